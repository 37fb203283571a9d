"""low_rank: SVDQuant's 16-bit low-rank branch (Li et al. 2024): W = L1 L2 + R, the branch kept in BF16, the
residual R quantized in the layer's weight format.

``low_rank{rank=32,ref_dim=0}``

For every candidate Linear with a quantized weight format, on its TRANSFORMED weight (``LayerWeights.weight`` = W R
diag(s) P: run it after rotate / smooth / outliers / reorder, so the branch sees SVDQuant's smoothed input X diag(s)^-1
and absorbs the outliers smoothing migrated into the weight): the truncated SVD W = U S V^T gives L1 = U_r S_r
[N, r] and L2 = V_r^T [r, K], both rounded to BF16 as stored, and the weight becomes the residual W - L1 L2 (computed
against the rounded factors, so the branch plus an exact residual reproduces W). Online, the emulator adds
bf16(bf16(x) L2^T) L1^T to the quantized product (backends/emulator/linear.py).

Rank: ``rank`` itself (SVDQuant's default 32), or with ``ref_dim > 0`` scaled to the layer, r = max(1,
round(rank * min(N, K) / ref_dim)): rank 32 at FLUX's 3072 keeps the branch's share of the layer's parameters, which
on qwc's tiny models (dims 64-256) gives r = 1 where rank 32 would hold a quarter to a half of the weight in BF16.
A rank above min(N, K) is a PipelineError. Layers kept at fp32 / bf16 get no branch.

Evidence per layer (``evidence["low_rank"]``): r, the singular-value energy share of the branch, the residual's
Frobenius norm relative to W and the branch's BF16 bytes. Layers with a branch get ``LayerPlan.low_rank = r``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from qwc.errors import PipelineError
from qwc.pipeline import CompileState, Pass

NOT_QUANTIZED = ("fp32", "bf16")


def low_rank_split(w: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """(L1 [N, r] bf16, L2 [r, K] bf16, residual [N, K] fp32 = W - L1 L2, energy share of the top r singular values)."""
    wd = w.double()
    u, s, vh = torch.linalg.svd(wd, full_matrices=False)
    up = (u[:, :r] * s[:r]).to(torch.bfloat16)
    down = vh[:r].to(torch.bfloat16)
    resid = (wd - up.double() @ down.double()).float()
    total = float((s ** 2).sum())
    return up, down, resid, (float((s[:r] ** 2).sum()) / total if total > 0 else 1.0)


@dataclass(frozen=True)
class LowRank(Pass):
    name = "low_rank"
    requires = ("formats",)
    provides = ("low_rank",)
    rank: int = 32
    ref_dim: int = 0

    def __post_init__(self):
        if self.rank < 1:
            raise PipelineError(f"low_rank: rank={self.rank} must be >= 1")
        if self.ref_dim < 0:
            raise PipelineError(f"low_rank: ref_dim={self.ref_dim} must be >= 0 (0: rank as given)")

    def layer_rank(self, n: int, k: int) -> int:
        if self.ref_dim:
            return max(1, round(self.rank * min(n, k) / self.ref_dim))
        return self.rank

    def run(self, state: CompileState) -> None:
        done = 0
        for fqn, lp in state.plan.layers.items():
            if lp.w_format in NOT_QUANTIZED:
                continue
            lw = state.weights[fqn]
            if lp.low_rank:
                raise PipelineError(f"low_rank: {fqn} already has a rank-{lp.low_rank} branch")
            if lw.copies:
                raise PipelineError(f"low_rank: {fqn} has per-mode weight copies ({', '.join(lp.mode_copies)}); one "
                                    f"low-rank branch cannot serve their different permutations")
            if lw.lowered is not None:
                raise PipelineError(f"low_rank: {fqn} was already quantized by {lp.weight_method}; run low_rank "
                                    f"before gptq")
            r = self.layer_rank(lp.out_features, lp.in_features)
            if r > min(lp.out_features, lp.in_features):
                raise PipelineError(f"low_rank: rank {r} exceeds min(N, K) = {min(lp.out_features, lp.in_features)} "
                                    f"of {fqn} ({lp.in_features}->{lp.out_features}); use ref_dim to scale the rank")
            up, down, resid, energy = low_rank_split(lw.weight, r)
            wn = float(lw.weight.double().norm())
            lw.lora_up, lw.lora_down, lw.weight = up, down, resid
            lp.low_rank = r
            lp.evidence["low_rank"] = {"rank": r, "rank_requested": self.rank, "ref_dim": self.ref_dim,
                                       "energy_share": energy,
                                       "residual_rel_norm": float(resid.double().norm()) / wn if wn > 0 else 0.0,
                                       "branch_bytes": 2 * r * (lp.in_features + lp.out_features)}
            done += 1
        if done == 0:
            raise PipelineError("low_rank: no Linear has a quantized weight format to split")
        # the factors live in the current input coordinates: a later transform pass would invalidate them
        state.cache["low_rank_transform_version"] = state.cache.get("transform_version", 0)

    def verify(self, state: CompileState) -> None:
        for fqn, lp in state.plan.layers.items():
            lw = state.weights[fqn]
            if lp.low_rank and (lw.lora_up is None or tuple(lw.lora_up.shape) != (lp.out_features, lp.low_rank)):
                raise PipelineError(f"low_rank: {fqn} has no [{lp.out_features}, {lp.low_rank}] factor")
