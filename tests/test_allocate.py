"""Bit allocation from co-training saliency (allocate_bits) on the seeded tiny Fast-WAM."""
import itertools
import math

import pytest
import torch

from qwc.compiler import descriptors, init_state
from qwc.errors import PipelineError
from qwc.lowering import decode_layer, quantize_weight
from qwc.passes.allocate_bits import bootstrap_stability, column_scores, element_scores, select
from qwc.pipeline import build_passes
from qwc.plugins import registry
from qwc.benchmark import calibration_for

N_CAL = 8


def run_pipeline(pipeline, n_cal=N_CAL, seed=0):
    p = registry().arch("fastwam")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = calibration_for(p, model, n_cal, seed)
    passes = build_passes(registry(), pipeline)
    st = init_state(p, model, "t", [q.spec() for q in passes], cal, seed, False)
    for q in passes:
        q.run(st)
        st.facts.update(q.provides)
        q.verify(st)
        st.plan.validate()
    return st


@pytest.fixture(scope="module")
def state():
    return run_pipeline("assign_formats{w=nvfp4,a=nvfp4},saliency,allocate_bits")


def test_exactly_floor_budget_linears_upgraded_by_benefit(state):
    layers = state.plan.layers
    n = len(layers)
    assert n == 40
    picked = [f for f, lp in layers.items() if lp.w_format == "fp8_e4m3"]
    assert len(picked) == math.floor(0.2 * n) == 8
    for f, lp in layers.items():
        ev = lp.evidence["allocation"]
        assert ev["selected"] == (f in picked)
        assert (lp.w_format, lp.a_format) == (("fp8_e4m3",) * 2 if f in picked else ("nvfp4",) * 2)
        assert ev["benefit"] == pytest.approx(ev["D_lo"] - ev["D_hi"], rel=1e-9)
        assert ev["D_lo"] > ev["D_hi"] > 0
    assert sorted(lp.evidence["allocation"]["rank"] for lp in layers.values()) == list(range(1, n + 1))
    by_benefit = sorted(layers, key=lambda f: -layers[f].evidence["allocation"]["benefit"])
    assert set(by_benefit[:8]) == set(picked)
    assert all(layers[f].evidence["allocation"]["rank"] <= 8 for f in picked)
    summary = state.plan.descriptors["bit_allocation"]
    assert summary["capacity"] == 8 and summary["selected"] == 8 and summary["source"] == "joint"


def test_average_bits_descriptor_is_4_8(state):
    d = descriptors(state.plan)
    assert d["avg_weight_bits_by_count"] == pytest.approx(4.8)   # 0.8 * 4 + 0.2 * 8
    assert d["avg_activation_bits_by_count"] == pytest.approx(4.8)


def test_distortion_is_the_kronecker_trace(state):
    """D_L(b) = 1/2 tr(G eps Sigma eps^T) with diagonal factors, eps from the artifact's own RTN encoding (lowering
    + decode), equals the recorded evidence; element and column scores sum to B_L."""
    sal = state.cache["saliency"][1]
    for f in ["mot.mixtures.video.blocks.0.self_attn.v", "mot.mixtures.action.blocks.1.ffn.2"]:
        lp, lw = state.plan.layers[f], state.weights[f]
        g, s = sal.factors(f)
        w = lw.weight.double()
        d = {}
        for fmt in ("nvfp4", "fp8_e4m3"):
            dec = decode_layer(type(lp)(**{**lp.__dict__, "w_format": fmt}),
                               {f"{f}.{k}": v for k, v in quantize_weight(lw.weight, fmt, f).items()})
            eps = dec["main"][:, :w.shape[1]].double() - w
            d[fmt] = 0.5 * float(torch.trace(torch.diag(g) @ eps @ torch.diag(s) @ eps.T))
        ev = lp.evidence["allocation"]
        assert ev["D_lo"] == pytest.approx(d["nvfp4"], rel=1e-9)
        assert ev["D_hi"] == pytest.approx(d["fp8_e4m3"], rel=1e-9)
        from qwc.passes.allocate_bits import benefit_delta
        delta = benefit_delta(state, f, "nvfp4", "fp8_e4m3")[2]
        assert float(element_scores(g, s, delta).sum()) == pytest.approx(ev["benefit"], rel=1e-9)
        assert float(column_scores(g, s, delta).sum()) == pytest.approx(ev["benefit"], rel=1e-9)


def test_bootstrap_element_rankings_less_stable_than_layer(state):
    """Trajectory-level bootstrap of the top-20% selection: element-level selections move measurably more than
    layer-level ones (paper: layer totals are the calibration-stable allocation unit)."""
    b = state.plan.descriptors["bit_allocation"]["bootstrap"]
    jac = b["jaccard_mean"]
    assert b["resamples"] == 100 and b["trajectories"] == N_CAL
    assert b["units"] == {"element": 557056, "column": 4480, "layer": 40}
    assert jac["element"] < jac["layer"] - 0.02
    assert jac["element"] < jac["column"] <= jac["layer"]
    for lp in state.plan.layers.values():
        ev = lp.evidence["allocation"]
        assert 0.0 <= ev["bootstrap_selection_frequency"] <= 1.0
        assert ev["bootstrap_jaccard_mean"] == jac
    freq = [lp.evidence["allocation"]["bootstrap_selection_frequency"] for lp in state.plan.layers.values()]
    assert sum(freq) == pytest.approx(8.0)   # every resample selects exactly the budget


