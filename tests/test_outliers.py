"""Shared-basis outlier calibration: the random-effects estimators, Proposition 1, and the pass on the tiny model."""
import math

import pytest
import torch

import qwc
from qwc.errors import CalibrationError, PipelineError
from qwc.passes.outliers import bootstrap_stability, crossover, random_effects

from helpers import compile_tiny, fastwam, rel_err, tiny_checkpoint
from qwc.benchmark import calibration_for


def synth(m, n, c, sigma2, tau2, seed=0):
    g = torch.Generator().manual_seed(seed)
    mu = torch.linspace(1.0, 10.0, c, dtype=torch.float64)
    eta = torch.randn(m, 1, c, generator=g, dtype=torch.float64)
    xi = torch.randn(m, n, c, generator=g, dtype=torch.float64)
    return mu + math.sqrt(tau2) * eta + math.sqrt(sigma2) * xi, mu + math.sqrt(tau2) * eta[:, 0]


def test_random_effects_recovers_variances():
    z, _ = synth(8, 100, 4000, sigma2=1.0, tau2=0.25)
    s2, t2 = random_effects(z)
    assert abs(float(s2.mean()) - 1.0) < 0.02
    assert abs(float(t2.mean()) - 0.25) < 0.03


@pytest.mark.parametrize("sigma2, tau2", [(1.0, 0.1), (4.0, 0.1), (1.0, 0.02)])
def test_crossover_within_20_percent(sigma2, tau2):
    z, _ = synth(16, 200, 3000, sigma2, tau2, seed=1)
    n_star = crossover(z, k=1500, h=1000)
    assert abs(n_star / (sigma2 / tau2) - 1) < 0.2, n_star


@pytest.mark.parametrize("n", [2, 5, 10, 20, 40])
def test_pooled_risk_ratio_follows_prediction(n):
    m, sigma2, tau2 = 4, 1.0, 0.1
    n_star = sigma2 / tau2
    z, e = synth(m, n, 20000, sigma2, tau2, seed=n)
    per_ctx = ((z.mean(1) - e) ** 2).mean()
    pooled = ((z.mean(1).mean(0, keepdim=True) - e) ** 2).mean()
    predicted = 1 / m + (m - 1) / m * n / n_star
    assert abs(float(pooled / per_ctx) / predicted - 1) < 0.1


@pytest.mark.parametrize("n", [2, 8, 32, 128])
def test_pooling_wins_at_every_n_without_heterogeneity(n):
    m = 3
    z, e = synth(m, n, 5000, 1.0, 0.0, seed=n)
    per_ctx = ((z.mean(1) - e) ** 2).mean()
    pooled = ((z.mean(1).mean(0, keepdim=True) - e) ** 2).mean()
    assert pooled < per_ctx
    assert crossover(z, k=100, h=50) > 1e6   # tau^2 = 0 -> N* -> infinity: always pool


def test_bootstrap_stability_prefers_pooling_when_homogeneous():
    z, _ = synth(2, 8, 256, 1.0, 0.0, seed=3)
    w = torch.tensor([0.5, 0.5], dtype=torch.float64)
    stab = bootstrap_stability(z, 5, w, reps=64, seed=0)
    assert stab["pooled"] >= stab["per_context"]


def test_estimator_input_errors():
    with pytest.raises(CalibrationError, match="trajectories >= 2"):
        random_effects(torch.zeros(2, 1, 4))


@pytest.fixture(scope="module")
def sbc(tmp_path_factory):
    return compile_tiny(tmp_path_factory.mktemp("sbc"), "sbc-w4a4", calib_size=6)


def test_plan_has_groups_decisions_and_floor_rho_d_channels(sbc):
    plan = sbc.plan
    for fqn, lp in plan.layers.items():
        assert lp.outlier_channels == math.floor(0.02 * lp.in_features)
        assert lp.rotation == "hadamard" and lp.smoothing and lp.permuted
        assert len(lp.evidence["outliers"]["channels"]) == lp.outlier_channels
    paired = [g for g in plan.groups.values() if g.coupling == "shared_value_pathway"]
    assert len(paired) == 2
    for g in paired:
        ev = g.evidence["outliers"]
        assert {"n_star", "n_eff", "stability", "member_iou", "decision"} <= set(ev)
        assert isinstance(g.pooled, bool)
        chans = {tuple(plan.layers[f].evidence["outliers"]["channels"]) for f, _ in g.members}
        assert (len(chans) == 1) == g.pooled   # pooled groups share one literal mask


