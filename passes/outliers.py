"""outliers: K = floor(rho * d) input channels per Linear on the BF16 exception path (Atom's primitive), chosen by
shared-basis outlier calibration (paper section 3.1).

For a coordinate-admissible group g of contexts i with exposure weights pi_i, the mask is TopK of the pooled energy
e_g = sum_i pi_i e_i. Whether to pool is screened per group: under the random-effects model
z_i^(n)(c) = mu(c) + tau_c eta_i(c) + sigma_c xi_i^(n)(c), pooling beats per-context masks while N_cal < N*_g, with
N*_g = median over the rank window H_g (half-width h around K) of sigma_c^2 / max(tau_c^2, eps); a trajectory-level
bootstrap must also show pooled mask stability no worse than per-context. The chosen channels are moved to the end
of the reduction dim by a permutation fused into the weight.

Per-context masks on one physical Linear that runs in several modes (LingBot-VA's shared backbone; grouping
per_context or paired_o) give it one weight copy per mode (``LayerPlan.mode_copies``), each permuted by its own mask;
the run time picks the copy of the executing mode. The screened grouping never does this: where its screen prefers
per-context masks on a shared Linear it pools, and the evidence says so.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from qwc.errors import CalibrationError, PipelineError
from qwc.pipeline import MAX_REPEATS, CompileState, Pass, check_range

GROUPINGS = ("screened", "per_context", "paired_o", "global")


def random_effects(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One-way random-effects (ANOVA) estimates per channel from z [members, trajectories, channels]:
    sigma2 = mean within-member variance (unbiased), tau2 = max(var of member means - sigma2 / N, 0)."""
    if z.dim() != 3 or z.shape[1] < 2:
        raise CalibrationError(f"random_effects needs z of shape [members, trajectories >= 2, channels], got "
                               f"{tuple(z.shape)}")
    z = z.double()
    n = z.shape[1]
    sigma2 = z.var(dim=1, unbiased=True).mean(0)
    if z.shape[0] < 2:
        return sigma2, torch.zeros_like(sigma2)
    means = z.mean(1)
    tau2 = (means.var(dim=0, unbiased=True) - sigma2 / n).clamp_min(0)
    return sigma2, tau2


def rank_window(score: torch.Tensor, k: int, h: int) -> torch.Tensor:
    """Channel indices ranked k-h .. k+h-1 (0-based) by descending score: the TopK boundary."""
    order = torch.argsort(score, descending=True, stable=True)
    lo, hi = max(k - h, 0), min(k + h, score.numel())
    return order[lo:max(hi, lo + 1)]


def crossover(z: torch.Tensor, k: int, h: int, eps: float = 1e-12, weights: torch.Tensor | None = None) -> float:
    """N*_g: the median over the rank window H_g of sigma_c^2 / max(tau_c^2, eps)."""
    sigma2, tau2 = random_effects(z)
    pooled = _pooled_energy(z, weights)
    win = rank_window(pooled, k, h)
    ratio = sigma2[win] / tau2[win].clamp_min(eps)
    return float(ratio.median())


