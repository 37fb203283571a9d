"""The out-of-tree example benchmark plugin examples/qwc-reach2d (issue 25).

``test_install_eval_uninstall`` installs the package into the running environment with pip (from a scratch copy,
offline, as tests/test_toywam.py does for the example arch), checks through fresh interpreters that `qwc plugins`
lists the benchmark under its package and that `qwc eval` runs its task on the bundled tiny Fast-WAM, then uninstalls
it and checks that it is gone. The in-process test checks the plugin's protocol behaviour through the registry.
"""
from __future__ import annotations

import importlib
import json
import shutil
import sys
from pathlib import Path

import pytest

import qwc
from qwc.errors import BenchmarkError
from qwc.plugins import build_registry

from test_toywam import QWC, _offline_build_flags, _pip, _run

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "qwc-reach2d"
DIST = "qwc-reach2d"
BUNDLED = ROOT / "benchmark_plugins" / "push2d" / "data" / "fastwam_push2d.pt"


def _benchmarks(cwd) -> dict:
    data = json.loads(_run([QWC, "plugins", "--json"], cwd).stdout)
    return {e["name"]: e for e in data["benchmarks"]}


def test_install_eval_uninstall(tmp_path):
    import importlib.metadata as md
    try:
        md.distribution(DIST)
        pytest.skip(f"{DIST} is installed in this environment already; not touching it")
    except md.PackageNotFoundError:
        pass
    src = tmp_path / "src" / "qwc-reach2d"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    _pip("install", *_offline_build_flags(), "--no-deps", str(src), cwd=tmp_path)
    try:
        rows = _benchmarks(tmp_path)
        assert rows["reach2d"]["package"] == DIST and rows["reach2d"]["supports"] == {"fastwam": ["tiny"]}
        out = tmp_path / "r.json"
        _run([QWC, "eval", BUNDLED, "--benchmark", "reach2d", "--episodes", "4", "--seeds", "42",
              "--max-steps", "24", "--json", out, "--quiet"], tmp_path)
        r = json.loads(out.read_text())
        assert r["benchmark"] == "reach2d" and r["task"] == "reach_dot" and r["episodes_per_seed"] == 4
        assert len(r["per_seed"][0]["outcomes"]) == 4 and r["per_seed"][0]["final_dist"] > 0
        assert r["expert_chunk_rel_mse"] is None          # reach2d has no held-out chunks
    finally:
        _pip("uninstall", "-y", DIST, cwd=tmp_path)
    assert "reach2d" not in _benchmarks(tmp_path)


@pytest.fixture()
def reach2d(monkeypatch):
    sys.path.insert(0, str(EXAMPLE))
    try:
        mod = importlib.import_module("qwc_reach2d.plugin")
    finally:
        sys.path.pop(0)
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", build_registry(extra_plugins=[(mod, DIST)]))
    return qwc.plugins.registry()


def test_protocol_on_the_example_benchmark(reach2d):
    from qwc.evaluate import evaluate
    fw = reach2d.arch("fastwam")
    m = fw.load(str(BUNDLED))
    kw = dict(episodes=3, protocol_seeds=(42, 43), progress=False, max_steps=16, benchmark="reach2d")
    r1, r2 = evaluate(m, fw, **kw), evaluate(m, fw, **kw)
    assert r1["per_seed"] == r2["per_seed"] and r1["tolerance"] == 0.03 and r1["horizon"] == 16
    b = reach2d.benchmark("reach2d")
    assert b.data_roles(42, n_test=3).test == b.data_roles(42).test[:3]
    assert not set(b.data_roles(42).test) & set(b.data_roles(43).test)
    lb = reach2d.arch("lingbot_va")
    with pytest.raises(BenchmarkError, match=r"'reach2d' does not support arch 'lingbot_va' config 'push2d'; it "
                                             r"supports fastwam \(config tiny\)"):
        evaluate(lb.build("push2d", seed=0), lb, **kw)
    with pytest.raises(BenchmarkError, match="no held-out chunks"):
        evaluate(m, fw, reference=m, **kw)
    from qwc.schema import check_calibration_schema
    check_calibration_schema(fw, m, b.calibration_set(fw, m, 2, 42))     # its D_cal is in the arch's schema
