"""Catalogue, path confinement: a file that names another file (a LingBot-VA shard index, an artifact manifest, an ONNX
manifest) cannot make qwc read or follow anything outside its folder, symlinks inside an artifact are refused, and
the checkpoint digest the manifest records covers every byte the loader read."""
from __future__ import annotations

import json
import os
import shutil

import pytest

import qwc
from helpers import compile_tiny
from reliability_util import FAST, assert_fails, assert_no_partial, tree

from qwc.arch_plugins.lingbot_va import checkpoint as LB
from qwc.compiler import _checkpoint_sha
from qwc.errors import ArtifactError, CheckpointError
from qwc.plugins import registry


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("paths")
    d = tmp / "sharded"
    LB.save(registry().arch("lingbot_va").build("tiny", seed=0), str(d), max_shard_bytes=400_000)
    return d


def _lb_fails(capsys, tmp_path, ckpt, *needles):
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--arch", "lingbot_va", "--config", "tiny", "--checkpoint", ckpt, "--out", out,
                          "--calib-size", "2", *FAST], *needles)
    assert_no_partial(out)


def _with_entry(sharded, tmp_path, edit):
    """A copy of the sharded checkpoint whose index points one shard's keys at ``edit(t, shard)``."""
    d = shutil.copytree(sharded, tmp_path / "ck")
    t = d / "transformer"
    index = json.loads((t / LB.INDEX).read_text())
    shard = sorted(set(index["weight_map"].values()))[-1]
    target = edit(t, shard)
    key = sorted(k for k, v in index["weight_map"].items() if v == shard)[0]
    index["weight_map"] = {k: (target if v == shard else v) for k, v in index["weight_map"].items()}
    (t / LB.INDEX).write_text(json.dumps(index))
    return d, key, target


@pytest.mark.parametrize("how", ["dotdot", "absolute"])
def test_lingbot_index_entry_outside_the_folder(sharded, tmp_path, capsys, how):
    """The index names a real, loadable shard outside the folder (before the fix it was read, and the recorded
    digest did not cover it: different weights, same sha256)."""
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def edit(t, shard):
        shutil.move(t / shard, elsewhere / shard)
        return f"../../elsewhere/{shard}" if how == "dotdot" else str(elsewhere / shard)

    d, key, target = _with_entry(sharded, tmp_path, edit)
    _lb_fails(capsys, tmp_path, d, f"the index entry {key!r} -> {target!r} is not a file name inside the folder")


def test_lingbot_shard_symlinked_out_of_the_folder(sharded, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def edit(t, shard):
        shutil.move(t / shard, elsewhere / shard)
        (t / shard).symlink_to(elsewhere / shard)
        return shard

    d, key, shard = _with_entry(sharded, tmp_path, edit)
    _lb_fails(capsys, tmp_path, d, f"{shard!r} is a symlink to {elsewhere / shard}, outside the folder")
    # the config and the single-file weights likewise
    single = tmp_path / "single"
    LB.save(registry().arch("lingbot_va").build("tiny", seed=0), str(single))
    t = single / "transformer"
    shutil.move(t / "config.json", elsewhere / "config.json")
    (t / "config.json").symlink_to(elsewhere / "config.json")
    _lb_fails(capsys, tmp_path, single, "the config 'config.json' is a symlink to")


def test_checkpoint_digest_covers_every_file_read(sharded, tmp_path):
    """A change to any byte the LingBot-VA loader reads (each shard, the index, the config) changes the digest the
    manifest records; a symlink out of the folder is refused rather than hashed by name."""
    d = shutil.copytree(sharded, tmp_path / "ck")
    t = d / "transformer"
    base = _checkpoint_sha(d)
    read = sorted(p.name for p in t.iterdir())
    assert LB.INDEX in read and "config.json" in read and sum(".safetensors" in n for n in read) >= 3
    for name in read:
        f = t / name
        raw = f.read_bytes()
        f.write_bytes(raw[:-1] + bytes([raw[-1] ^ 1]))
        assert _checkpoint_sha(d) != base, name
        f.write_bytes(raw)
    assert _checkpoint_sha(d) == base
    (d / "notes").symlink_to(tmp_path)
    with pytest.raises(CheckpointError, match="notes is a symlink to .* outside the checkpoint folder"):
        _checkpoint_sha(d)


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    return compile_tiny(tmp_path_factory.mktemp("artsym"), "fp16", calib_size=2).path


@pytest.mark.parametrize("what", ["graphs", "weights.safetensors", "extra"])
def test_symlinks_inside_an_artifact_are_refused(art, tmp_path, capsys, what):
    """A symlink inside an artifact - even to a byte-identical copy outside, which passes every hash - is refused by
    qwc inspect and qwc.load (before the fix it was followed)."""
    d = shutil.copytree(art, tmp_path / "a")
    outside = tmp_path / "outside"
    outside.mkdir()
    if what == "extra":
        (d / "extra").symlink_to(outside)
        rel = "extra"
    else:
        shutil.move(d / what, outside / what)
        (d / what).symlink_to(outside / what)
        rel = what
    before = tree(outside)
    assert_fails(capsys, ["inspect", d], f"{rel} is a symlink (refused: it can point outside)")
    with pytest.raises(ArtifactError, match="is a symlink"):
        qwc.load(d)
    assert tree(outside) == before


def test_onnx_manifest_names_are_confined(art, tmp_path):
    pytest.importorskip("onnx")
    from qwc.onnx import export_onnx, graph_for, read_manifest
    from qwc.onnx.errors import ExportError
    d = tmp_path / "e"
    export_onnx(art, mode="video_prefill", out=d)
    assert graph_for(d, "video_prefill", 0) == d / "video_prefill.onnx"
    man = json.loads((d / "onnx_manifest.json").read_text())
    del man["manifest_sha256"]          # an export of an older qwc (no digest): its names are still confined
    man["modes"]["video_prefill"]["schedule"]["0"] = "../../etc/passwd"
    (d / "onnx_manifest.json").write_text(json.dumps(man))
    with pytest.raises(ExportError, match=r"step 0 graph '../../etc/passwd' is not a file name inside"):
        graph_for(d, "video_prefill", 0)
    man["modes"]["video_prefill"]["schedule"]["0"] = "video_prefill.onnx"
    (d / "onnx_manifest.json").write_text(json.dumps(man))
    os.rename(d / "video_prefill.onnx", tmp_path / "g.onnx")
    (d / "video_prefill.onnx").symlink_to(tmp_path / "g.onnx")
    with pytest.raises(ExportError, match="video_prefill.onnx is a symlink"):
        read_manifest(d)
    man["manifest_sha256"] = "0" * 64
    (d / "onnx_manifest.json").write_text(json.dumps(man))
    with pytest.raises(ExportError, match="does not match its manifest_sha256"):
        read_manifest(d)
