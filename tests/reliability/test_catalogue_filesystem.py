"""Catalogue, the file system: an output directory that exists (refused unless --force), an output path that is a
file or has no parent, a read-only parent, a full disk mid-write, a failed or interrupted rename, and a compile
interrupted mid-pass. The previous artifact always stays intact, byte for byte, and no temporary sibling remains.

Tests run as root, where chmod does not stop writes, so read-only and out-of-space are simulated by making the
file-system calls qwc makes raise the OSError the kernel would."""
from __future__ import annotations

import builtins
import errno
import os
import shutil

import pytest

import qwc.artifact
from helpers import compile_tiny, tiny_checkpoint
from reliability_util import (FAST, assert_fails, assert_no_partial, calib_file, cli, fastwam_trajectory, leftovers,
                              tree)

from qwc.artifact import read_artifact


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fs")
    ckpt = tiny_checkpoint(tmp)
    cal = calib_file(tmp / "cal.pt", [fastwam_trajectory(0), fastwam_trajectory(1)])
    prev = compile_tiny(tmp, "fp16", name="prev", calib_size=2)
    return ckpt, cal, prev.path


@pytest.fixture
def out(env, tmp_path):
    """A copy of a previous artifact at the output path."""
    d = tmp_path / "out"
    shutil.copytree(env[2], d)
    return d


def _args(env, out, *extra):
    return ["compile", "--checkpoint", env[0], "--calib", env[1], "--out", out, *FAST, *extra]


def _intact(out, before):
    assert tree(out) == before, "the previous artifact changed"
    assert read_artifact(out)
    assert leftovers(out) == [], leftovers(out)


def test_existing_output_is_refused_without_force_and_replaced_with_it(env, out, capsys):
    before = tree(out)
    assert_fails(capsys, _args(env, out), f"output directory {out} exists (pass --force to replace it)")
    _intact(out, before)
    code, err = cli(capsys, *_args(env, out, "--force", "--seed", "7"))
    assert code == 0, err
    assert tree(out) != before and read_artifact(out).manifest["seed"] == 7
    assert leftovers(out) == []


def test_output_path_is_a_file_or_has_no_parent(env, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("precious")
    assert_fails(capsys, _args(env, f, "--force"), f"output path {f} exists and is not a directory")
    assert f.read_text() == "precious" and leftovers(f) == []
    orphan = tmp_path / "no" / "such" / "out"
    assert_fails(capsys, _args(env, orphan), f"parent directory {orphan.parent} of the output does not exist")
    assert not (tmp_path / "no").exists()


def test_read_only_parent(env, tmp_path, capsys, monkeypatch):
    real_mkdir = qwc.artifact.Path.mkdir

    def mkdir(self, *a, **k):
        if self.name.startswith(".new.tmp-"):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(qwc.artifact.Path, "mkdir", mkdir)
    new = tmp_path / "new"
    assert_fails(capsys, _args(env, new), f"cannot write artifact {new}: Permission denied", "nothing was written")
    assert_no_partial(new)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod; simulated in test_read_only_parent")
def test_read_only_parent_chmod(env, tmp_path, capsys):  # pragma: no cover - CI runs as root
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert_fails(capsys, _args(env, ro / "new"), "Permission denied")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o700)


def _enospc_on(monkeypatch, name):
    """open() in qwc.artifact: the file ``name`` gets half its bytes written, then the disk is full."""
    class Full:
        def __init__(self, f):
            self.f = f

        def write(self, b):
            self.f.write(b[: len(b) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, k):
            return getattr(self.f, k)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    def fake_open(path, mode="r", *a, **k):
        f = builtins.open(path, mode, *a, **k)
        return Full(f) if str(path).endswith(name) and "w" in mode else f

    monkeypatch.setattr(qwc.artifact, "open", fake_open, raising=False)


@pytest.mark.parametrize("name", ["weights.safetensors", "manifest.json"])
def test_out_of_space_mid_write(env, out, capsys, monkeypatch, name):
    before = tree(out)
    _enospc_on(monkeypatch, name)
    assert_fails(capsys, _args(env, out, "--force"), f"cannot write artifact {out}: No space left on device")
    _intact(out, before)
    new = out.parent / "fresh"
    assert_fails(capsys, _args(env, new), "No space left on device")
    assert_no_partial(new)


def _rename_fails_on(monkeypatch, nth, exc):
    real = os.rename
    calls = []

    def rename(src, dst):
        calls.append((src, dst))
        if len(calls) == nth:
            raise exc
        return real(src, dst)

    monkeypatch.setattr(qwc.artifact.os, "rename", rename)
    return calls


def test_rename_into_place_fails(env, out, capsys, monkeypatch):
    """The previous artifact was moved aside when renaming the new one in failed: it is put back (before the fix it
    was left under .out.old-* and the output path was empty)."""
    before = tree(out)
    calls = _rename_fails_on(monkeypatch, 2, OSError(errno.EBUSY, "Device or resource busy"))
    assert_fails(capsys, _args(env, out, "--force"), f"cannot write artifact {out}: Device or resource busy")
    assert len(calls) == 3   # out -> old, tmp -> out (fails), old -> out
    _intact(out, before)


def test_interrupt_between_the_renames(env, out, capsys, monkeypatch):
    before = tree(out)
    _rename_fails_on(monkeypatch, 2, KeyboardInterrupt())
    assert_fails(capsys, _args(env, out, "--force"), rc=130)
    _intact(out, before)


def test_interrupt_mid_write(env, out, capsys, monkeypatch):
    before = tree(out)
    real_open = builtins.open

    def fake_open(path, mode="r", *a, **k):
        if str(path).endswith("graphs/video_prefill.txt") and "w" in mode:
            raise KeyboardInterrupt
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr(qwc.artifact, "open", fake_open, raising=False)
    code, err = cli(capsys, *_args(env, out, "--force"))
    assert code == 130 and "qwc: interrupted" in err
    _intact(out, before)


def test_interrupt_mid_pass(env, out, capsys, monkeypatch):
    from qwc.passes.assign_formats import AssignFormats

    def interrupted(self, state):
        raise KeyboardInterrupt

    monkeypatch.setattr(AssignFormats, "run", interrupted)
    before = tree(out)
    code, err = cli(capsys, *_args(env, out, "--force"))
    assert code == 130 and "qwc: interrupted" in err
    _intact(out, before)
    new = out.parent / "fresh"
    assert cli(capsys, *_args(env, new))[0] == 130
    assert_no_partial(new)
