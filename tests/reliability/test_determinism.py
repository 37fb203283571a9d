"""Determinism: the same checkpoint, calibration set, recipe and seed compile to byte-identical artifacts (sha256 of
every file, the manifest included), in one process and in another with a different hash seed, on the CPU.

The default compile is `qwc compile` with no recipe argument: the default recipe (qwc.compiler.default_recipe; now
quantwams: rotate, smooth, screened outliers, joint saliency, bit allocation, GPTQ, replay-audited schedules) on the
bundled tiny Fast-WAM with its push2d calibration set. With --calib-size 2 one such compile takes more than nine
CPU-minutes (the closed-loop schedule rollouts dominate), so the literal default runs in the long run
(HYPOTHESIS_PROFILE=long, see docs/reliability.md). CI runs the default recipe's activation axis (its passes up to the
screened outlier masks, with their trajectory bootstrap, on the default checkpoint and calibration set): the passes
whose decisions depend on calibration statistics, iteration order and seeded resampling, at a cost CI can afford."""
from __future__ import annotations

import inspect
import os
import subprocess
import sys

import pytest
import torch

from reliability_util import cli, tree

from qwc.artifact import read_artifact
from qwc.compiler import default_recipe
from qwc.pipeline import parse_pipeline
from qwc.plugins import registry

LONG = os.environ.get("HYPOTHESIS_PROFILE") == "long"
CI_PASSES = ("assign_formats", "rotate", "smooth", "outliers")   # the default recipe's activation axis
CI_SIZES = {"outliers": {"bootstrap": "8"}}


def default_recipe_name() -> str:
    reg = registry()
    takes_arch = len(inspect.signature(default_recipe).parameters) > 1   # default_recipe(reg[, plugin])
    return default_recipe(reg, reg.arch("fastwam")) if takes_arch else default_recipe(reg)


def ci_pipeline() -> str:
    """The default recipe's pipeline, cut to CI_PASSES, each pass with the recipe's options (bootstrap sizes cut)."""
    items = []
    for name, opts in parse_pipeline(registry().recipe(default_recipe_name()).pipeline):
        if name in CI_PASSES:
            opts = {**opts, **CI_SIZES.get(name, {})}
            items.append(name + ("{" + ",".join(f"{k}={v}" for k, v in opts.items()) + "}" if opts else ""))
    assert [i.split("{")[0] for i in items] == list(CI_PASSES), items
    return ",".join(items)


def _subprocess_compile(args, hashseed):
    """The same compile in a fresh process with another hash seed and this process's intra-op thread count
    (tests/conftest.py runs the tests single-threaded; see test_bit_allocation_evidence_is_thread_count_invariant
    for what a different thread count changes)."""
    threads = str(torch.get_num_threads())
    env = dict(os.environ, PYTHONHASHSEED=str(hashseed), OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    r = subprocess.run([sys.executable, "-m", "qwc.cli", *map(str, args)], env=env, capture_output=True, text=True,
                       timeout=3600)
    assert r.returncode == 0, r.stderr[-2000:]


def _assert_identical(a, b):
    ta, tb = tree(a), tree(b)
    assert set(ta) == set(tb)
    diff = sorted(k for k in ta if ta[k] != tb[k])
    assert not diff, f"files differ between two identical compiles: {diff}"


def _twice(tmp_path, capsys, args):
    args = [*args, "--threads", "1"]   # the manifest records the thread count (whose default follows the load)
    code, err = cli(capsys, *args, "--out", tmp_path / "a")
    assert code == 0, err
    _subprocess_compile([*args, "--out", tmp_path / "b"], hashseed=12345)
    _assert_identical(tmp_path / "a", tmp_path / "b")
    return read_artifact(tmp_path / "a")


def test_default_checkpoint_calibration_and_recipe_axis_are_byte_identical(tmp_path, capsys):
    art = _twice(tmp_path, capsys, ["compile", "--quiet", "--calib-size", "2", "--pipeline", ci_pipeline()])
    assert art.manifest["recipe"] == "custom" and art.manifest["seed"] == 42   # an explicit pipeline is "custom"
    assert [p.split("{")[0] for p in art.manifest["pipeline"]] == list(CI_PASSES)
    assert any(g.pooled is not None for g in art.plan.groups.values())   # the screening really ran


@pytest.mark.skipif(not LONG, reason="more than nine CPU-minutes per compile: runs in the long run "
                                     "(HYPOTHESIS_PROFILE=long)")
def test_literal_default_compile_is_byte_identical(tmp_path, capsys):
    art = _twice(tmp_path, capsys, ["compile", "--quiet", "--calib-size", "2"])
    assert art.manifest["recipe"] == default_recipe_name()


def test_bit_allocation_evidence_is_thread_count_invariant():
    """The literal default compile at 1 vs 2 threads once gave plan.json files differing in the last digits of 20
    D_lo / D_hi / benefit values: layer_benefit was a float64 BLAS matrix-vector product, whose rounding depends on the
    thread partition. Now row-wise sums and math.fsum (passes/allocate_bits.py); the column scores likewise."""
    from qwc.passes.allocate_bits import column_scores, layer_benefit
    gen = torch.Generator().manual_seed(0)
    g = torch.rand(256, dtype=torch.float64, generator=gen) * 1e-3        # a 256 x 128 Linear of the tiny Fast-WAM
    delta = torch.randn(256, 128, dtype=torch.float64, generator=gen) * 1e-4
    s = torch.rand(128, dtype=torch.float64, generator=gen)
    before = torch.get_num_threads()
    try:
        values = []
        for n in (1, 2):
            torch.set_num_threads(n)
            values.append((float(layer_benefit(g, s, delta)), column_scores(g, s, delta)))
    finally:
        torch.set_num_threads(before)
    assert values[0][0] == values[1][0], values
    assert torch.equal(values[0][1], values[1][1])
    ref = 0.5 * float((g[:, None] * delta * s[None]).sum())
    assert abs(values[0][0] - ref) <= 1e-12 * abs(ref) + 1e-30
