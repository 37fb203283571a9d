"""Benchmarks as plugins (issue 25): the registry lists them, `qwc eval` / `qwc compile` find them by name and refuse
unsupported (arch, config) pairs naming the supported ones, arch plugins and the core import no benchmark, and the
move changed no number (figures measured at commit fc98381, before the move, by the same calls)."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import qwc
from qwc.benchmark import calibration_for, compile_benchmark
from qwc.cli import main
from qwc.compiler import calibration_digest, default_recipe
from qwc.errors import BenchmarkError, PluginError
from qwc.evaluate import evaluate
from qwc.plugins import registry

ROOT = Path(__file__).resolve().parents[1]


def test_builtin_benchmarks_are_registered_and_listed(capsys):
    reg = registry()
    assert {"push2d", "metaworld", "libero"} <= set(reg.names("benchmark"))
    assert reg.entries["benchmark"]["push2d"].package == "qwc"
    assert main(["plugins", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["benchmarks"]}
    assert rows["push2d"]["supports"] == {"fastwam": ["tiny"], "lingbot_va": ["push2d", "push2d_p2"]}
    assert rows["push2d"]["tasks"] == ["push_short", "push_long"]
    assert rows["metaworld"]["supports"] == {"fastwam": ["metaworld"]} and rows["libero"]["supports"] == {}
    assert main(["plugins"]) == 0
    assert "supports: fastwam (tiny); lingbot_va (push2d, push2d_p2)" in capsys.readouterr().out
    with pytest.raises(PluginError, match="unknown benchmark 'nope'.*push2d"):
        reg.benchmark("nope")


def test_arch_plugins_and_the_core_import_no_benchmark():
    pat = re.compile(r"qwc\.bench|bench\.")
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in (ROOT / "arch_plugins").rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1) if pat.search(line)]
    assert hits == []
    imp = re.compile(r"^\s*(from|import)\s+\S*(benchmark_plugins|push2d|metaworld|libero)")
    core = [f"{p.relative_to(ROOT)}:{i}" for p in (ROOT / "qwc").rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1) if imp.search(line)]
    left = [p for d in ("bench", "data") for p in (ROOT / "qwc" / d).rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    assert core == [] and left == []


def test_compile_benchmark_and_default_recipe_come_from_the_benchmark():
    reg = registry()
    assert compile_benchmark(reg, "fastwam", "tiny").name == "push2d"
    assert compile_benchmark(reg, "lingbot_va", "push2d_p2").name == "push2d"
    assert compile_benchmark(reg, "fastwam", "full") is None
    assert compile_benchmark(reg, "fastwam", "metaworld") is None          # Meta-World is opt-in (--calib)
    assert default_recipe(reg, reg.arch("fastwam"), "metaworld") == "quantwams-synthetic"
    assert default_recipe(reg, reg.arch("fastwam"), "tiny", reg.benchmark("push2d")) == "quantwams"
    with pytest.raises(BenchmarkError, match=r"--calib: benchmark 'push2d' does not support arch 'fastwam' config "
                                             r"'full'; it supports fastwam \(config tiny\); lingbot_va \(config "
                                             r"push2d, push2d_p2\)"):
        compile_benchmark(reg, "fastwam", "full", "push2d")


def test_eval_refuses_an_unsupported_pair_naming_the_supported(tmp_path, capsys):
    p = registry().arch("fastwam")
    ck = tmp_path / "full_layout_mid.pt"
    p.save(p.build("metaworld", seed=0), str(ck))      # a Fast-WAM of a config push2d has no adapter for
    assert main(["eval", str(ck), "--benchmark", "push2d", "--episodes", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "benchmark 'push2d' does not support arch 'fastwam' config 'metaworld'" in err
    assert "it supports fastwam (config tiny); lingbot_va (config push2d, push2d_p2)" in err
    assert main(["eval", str(ck), "--benchmark", "nope", "--quiet"]) == 2
    assert "unknown benchmark 'nope'" in capsys.readouterr().err
    assert main(["eval", str(ck), "--benchmark", "push2d", "--task", "push_far", "--quiet"]) == 2
    assert "unknown push2d task 'push_far'" in capsys.readouterr().err


def test_a_new_arch_is_refused_by_push2d_not_crashed(tmp_path):
    """Before the move, an arch push2d has no adapter for crashed in the Fast-WAM adapter (AttributeError 'text_dim')."""
    import importlib
    import sys
    sys.path.insert(0, str(ROOT / "examples" / "qwc-toywam"))
    try:
        toy = importlib.import_module("qwc_toywam.plugin")
    finally:
        sys.path.pop(0)
    arch = toy.ToyWAMPlugin()
    with pytest.raises(BenchmarkError, match="does not support arch 'toywam' config 'tiny'"):
        evaluate(arch.build("tiny", seed=0), arch, "push_short", episodes=1, protocol_seeds=(42,), progress=False)


# --- the move changed no number: these figures were measured at fc98381 (qwc/bench inside the core) --------------

def test_push2d_results_are_those_before_the_move():
    reg = registry()
    push2d = reg.benchmark("push2d")
    fw, lb = reg.arch("fastwam"), reg.arch("lingbot_va")
    m = fw.load(push2d.bundled_checkpoint("fastwam", "tiny"))
    r = evaluate(m, fw, "push_short", episodes=6, protocol_seeds=(42,), progress=False, max_steps=60)
    assert r["per_seed"][0]["outcomes"] == "001010"
    assert r["final_dist_mean"] == 0.16738351004943786 and r["expert_chunk_rel_mse"] == 0.03765446846596978
    assert calibration_digest(calibration_for(fw, m, 4, 42)) == \
        "e78512df09e097df42f9d2a96faec3656e4f21b1f7b8ff75b025599481d185b7"
    lm = lb.load(push2d.bundled_checkpoint("lingbot_va", "push2d"))
    r = evaluate(lm, lb, "push_long", episodes=3, protocol_seeds=(42,), progress=False, max_steps=24,
                 expert_error=False)
    assert r["per_seed"][0]["outcomes"] == "000" and r["final_dist_mean"] == 0.3890751806550789
    assert calibration_digest(calibration_for(lb, lm, 2, 42)) == \
        "b19c5d2609d2e069f815397aef91686ae8548cb93b14357b60cfc21fd0a017c5"


def test_calib_benchmark_is_the_default_draw(tmp_path):
    a = qwc.compile(arch="fastwam", recipe="rtn-w4a4", out=tmp_path / "a", progress=False, calib_size=2)
    b = qwc.compile(arch="fastwam", recipe="rtn-w4a4", calib="push2d", out=tmp_path / "b", progress=False,
                    calib_size=2)
    ca, cb = a.manifest["calibration"], b.manifest["calibration"]
    assert ca == cb and ca["benchmark"] == "push2d"
    assert ca["source"] == "push2d.calibration_set(fastwam, n=2, seed=42)"
    assert a.manifest["checkpoint"]["path"] == "bundled:fastwam_push2d.pt"
    c = qwc.compile(arch="fastwam", config="metaworld", recipe="fp16", out=tmp_path / "c", progress=False,
                    calib_size=1)
    assert c.manifest["calibration"]["benchmark"] is None          # no benchmark: the arch's own synthetic set
    assert c.manifest["calibration"]["source"] == "fastwam.calibration_set(n=1, seed=42)"
