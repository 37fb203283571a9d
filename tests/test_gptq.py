"""GPTQ on the NVFP4 (two-level, block-16) and FP8 E4M3 grids: error against RTN on calibration activations,
bit-exact lowering, reference equivalence, ordering, damping escalation, end-to-end compile."""
import json

import pytest
import torch

import qwc
from qwc import runtime
from qwc.cli import main
from qwc.compiler import init_state
from qwc.errors import PipelineError
from qwc.formats import e2m1, fp8, nvfp4
from qwc.lowering import decode_layer, lower_layer, padded
from qwc.passes.allocate_bits import rtn_dequant
from qwc.passes.gptq import decode_main, gptq_quantize, processing_order, proxy_loss
from qwc.pipeline import build_passes
from qwc.plugins import registry

from helpers import fastwam, rel_err, tiny_checkpoint
from qwc.benchmark import calibration_for

PIPELINE = "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth,outliers,saliency,allocate_bits{bootstrap=0},gptq"


@pytest.fixture(scope="module")
def state():
    p = fastwam()
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = calibration_for(p, model, 4, 0)
    passes = build_passes(registry(), PIPELINE)
    st = init_state(p, model, "t", [q.spec() for q in passes], cal, 0, False)
    for q in passes:
        q.run(st)
        st.facts.update(q.provides)
        q.verify(st)
    st.plan.validate()
    return st


def _calibration_inputs(st):
    """Every candidate's calibration inputs in its quantizer coordinates ((x R) / s)[:, perm] (all modes/steps)."""
    xs, hs = {}, []
    tr = {f: st.input_transform(f, permute=True) for f in st.linears}
    for f in st.linears:
        def hook(m, inp, f=f):
            x = inp[0].reshape(-1, inp[0].shape[-1]).float()
            xs.setdefault(f, []).append(tr[f](x) if tr[f] else x)
        hs.append(st.model.get_submodule(f).register_forward_pre_hook(hook))
    try:
        for t in st.calibration:
            with runtime.trajectory_context(int(t["id"])):
                st.arch.policy(st.model, st.arch.trajectory_obs(t))
    finally:
        for h in hs:
            h.remove()
    return {f: torch.cat(v).double() for f, v in xs.items()}


def test_gptq_beats_rtn_on_calibration_activations_every_layer(state):
    """||X W^T - X Wq^T|| on the calibration activations, GPTQ (decoded from the lowered artifact tensors) vs round to
    nearest, for every candidate Linear, after rotation, smoothing and outlier reordering (outliers BF16 both ways)."""
    xs = _calibration_inputs(state)
    ratios = {}
    for f, lp in state.plan.layers.items():
        assert lp.weight_method == "gptq" and lp.w_format in ("nvfp4", "fp8_e4m3")
        km = lp.in_features - lp.outlier_channels
        w = state.weights[f].weight[:, :km]
        wq = decode_layer(lp, lower_layer(lp, state.weights[f]))["main"][:, :km]
        x = xs[f][:, :km]
        e_gptq = (x @ (w.double() - wq.double()).T).norm()
        e_rtn = (x @ (w.double() - rtn_dequant(w, lp.w_format).double()).T).norm()
        ratios[f] = float(e_gptq / e_rtn)
        # the recorded proxy loss is this same quantity (mean over tokens of the squared output error)
        assert lp.evidence["gptq"]["proxy_ratio"] == pytest.approx(ratios[f] ** 2, rel=1e-4)
    assert {state.plan.layers[f].w_format for f in ratios} == {"nvfp4", "fp8_e4m3"}
    assert any(state.plan.layers[f].outlier_channels % 16 for f in ratios)   # padded last blocks are exercised
    assert max(ratios.values()) < 0.6, ratios
    assert sum(ratios.values()) / len(ratios) < 0.3