def test_bootstrap_full_data_resample_is_exact(state):
    """With the identity 'resample' (every trajectory once) the vectorised bootstrap reproduces the pass's choice."""
    sal = state.cache["saliency"][1]
    alloc = state.cache["allocation"]
    fqns = alloc["fqns"]
    from qwc.passes.allocate_bits import benefit_delta
    deltas = {f: benefit_delta(state, f, "nvfp4", "fp8_e4m3")[2] for f in fqns}
    out = bootstrap_stability(sal, fqns, deltas, 0.2, None, 8, 0, 0)
    assert out["jaccard_mean"] == {"element": 1.0, "column": 1.0, "layer": 1.0}
    g_all = torch.stack([torch.tensor(state.plan.layers[f].evidence["allocation"]["benefit"]) for f in fqns])
    assert set(torch.topk(g_all, 8).indices.tolist()) == set(torch.nonzero(alloc["mask"]).flatten().tolist())


def test_knapsack_is_optimal():
    gen = torch.Generator().manual_seed(3)
    for trial in range(20):
        n = 9
        b = torch.rand(n, generator=gen, dtype=torch.float64)
        c = [int(x) * 16 for x in torch.randint(1, 12, (n,), generator=gen)]
        cap = (sum(c) * 2) // 5
        mask, solver = select(b, c, cap)
        assert solver == "knapsack-dp"
        assert sum(ci for ci, z in zip(c, mask) if z) <= cap
        best = max(sum(float(b[i]) for i in s) for r in range(n + 1) for s in itertools.combinations(range(n), r)
                   if sum(c[i] for i in s) <= cap)
        assert float(b[mask].sum()) == pytest.approx(best, rel=1e-12)


def test_params_cost():
    st = run_pipeline("assign_formats,saliency,allocate_bits{cost=params,bootstrap=10}", n_cal=2)
    layers = st.plan.layers.values()
    total = sum(lp.in_features * lp.out_features for lp in layers)
    up = [lp for lp in layers if lp.w_format == "fp8_e4m3"]
    assert up and sum(lp.in_features * lp.out_features for lp in up) <= math.floor(0.2 * total)
    assert st.plan.descriptors["bit_allocation"]["solver"] == "knapsack-dp"
    assert all(lp.evidence["allocation"]["cost"] == lp.in_features * lp.out_features for lp in layers)


@pytest.mark.parametrize("opts,match", [
    ("budget=1.5", "fraction in"), ("budget=0", "fraction in"), ("budget=-0.2", "fraction in"),
    ("granularity=element,cost=params", "cost=count"), ("granularity=row", "known: element"),
    ("granularity=column,upgrade=wa", "only upgrade weights"), ("upgrade=a", "known: auto"), ("cost=bits", "known: count"), ("lo=int4", "lo='int4'"),
    ("hi=nvfp4", "both"),
])
def test_bad_options(opts, match):
    with pytest.raises(PipelineError, match=match):
        build_passes(registry(), f"assign_formats,saliency,allocate_bits{{{opts}}}")


def test_budget_too_small_and_no_candidates():
    with pytest.raises(PipelineError, match="upgrades no Linear"):
        run_pipeline("assign_formats,saliency,allocate_bits{budget=0.01,bootstrap=0}", n_cal=1)
    with pytest.raises(PipelineError, match="no candidate Linear has w_format=nvfp4"):
        run_pipeline("assign_formats{w=fp8_e4m3,a=fp8_e4m3},saliency,allocate_bits{bootstrap=0}", n_cal=1)
    with pytest.raises(PipelineError, match="requires"):
        build_passes(registry(), "assign_formats,allocate_bits")


# --- element / column granularity (the paper's granularity ablation) ------------------------------------------------

@pytest.fixture(scope="module", params=["element", "column"])
def mixed(request):
    return request.param, run_pipeline(f"assign_formats{{w=nvfp4,a=nvfp4}},saliency,"
                                       f"allocate_bits{{granularity={request.param},bootstrap=0}}", n_cal=2)


