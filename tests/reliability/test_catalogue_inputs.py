"""Catalogue, inputs: shapes a format cannot take, bad calibration sets, and unknown names / out-of-range options.
Every case exits 2 from `qwc compile` with a one-line error naming the offender and leaves no output behind."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from helpers import tiny_checkpoint
from reliability_util import FAST, assert_fails, assert_no_partial, calib_file, fastwam_trajectory

from qwc import hadamard
from qwc.arch_plugins.fastwam.plugin import CONFIGS
from qwc.benchmark_plugins.push2d import data_roles, train_seeds
from qwc.errors import FormatError, HadamardError
from qwc.formats import nvfp4


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("inputs"))


def _fails(capsys, tmp_path, args, *needles, rc=2):
    out = tmp_path / "out"
    err = assert_fails(capsys, ["compile", "--out", out, "--quiet", *args], *needles, rc=rc)
    assert_no_partial(out)
    return err


# ------------------------------------------------------------------------------------------------------ shapes

def test_reduction_dim_not_divisible_by_16_for_nvfp4(tmp_path, capsys, monkeypatch):
    """A model whose action-expert FFN is 72 wide: its ffn.2 reduces over K = 72, and NVFP4 needs K % 16 == 0."""
    monkeypatch.setitem(CONFIGS, "k72", replace(CONFIGS["tiny"], action_ffn=72))
    _fails(capsys, tmp_path, ["--config", "k72", "--recipe", "rtn-w4a4", "--calib-size", "2"],
           "assign_formats: mot.mixtures.action.blocks.0.ffn.2 has in_features 72, not divisible by the "
           "nvfp4 block size 16")
    with pytest.raises(FormatError, match=r"K=24.*'blocks.0.cross_attn.k'|'blocks.0.cross_attn.k'.*K=24"):
        nvfp4.quantize(torch.randn(4, 24), name="blocks.0.cross_attn.k")


def test_hadamard_size_with_no_construction(tmp_path, capsys, monkeypatch):
    assert not hadamard.is_supported(116)
    monkeypatch.setitem(CONFIGS, "k116", replace(CONFIGS["tiny"], action_ffn=116))
    _fails(capsys, tmp_path, ["--config", "k116", "--recipe", "rotate-only", "--calib-size", "2"],
           "rotate: group 'action.blocks.0.ffn.2' has input dim 116, which has no Hadamard construction",
           "rotate{block_diagonal=true}")
    with pytest.raises(HadamardError, match="116"):
        hadamard.hadamard(116)


# ------------------------------------------------------------------------------------------------- calibration

def test_empty_calibration_set(ckpt, tmp_path, capsys):
    cal = calib_file(tmp_path / "cal.pt", [])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, *FAST], "the calibration set is empty")


@pytest.mark.parametrize("n", ["0", "-1"])
def test_non_positive_calib_size(ckpt, tmp_path, capsys, n):
    """--calib-size -1 used to draw 1023 trajectories (a negative slice of the seed pool), silently."""
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib-size", n, *FAST],
           f"calib_size must be a positive number of trajectories, got {n}")


def test_too_small_for_screening(ckpt, tmp_path, capsys):
    cal = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0)])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, "--pipeline",
                              "assign_formats{w=fp32,a=fp32},outliers{bootstrap=1}"],
           "outliers: screening needs at least 2 calibration trajectories, got 1")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_nan_inf_in_calibration_inputs(ckpt, tmp_path, capsys, bad):
    t = fastwam_trajectory(1)
    t["video"][0, 3, 1, 2, 2] = bad
    cal = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0), t])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, *FAST],
           "calibration trajectory 1: input 'video' holds NaN or Inf")


def test_inf_activation_inside_the_network(ckpt, tmp_path, capsys):
    """Finite inputs whose activations overflow: the calibrator names the Linear, mode, step and trajectory."""
    t = fastwam_trajectory(1)
    t["proprio"] = t["proprio"].clamp(-1, 1) * 1e30
    cal = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0), t])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, "--pipeline", "assign_formats{w=fp32,a=fp32},"
                              "smooth"], "NaN or Inf in the input of mot.mixtures.", "on calibration trajectory 1")


def test_duplicated_trajectory_id(ckpt, tmp_path, capsys):
    cal = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0), fastwam_trajectory(1), fastwam_trajectory(0)])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, *FAST], "calibration trajectory ids repeat: [0]")


def test_calibration_trajectory_in_another_data_role(ckpt, tmp_path, capsys):
    """A calibration episode that is also a D_test episode of the protocol seed (42) is leakage: refused."""
    test_seed = data_roles(42).test[5]
    t = dict(fastwam_trajectory(1), seed=test_seed)
    cal = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0), t])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, "--seed", "42", *FAST],
           f"calibration trajectory 1 (initial-state seed {test_seed}) is also in D_test of protocol seed 42")


def test_data_roles_refuse_a_pool_that_repeats_a_trajectory():
    pool = train_seeds(8)
    with pytest.raises(ValueError, match="train_pool repeats seeds"):
        data_roles(0, n_cal=8, train_pool=pool + pool[:1])
    with pytest.raises(ValueError, match="n_val=-1"):
        data_roles(0, n_val=-1)


@pytest.mark.parametrize("case, needle", [
    ("garbage", "cannot be read"),
    ("not-a-list", "expected a list of trajectory dicts"),
    ("missing-key", "calibration trajectory 0: fields missing ['proprio'], unexpected []"),
    ("bad-id", "calibration trajectory #0: 'id' must be an integer, got 'zero'"),
])
def test_malformed_calibration_file(ckpt, tmp_path, capsys, case, needle):
    cal = tmp_path / "cal.pt"
    if case == "garbage":
        cal.write_bytes(b"PK\x03\x04 not a torch file")
    elif case == "not-a-list":
        torch.save({"id": 0}, cal)
    elif case == "missing-key":
        t = fastwam_trajectory(0)
        del t["proprio"]
        torch.save([t, fastwam_trajectory(1)], cal)
    else:
        torch.save([dict(fastwam_trajectory(0), id="zero")], cal)
    pipeline = ["--pipeline", "assign_formats{w=fp32,a=fp32},smooth"] if case == "missing-key" else FAST
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, *pipeline], str(cal) if case == "garbage" else "",
           needle)


# ---------------------------------------------------------------------------------------------- names / options

@pytest.mark.parametrize("args, needle", [
    (["--arch", "nope"], "unknown arch 'nope' (known: fastwam, lingbot_va"),
    (["--config", "huge"], "arch 'fastwam' has no config 'huge' (known: full, metaworld, mid, tiny)"),
    (["--recipe", "nope"], "unknown recipe 'nope'"),
    (["--backend", "nope"], "unknown backend 'nope' (known: emulator"),
    (["--pipeline", "assign_formats,nope"], "unknown pass 'nope'"),
    (["--pipeline", "assign_formats{bogus=1}"], "pass 'assign_formats': unknown option(s) ['bogus']"),
    (["--pipeline", "assign_formats{w=int3}"], "unknown format 'int3'"),
    (["--pipeline", "assign_formats{w=nvfp4"], "cannot parse pipeline at position 0"),
    (["--pipeline", "rotate,assign_formats"], "pass 'rotate' (position 0) requires ['formats']"),
    (["--pipeline", "assign_formats,outliers{rho=abc}"], "option rho='abc' is not a valid float"),
    (["--pipeline", "assign_formats,outliers{rho=0}"], "outliers: rho=0.0 must be in (0, 1)"),
    (["--pipeline", "assign_formats,outliers{rho=1}"], "outliers: rho=1.0 must be in (0, 1)"),
    (["--pipeline", "assign_formats,outliers{rho=-0.5}"], "outliers: rho=-0.5 must be in (0, 1)"),
    (["--pipeline", "assign_formats,smooth{alpha=1.5}"], "smooth: alpha=1.5 outside [0, 1]"),
    (["--pipeline", "assign_formats,saliency,allocate_bits{budget=1.5}"],
     "allocate_bits: budget=1.5 must be a fraction in (0, 1]"),
    (["--pipeline", "assign_formats,schedule{k=-1}"], "schedule: k=-1 must be positive"),
    (["--seed", "-1"], "seed must be a non-negative integer, got -1"),
])
def test_unknown_names_and_bad_options_fail_before_any_work(tmp_path, capsys, args, needle):
    _fails(capsys, tmp_path, args, needle)


def test_budget_above_the_candidate_count():
    """allocate_bits' budget is a fraction of the candidate Linears; above 1 it would upgrade more than exist."""
    from qwc.errors import PipelineError
    from qwc.pipeline import build_passes
    from qwc.plugins import registry
    with pytest.raises(PipelineError, match=r"budget=1.01 must be a fraction in \(0, 1\]"):
        build_passes(registry(), "assign_formats,saliency,allocate_bits{budget=1.01}")


def test_k_above_t(ckpt, tmp_path, capsys):
    """The Fast-WAM action stream has T = 10 denoising steps; protecting 11 is refused before any profiling."""
    cal = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0), fastwam_trajectory(1)])
    _fails(capsys, tmp_path, ["--checkpoint", ckpt, "--calib", cal, "--pipeline",
                              "assign_formats{w=nvfp4,a=nvfp4},schedule{method=synthetic,k=11}"],
           "schedule: k=11 is above the action stream's 10 steps")
