"""Co-training output-gradient statistics (qwc.gradients) and the saliency pass on the seeded tiny Fast-WAM."""
import pytest
import torch

from qwc import gradients
from qwc.arch_plugins.fastwam.plugin import FastWAMPlugin
from qwc.compiler import init_state
from qwc.errors import CalibrationError, PipelineError
from qwc.pipeline import build_passes
from qwc.plugins import registry
from qwc.benchmark import calibration_for

N_CAL = 4


class Weighted(FastWAMPlugin):
    """Fast-WAM with non-unit training-time loss weights, so lambda_v * lambda_a is not 1."""
    loss_weights = {"video": 0.7, "action": 1.3}


@pytest.fixture(scope="module")
def setup():
    p = Weighted()
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = calibration_for(p, model, N_CAL, 0)
    fqns = [s.fqn for s in p.candidate_linears(model)]
    before = {k: v.clone() for k, v in model.state_dict().items()}
    stats = gradients.collect(p, model, cal, fqns, seed=0, progress=False)
    return p, model, cal, fqns, before, stats


def test_joint_minus_fusion_is_twice_the_cross_term(setup):
    """diag(G_joint - G_fusion) = 2 lambda_v lambda_a E[g_v * g_a] (paper eq. joint-diagonal-term), per channel, with
    the joint factor accumulated from the combined gradient and the fusion one from the separate marginals."""
    p, _, _, fqns, _, st = setup
    lv, la = 0.7, 1.3
    assert (st.lambda_v, st.lambda_a) == (lv, la)
    rel_cross = []
    for f in fqns:
        joint, fusion = st.fisher_diag(f, "joint"), st.fisher_diag(f, "fusion")
        cross = 2 * lv * la * st.stat("gva", f)
        scale = float(joint.abs().max())
        assert scale > 0, f
        torch.testing.assert_close(joint - fusion, cross, rtol=0, atol=1e-9 * scale)
        # per trajectory too (what the bootstrap resamples)
        jt = st.fisher_traj(f, "joint")
        ft = st.fisher_traj(f, "fusion")
        torch.testing.assert_close(jt - ft, 2 * lv * la * st.traj["gva"][f], rtol=0, atol=1e-9 * scale)
        rel_cross.append(float(cross.abs().max()) / scale)
    # not 0 = 0: the video Linears whose keys/values the action stream reads carry a real cross term
    assert max(rel_cross) > 1e-3


def test_action_linears_get_no_video_gradient(setup):
    """Fast-WAM's training mask: video never attends to action, so g_v = 0 on every action Linear (joint = fusion
    there, up to the fp32 rounding of the total loss's own backward), while the video Linears get gradients from both
    objectives."""
    _, _, _, fqns, _, st = setup
    for f in fqns:
        if ".action." in f:
            assert float(st.stat("gv2", f).abs().max()) == 0.0, f
            torch.testing.assert_close(st.fisher_diag(f, "joint"), st.fisher_diag(f, "action"), rtol=2e-6, atol=0)
        else:
            assert float(st.stat("gv2", f).sum()) > 0, f
    kv = [f for f in fqns if ".video." in f and f.endswith(("self_attn.k", "self_attn.v"))]
    assert all(float(st.stat("ga2", f).sum()) > 0 for f in kv)


def test_joint_equals_gradient_of_the_total_loss(setup):
    """An independent backward of the plugin's own 'total' term gives the same per-channel sums as the joint
    statistic (lambda_v g_v + lambda_a g_a) on trajectory 0."""
    p, model, cal, fqns, _, st = setup
    outs, hs = {}, []
    for f in fqns:
        hs.append(model.get_submodule(f).register_forward_hook(lambda m, i, o, f=f: outs.setdefault(f, o)))
        model.get_submodule(f).weight.requires_grad_(True)
    try:
        losses = p.loss(model, cal[0], generator=torch.Generator().manual_seed(0 * 1000003 + int(cal[0]["id"])))
        grads = torch.autograd.grad(losses["total"], [outs[f] for f in fqns], allow_unused=True)
    finally:
        for h in hs:
            h.remove()
        model.requires_grad_(False)
    for f, g in zip(fqns, grads):
        ref = g.reshape(-1, g.shape[-1]).double().pow(2).sum(0)
        torch.testing.assert_close(st.traj["joint"][f][0], ref, rtol=1e-5, atol=1e-12 * float(ref.max()))