def test_rotation_only_reproduces_fp(tmp_path):
    art = compile_tiny(tmp_path, "rotate-only")
    p = fastwam()
    fp = p.load(str(tiny_checkpoint(tmp_path)), "tiny")
    obs = p.trajectory_obs(calibration_for(p, fp, 1, 5)[0])
    assert rel_err(p.policy(qwc.load(art.path), obs), p.policy(fp, obs)) < 1e-5


def test_pass_option_errors(tmp_path):
    for pipe, msg in [("assign_formats,outliers{rho=1.5}", r"rho=1.5 must be in \(0, 1\)"),
                      ("assign_formats,outliers{grouping=magic}", "unknown grouping 'magic'"),
                      ("outliers,assign_formats", "requires \\['formats'\\]"),
                      ("assign_formats,smooth{alpha=2}", "alpha=2.0 outside")]:
        with pytest.raises(PipelineError, match=msg):
            compile_tiny(tmp_path, "fp16", name="x", pipeline=pipe)
    with pytest.raises(CalibrationError, match="at least 2 calibration trajectories"):
        compile_tiny(tmp_path, "sbc-w4a4", name="y", calib_size=1)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


PLANTED_MAGNITUDE = 150.0   # hundreds-fold, as DiTs grow them; at 40x NVFP4's 16-element block scales absorb them


def _planted_outlier_model(tmp, magnitude=PLANTED_MAGNITUDE):
    """The seeded tiny Fast-WAM with a few massive activation channels planted the way DiTs grow them (the
    modulation's scale terms and the affine norm before cross-attention), so the BF16 outlier path has work to do."""
    p = fastwam()
    m = p.build("tiny", seed=0)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for expert in (m.video, m.action):
            d = expert.blocks[0].modulation.shape[-1]
            for blk in expert.blocks:
                ch = torch.randperm(d, generator=g)[:2]
                blk.modulation[0, 1, ch] += magnitude
                blk.modulation[0, 4, ch] += magnitude
                blk.norm3.weight[ch] *= magnitude
    path = tmp / "planted.pt"
    p.save(m, path)
    return p, path


def test_outlier_masks_beat_rtn_on_held_out_trajectories(tmp_path):
    """Held-out push2d trajectories (protocol seeds never used for calibration), 150x planted channels: rtn-w4a4 0.061,
    screened shared-basis outlier masks 0.045 mean relative action-chunk error, lower on each of the 8 trajectories.
    (At 40x the masks gain nothing on the current push2d inputs, 0.0299 vs 0.0303; rotation and smoothing raise the
    error: docs/activation-axis.md, benchmarks/activation_axis_ablation.py.)"""
    p, ckpt = _planted_outlier_model(tmp_path)
    fp = p.load(str(ckpt), "tiny")
    held_out = [p.trajectory_obs(calibration_for(p, fp, 1, 1000 + s)[0]) for s in range(8)]
    errs = {}
    for name, pipe in (("rtn", "assign_formats{w=nvfp4,a=nvfp4}"),
                       ("sbc", "assign_formats{w=nvfp4,a=nvfp4},outliers{grouping=screened}")):
        art = qwc.compile(checkpoint=str(ckpt), pipeline=pipe, out=tmp_path / name, calib_size=8, progress=False)
        q = qwc.load(art.path)
        errs[name] = [float(rel_err(p.policy(q, o), p.policy(fp, o))) for o in held_out]
    assert sum(errs["sbc"]) < 0.85 * sum(errs["rtn"]), errs
    assert sum(a < b for a, b in zip(errs["sbc"], errs["rtn"])) >= 7, errs
