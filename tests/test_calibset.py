"""The on-disk calibration set (qwc.calibset, docs/calibration.md): a set written by a user's own script compiles the
tiny Fast-WAM; a bad set is refused before any pass, naming the file, the field and the expected shape; `--calib
NAME` takes a benchmark's D_cal; the converter from push2d's demonstrations writes a set with the same manifest
sha256 as the benchmark's D_cal it came from."""
from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from qwc import calib_cli, calibset, calibset_write
from qwc.benchmark import calibration_for
from qwc.calib_source import resolve
from qwc.cli import main
from qwc.compiler import calibration_digest
from qwc.digest import sha256_bytes
from qwc.errors import CalibrationError
from qwc.plugins import registry

ROOT = Path(__file__).resolve().parent.parent
FAST = ["--quiet", "--recipe", "rtn-w4a4", "--threads", "1"]


def _script():
    spec = importlib.util.spec_from_file_location("write_calib", ROOT / "examples" / "calibration" / "write_calib.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def script():
    return _script()


@pytest.fixture(scope="module")
def fastwam():
    p = registry().arch("fastwam")
    return p, p.build("tiny", device="meta")


def _run(capsys, *args, stdout=False):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return (rc, cap.out, cap.err) if stdout else (rc, cap.err)


def _no_pass(monkeypatch):
    """Fail the test if any pass runs."""
    from qwc import pipeline

    def boom(self, state):
        raise AssertionError("a pass ran")
    monkeypatch.setattr(pipeline.PassManager, "run", boom)


# ------------------------------------------------------------------------------------------------ the user's script
def test_the_example_declares_the_arch_schema(script):
    fields = calib_cli.schema("fastwam", "tiny")["fields"]
    assert {k: v for k, v in fields.items() if v.get("required", True)} == script.FIELDS


def test_a_set_written_by_the_users_script_compiles_tiny_fastwam(script, tmp_path, capsys, fastwam):
    cal = tmp_path / "my-calib"
    script.main(["--out", str(cal), "--episodes", "3", "--per-file", "2"])
    assert sorted(os.listdir(cal)) == ["calibration.json", "shard-00000.safetensors", "shard-00001.safetensors"]
    out = tmp_path / "art"
    rc, err = _run(capsys, "compile", "--calib", cal, "--out", out, *FAST)
    assert rc == 0, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["calibration"]["source"] == str(cal) and man["calibration"]["trajectories"] == 3
    # the manifest's sha256 is the data's, whatever the files: one episode per file, written by qwc, is the same set
    plugin, model = fastwam
    per_episode = calibset_write.write(tmp_path / "again", calibset.read(cal, plugin, model), "fastwam", "tiny")
    again = calibset.read(per_episode, plugin, model)
    assert len(list(per_episode.glob("episode-*.safetensors"))) == 3
    assert calibration_digest(again) == man["calibration"]["sha256"]
    traj = again[1]
    assert traj["id"] == 1 and traj["proprio"].shape == (2, 4) and traj["video"].dtype == torch.float32


def test_a_wrong_shape_is_refused_before_any_pass(script, tmp_path, capsys, monkeypatch):
    eps = list(script.my_episodes(3, points=2))
    eps[1][1]["proprio"] = np.zeros((2, 5), np.float32)
    cal = script.write_set(str(tmp_path / "cal"), eps)
    _no_pass(monkeypatch)
    out = tmp_path / "art"
    rc, err = _run(capsys, "compile", "--calib", cal, "--out", out, *FAST)
    assert rc == 2
    assert err.startswith("qwc: error: calibration set") and err.count("\n") == 1, err
    for needle in ("file episode-00001.safetensors", "episode 1", "field 'proprio'", "shape (2, 5)", "(P, 4)"):
        assert needle in err, err
    assert not out.exists() and sorted(os.listdir(tmp_path)) == ["cal"]


# --------------------------------------------------------------------------------------------------- validation
def _set(tmp_path, script, n=2, per_file=1, **over):
    eps = list(script.my_episodes(n, points=2))
    return Path(script.write_set(str(tmp_path / "cal"), eps, per_file=per_file, **over))


def _edit(cal: Path, fn):
    h = json.loads((cal / "calibration.json").read_text())
    fn(h)
    (cal / "calibration.json").write_text(json.dumps(h))


def _resave(cal: Path, name: str, tensors: dict):
    """Rewrite a file (and its sha256 in the header): the damage is in the data, not the checksum."""
    from safetensors.torch import save
    data = save(tensors)
    (cal / name).write_bytes(data)
    _edit(cal, lambda h: h["files"].__setitem__(name, sha256_bytes(data)))


def _tensors(cal: Path, name: str) -> dict:
    from safetensors.torch import load_file
    return load_file(cal / name)


CASES = {
    "unknown field": (lambda c: _edit(c, lambda h: h["fields"].__setitem__("depth", {"dtype": "float32",
                                                                                     "shape": ["P"]})),
                      ["'fields' missing [], unexpected ['depth']", "proprio: torch.float32 (P, 4)"]),
    "missing field": (lambda c: _edit(c, lambda h: h["fields"].pop("context")),
                      ["'fields' missing ['context']"]),
    "dtype in header": (lambda c: _edit(c, lambda h: h["fields"]["video"].__setitem__("dtype", "float16")),
                        ["field 'video' is declared float16", "torch.float32 (P, 48, 3, 16, 16)"]),
    "shape in header": (lambda c: _edit(c, lambda h: h["fields"]["actions"].__setitem__("shape", ["P", 8, 2])),
                        ["field 'actions' is declared with shape (P, 8, 2)", "expects (P, 16, 2)"]),
    "arch": (lambda c: _edit(c, lambda h: h.__setitem__("arch", "lingbot_va")),
             ["written for lingbot_va/tiny", "this compile is fastwam/tiny"]),
    "config": (lambda c: _edit(c, lambda h: h.__setitem__("config", "mid")),
               ["written for fastwam/mid", "this compile is fastwam/tiny"]),
    "version": (lambda c: _edit(c, lambda h: h.__setitem__("version", 2)), ["'version' is 2"]),
    "count": (lambda c: _edit(c, lambda h: h.__setitem__("num_episodes", 3)),
              ["'num_episodes' is 3, its 'episodes' list holds 2"]),
    "duplicate id": (lambda c: _edit(c, lambda h: h["episodes"][1].__setitem__("id", 0)),
                     ["episode #1: id 0 repeats episode #0"]),
    "escaping path": (lambda c: _edit(c, lambda h: h["files"].__setitem__("../x.safetensors", "0" * 64)),
                      ["file name '../x.safetensors' is not a plain relative path"]),
    "symlink out": (lambda c: (Path(c.parent / "outside.safetensors").write_bytes(b"x"),
                               os.symlink(c.parent / "outside.safetensors", c / "link.safetensors"),
                               _edit(c, lambda h: h["files"].__setitem__("link.safetensors", "0" * 64))),
                    ["file link.safetensors resolves to", "outside the set's folder"]),
    "missing file": (lambda c: (c / "episode-00001.safetensors").unlink(),
                     ["file episode-00001.safetensors (listed in calibration.json) is missing"]),
    "tampered": (lambda c: (lambda b: (c / "episode-00000.safetensors").write_bytes(
                     b[:-1] + bytes([b[-1] ^ 1])))((c / "episode-00000.safetensors").read_bytes()),
                 ["file episode-00000.safetensors: sha256 differs"]),
    "truncated": (lambda c: (lambda b: ((c / "episode-00000.safetensors").write_bytes(b[:-100]), _edit(
                     c, lambda h: h["files"].__setitem__("episode-00000.safetensors", sha256_bytes(
                         b[:-100])))))((c / "episode-00000.safetensors").read_bytes()),
                  ["file episode-00000.safetensors: the safetensors header accounts for", "(truncated)"]),
    "missing tensor": (lambda c: _resave(c, "episode-00001.safetensors", {
                           k: v for k, v in _tensors(c, "episode-00001.safetensors").items() if k != "1/context"}),
                       ["file episode-00001.safetensors: tensors missing ['1/context']"]),
    "dtype in data": (lambda c: _resave(c, "episode-00000.safetensors", {
                          k: (v.double() if k == "0/actions" else v)
                          for k, v in _tensors(c, "episode-00000.safetensors").items()}),
                      ["episode 0: field 'actions' is float64 of shape (2, 16, 2), expected float32"]),
    "inconsistent P": (lambda c: _resave(c, "episode-00000.safetensors", {
                           k: (v[:1] if k == "0/video" else v)
                           for k, v in _tensors(c, "episode-00000.safetensors").items()}),
                       ["episode 0: field 'video' has shape (1, 48, 3, 16, 16)", "bound so far: P=2"]),
    "NaN": (lambda c: _resave(c, "episode-00001.safetensors", {
                k: (v.index_fill(0, torch.tensor([1]), float("nan")) if k == "1/context" else v)
                for k, v in _tensors(c, "episode-00001.safetensors").items()}),
            ["file episode-00001.safetensors: episode 1: field 'context' holds NaN or Inf"]),
    "Inf": (lambda c: _resave(c, "episode-00000.safetensors", {
                k: (v.index_fill(0, torch.tensor([0]), float("inf")) if k == "0/proprio" else v)
                for k, v in _tensors(c, "episode-00000.safetensors").items()}),
            ["episode 0: field 'proprio' holds NaN or Inf"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_bad_set_is_refused_naming_what_is_wrong(case, script, tmp_path, fastwam):
    damage, needles = CASES[case]
    cal = _set(tmp_path, script)
    damage(cal)
    with pytest.raises(CalibrationError) as exc:
        calibset.read(cal, *fastwam)
    assert str(exc.value).startswith(f"calibration set {cal}"), exc.value
    for n in needles:
        assert n in str(exc.value), exc.value


def test_scalar_fields_against_the_schema(tmp_path):
    """LingBot-VA's int fields live in the episode entries and must equal the config's values."""
    plugin = registry().arch("lingbot_va")
    model = plugin.build("tiny", device="meta")
    trajs = plugin.synthetic_calibration_set(model, 2, 0)
    cal = calibset_write.write(tmp_path / "cal", trajs, "lingbot_va", "tiny", plugin.calibration_schema(model))
    back = calibset.read(cal, plugin, model)
    assert calibration_digest(back) == calibration_digest(trajs)
    assert back[0]["frame_chunk"] == model.cfg.frame_chunk
    _edit(cal, lambda h: h["episodes"][1].__setitem__("frame_chunk", model.cfg.frame_chunk + 1))
    with pytest.raises(CalibrationError, match=r"episode 1: field 'frame_chunk' is 3, expected int == 2"):
        calibset.read(cal, plugin, model)


def test_the_set_is_read_lazily_and_a_file_changed_since_is_refused(script, tmp_path, fastwam):
    cal = _set(tmp_path, script, n=3)
    cs = calibset.read(cal, *fastwam)
    assert len(cs) == 3 and not any(isinstance(v, torch.Tensor) for e in cs.episodes for v in e.values())
    assert [t["id"] for t in cs[1:]] == [1, 2]
    f = cal / "episode-00002.safetensors"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10 ** 9))
    with pytest.raises(CalibrationError, match="file episode-00002.safetensors changed after it was validated"):
        cs[2]


# ------------------------------------------------------------------------------- --calib NAME and the converter
def test_calib_spec_is_a_path_or_a_benchmark_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve("push2d").kind == "benchmark"
    with pytest.raises(CalibrationError, match=r"--calib nope: no such file or folder, and no benchmark of that name "
                                               r"\(benchmarks: libero, metaworld, push2d\)"):
        resolve("nope")
    with pytest.raises(CalibrationError, match=r"--calib ./push2d: no such file or folder$"):
        resolve("./push2d")
    (tmp_path / "push2d").mkdir()
    with pytest.raises(CalibrationError, match=r"ambiguous.*write ./push2d for the path"):
        resolve("push2d")
    assert resolve("./push2d").kind == "path"
    (tmp_path / "mycal").mkdir()
    src = resolve("mycal")
    assert src.kind == "path" and src.path == Path("mycal")


def test_calib_benchmark_refuses_a_config_it_does_not_support(tmp_path, capsys, monkeypatch):
    _no_pass(monkeypatch)
    out = tmp_path / "art"
    rc, err = _run(capsys, "compile", "--arch", "lingbot_va", "--config", "tiny", "--calib", "push2d", "--out", out,
                   *FAST)
    assert rc == 2 and ("benchmark 'push2d' does not support arch 'lingbot_va' config 'tiny'; it supports fastwam "
                        "(config tiny)") in err, err
    assert not out.exists()


def test_the_push2d_converter_writes_the_benchmarks_dcal(tmp_path, capsys, fastwam):
    """qwc calib export --benchmark push2d: the set read back is the D_cal that `--calib push2d` (and the default
    compile) draws, tensor for tensor, so the compile's manifest sha256 is the same."""
    cal = tmp_path / "push2d-cal"
    rc, err = _run(capsys, "calib", "export", "--benchmark", "push2d", "--arch", "fastwam", "--n", "2",
                   "--episodes-per-file", "2", "--out", cal)
    assert rc == 0, err
    plugin, model = fastwam
    dcal = calibration_for(plugin, model, 2, 42)
    back = calibset.read(cal, plugin, model)
    assert [t["seed"] for t in back] == [t["seed"] for t in dcal]
    for a, b in zip(back, dcal):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))
    out = tmp_path / "art"
    rc, err = _run(capsys, "compile", "--calib", cal, "--out", out, *FAST)
    assert rc == 0, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["calibration"]["sha256"] == calibration_digest(dcal)
    rc, err = _run(capsys, "calib", "export", "--benchmark", "push2d", "--arch", "fastwam", "--n", "2", "--out", cal)
    assert rc == 2 and f"output {cal} exists" in err
    rc, text, err = _run(capsys, "calib", "check", cal, stdout=True)
    assert rc == 0 and "2 episodes in 1 files, valid for fastwam/tiny" in text, err


def test_the_torch_file_converter_keeps_the_data(script, tmp_path, capsys, fastwam):
    trajs = [{"id": i, "seed": 10 ** 6 + i, **{k: torch.from_numpy(a) for k, a in arrays.items()}}
             for i, arrays in script.my_episodes(2, points=1)]
    torch.save(trajs, tmp_path / "old.pt")
    rc, err = _run(capsys, "calib", "export", "--torch", tmp_path / "old.pt", "--arch", "fastwam", "--out",
                   tmp_path / "new")
    assert rc == 0, err
    back = calibset.read(tmp_path / "new", *fastwam)
    assert calibration_digest(back) == calibration_digest(trajs) and back[1]["seed"] == 10 ** 6 + 1
    rc, err = _run(capsys, "calib", "export", "--torch", tmp_path / "old.pt", "--benchmark", "push2d", "--arch",
                   "fastwam", "--out", tmp_path / "x")
    assert rc == 2 and "takes one of --benchmark NAME and --torch FILE" in err and not (tmp_path / "x").exists()