def _pooled_energy(z: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    w = torch.full((z.shape[0],), 1.0 / z.shape[0], dtype=torch.float64) if weights is None else weights.double()
    return (z.double().mean(1) * w[:, None]).sum(0)


def topk_mask(score: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest entries (ties broken by the lower index: deterministic)."""
    return torch.argsort(score, descending=True, stable=True)[:k]


def _permutation(mask: torch.Tensor, k: int) -> torch.Tensor:
    """[K] permutation: the kept channels in order, then the outlier channels ``mask`` (sorted) at the end."""
    is_out = torch.zeros(k, dtype=torch.bool)
    is_out[mask] = True
    return torch.cat([torch.nonzero(~is_out).flatten(), mask.sort().values])


def iou(a: torch.Tensor, b: torch.Tensor) -> float:
    sa, sb = set(a.tolist()), set(b.tolist())
    return len(sa & sb) / max(len(sa | sb), 1)


def bootstrap_stability(z: torch.Tensor, k: int, weights: torch.Tensor, reps: int, seed: int) -> dict:
    """Mean IoU of bootstrap masks (whole trajectories resampled, pairing across members kept) with the full-data
    mask, for the pooled mask and (averaged over members) for per-context masks."""
    g = torch.Generator().manual_seed(seed)
    m, n, _ = z.shape
    full_pooled = topk_mask(_pooled_energy(z, weights), k)
    full_ctx = [topk_mask(z[i].mean(0), k) for i in range(m)]
    pooled, ctx = [], []
    for _ in range(reps):
        idx = torch.randint(0, n, (n,), generator=g)
        zb = z[:, idx]
        pooled.append(iou(topk_mask(_pooled_energy(zb, weights), k), full_pooled))
        ctx.append(sum(iou(topk_mask(zb[i].mean(0), k), full_ctx[i]) for i in range(m)) / m)
    return {"pooled": sum(pooled) / reps, "per_context": sum(ctx) / reps}


def sample_size_curves(z: torch.Tensor, k: int, weights: torch.Tensor, reps: int, seed: int) -> dict:
    """Diagnostics against the full-data estimates as the reference, for N = 1 .. N_cal trajectories subsampled:
    the pooled / per-context risk ratio of the energy estimates (measured, and predicted 1/M + (M-1)/M N/N*), and
    the share of each context's full-data Top-K energy that pooled and per-context masks recover."""
    g = torch.Generator().manual_seed(seed + 1)
    m, n, _ = z.shape
    e_full = z.double().mean(1)                                          # [M, C]
    sigma2, tau2 = random_effects(z)
    top_energy = torch.stack([e_full[i][topk_mask(e_full[i], k)].sum() for i in range(m)])
    ns = sorted({max(1, round(n * f)) for f in (0.125, 0.25, 0.5, 0.75, 1.0)})
    risk, pred, rec_pool, rec_ctx = [], [], [], []
    for nn in ns:
        r_pool = r_ctx = rp = rc = 0.0
        for _ in range(reps):
            idx = torch.randint(0, n, (nn,), generator=g)
            est = z[:, idx].double().mean(1)
            pooled = (est * weights[:, None]).sum(0)
            r_pool += float(((pooled[None] - e_full) ** 2).mean())
            r_ctx += float(((est - e_full) ** 2).mean())
            pm = topk_mask(pooled, k)
            rp += float(sum(e_full[i][pm].sum() / top_energy[i] for i in range(m)) / m)
            rc += float(sum(e_full[i][topk_mask(est[i], k)].sum() / top_energy[i] for i in range(m)) / m)
        risk.append(r_pool / max(r_ctx, 1e-300))
        n_star = float((sigma2 / tau2.clamp_min(1e-12)).median())
        pred.append(1 / m + (m - 1) / m * nn / n_star)
        rec_pool.append(rp / reps)
        rec_ctx.append(rc / reps)
    return {"curves": {"N": ns, "risk_ratio_measured": risk, "risk_ratio_predicted": pred,
                       "recovered_topk_energy_pooled": rec_pool, "recovered_topk_energy_per_context": rec_ctx}}


@dataclass(frozen=True)
class Outliers(Pass):
    name = "outliers"
    requires = ("formats",)
    provides = ("outliers",)
    scope = "block"
    rho: float = 0.02
    grouping: str = "screened"
    h: int = 0                 # rank-window half-width; 0 means max(1, K // 2)
    bootstrap: int = 64
    eps: float = 1e-12

    def __post_init__(self):
        if not 0.0 < self.rho < 1.0:
            raise PipelineError(f"outliers: rho={self.rho} must be in (0, 1)")
        if self.grouping not in GROUPINGS:
            raise PipelineError(f"outliers: unknown grouping {self.grouping!r} (known: {', '.join(GROUPINGS)})")
        if self.h < 0 or self.bootstrap < 1:
            raise PipelineError(f"outliers: h must be >= 0 and bootstrap >= 1 (got h={self.h}, "
                                f"bootstrap={self.bootstrap})")
        check_range("outliers", "bootstrap", self.bootstrap, 1, MAX_REPEATS)
        check_range("outliers", "eps", self.eps, 0.0, 1e-3, lo_open=True,
                    why="the floor of the between-trajectory variance in N*")

    def run(self, state: CompileState) -> None:
        stats = state.calibrate()
        n_cal = len(stats.trajectories)
        if n_cal < 2:
            raise CalibrationError(f"outliers: screening needs at least 2 calibration trajectories, got {n_cal}")
        exposure = {m.name: m.calls_per_policy_step for m in state.arch.modes(state.model)}
        chosen: dict[str, torch.Tensor] = {}
        per_mode: dict[str, dict[str, torch.Tensor]] = {}     # fqn -> mode -> mask (one weight copy per mode)
        for gid, g in state.active_groups().items():
            members = [tuple(m) for m in g.members]
            k = math.floor(self.rho * g.dim)
            if k == 0:
                raise PipelineError(f"outliers: rho={self.rho} keeps no channel of group {gid!r} (dim {g.dim})")
            z = torch.stack([stats.energy[c] for c in members])               # [M, N, K]
            w = torch.tensor([float(exposure[mode]) for _, mode in members], dtype=torch.float64)
            w = w / w.sum()
            h = self.h or max(1, k // 2)
            ev = {"k": k, "members": len(members), "n_cal": n_cal, "exposure": [round(float(x), 6) for x in w]}
            fqns = list(dict.fromkeys(f for f, _ in members))
            if len(members) == 1:
                pool, ev["decision"] = True, "single context"
            elif self.grouping == "per_context":
                pool, ev["decision"] = False, "per-context masks (grouping=per_context)"
            elif self.grouping == "global" or (self.grouping == "paired_o" and g.coupling == "shared_value_pathway"):
                pool, ev["decision"] = True, f"pooled without screening (grouping={self.grouping})"
            elif self.grouping == "paired_o":
                pool, ev["decision"] = False, "per-context masks (grouping=paired_o, not a paired o group)"
            else:
                n_star = crossover(z, k, h, self.eps, w)
                stab = bootstrap_stability(z, k, w, self.bootstrap, state.seed)
                pool = n_cal < n_star and stab["pooled"] >= stab["per_context"]
                ev["screen_verdict"] = "pooled" if pool else "per-context"
                if not pool and len(fqns) == 1:
                    # the members are modes of one physical Linear: per-context masks would need one weight copy
                    # per mode, which no backend executes; the group pools and the plan says so
                    pool = True
                    ev["override"] = ("pooled: the contexts share one physical weight, per-context masks would need "
                                      "a weight copy per mode")
                ev.update({"n_star": n_star if math.isfinite(n_star) else 1e300, "h": h,
                           "n_eff": n_cal / float((w ** 2).sum()), "stability": stab,
                           "decision": ev["screen_verdict"] + f": N_cal={n_cal} "
                           f"{'<' if n_cal < n_star else '>='} N*={n_star:.3g}, bootstrap IoU pooled "
                           f"{stab['pooled']:.3f} vs per-context {stab['per_context']:.3f}"})
            ctx_masks = {c: topk_mask(z[i].mean(0), k) for i, c in enumerate(members)}
            if len(members) > 1:
                ev["member_iou"] = [[round(iou(ctx_masks[a], ctx_masks[b]), 4) for b in members] for a in members]
                ev["context_masks"] = {f"{f}|{m}": ctx_masks[(f, m)].sort().values.tolist() for f, m in members}
                ev.update(sample_size_curves(z, k, w, self.bootstrap, state.seed))
            if pool:
                mask = topk_mask(_pooled_energy(z, w), k)
                for f in fqns:
                    chosen[f] = mask
            else:
                for f in fqns:
                    own = [c for c in members if c[0] == f]
                    if len(own) > 1:
                        per_mode[f] = {m: ctx_masks[(f, m)] for _, m in own}
                        ev.setdefault("mode_copies", []).append(f)
                    chosen[f] = ctx_masks[own[0]]
            g.pooled = bool(pool) if len(members) > 1 else None
            g.evidence["outliers"] = ev
        for fqn in state.layer_names():
            lp = state.plan.layers[fqn]
            if fqn not in chosen:
                raise PipelineError(f"outliers: {fqn} belongs to no group with a mask decision")
            if lp.permuted:
                raise PipelineError(f"outliers: {fqn} is already permuted")
            lw = state.weights[fqn]
            if fqn in per_mode:
                self._mode_copies(lp, lw, per_mode[fqn], exposure)
                continue
            mask = chosen[fqn]
            perm = _permutation(mask, lp.in_features)
            lw.weight = lw.weight.index_select(1, perm).contiguous()
            lw.perm = perm
            lp.permuted, lp.outlier_channels = True, int(mask.numel())
            lp.evidence["outliers"] = {"channels": mask.sort().values.tolist()}
        state.transforms_changed()

    @staticmethod
    def _mode_copies(lp, lw, masks: dict, exposure: dict) -> None:
        """One weight copy per mode, permuted by that mode's mask; the primary copy (most calls per policy step,
        then the layer's mode order) is mirrored in ``lw.weight`` / ``lw.perm`` for the calibration statistics."""
        from qwc.pipeline import LayerWeights
        missing = [m for m in lp.modes if m not in masks]
        if missing:
            raise PipelineError(f"outliers: {lp.fqn} runs in modes {missing} that its group has no mask for")
        modes = list(lp.modes)
        primary = max(modes, key=lambda m: (exposure[m], -modes.index(m)))
        lw.copies = {}
        for m in modes:
            perm = _permutation(masks[m], lp.in_features)
            lw.copies[m] = LayerWeights(lw.weight.index_select(1, perm).contiguous(), lw.bias, smooth=lw.smooth,
                                        perm=perm)
        lw.weight, lw.perm = lw.copies[primary].weight, lw.copies[primary].perm
        lp.permuted, lp.outlier_channels, lp.mode_copies = True, int(masks[primary].numel()), modes
        lp.evidence["outliers"] = {"channels": masks[primary].sort().values.tolist(), "primary_copy": primary,
                                   "channels_by_mode": {m: masks[m].sort().values.tolist() for m in modes}}

    def verify(self, state: CompileState) -> None:
        for fqn, lp in state.plan.layers.items():
            want = math.floor(self.rho * lp.in_features)
            if lp.outlier_channels != want:
                raise PipelineError(f"outliers: {fqn} has {lp.outlier_channels} outlier channels, expected {want}")
