"""Catalogue, unbounded work and arguments: every iterative procedure has a bound and fails with a message when it
hits it (GPTQ damping retries, closed-loop rollout steps, ONNX step unrolling); every numeric pass option is
range-checked, NaN and Inf included; `qwc eval`'s protocol arguments are checked before any model is loaded."""
from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from helpers import compile_tiny
from reliability_util import assert_fails, assert_no_partial

from qwc.errors import PipelineError
from qwc.pipeline import Pass, PassManager, build_passes
from qwc.plugins import registry


# ------------------------------------------------------------------------------------------ pass options

@pytest.mark.parametrize("pipeline, needle", [
    ("assign_formats,gptq{damp=inf,max_damp=inf}", "pass 'gptq': option damp='inf' must be a finite number"),
    ("assign_formats,gptq{damp=0.01,max_damp=nan}", "pass 'gptq': option max_damp='nan' must be a finite number"),
    ("assign_formats,gptq{damp=1e-6,max_damp=1e7}", "max_damp=1e+07 is more than 12 tenfold escalations above "
                                                    "damp=1e-06"),
    ("assign_formats,outliers{eps=nan}", "pass 'outliers': option eps='nan' must be a finite number"),
    ("assign_formats,outliers{eps=0}", "outliers: eps=0.0 must be in (0, 0.001]"),
    ("assign_formats,outliers{bootstrap=1000000000}", "outliers: bootstrap=1000000000 must be in [1, 100000]"),
    ("assign_formats,smooth{alpha=nan}", "pass 'smooth': option alpha='nan' must be a finite number"),
    ("assign_formats,clip{a=-inf}", "pass 'clip': option a='-inf' must be a finite number"),
    ("assign_formats,saliency,allocate_bits{bootstrap=1000000000}", "allocate_bits: bootstrap=1000000000 must be in "
                                                                    "[0, 100000]"),
    ("assign_formats,schedule{rollouts=0}", "schedule: rollouts=0 must be in [1, 100000]"),
    ("assign_formats,schedule{protocol_seed=-1}", "schedule: protocol_seed=-1 must be in [0, inf)"),
])
def test_numeric_pass_options_are_range_checked(tmp_path, capsys, pipeline, needle):
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--quiet", "--pipeline", pipeline, "--out", out], needle)
    assert_no_partial(out)


def test_python_api_options_get_the_same_checks():
    """Passes built in Python skip the pipeline parser: PassManager applies the uniform finite / integer checks."""
    from qwc.passes.gptq import GPTQ
    with pytest.raises(PipelineError, match="need finite 0 < damp <= max_damp"):
        GPTQ(damp=float("inf"), max_damp=float("inf"))

    @dataclass(frozen=True)
    class Scaled(Pass):       # a third-party pass without range checks of its own
        name = "scaled"
        factor: float = 1.0
        repeats: int = 1

    with pytest.raises(PipelineError, match=r"pass 'scaled': option factor=nan must be a finite number"):
        PassManager([Scaled(factor=float("nan"))])
    with pytest.raises(PipelineError, match=r"pass 'scaled': option repeats=2.5 must be an integer"):
        PassManager([Scaled(repeats=2.5)])
    assert build_passes(registry(), "assign_formats,gptq{damp=0.01,max_damp=10}")  # the defaults stay accepted


@pytest.mark.parametrize("damp, max_damp, runs", [(0.01, 10.0, 4), (1e-6, 1e6, 13)])
def test_gptq_damping_retries_are_bounded(monkeypatch, damp, max_damp, runs):
    """A Hessian that never factorises: the retries stop at max_damp (at most 12 escalations) with a message."""
    from qwc.passes import gptq
    calls = []

    def never(*a, **k):
        calls.append(a[3])
        raise gptq._Retry("Cholesky failed")
    monkeypatch.setattr(gptq, "_run", never)
    with pytest.raises(PipelineError, match=r"gptq: lin: the Hessian stays ill-conditioned up to damp="):
        gptq.gptq_quantize(torch.randn(4, 16), torch.eye(16), "fp8_e4m3", damp=damp, max_damp=max_damp, name="lin")
    assert len(calls) == runs


# ------------------------------------------------------------------------------------------ rollout and ONNX

@pytest.mark.parametrize("args, needle", [
    (["--episodes", "0"], "episodes must be a positive number of test episodes per protocol seed, got 0"),
    (["--episodes", "-1"], "episodes must be a positive number of test episodes per protocol seed, got -1"),
    (["--seeds", ""], "--seeds names no protocol seed (got '')"),
    (["--seeds", ",,"], "--seeds names no protocol seed"),
    (["--seeds", "42,42"], "protocol seeds repeat: [42]"),
    (["--seeds", "-3"], "protocol seeds must be non-negative integers, got [-3]"),
    (["--execute-steps", "0"], "execute_steps must be a positive number of actions per chunk, got 0"),
    (["--max-steps", "0"], "max_steps must be a positive number of environment steps, got 0"),
    (["--noise-seed", "-1"], "noise_seed must be a non-negative integer, got -1"),
    (["--benchmark", "metaworld", "--episodes", "0"], "episodes must be a positive number"),
])
def test_eval_arguments_are_checked_before_any_work(tmp_path, capsys, args, needle):
    """`--episodes 0` was a traceback, `--seeds ""` exited 0 with success nan, `--execute-steps 0` never ended; the
    checks run before the model is loaded (the directory here does not even exist)."""
    assert_fails(capsys, ["eval", tmp_path / "nowhere", "--quiet", *args], needle)


def test_rollout_refuses_a_step_that_cannot_advance():
    from qwc.benchmark_plugins.push2d import rollout
    import numpy as np
    with pytest.raises(ValueError, match="execute_steps must be a positive integer, got 0"):
        rollout(lambda o: np.zeros((1, 16, 2)), "push_short", [1], execute_steps=0, progress=False)
    with pytest.raises(ValueError, match="returned an empty chunk"):
        rollout(lambda o: np.zeros((1, 0, 2)), "push_short", [1], execute_steps=8, progress=False)


def test_onnx_step_unrolling_is_bounded(tmp_path, monkeypatch):
    """The exporter maps every step of a stream to a graph; a stream beyond the cap is refused before anything is
    written (a plan with 10^8 steps, which the loader refuses first, used to hang export-onnx)."""
    pytest.importorskip("onnx")
    from qwc.onnx import export as ex
    from qwc.onnx.errors import ExportError
    art = compile_tiny(tmp_path, "fp16", calib_size=2)
    monkeypatch.setattr(ex, "MAX_UNROLLED_STEPS", 5)
    out = tmp_path / "onnx"
    with pytest.raises(ExportError, match="mode 'action_denoise': stream 'action' has 10 steps; the exporter maps "
                                          "at most 5 steps"):
        ex.export_onnx(art.path, out=out)
    assert not out.exists()


@pytest.mark.parametrize("size, needle", [
    ("100000000", "calib_size 100000000 is above 100000 trajectories"),
    ("5000", "push2d.calibration_set(fastwam, n=5000, seed=42) cannot be drawn: n_cal=5000 exceeds the training pool (1024)"),
])
def test_calib_size_beyond_what_can_be_drawn(tmp_path, capsys, size, needle):
    """`--calib-size 5000` on push2d was a raw ValueError traceback; 10^8 synthetic trajectories had no bound."""
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--quiet", "--recipe", "fp16", "--calib-size", size, "--out", out], needle)
    assert_no_partial(out)