def test_weights_never_updated_and_flags_restored(setup):
    _, model, _, _, before, _ = setup
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not any(q.requires_grad for q in model.parameters())
    assert all(q.grad is None for q in model.parameters())


def test_deterministic(setup):
    p, model, cal, fqns, _, st = setup
    again = gradients.collect(p, model, cal[:2], fqns[:6], seed=0, progress=False)
    for f in fqns[:6]:   # per-trajectory statistics do not depend on which other trajectories are collected
        for s in ("gv2", "ga2", "gva", "joint"):
            assert torch.equal(again.traj[s][f], st.traj[s][f][:2])
        assert torch.equal(again.sumsq[f], st.sumsq[f][:2])
    other = gradients.collect(p, model, cal[:1], fqns[:2], seed=1, progress=False)
    assert not torch.equal(other.traj["joint"][fqns[1]][0], st.traj["joint"][fqns[1]][0])  # the seed is used


def test_sigma_is_mean_input_second_moment(setup):
    p, model, cal, fqns, _, st = setup
    f = fqns[0]
    xs = []
    h = model.get_submodule(f).register_forward_pre_hook(lambda m, i: xs.append(i[0].reshape(-1, i[0].shape[-1])))
    try:
        with torch.no_grad():
            for t in cal:
                p.loss(model, t, generator=torch.Generator().manual_seed(int(t["id"])))
    finally:
        h.remove()
    x = torch.cat(xs).double()
    torch.testing.assert_close(st.sigma_diag(f), x.pow(2).mean(0), rtol=1e-10, atol=0)


def test_nan_gradient_is_a_calibration_error_naming_the_linear(setup):
    p, model, cal, fqns, _, _ = setup
    target = model.get_submodule("mot.mixtures.action.blocks.1.ffn.2")
    # finite forward, NaN backward: d/dy sqrt(0 * y) = 0 * inf
    h = target.register_forward_hook(lambda m, i, o: o + (o * 0).sqrt())
    try:
        with pytest.raises(CalibrationError, match=r"output gradient of Linear mot\.mixtures\."):
            gradients.collect(p, model, cal[:1], fqns, progress=False)
    finally:
        h.remove()
    assert not any(q.requires_grad for q in model.parameters())


def test_loss_weights_must_match_the_loss():
    class Wrong(FastWAMPlugin):
        loss_weights = {"video": 2.0, "action": 1.0}

        def loss(self, model, batch, generator=None):
            out = super().loss(model, batch, generator)
            out["total"] = out["video"] + out["action"]
            return out
    p = Wrong()
    model = p.build("tiny")
    model.requires_grad_(False)
    with pytest.raises(CalibrationError, match="training-time weights"):
        gradients.collect(p, model, calibration_for(p, model, 1, 0), [s.fqn for s in p.candidate_linears(model)][:2],
                          progress=False)


def _state(p, model, cal, pipeline):
    passes = build_passes(registry(), pipeline)
    st = init_state(p, model, "t", [q.spec() for q in passes], cal, 0, False)
    for q in passes:
        q.run(st)
        st.facts.update(q.provides)
        q.verify(st)
    return st


def test_saliency_pass_sources(setup):
    p, model, cal, fqns, _, grad = setup
    joint = _state(p, model, cal[:2], "assign_formats,saliency")
    ev = joint.plan.layers[fqns[0]].evidence["saliency"]
    assert ev["source"] == "joint" and ev["trajectories"] == 2 and ev["lambda_video"] == 0.7
    assert ev["fisher_trace"] > 0 and ev["sigma_trace"] > 0
    assert ev["cross_term"] == pytest.approx(ev["fisher_trace"] - 0.49 * ev["fisher_trace_video"]
                                             - 1.69 * ev["fisher_trace_action"], rel=1e-6, abs=1e-12)
    act = _state(p, model, cal[:2], "assign_formats,saliency{source=activation}")
    sal = act.cache["saliency"][1]
    assert sal.source == "activation" and not sal.stats.with_gradients   # gradient-free: a forward pass only
    g, s = sal.factors(fqns[0])
    assert torch.equal(g, torch.ones_like(g))
    torch.testing.assert_close(s, joint.cache["saliency"][1].factors(fqns[0])[1])
    for src in ("fusion", "video", "action"):
        st = _state(p, model, cal[:2], f"assign_formats,saliency{{source={src}}}")
        assert st.plan.layers[fqns[0]].evidence["saliency"]["source"] == src
    bad = build_passes(registry(), "assign_formats,saliency{source=hessian}")[1]   # sources are the arch's terms
    with pytest.raises(PipelineError, match="unknown source 'hessian'.*loss terms of arch 'fastwam': video, action"):
        bad.check_arch(p)
    with pytest.raises(PipelineError, match="requires"):
        build_passes(registry(), "saliency,assign_formats")


