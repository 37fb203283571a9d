"""Baseline recipes (GPTQ W4A16, SmoothQuant W8A8, Atom, SVDQuant and the matched-budget Atom* / SVDQuant*) and the
numerics they need: INT4 group-128 / INT8 through the artifact, Atom's activation clipping, the low-rank branch."""
from __future__ import annotations

import json
import math

import pytest
import torch

import qwc
from qwc.backend import Backend, Capabilities
from qwc.errors import CapabilityError, PipelineError, PlanError, QwcError
from qwc.formats import activation, intq
from qwc.lowering import decode_layer, lower_layer, padded, pack_int4, quantize_weight, unpack_int4
from qwc.pipeline import LayerWeights
from qwc.plan import LayerPlan, QuantPlan
from qwc.plugins import registry

from helpers import compile_tiny, rel_err, tiny_checkpoint
from qwc.benchmark import calibration_for

BASELINES = ("gptq-w4a16", "smoothquant-w8a8", "atom-w4a4", "svdquant-w4a4", "atom-matched", "svdquant-matched")
# relative L2 error of one policy call's action chunk vs the FP model (seeded random tiny Fast-WAM, 2 trajectories)
BOUNDS = {"gptq-w4a16": 0.02, "smoothquant-w8a8": 0.005, "atom-w4a4": 0.05, "svdquant-w4a4": 0.05,
          "atom-matched": 0.05, "svdquant-matched": 0.05}


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("baselines")
    arts = {r: compile_tiny(tmp, r, calib_size=2) for r in BASELINES}
    return arts, tmp


def _fp_and_obs(tmp, arch="fastwam"):
    p = registry().arch(arch)
    fp = p.load(str(tiny_checkpoint(tmp, arch=arch)), "tiny")
    return p, fp, p.trajectory_obs(calibration_for(p, fp, 1, 11)[0])


@pytest.mark.parametrize("recipe", BASELINES)
def test_baseline_compiles_and_runs_close_to_fp(compiled, recipe):
    arts, tmp = compiled
    p, fp, obs = _fp_and_obs(tmp)
    err = rel_err(p.policy(qwc.load(arts[recipe].path), obs), p.policy(fp, obs))
    assert err <= BOUNDS[recipe], f"{recipe}: {err:.4f}"


def test_baseline_plans_are_faithful(compiled):
    arts, _ = compiled
    plans = {r: a.plan for r, a in arts.items()}
    lay = {r: list(p.layers.values()) for r, p in plans.items()}
    n = len(lay["gptq-w4a16"])
    # GPTQ W4A16: INT4 g128 weights rounded by GPTQ, BF16 activations, nothing else
    assert all(lp.w_format == "int4_g128" and lp.a_format == "bf16" and lp.weight_method == "gptq"
               and not (lp.rotation or lp.smoothing or lp.outlier_channels) for lp in lay["gptq-w4a16"])
    # SmoothQuant W8A8: smoothing, INT8 W and A, RTN
    assert all(lp.w_format == lp.a_format == "int8" and lp.smoothing and lp.weight_method == "rtn"
               for lp in lay["smoothquant-w8a8"])
    assert all(lp.evidence["smoothing"]["alpha"] == 0.5 for lp in lay["smoothquant-w8a8"])
    # Atom: INT4 g128 W and A, 1/32 reordered outliers, clip 0.9 / 0.85, GPTQ
    for lp in lay["atom-w4a4"]:
        assert lp.w_format == lp.a_format == "int4_g128" and lp.permuted and lp.weight_method == "gptq"
        assert lp.outlier_channels == math.floor(lp.in_features / 32) and lp.a_clip_ratio == 0.9
        assert lp.evidence["gptq"]["clip"] == 0.85 and lp.evidence["outliers"]["method"] == "atom_reorder"
    # SVDQuant: smoothing + a low-rank branch + NVFP4 residual; no outliers, no W8, no schedule
    for lp in lay["svdquant-w4a4"]:
        assert lp.w_format == lp.a_format == "nvfp4" and lp.smoothing and lp.low_rank >= 1
        assert lp.outlier_channels == 0
        assert lp.low_rank == max(1, round(32 * min(lp.in_features, lp.out_features) / 3072))
    assert plans["svdquant-w4a4"].descriptors["low_rank_bytes"] == sum(
        2 * lp.low_rank * (lp.in_features + lp.out_features) for lp in lay["svdquant-w4a4"])
    # matched budget: QuantWAMs' counts -- top 20% W8 by count, 2% outliers, the arch's protected steps
    for r, hi, lo, prot in (("atom-matched", "int8", "int4_g128", "int8"),
                            ("svdquant-matched", "fp8_e4m3", "nvfp4", "fp8_e4m3")):
        w8 = [lp for lp in lay[r] if lp.w_format == hi]
        assert len(w8) == math.floor(0.2 * n) and all(lp.a_format == hi for lp in w8)
        assert all(lp.w_format == lo for lp in lay[r] if lp not in w8)
        assert all(lp.outlier_channels == math.floor(0.02 * lp.in_features) for lp in lay[r])
        s = plans[r].schedules["action"]
        assert len(s.protected_steps) == 1 and s.protected_format == prot and s.method == "synthetic"
        assert plans[r].descriptors["bit_allocation"]["source"] == "activation"   # no co-training gradients
    assert all(lp.a_clip_ratio == 0.9 for lp in lay["atom-matched"] if lp.a_format == "int4_g128")
    assert all(lp.a_clip_ratio == 1.0 for lp in lay["atom-matched"] if lp.a_format == "int8")
    assert all(lp.low_rank >= 1 and lp.smoothing for lp in lay["svdquant-matched"])


