"""reorder: Atom's outlier channels (Zhao et al. 2023): per Linear, the input channels with the largest square-sum
over the calibration activations go to the end of the reduction dim and run at higher precision (qwc's BF16
exception path; Atom's "keeper" runs them at INT8 or FP16), the rest at the low-bit format.

``reorder{fraction=0.03125,channels=0,sort=true}``

Score: Atom's act_sort_metric "hessian", the diagonal of X^T X, i.e. the square-sum of each (transformed) input
channel over every calibration token of every mode the Linear runs in (one physical weight, one order). Count:
``channels`` > 0 keeps exactly that many (Atom's keeper=128; must be < K), else floor(fraction * K). Atom keeps 128
of 4096 channels (fraction 1/32, the default); on tiny models 128 channels would exceed K, so the count is given as a
fraction. ``sort=true`` is Atom's reorder: every channel sorted by ascending score, so the INT4 groups of 128 hold
channels of similar magnitude and the top-k are the trailing ones; ``sort=false`` keeps the main channels in their
natural order and only moves the top-k to the end (a plain magnitude outlier split, e.g. for the SVDQuant* control).

The permutation is fused into the weight (``LayerPlan.permuted``, ``outlier_channels`` = k); evidence per layer
(``evidence["outliers"]``): the channels, the method and the outliers' share of the square-sum.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from qwc.errors import PipelineError
from qwc.pipeline import CompileState, Pass


def square_sum(stats, fqn: str) -> torch.Tensor:
    """sum over calibration tokens (all modes, all trajectories) of x_j^2, [K] float64."""
    tot = None
    for c in stats.contexts(fqn):
        s = (stats.energy[c].double() * stats.tokens[c].double()[:, None]).sum(0)
        tot = s if tot is None else tot + s
    return tot


@dataclass(frozen=True)
class Reorder(Pass):
    name = "reorder"
    requires = ("formats",)
    provides = ("outliers",)
    scope = "block"
    fraction: float = 1 / 32
    channels: int = 0
    sort: bool = True

    def __post_init__(self):
        if not 0.0 < self.fraction < 1.0:
            raise PipelineError(f"reorder: fraction={self.fraction} must be in (0, 1)")
        if self.channels < 0:
            raise PipelineError(f"reorder: channels={self.channels} must be >= 0 (0: use fraction)")

    def count(self, k_in: int) -> int:
        return self.channels if self.channels else math.floor(self.fraction * k_in)

    def run(self, state: CompileState) -> None:
        stats = state.calibrate()
        for fqn in state.layer_names():
            lp = state.plan.layers[fqn]
            if lp.permuted:
                raise PipelineError(f"reorder: {fqn} is already permuted")
            if lp.low_rank:
                raise PipelineError(f"reorder: {fqn} already has a low-rank branch; reorder before low_rank")
            k = self.count(lp.in_features)
            if not 0 < k < lp.in_features:
                raise PipelineError(f"reorder: {k} outlier channels for {fqn} (in_features {lp.in_features}): need "
                                    f"0 < k < K (fraction={self.fraction}, channels={self.channels})")
            score = square_sum(stats, fqn)
            if score is None:
                raise PipelineError(f"reorder: no calibration statistics for {fqn}")
            order = torch.argsort(score, descending=False, stable=True)
            top = order[-k:]
            if self.sort:
                perm = order
            else:
                is_out = torch.zeros(lp.in_features, dtype=torch.bool)
                is_out[top] = True
                perm = torch.cat([torch.nonzero(~is_out).flatten(), top.sort().values])
            lw = state.weights[fqn]
            lw.weight = lw.weight.index_select(1, perm).contiguous()
            lw.perm = perm
            lp.permuted, lp.outlier_channels = True, k
            total = float(score.sum())
            lp.evidence["outliers"] = {"channels": top.sort().values.tolist(), "method": "atom_reorder",
                                       "metric": "square_sum", "sorted": self.sort,
                                       "energy_share": float(score[top].sum()) / total if total > 0 else 0.0}
        state.transforms_changed()

    def verify(self, state: CompileState) -> None:
        for fqn, lp in state.plan.layers.items():
            if lp.outlier_channels != self.count(lp.in_features):
                raise PipelineError(f"reorder: {fqn} has {lp.outlier_channels} outlier channels, expected "
                                    f"{self.count(lp.in_features)}")