def test_lowered_decodes_exactly_to_gptq_weights(state):
    """The artifact layout (lower_layer -> decode_layer, what the emulator loads) gives exactly the weights GPTQ
    computed internally; the global NVFP4 scale is the RTN one of the whole main weight; FP8 scales are static."""
    stats = state.calibrate(hessian_for=list(state.linears))
    for f, lp in state.plan.layers.items():
        lw = state.weights[f]
        km = lp.in_features - lp.outlier_channels
        h = stats.hessian[f][lw.perm][:, lw.perm][:km, :km]
        w = lw.weight[:, :km]
        res = gptq_quantize(w, h, lp.w_format, 0.01, 128, "act", name=f)
        dec = decode_layer(lp, lower_layer(lp, lw))
        assert dec["main"].shape[1] == (padded(km) if lp.w_format == "nvfp4" else km)
        assert torch.equal(dec["main"][:, :km], res.dequant), f
        if lp.w_format == "nvfp4":
            assert torch.equal(dec["main"][:, km:], torch.zeros(lp.out_features, padded(km) - km))
            assert torch.equal(lw.lowered["weight_global_scale"], nvfp4.default_per_tensor_scale(w))
        else:
            assert torch.equal(lw.lowered["weight_scale"], fp8.compute_scale(w, axis=-1))
        assert torch.equal(dec["outlier"], lw.weight[:, km:].to(torch.bfloat16).float())
        ev = lp.evidence["gptq"]
        assert ev["damp"] == 0.01 and ev["damp_escalations"] == 0 and ev["proxy_loss_gptq"] < ev["proxy_loss_rtn"]