def test_element_and_column_units_take_the_global_top_budget(mixed):
    unit, st = mixed
    from qwc.passes.allocate_bits import benefit_delta
    sal = st.cache["saliency"][1]
    fqns = list(st.plan.layers)
    score = element_scores if unit == "element" else column_scores
    scores = {f: score(*sal.factors(f), benefit_delta(st, f, "nvfp4", "fp8_e4m3")[2]).reshape(-1) for f in fqns}
    flat = torch.cat([scores[f] for f in fqns])
    k = math.floor(0.2 * flat.numel())
    threshold = torch.sort(flat, descending=True).values[k - 1]
    chosen = 0
    for f, lp in st.plan.layers.items():
        assert lp.a_format == "nvfp4"                     # activations are per Linear: never upgraded here
        m = st.weights[f].hi_mask
        if lp.w_hi_format is None:
            assert m is None and lp.w_format in ("nvfp4", "fp8_e4m3")
            chosen += scores[f].numel() if lp.w_format == "fp8_e4m3" else 0
            continue
        assert (lp.w_format, lp.w_hi_format, lp.w_hi_unit) == ("nvfp4", "fp8_e4m3", unit)
        assert m.shape == ((lp.out_features, lp.in_features) if unit == "element" else (lp.in_features,))
        assert lp.w_hi_count == int(m.sum()) * (1 if unit == "element" else lp.out_features)
        assert bool((scores[f][m.reshape(-1)] >= threshold).all())      # every chosen unit is in the global top k
        assert lp.evidence["allocation"]["hi_units"] == int(m.sum())
        chosen += int(m.sum())
    assert chosen == k and st.plan.descriptors["bit_allocation"]["selected"] == k
    d = descriptors(st.plan)
    share = st.plan.descriptors["bit_allocation"]["hi_weight_share"]
    assert d["avg_activation_bits_by_count"] == 4.0 and 4.0 < d["avg_weight_bits_by_count"] < 8.0
    assert d["avg_weight_bits_by_params_incl_outliers"] == pytest.approx(4 + 4 * share)


def test_mixed_weights_lower_and_decode_to_where_mask_hi_lo(mixed, tmp_path):
    """The artifact round trip of a mixed Linear: decoded main = where(mask, Q_fp8(W), Q_nvfp4(W)) bit for bit, the
    emulator runs it, and the Triton backend, GPTQ and a corrupted mask refuse loudly."""
    from qwc.errors import ArtifactError, CapabilityError
    from qwc.lowering import lower_layer
    from qwc.passes.allocate_bits import rtn_dequant
    unit, st = mixed
    f = next(f for f, lp in st.plan.layers.items() if lp.w_hi_format is not None)
    lp, lw = st.plan.layers[f], st.weights[f]
    tensors = lower_layer(lp, lw)
    main = decode_layer(lp, tensors)["main"][:, :lp.in_features]
    m = lw.hi_mask if unit == "element" else lw.hi_mask[None].expand(lp.out_features, -1)
    want = torch.where(m, rtn_dequant(lw.weight, "fp8_e4m3"), rtn_dequant(lw.weight, "nvfp4"))
    assert torch.equal(main.view(torch.int32), want.view(torch.int32))
    bad = dict(tensors)
    flip = bad[f"{f}.weight_hi_mask"].clone()
    flip.view(-1)[0] ^= 1
    bad[f"{f}.weight_hi_mask"] = flip
    with pytest.raises(ArtifactError, match="w_hi_count"):
        decode_layer(lp, bad)
    plain = type(lp)(**{**lp.__dict__, "w_hi_format": None, "w_hi_unit": None, "w_hi_count": 0})
    with pytest.raises(ArtifactError, match="holds a weight_hi_mask"):
        decode_layer(plain, tensors)
    from qwc.backends.triton.backend import TritonBackend
    with pytest.raises(CapabilityError, match="mixed weight precision"):
        TritonBackend().check(st.plan)
    from qwc.passes.gptq import GPTQ
    with pytest.raises(PipelineError, match="one format per Linear"):
        GPTQ().targets(st)


def test_granularity_recipes_compile_and_load_in_the_emulator(tmp_path):
    import qwc
    art = qwc.compile(arch="fastwam", recipe="ablate-gran-column", out=tmp_path / "col", calib_size=2,
                      progress=False, pipeline="assign_formats{w=nvfp4,a=nvfp4},saliency,"
                                               "allocate_bits{granularity=column,bootstrap=0}")
    assert any(lp.w_hi_unit == "column" for lp in art.plan.layers.values())
    from qwc.artifact import read_artifact
    assert read_artifact(tmp_path / "col").plan.to_json() == art.plan.to_json()
    model = qwc.load(tmp_path / "col", backend="emulator")
    f = next(f for f, lp in art.plan.layers.items() if lp.w_hi_unit == "column")
    assert "EmulatedLinear" in model.get_submodule(f).describe()
    from qwc.plugins import registry
    st = run_pipeline("assign_formats{w=nvfp4,a=nvfp4},saliency,allocate_bits{upgrade=w,bootstrap=0}", n_cal=2)
    up = [lp for lp in st.plan.layers.values() if lp.w_format == "fp8_e4m3"]
    assert len(up) == 8 and all(lp.a_format == "nvfp4" for lp in st.plan.layers.values())
    assert st.plan.descriptors["bit_allocation"]["upgrade"] == "w"
    for g in ("element", "column", "layer", "layer-w"):
        pipe = registry().recipe(f"ablate-gran-{g}").pipeline
        assert f"granularity={g.split('-')[0]}" in pipe and ",gptq," not in pipe and "schedule{method=synthetic}" in pipe
