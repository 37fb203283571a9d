"""Catalogue, output safety: qwc replaces only a directory it verifiably wrote, never one that holds or lies inside an
input of the run or inside another qwc directory; interrupted replacements (the state a SIGKILL leaves, built here
directly) are recovered by the next compile, `qwc inspect` and `qwc.load`; a second writer of one output fails at
once; export-onnx and report obey the same rules. Every refusal is exit 2 with nothing touched."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

import qwc
from helpers import compile_tiny, tiny_checkpoint
from reliability_util import FAST, assert_fails, calib_file, cli, fastwam_trajectory, leftovers, reseal, tree

from qwc.artifact import read_artifact
from qwc.outdir import MARKER


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("outsafe")
    ckpt = tiny_checkpoint(tmp)
    cal = calib_file(tmp / "cal.pt", [fastwam_trajectory(0), fastwam_trajectory(1)])
    prev = compile_tiny(tmp, "fp16", name="prev", calib_size=2)
    return ckpt, cal, prev.path


def _args(env, out, *extra):
    return ["compile", "--checkpoint", env[0], "--calib", env[1], "--out", out, *FAST, *extra]


def _copy(env, d):
    shutil.copytree(env[2], d)
    return d


def _snapshot(d):
    """Every path under d (files with their bytes) - to assert that nothing at all changed."""
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def test_force_refuses_a_directory_that_is_no_qwc_artifact(env, tmp_path, capsys):
    user = tmp_path / "photos"
    (user / "2026").mkdir(parents=True)
    (user / "2026" / "a.jpg").write_bytes(b"\xff\xd8 precious")
    before = _snapshot(user)
    assert_fails(capsys, _args(env, user, "--force"), f"output directory {user} is not a qwc artifact qwc wrote",
                 "holds no manifest.json", "move or delete it yourself")
    assert _snapshot(user) == before and leftovers(user) == []


def test_force_refuses_an_artifact_holding_a_foreign_or_changed_file(env, tmp_path, capsys):
    art = _copy(env, tmp_path / "art")
    (art / "graphs" / "my_notes.txt").write_text("mine")
    before = _snapshot(art)
    assert_fails(capsys, _args(env, art, "--force"), "holds files its manifest.json does not list",
                 "graphs/my_notes.txt")
    assert _snapshot(art) == before
    art2 = _copy(env, tmp_path / "art2")
    (art2 / "plan.json").write_text((art2 / "plan.json").read_text() + " ")
    before = _snapshot(art2)
    assert_fails(capsys, _args(env, art2, "--force"), "plan.json was changed since qwc wrote it")
    assert _snapshot(art2) == before


def test_output_that_contains_or_is_inside_an_input(env, tmp_path, capsys):
    ck_dir = tmp_path / "ckdir"
    ck_dir.mkdir()
    ckpt = ck_dir / "model.pt"
    shutil.copy(env[0], ckpt)
    before = _snapshot(ck_dir)
    base = ["compile", "--checkpoint", ckpt, "--calib", env[1], *FAST, "--force", "--out"]
    assert_fails(capsys, base + [ck_dir], f"output {ck_dir} contains the input {ckpt} of this run")
    assert_fails(capsys, base + [ckpt], f"output {ckpt} contains the input {ckpt}")      # the checkpoint itself
    assert _snapshot(ck_dir) == before
    cal_dir = tmp_path / "caldir"
    cal_dir.mkdir()
    cal = shutil.copy(env[1], cal_dir / "cal.pt")
    assert_fails(capsys, ["compile", "--checkpoint", env[0], "--calib", cal, *FAST, "--force", "--out", cal_dir],
                 f"contains the input {cal}")
    # inside a checkpoint folder (LingBot-VA's layout is a folder)
    lb = tiny_checkpoint(tmp_path, arch="lingbot_va")
    inside = lb / "out"
    assert_fails(capsys, ["compile", "--arch", "lingbot_va", "--checkpoint", lb, *FAST, "--calib-size", "2",
                          "--out", inside], f"output {inside} is inside the input {lb}")
    assert not inside.exists()


def test_output_that_is_a_symlink(env, tmp_path, capsys):
    target = _copy(env, tmp_path / "real")
    link = tmp_path / "link"
    link.symlink_to(target)
    before = tree(target)
    assert_fails(capsys, _args(env, link, "--force"), f"output path {link} is a symlink (to {target})",
                 "pass the target path instead")
    assert link.is_symlink() and tree(target) == before


def test_output_inside_an_existing_artifact(env, tmp_path, capsys):
    art = _copy(env, tmp_path / "art")
    before = tree(art)
    for sub in (art / "graphs" / "x", art / "nested"):
        assert_fails(capsys, _args(env, sub), f"output {sub} is inside the qwc artifact {art}")
    assert tree(art) == before and read_artifact(art)


def test_output_name_too_long_fails_before_any_work(env, tmp_path, capsys, monkeypatch):
    import qwc.compiler as C

    def never(*a, **k):
        raise AssertionError("the checkpoint was loaded before the output path was checked")

    monkeypatch.setattr(C, "_checkpoint_sha", never)
    for n in (242, 256):            # 242 + the 14 bytes of '.' + '.tmp-XXXXXXXX' > 255; 256 > 255 alone
        out = tmp_path / ("n" * n)
        assert_fails(capsys, _args(env, out), "exceeds this file system's 255-byte name limit")
        assert os.listdir(tmp_path) == []
    ok = tmp_path / ("n" * 241)     # 241 + 14 = 255 fits
    monkeypatch.undo()
    assert cli(capsys, *_args(env, ok))[0] == 0 and read_artifact(ok) and leftovers(ok) == []


def test_unwritable_parent_fails_before_any_work(env, tmp_path, capsys, monkeypatch):
    import qwc.outdir as O
    monkeypatch.setattr(O.os, "access", lambda p, mode: False)
    out = tmp_path / "new"
    assert_fails(capsys, _args(env, out), f"parent directory {tmp_path} of the output is not writable")
    assert not out.exists() and leftovers(out) == []


def _strand_old(art, name="0123abcd"):
    """The state a SIGKILL between the two renames of --force leaves: OUT moved aside, nothing at OUT."""
    old = art.parent / f".{art.name}.old-{name}"
    os.rename(art, old)
    return old


def test_interrupted_force_is_restored_by_inspect_load_and_compile(env, tmp_path, capsys):
    for how in ("inspect", "load", "compile"):
        art = _copy(env, tmp_path / how)
        before = tree(art)
        _strand_old(art)
        assert not art.exists()
        if how == "inspect":
            code, err = cli(capsys, "inspect", art)
            assert code == 0, err
        elif how == "load":
            capsys.readouterr()
            qwc.load(art)
            err = capsys.readouterr().err
        else:   # the next compile restores it, then refuses to replace it without --force, as for any artifact
            code, err = cli(capsys, *_args(env, art))
            assert code == 2 and f"qwc: error: output directory {art} exists (pass --force" in err, err
        assert f"restored {art} from .{how}.old-0123abcd" in err, err
        assert tree(art) == before and leftovers(art) == []


def test_stranded_temporaries_are_removed_and_foreign_ones_kept(env, tmp_path, capsys):
    art = _copy(env, tmp_path / "out")
    before = tree(art)
    complete = shutil.copytree(art, tmp_path / ".out.tmp-0000aaaa")       # SIGKILL just before the rename
    partial = tmp_path / ".out.tmp-0000bbbb"                                 # SIGKILL mid-write
    (partial / "graphs").mkdir(parents=True)
    (partial / MARKER).touch()
    (partial / "plan.json").write_bytes(b"{\"half")
    (partial / "graphs" / "video_prefill.txt").write_bytes(b"graph")
    done = shutil.copytree(art, tmp_path / ".out.old-0000cccc")              # SIGKILL before the old was deleted
    emptied = tmp_path / ".out.old-0000eeee"                                 # SIGKILL after its last file went
    (emptied / "graphs").mkdir(parents=True)
    foreign = tmp_path / ".out.tmp-0000dddd"                                 # not qwc's: a user file in it
    foreign.mkdir()
    (foreign / MARKER).touch()
    (foreign / "thesis.tex").write_text("mine")
    code, err = cli(capsys, "inspect", art)
    assert code == 0, err
    for p in (complete, partial, done, emptied):
        assert not p.exists() and f"removed the stranded temporary qwc artifact {p}" in err.replace(
            "moved-aside", "temporary")
    assert (foreign / "thesis.tex").read_text() == "mine"
    assert f"left {foreign} alone: it is not verifiably a qwc artifact qwc wrote" in err
    assert tree(art) == before
    shutil.rmtree(foreign)
    # a compile with --force afterwards: replaced, nothing beside it
    code, err = cli(capsys, *_args(env, art, "--force", "--seed", "3"))
    assert code == 0, err
    assert read_artifact(art).manifest["seed"] == 3 and leftovers(art) == []


def _hold_lock(path):
    """A separate process holding the flock of ``path`` (as a running compile does); returns it once it holds."""
    code = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
            "fcntl.flock(fd, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_concurrent_compile_fails_at_once_and_a_killed_holder_leaves_no_stale_lock(env, tmp_path, capsys,
                                                                                     monkeypatch):
    import qwc.compiler as C
    out = tmp_path / "busy"
    holder = _hold_lock(tmp_path / ".busy.lock")
    try:
        def never(*a, **k):
            raise AssertionError("work started although the output is locked")
        monkeypatch.setattr(C, "_checkpoint_sha", never)
        t0 = time.monotonic()
        assert_fails(capsys, _args(env, out), f"qwc artifact {out} is being written by another qwc process",
                     ".busy.lock")
        assert time.monotonic() - t0 < 5
        assert not out.exists()
    finally:
        holder.kill()                   # SIGKILL: the kernel drops the flock, the lock file stays
        holder.wait()
    monkeypatch.undo()
    assert (tmp_path / ".busy.lock").exists()
    code, err = cli(capsys, *_args(env, out))
    assert code == 0, err
    assert leftovers(out) == []       # the lock file is gone with the compile that took it over


def test_report_never_writes_into_an_artifact_or_a_user_folder(env, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    art = _copy(env, tmp_path / "art")
    before = tree(art)
    assert_fails(capsys, ["report", art, "--out", art], f"output {art} contains the input {art}")
    assert_fails(capsys, ["report", art, "--out", art / "graphs" / "r"], f"is inside the input {art}")
    user = tmp_path / "pictures"
    user.mkdir()
    (user / "allocation.png").write_bytes(b"my own plot")
    assert_fails(capsys, ["report", art, "--out", user], "is not a qwc report qwc wrote")
    assert (user / "allocation.png").read_bytes() == b"my own plot"
    # an fp16 plan holds no evidence: the error leaves no empty report folder behind (it used to)
    assert_fails(capsys, ["report", art], "the plan holds no diagnostics to plot")
    assert not (tmp_path / "art-report").exists() and leftovers(tmp_path / "art-report") == []
    assert tree(art) == before


def test_report_written_whole_and_replaced_only_when_its_own(env, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from qwc.plan import QuantPlan
    art = _copy(env, tmp_path / "art")
    plan = QuantPlan.from_json((art / "plan.json").read_bytes())
    sched = next(iter(plan.schedules.values()))
    sched.evidence = {"S_syn": [1.0 + t for t in range(sched.steps)]}
    (art / "plan.json").write_text(plan.to_json())
    reseal(art)
    rep = tmp_path / "rep"
    for _ in range(2):              # the second run replaces the first report
        code, err = cli(capsys, "report", art, "--out", rep)
        assert code == 0, err
        assert sorted(p.name for p in rep.iterdir()) == ["qwc_report.json", "schedule_profiles.png"]
        assert leftovers(rep) == []
    man = json.loads((rep / "qwc_report.json").read_text())
    assert set(man["files"]) == {"schedule_profiles.png"}
    (rep / "extra.txt").write_text("mine")
    assert_fails(capsys, ["report", art, "--out", rep], "holds files its qwc_report.json does not list")
    assert (rep / "extra.txt").read_text() == "mine"


@pytest.fixture(scope="module")
def onnx_export(env, tmp_path_factory):
    pytest.importorskip("onnx")
    from qwc.onnx import export_onnx
    d = tmp_path_factory.mktemp("onx") / "e"
    export_onnx(env[2], mode="video_prefill", out=d)
    return d


def test_export_onnx_never_deletes_what_a_foreign_or_tampered_manifest_lists(env, onnx_export, tmp_path, capsys):
    victim_dir = tmp_path / "victim"
    victim_dir.mkdir()
    (victim_dir / "model.onnx").write_bytes(b"someone else's model")
    (tmp_path / "outside.txt").write_text("outside")
    forged = {"format": "qwc-onnx", "version": 1, "external_data": "../outside.txt",
              "modes": {"video_prefill": {"graphs": {"model.onnx": {}}}}}
    (victim_dir / "onnx_manifest.json").write_text(json.dumps(forged))
    before = _snapshot(victim_dir)
    assert_fails(capsys, ["export-onnx", env[2], "--mode", "video_prefill", "--out", victim_dir],
                 f"output directory {victim_dir} is not a qwc ONNX export qwc wrote",
                 "does not match its manifest_sha256")
    assert _snapshot(victim_dir) == before and (tmp_path / "outside.txt").read_text() == "outside"
    # a real export whose manifest was edited to list a user's file (and re-sealed to its own digest)
    mine = tmp_path / "mine"
    shutil.copytree(onnx_export, mine)
    (mine / "notes.onnx").write_bytes(b"my notes")
    man = json.loads((mine / "onnx_manifest.json").read_text())
    man["files"]["notes.onnx"] = "0" * 64
    from qwc.artifact import manifest_digest
    man["manifest_sha256"] = manifest_digest(man)
    (mine / "onnx_manifest.json").write_text(json.dumps(man))
    before = _snapshot(mine)
    assert_fails(capsys, ["export-onnx", env[2], "--mode", "video_prefill", "--out", mine],
                 "notes.onnx was changed since qwc wrote it")
    assert _snapshot(mine) == before
    # into the artifact itself, or a folder holding it
    assert_fails(capsys, ["export-onnx", env[2], "--out", env[2] / "onnx"], "inside the artifact")
    assert_fails(capsys, ["export-onnx", env[2], "--out", env[2].parent], f"contains the input {env[2]}")


def test_export_onnx_replaces_its_own_export_whole(env, onnx_export, tmp_path, capsys):
    d = tmp_path / "again"
    shutil.copytree(onnx_export, d)
    stranded = tmp_path / ".again.tmp-0000abcd"          # an export SIGKILLed mid-write
    stranded.mkdir()
    (stranded / MARKER).touch()
    (stranded / "video_prefill.onnx").write_bytes(b"half a graph")
    code, err = cli(capsys, "export-onnx", env[2], "--mode", "action_denoise", "--out", d)
    assert code == 0, err
    assert f"removed the stranded temporary qwc ONNX export {stranded}" in err and not stranded.exists()
    assert sorted(p.name for p in d.iterdir()) == ["action_denoise.onnx", "onnx_manifest.json"]
    assert leftovers(d) == []
    man = json.loads((d / "onnx_manifest.json").read_text())
    from qwc.artifact import manifest_digest, sha256_file
    assert man["manifest_sha256"] == manifest_digest(man)
    assert man["files"] == {"action_denoise.onnx": sha256_file(d / "action_denoise.onnx")}
