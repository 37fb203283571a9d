"""End to end: compile the tiny Fast-WAM, inspect it, load it in the emulator and run whole policy calls."""
import json

import pytest
import torch

import qwc
from qwc.cli import main

from helpers import compile_tiny, fastwam, rel_err, tiny_checkpoint
from qwc.benchmark import calibration_for

# Bound for rtn-w4a4 on the seeded tiny Fast-WAM: relative L2 error of a whole action chunk (10 denoising steps)
# against the FP model. Measured ~0.7%; NVFP4 W4A4 on a healthy model stays well inside 10%.
RTN_W4A4_CHUNK_BOUND = 0.10


@pytest.fixture(scope="module")
def arts(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compile")
    return {r: compile_tiny(tmp, r) for r in ("fp16", "rtn-w4a4", "rtn-w8a8")}, tmp


def _obs(seed=3):
    p = fastwam()
    return p.trajectory_obs(calibration_for(p, p.build("tiny"), 1, seed)[0])


def test_fp16_matches_fp_model_to_float32_rounding(arts):
    arts, tmp = arts
    p = fastwam()
    fp = p.load(str(tiny_checkpoint(tmp)), "tiny")
    obs = _obs()
    ref = p.policy(fp, obs)
    out = p.policy(qwc.load(arts["fp16"].path), obs)
    assert torch.allclose(out, ref, rtol=1e-6, atol=1e-6)


def test_rtn_w4a4_error_is_bounded_and_nonzero(arts):
    arts, tmp = arts
    p = fastwam()
    fp = p.load(str(tiny_checkpoint(tmp)), "tiny")
    obs = _obs()
    ref = p.policy(fp, obs)
    e4 = rel_err(p.policy(qwc.load(arts["rtn-w4a4"].path), obs), ref)
    e8 = rel_err(p.policy(qwc.load(arts["rtn-w8a8"].path), obs), ref)
    assert 0 < e4 < RTN_W4A4_CHUNK_BOUND
    assert 0 < e8 < e4  # FP8 is finer than NVFP4


def test_quantized_linears_really_quantize(arts):
    """Every planned Linear is replaced and its weight sits on the NVFP4 grid (no silent FP fallback)."""
    arts, _ = arts
    m = qwc.load(arts["rtn-w4a4"].path)
    from qwc.backends.emulator.linear import EmulatedLinear
    plan = arts["rtn-w4a4"].plan
    for fqn in plan.layers:
        mod = m.get_submodule(fqn)
        assert isinstance(mod, EmulatedLinear) and mod.lp.w_format == "nvfp4"
    for fqn in plan.bypass:
        assert isinstance(m.get_submodule(fqn), torch.nn.Linear)
    assert len(plan.layers) == 40 and plan.descriptors["avg_weight_bits_by_count"] == 4.0


def test_inspect_json_lists_every_linear(arts, capsys):
    arts, _ = arts
    assert main(["inspect", str(arts["rtn-w4a4"].path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert len(info["layers"]) == 40
    l0 = info["layers"][0]
    for key in ("fqn", "stream", "in_features", "out_features", "w_format", "a_format", "outlier_channels", "group"):
        assert key in l0
    assert info["schedules"]["action"]["steps"] == 10
    assert {"steps", "protected_steps", "protected_format", "method"} <= set(info["schedules"]["action"])
    assert main(["inspect", str(arts["rtn-w4a4"].path)]) == 0
    assert "mot.mixtures.video.blocks.1.ffn.2" in capsys.readouterr().out


def test_archs_full_counts(capsys):
    assert main(["archs", "fastwam", "--config", "full", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["block_linears"] == 600
    assert abs(info["streams"]["video"]["parameters"] / 1e9 - 5.0) < 0.05
    assert abs(info["streams"]["action"]["parameters"] / 1e9 - 1.0) < 0.05
    assert info["streams"]["action"]["candidate_linears"] == 300
    assert len(info["groups"]) == 30 + 2 * 9 * 30   # paired o per block + singles


def test_cli_compile_default_and_bad_inputs(tmp_path, capsys):
    out = tmp_path / "art"
    # the default recipe runs closed-loop rollouts (minutes); the default compile itself is covered by
    # tests/reliability's determinism test, this one checks the CLI's paths on a quick recipe
    assert main(["compile", "--out", str(out), "--quiet", "--calib-size", "2", "--recipe", "rtn-w4a4"]) == 0
    assert (out / "manifest.json").exists()
    man = json.loads((out / "manifest.json").read_text())
    assert 1 <= man["threads"] <= 4 and man["memory_estimate"]["total"] > 0
    # an existing output directory is refused without --force, and left untouched
    before = (out / "manifest.json").read_bytes()
    assert main(["compile", "--out", str(out), "--quiet"]) == 2
    assert "exists" in capsys.readouterr().err and (out / "manifest.json").read_bytes() == before
    for args, msg in [(["--arch", "nope"], "unknown arch 'nope'"), (["--recipe", "nope"], "unknown recipe 'nope'"),
                      (["--backend", "nope"], "unknown backend 'nope'"), (["--config", "huge"], "no config 'huge'"),
                      (["--pipeline", "assign_formats{w=int3}"], "unknown format 'int3'"),
                      (["--threads", "0"], "threads must be an integer from 1")]:
        bad = tmp_path / "bad"
        assert main(["compile", "--out", str(bad), "--quiet", *args]) == 2
        assert msg in capsys.readouterr().err
        assert not bad.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".bad")]