def _captured_output_reference(p, model, traj, fqns, seed=0):
    """Today's-before-hooks algorithm, kept as the reference: capture every candidate output, then autograd.grad of
    each objective w.r.t. all of them at once (full-model gradient buffers), sums in float64."""
    outs, hs = {}, []
    for f in fqns:
        hs.append(model.get_submodule(f).register_forward_hook(lambda m, i, o, f=f: outs.setdefault(f, o)))
        model.get_submodule(f).weight.requires_grad_(True)
    try:
        losses = p.loss(model, traj, generator=torch.Generator().manual_seed(seed * 1000003 + int(traj["id"])))
        ys = [outs[f] for f in fqns]
        gv = torch.autograd.grad(losses["video"], ys, retain_graph=True, allow_unused=True)
        ga = torch.autograd.grad(losses["action"], ys, allow_unused=True)
    finally:
        for h in hs:
            h.remove()
        model.requires_grad_(False)
    ref = {}
    for f, y, a, b in zip(fqns, ys, gv, ga):
        a = (torch.zeros_like(y) if a is None else a).reshape(-1, y.shape[-1]).double()
        b = (torch.zeros_like(y) if b is None else b).reshape(-1, y.shape[-1]).double()
        ref[f] = {"gv2": a.pow(2).sum(0), "ga2": b.pow(2).sum(0), "gva": (a * b).sum(0),
                  "joint": (p.loss_weights["video"] * a + p.loss_weights["action"] * b).pow(2).sum(0)}
    return ref


def test_hooked_checkpointed_statistics_equal_the_captured_output_reference(setup):
    """The per-Linear hooks under block checkpointing give the marginal statistics of the captured-output algorithm
    bit for bit, and the joint / cross statistics to fp32 backward rounding; checkpointing changes nothing."""
    p, model, cal, fqns, _, st = setup
    ref = _captured_output_reference(p, model, cal[0], fqns)
    ckpt = gradients.collect(p, model, cal[:1], fqns, seed=0, progress=False, checkpoint=True)
    for f in fqns:
        for s in ("gv2", "ga2", "joint", "gva"):
            assert torch.equal(ckpt.traj[s][f][0], st.traj[s][f][0]), (f, s)   # checkpointing: identical values
        assert torch.equal(st.traj["gv2"][f][0], ref[f]["gv2"]) and torch.equal(st.traj["ga2"][f][0], ref[f]["ga2"])
        scale = float(ref[f]["joint"].max())
        torch.testing.assert_close(st.traj["joint"][f][0], ref[f]["joint"], rtol=2e-6, atol=1e-9 * scale)
        torch.testing.assert_close(st.traj["gva"][f][0], ref[f]["gva"], rtol=0, atol=2e-6 * scale)


def test_blocks_are_recomputed_in_the_backward(setup):
    """Gradient checkpointing is on: every block of the training forward runs again in each of the three backwards
    (video, action, total), so a candidate Linear runs 4 times per trajectory (1 without checkpointing), and no
    parameter ever gets a gradient buffer."""
    p, model, cal, fqns, _, _ = setup
    lin = model.get_submodule(fqns[0])
    calls = []
    h = lin.register_forward_pre_hook(lambda m, i: calls.append(1))
    try:
        gradients.collect(p, model, cal[:1], fqns, seed=0, progress=False, checkpoint=True)
        with_ckpt = len(calls)
        calls.clear()
        gradients.collect(p, model, cal[:1], fqns, seed=0, progress=False, checkpoint=False)
    finally:
        h.remove()
    assert (with_ckpt, len(calls)) == (4, 1)
    assert all(q.grad is None and not q.requires_grad for q in model.parameters())