def _problem(n=24, k=64, tokens=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(k, k, generator=g, dtype=torch.float64) / k ** 0.5 + torch.eye(k, dtype=torch.float64)
    x = torch.randn(tokens, k, generator=g, dtype=torch.float64) @ mix
    w = torch.randn(n, k, generator=g) * 0.05
    return w, x, x.T @ x / tokens


def _reference_gptq(w, h, fmt, damp=0.01):
    """Textbook sequential OBS form of GPTQ (natural order, no lazy batches, explicit inverse-Hessian downdates)."""
    h = h.clone()
    h.diagonal().add_(damp * float(h.diagonal().mean()))
    hinv = torch.linalg.inv(h)
    W = w.double().clone()
    Q = torch.zeros_like(W)
    n, k = W.shape
    pts = nvfp4.default_per_tensor_scale(w.float())
    scale = fp8.compute_scale(w.float(), axis=-1)[:, 0]
    for j in range(k):
        col = W[:, j].float()
        if fmt == "nvfp4":
            if j % 16 == 0:   # block scale from the current (updated) block, as nvfp4's scale math
                amax = W[:, j:j + 16].float().abs().amax(1)
                s8 = torch.clamp((amax / 6.0) / pts, min=2 ** -6, max=448.0).to(torch.float8_e4m3fn).float()
            q = e2m1.round_to_grid(torch.clamp(col * ((1.0 / pts) / s8), -6, 6)) * (pts * s8)
        else:
            q = torch.clamp(col / scale, -448, 448).to(torch.float8_e4m3fn).float() * scale
        Q[:, j] = q.double()
        err = (W[:, j] - Q[:, j]) / hinv[j, j]
        W[:, j:] -= err[:, None] * hinv[j, j:][None, :]
        hinv = hinv - torch.outer(hinv[:, j], hinv[j, :]) / hinv[j, j]
    return Q.float()


@pytest.mark.parametrize("fmt", ["nvfp4", "fp8_e4m3"])
def test_matches_reference_gptq_and_lazy_batches(fmt):
    w, x, h = _problem()
    ref = _reference_gptq(w, h, fmt)
    for block in (16, 128):
        res = gptq_quantize(w, h, fmt, damp=0.01, block=block, order="natural")
        agree = float((res.dequant == ref).double().mean())
        assert agree > 0.995, (block, agree)
        assert proxy_loss(res.dequant - w, h) == pytest.approx(proxy_loss(ref - w, h), rel=2e-2)
    rtn = rtn_dequant(w, fmt)
    # on a generic well-conditioned problem GPTQ helps, but modestly (no low-rank shortcut)
    ratio = proxy_loss(res.dequant - w, h) / proxy_loss(rtn - w, h)
    assert 0.3 < ratio < 1.0
    if fmt == "nvfp4":   # natural order: the first block's scales see no error update yet -> RTN's scales
        q = nvfp4.quantize(w)
        assert torch.equal(res.lowered["weight_scale"][:, 0].view(torch.uint8), q.scales[:, 0].view(torch.uint8))


def test_processing_orders():
    scores = torch.tensor([0.5, 3.0, 1.0] + [0.0] * 13 + [9.0, 0.1] + [0.0] * 12, dtype=torch.float64)  # km = 30
    o = processing_order(scores, "nvfp4", "act")
    assert sorted(o.tolist()) == list(range(30))
    assert o[:14].tolist()[:2] == [16, 17] and set(o[:14].tolist()) == set(range(16, 30))  # heavier block first
    assert o[14:17].tolist() == [1, 2, 0]                                                    # act-order inside
    f = processing_order(scores, "fp8_e4m3", "act")
    assert f[:4].tolist() == [16, 1, 2, 0]
    assert processing_order(scores, "nvfp4", "natural").tolist() == list(range(30))
    w, x, h = _problem(k=48)
    for order in ("act", "natural"):
        for fmt in ("nvfp4", "fp8_e4m3"):
            res = gptq_quantize(w[:, :45], h[:45, :45], fmt, order=order)
            assert torch.equal(decode_main(res.lowered, fmt, 45), res.dequant)


def test_column_order_uses_saliency(state):
    """order=column processes blocks / columns by the saliency column scores C_L(j); still beats RTN everywhere."""
    from qwc.passes.gptq import GPTQ
    saved = {f: (state.weights[f].lowered, dict(state.plan.layers[f].evidence["gptq"])) for f in state.linears}
    try:
        GPTQ(order="column").run(state)
        assert all(lp.evidence["gptq"]["order"] == "column" for lp in state.plan.layers.values())
        assert all(lp.evidence["gptq"]["proxy_ratio"] < 1 for lp in state.plan.layers.values())
        assert any(not torch.equal(state.weights[f].lowered[k].view(torch.uint8), saved[f][0][k].view(torch.uint8))
                   for f in state.linears for k in ("weight_packed", "weight_fp8") if k in saved[f][0])
    finally:
        for f, (low, ev) in saved.items():
            state.weights[f].lowered = low
            state.plan.layers[f].evidence["gptq"] = ev


def test_ill_conditioned_hessian_escalates_damping_or_raises():
    w, x, h = _problem(k=32)
    bad = torch.eye(32, dtype=torch.float64)
    bad[0, 1] = bad[1, 0] = 2.5  # indefinite (eigenvalue -1.5), positive diagonal: fails until damp * 1 > 1.5
    res = gptq_quantize(w[:, :32], bad, "nvfp4", damp=0.01, max_damp=10.0)
    assert res.damp == pytest.approx(10.0) and res.escalations == 3
    assert torch.isfinite(res.dequant).all()
    with pytest.raises(PipelineError, match="ill-conditioned up to damp=1"):
        gptq_quantize(w[:, :32], bad, "nvfp4", damp=0.01, max_damp=1.0, name="layer.x")
    # a rank-1 Hessian and never-excited columns are fine with the default damping
    v = torch.randn(32, dtype=torch.float64)
    h1 = torch.outer(v, v)
    h1[5, :] = h1[:, 5] = 0
    res = gptq_quantize(w[:, :32], h1, "fp8_e4m3")
    assert res.escalations == 0 and res.dead_columns == 1 and torch.isfinite(res.dequant).all()
    with pytest.raises(PipelineError, match="non-finite"):
        gptq_quantize(w[:, :32], torch.full((32, 32), float("nan"), dtype=torch.float64), "nvfp4")


@pytest.mark.parametrize("opts,match", [("block=24", "multiple of 16"), ("damp=0", "damp"),
                                         ("order=random", "known: act"), ("damp=1,max_damp=0.1", "damp")])
def test_bad_options(opts, match):
    with pytest.raises(PipelineError, match=match):
        build_passes(registry(), f"assign_formats,gptq{{{opts}}}")


def test_unsupported_format_is_an_error():
    # every quantized weight format of qwc has a GPTQ grid (int4_g128 / int8 since the baselines); a grid it does not
    # know is refused by name, and a pipeline without any quantized weight is refused by the pass
    with pytest.raises(PipelineError, match="GPTQ supports nvfp4, fp8_e4m3, int4_g128, int8"):
        gptq_quantize(torch.randn(4, 16), torch.eye(16), "bf16", name="x")
    p = fastwam()
    model = p.build("tiny")
    model.requires_grad_(False)
    passes = build_passes(registry(), "assign_formats{w=bf16,a=bf16},gptq")
    st = init_state(p, model, "t", [q.spec() for q in passes], calibration_for(p, model, 1, 0), 0, False)
    passes[0].run(st)
    with pytest.raises(PipelineError, match="no Linear has a quantized weight format"):
        passes[1].run(st)


def test_cli_compile_gptq_mixed(tmp_path):
    """`qwc compile --recipe gptq-mixed` end to end on the tiny Fast-WAM: 4.8 average weight bits, every Linear
    GPTQ-rounded, the emulator loads it and its action chunk stays close to the FP model."""
    ckpt = tiny_checkpoint(tmp_path)
    out = tmp_path / "gm"
    assert main(["compile", "--checkpoint", str(ckpt), "--recipe", "gptq-mixed", "--calib-size", "4", "--out", str(out),
                 "--force", "--quiet"]) == 0
    plan = json.loads((out / "plan.json").read_text())
    assert plan["descriptors"]["avg_weight_bits_by_count"] == pytest.approx(4.8)
    assert all(lp["weight_method"] == "gptq" for lp in plan["layers"].values())
    assert sum(lp["w_format"] == "fp8_e4m3" for lp in plan["layers"].values()) == 8
    p = fastwam()
    fp = p.load(str(ckpt), "tiny")
    obs = p.trajectory_obs(calibration_for(p, fp, 1, 3)[0])
    err = rel_err(p.policy(qwc.load(out), obs), p.policy(fp, obs))
    assert 0 < err < 0.10


def test_hessian_batches_give_identical_weights(state):
    """Collecting the Hessians a few layers per calibration pass (bounded memory) changes nothing, and the pass
    leaves no Hessian behind in the compile-state cache."""
    from qwc.passes.gptq import GPTQ
    ref = {f: dict(state.weights[f].lowered) for f in state.linears}
    GPTQ(hessian_batch=20).run(state)
    for f in state.linears:
        low = state.weights[f].lowered
        assert low.keys() == ref[f].keys()
        assert all(torch.equal(low[k].view(torch.uint8) if low[k].dtype == torch.float8_e4m3fn else low[k],
                               ref[f][k].view(torch.uint8) if ref[f][k].dtype == torch.float8_e4m3fn else ref[f][k])
                   for k in low), f
    assert not any(getattr(v, "hessian", None) for v in state.cache.values())


@pytest.mark.parametrize("fmt", ["nvfp4", "int8"])
def test_proxy_losses_gathered_columns_and_precisions(fmt):
    """The evidence losses (GPTQ's own from its scaled errors, RTN's and the weight's from one pass over H) equal the
    direct tr(E H E^T), also when the damping dominates a rank-1 Hessian (then H is applied instead); ``columns``
    gathers a permuted main part out of a larger Hessian exactly like pre-slicing it; float32 stays within 1e-4."""
    w, x, h = _problem(k=64)
    v = torch.randn(64, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    for hh in (h, torch.outer(v, v)):
        r = gptq_quantize(w, hh, fmt, losses=True)
        assert r.dtype == torch.float64
        for key, e in (("gptq", r.dequant - w), ("rtn", rtn_dequant(w, fmt) - w), ("weight", w)):
            assert r.proxy[key] == pytest.approx(proxy_loss(e.double(), hh), rel=1e-6, abs=1e-14), key
        r32 = gptq_quantize(w, hh, fmt, losses=True, precision="float32")
        assert r32.dtype == torch.float32
        assert r32.proxy["gptq"] == pytest.approx(r.proxy["gptq"], rel=1e-4, abs=1e-12)
    perm = torch.randperm(70, generator=torch.Generator().manual_seed(1))
    big = torch.eye(70, dtype=torch.float64)
    big[perm[:64][:, None], perm[:64][None, :]] = h
    a, b = gptq_quantize(w, h, fmt), gptq_quantize(w, big, fmt, columns=perm[:64])
    assert torch.equal(a.dequant, b.dequant)
    with pytest.raises(PipelineError, match="precision='fp16'"):
        gptq_quantize(w, h, fmt, precision="fp16")


def test_float32_precision_accumulates_fp32_hessians():
    """gptq{precision=float32} asks the calibration for fp32 Hessians (half the bytes of the CPU's float64 ones);
    auto and float64 keep the device's accumulation dtype."""
    from qwc.passes.gptq import hessian_dtype
    p = registry().arch("fastwam")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    st = init_state(p, model, "t", [], p.calibration_set(model, 1, 0), 0, False)
    build_passes(registry(), "assign_formats{w=nvfp4,a=nvfp4}")[0].run(st)
    f = "mot.mixtures.video.blocks.0.ffn.2"
    assert hessian_dtype("auto", model) is None and hessian_dtype("float64", model) is None
    h64 = st.calibrate(hessian_for=[f], hessian_dtype=hessian_dtype("auto", model)).hessian[f]
    h32 = st.calibrate(hessian_for=[f], hessian_dtype=hessian_dtype("float32", model)).hessian[f]
    assert h64.dtype == torch.float64 and h32.dtype == torch.float32
    assert float((h32.double() - h64).norm() / h64.norm()) < 1e-5


def test_direct_factor_is_the_upper_factor_of_the_inverse():
    """factor=direct (U = J L'^-1 J from the Cholesky factor of the reversed H, the triangular inverse by halves)
    gives the upper-triangular U with U^T U = H^-1 of factor=inverse up to fp32 rounding, and GPTQ's codes and losses
    stay within the float32 bounds; auto picks direct for float32 on the CPU only, inverse for float64."""
    from qwc.passes.gptq import TRIL_BASE, _upper_factor, factor_choice
    g = torch.Generator().manual_seed(5)
    k = 2 * TRIL_BASE + 37                                          # odd halves and two levels of recursion
    x = torch.randn(3 * k, k, generator=g)
    x[:, :7] *= 10.0
    h = x.T @ x / x.shape[0]
    h.diagonal().add_(0.01 * float(h.diagonal().mean()))
    ud, ui = _upper_factor(h.clone(), "direct"), _upper_factor(h.clone(), "inverse")
    assert torch.equal(ud, ud.triu()) and bool((ud.diagonal() > 0).all())
    ref = _upper_factor(h.double(), "inverse")
    assert float((ud.double() - ref).norm() / ref.norm()) < 1e-5
    assert float((ud.double() - ref).norm()) <= 2 * float((ui.double() - ref).norm()) + 1e-6
    w = torch.randn(48, k, generator=g) * 0.02
    rd = gptq_quantize(w, h, "nvfp4", precision="float32", losses=True, factor="direct")
    ri = gptq_quantize(w, h, "nvfp4", precision="float32", losses=True, factor="inverse")
    assert (rd.factor, ri.factor) == ("direct", "inverse")
    same = (rd.lowered["weight_packed"] == ri.lowered["weight_packed"]).float().mean()
    assert float(same) >= 0.95
    assert rd.proxy["gptq"] == pytest.approx(ri.proxy["gptq"], rel=1e-2)
    assert factor_choice("auto", torch.float32, "cpu") == "direct"
    assert factor_choice("auto", torch.float64, "cpu") == "inverse"
    assert gptq_quantize(w, h.double(), "nvfp4").factor == "inverse"
    with pytest.raises(PipelineError, match="factor='lu'"):
        gptq_quantize(w, h, "nvfp4", factor="lu")