def test_baselines_compile_lingbot(tmp_path):
    """The shared-backbone LingBot-VA: one weight per Linear for all modes, one Atom order for all of them."""
    p, fp, obs = _fp_and_obs(tmp_path, "lingbot_va")
    ref = p.policy(fp, obs)
    for r in ("atom-matched", "svdquant-w4a4"):
        art = compile_tiny(tmp_path, r, arch="lingbot_va", calib_size=2)
        assert rel_err(p.policy(qwc.load(art.path), obs), ref) <= 0.1


# --- INT formats through the artifact --------------------------------------------------------------------------------

def _lp(n, k, fmt, outliers=0, **kw):
    return LayerPlan(fqn="l", stream="s", in_features=k, out_features=n, modes=["m"], w_format=fmt, a_format=fmt,
                     outlier_channels=outliers, **kw)


@pytest.mark.parametrize("n, k, outliers", [(8, 128, 0), (24, 200, 0), (16, 64, 2), (8, 256, 5)])
@pytest.mark.parametrize("clip", [1.0, 0.85])
def test_int_weights_round_trip_exactly(n, k, outliers, clip):
    g = torch.Generator().manual_seed(n * k + outliers)
    w = torch.randn(n, k, generator=g) * torch.logspace(-2, 1, k)[None]
    w[0, :] = 0.0                                  # an all-zero row: scale 1, exact zeros
    km = k - outliers
    for fmt in ("int4_g128", "int8"):
        parts = quantize_weight(w[:, :km], fmt, "l", clip=clip)
        lp = _lp(n, k, fmt, outliers)
        lw = LayerWeights(w.clone(), None, lowered=parts)
        dec = decode_layer(lp, lower_layer(lp, lw))
        if fmt == "int4_g128":
            kg = padded(km, 128)
            assert parts["weight_int4"].dtype == torch.uint8 and parts["weight_int4"].shape == (n, kg // 2)
            assert parts["weight_scale"].shape == (n, kg // 128)
            ref = intq.quantize_dequantize(torch.nn.functional.pad(w[:, :km], (0, kg - km)), 4, group_size=128,
                                           clip_ratio=clip)
            assert torch.equal(dec["main"], ref)
            assert torch.equal(dec["main"][:, km:], torch.zeros(n, kg - km))    # padded codes decode to 0
        else:
            assert parts["weight_int8"].dtype == torch.int8 and parts["weight_scale"].shape == (n, 1)
            assert torch.equal(dec["main"], intq.quantize_dequantize(w[:, :km], 8, axis=-1, clip_ratio=clip))
        assert torch.equal(dec["main"][0], torch.zeros_like(dec["main"][0]))
        if outliers:
            assert torch.equal(dec["outlier"], w[:, km:].to(torch.bfloat16).float())


def test_int4_packing_is_twos_complement_low_nibble_first():
    q = torch.tensor([[-8, 7, -1, 0, 3, -5]], dtype=torch.int8)
    packed = pack_int4(q)
    assert packed.tolist() == [[0x78, 0x0F, 0xB3]]
    assert torch.equal(unpack_int4(packed), q)
    allq = torch.arange(-8, 8, dtype=torch.int8).repeat(3, 2)
    assert torch.equal(unpack_int4(pack_int4(allq)), allq)


def test_int_activation_fake_quant_in_the_emulator():
    """EmulatedLinear's int4 path equals intq on the zero-padded main part (clip included); int8 per token."""
    from qwc.backends.emulator.linear import EmulatedLinear
    n, k, outliers = 12, 100, 3
    g = torch.Generator().manual_seed(5)
    w, x = torch.randn(n, k, generator=g), torch.randn(7, k, generator=g) * 3
    km = k - outliers
    for fmt, clip in (("int4_g128", 0.9), ("int8", 1.0)):
        lp = _lp(n, k, fmt, outliers, a_clip_ratio=clip)
        plan = QuantPlan(arch="a", config="c", recipe="r", pipeline=[], layers={"l": lp})
        plan.validate()
        dec = decode_layer(lp, lower_layer(lp, LayerWeights(w.clone(), None)))
        y = EmulatedLinear(lp, plan, dec)(x)
        kp = dec["main"].shape[1]
        xm = torch.nn.functional.pad(x[:, :km], (0, kp - km))
        xq = (intq.quantize_dequantize(xm, 4, group_size=128, clip_ratio=clip) if fmt == "int4_g128"
              else intq.quantize_dequantize(xm, 8, axis=-1))
        ref = xq @ dec["main"].T + x[:, km:].to(torch.bfloat16).float() @ dec["outlier"].T
        assert torch.equal(y, ref)
    with pytest.raises(QwcError, match="int4_g128 only"):
        activation.fake_quant(x, "int8", clip_ratio=0.9)


# --- the low-rank branch -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n, k, r", [(16, 32, 3), (64, 128, 1), (32, 32, 32)])
def test_low_rank_branch_reproduces_w_with_fp_residual(n, k, r):
    from qwc.backends.emulator.linear import EmulatedLinear
    from qwc.passes.low_rank import low_rank_split
    g = torch.Generator().manual_seed(n + k + r)
    w = torch.randn(n, k, generator=g)
    up, down, resid, energy = low_rank_split(w, r)
    assert up.dtype == down.dtype == torch.bfloat16 and up.shape == (n, r) and down.shape == (r, k)
    lp = _lp(n, k, "fp32", low_rank=r)
    lw = LayerWeights(resid, None, lora_up=up, lora_down=down)
    tensors = lower_layer(lp, lw)
    assert tensors["l.lora_up"].dtype == torch.bfloat16 and tensors["l.lora_down"].shape == (r, k)
    dec = decode_layer(lp, tensors)
    # the stored residual plus the stored branch is W, up to the fp32 rounding of the residual
    recon = dec["main"].double() + dec["lora_up"].double() @ dec["lora_down"].double()
    assert float((recon - w.double()).abs().max()) <= 4 * 2 ** -24 * float(w.abs().max())
    if r == min(n, k):
        assert energy == pytest.approx(1.0)
    plan = QuantPlan(arch="a", config="c", recipe="r", pipeline=[], layers={"l": lp})
    x = torch.randn(5, k, generator=g)
    y = EmulatedLinear(lp, plan, dec)(x)
    # the branch runs in BF16 (input and [T, r] intermediate): within BF16 rounding of the exact product
    assert rel_err(y, x @ w.T) <= 2e-2
    h = (x.to(torch.bfloat16).float() @ dec["lora_down"].T).to(torch.bfloat16).float()
    assert torch.equal(y, x @ dec["main"].T + h @ dec["lora_up"].T)


def test_low_rank_pipeline_order_and_options(tmp_path):
    for pipe, err, msg in [
        ("assign_formats,low_rank{rank=0}", PipelineError, "rank=0"),
        ("assign_formats,low_rank{rank=100}", PipelineError, "exceeds min"),
        ("assign_formats,low_rank{rank=2},rotate", QwcError, "after low_rank"),
        ("assign_formats,low_rank{rank=1},reorder", PipelineError, "reorder before low_rank"),
        ("assign_formats,gptq,low_rank{rank=1}", PipelineError, "before gptq"),
        ("assign_formats{w=fp32,a=fp32},low_rank", PipelineError, "no Linear has a quantized weight"),
        ("assign_formats,reorder{fraction=0}", PipelineError, "fraction=0"),
        ("assign_formats,reorder{channels=64}", PipelineError, "0 < k < K"),
        ("assign_formats,clip{a=1.5}", PipelineError, "a=1.5"),
        ("assign_formats,clip", PipelineError, "no Linear has int4_g128"),
        ("assign_formats,gptq{clip=0.85}", PipelineError, "applies to int4_g128"),
        ("assign_formats{w=int4_g128,a=int4_g128},schedule{method=synthetic,protected=int3}", PipelineError,
         "not an activation format"),
    ]:
        with pytest.raises(err, match=msg):
            compile_tiny(tmp_path, "fp16", name="bad", calib_size=2, pipeline=pipe, force=True)


# --- plan schema and capabilities ----------------------------------------------------------------------------------

def test_optional_plan_fields_strict_and_omitted_at_defaults():
    lp = _lp(8, 128, "int4_g128")
    plan = QuantPlan(arch="a", config="c", recipe="r", pipeline=[], layers={"l": lp})
    d = json.loads(plan.to_json())["layers"]["l"]
    assert "low_rank" not in d and "a_clip_ratio" not in d        # plans without them are byte-identical
    lp.low_rank, lp.a_clip_ratio = 3, 0.9
    back = QuantPlan.from_json(plan.to_json())
    assert back.layers["l"].low_rank == 3 and back.layers["l"].a_clip_ratio == 0.9
    for field, value, msg in (("low_rank", 9, "low_rank 9 outside"), ("low_rank", -1, "outside"),
                              ("a_clip_ratio", 1.5, "outside"), ("a_clip_ratio", 0.0, "outside")):
        bad = json.loads(plan.to_json())
        bad["layers"]["l"][field] = value
        with pytest.raises(PlanError, match=msg):
            QuantPlan.from_dict(bad)
    bad = json.loads(plan.to_json())
    bad["layers"]["l"]["low_rank"] = "3"
    with pytest.raises(PlanError, match="expected int"):
        QuantPlan.from_dict(bad)
    bad = json.loads(plan.to_json())
    bad["layers"]["l"]["a_format"] = "nvfp4"                    # clipping is an int4_g128 quantizer option
    with pytest.raises(PlanError, match="needs an int4_g128 activation"):
        QuantPlan.from_dict(bad)


def test_backends_without_the_features_refuse_them(compiled):
    arts, _ = compiled

    class Plain(Backend):
        name = "plain"
        capabilities = Capabilities(w_formats=("nvfp4", "int4_g128", "int8", "fp8_e4m3", "fp32"),
                                    a_formats=("nvfp4", "int4_g128", "int8", "fp8_e4m3", "fp32", "bf16"),
                                    devices=("cpu",))
    with pytest.raises(CapabilityError, match="low-rank branch"):
        Plain().check(arts["svdquant-w4a4"].plan)
    with pytest.raises(CapabilityError, match="activation clip ratio 0.9"):
        Plain().check(arts["atom-w4a4"].plan)
    from qwc.backends.emulator.backend import EmulatorBackend
    for a in arts.values():
        EmulatorBackend().check(a.plan)


@pytest.mark.parametrize("fmt, k, clip", [("int4_g128", 200, 1.0), ("int4_g128", 128, 0.85), ("int8", 72, 1.0)])
def test_gptq_int_grids_match_rtn_on_a_diagonal_hessian(fmt, k, clip):
    """With H = I no error propagates, so GPTQ on the INT grids must reproduce round-to-nearest exactly (the grids,
    scales, clip and partial last group are those of the lowering), and its lowered tensors decode to its weights."""
    from qwc.passes.allocate_bits import rtn_dequant
    from qwc.passes.gptq import decode_main, gptq_quantize
    g = torch.Generator().manual_seed(k)
    w = torch.randn(16, k, generator=g)
    for order in ("natural", "act"):
        res = gptq_quantize(w, torch.eye(k), fmt, order=order, clip=clip, name="x")
        assert torch.equal(res.dequant, rtn_dequant(w, fmt, clip=clip if fmt == "int4_g128" else 1.0))
        assert torch.equal(decode_main(res.lowered, fmt, k), res.dequant)
    h = torch.randn(k, 2 * k, generator=g)
    h = h @ h.T / (2 * k)
    res = gptq_quantize(w, h, fmt, clip=clip, name="x")
    err = lambda q: float(((q - w).double() @ h.double() * (q - w).double()).sum())
    assert err(res.dequant) < err(rtn_dequant(w, fmt, clip=clip if fmt == "int4_g128" else 1.0))
