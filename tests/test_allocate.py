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

N_CAL = 8


def run_pipeline(pipeline, n_cal=N_CAL, seed=0):
    p = registry().arch("fastwam")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = p.calibration_set(model, n_cal, seed)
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
    ("granularity=element", "cannot be assigned"), ("granularity=column", "cannot be assigned"),
    ("granularity=row", "known: element"), ("cost=bits", "known: count"), ("lo=int4", "lo='int4'"),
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
