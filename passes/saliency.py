"""saliency: co-training-objective Fisher factors of every candidate Linear (paper section 3.2).

``saliency{source=joint|fusion|<loss term>|activation}`` collects, over the calibration trajectories and at the
plugin's training-time loss weights, the diagonal output factor G_L and the input factor Sigma_L (qwc.gradients):

    joint       diag E[(lambda_v g_v + lambda_a g_a)^2]          (default; the empirical Fisher of l_co)
    fusion      lambda_v^2 diag E[g_v^2] + lambda_a^2 diag E[g_a^2]   (post-hoc fusion, no cross-objective term)
    <term>      one loss term alone, named as the plugin names it in loss_weights (e.g. video: lambda_v^2 diag
                E[g_v^2], action: lambda_a^2 diag E[g_a^2])
    activation  G = I (gradient-free, activation-only score; a forward pass only)

The factors stay in ``state.cache["saliency"]`` (a Saliency object) for ``allocate_bits`` and ``gptq{order=column}``;
the plan gets per-layer scalar evidence (``evidence["saliency"]``): the source, tr G, tr Sigma, the unit-error
sensitivity 1/2 tr(G) tr(Sigma), and for gradient sources the retained cross term 2 lambda_v lambda_a sum_i
E[g_v,i g_a,i] = tr(G_joint - G_fusion).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from qwc.errors import PipelineError
from qwc.gradients import SOURCES, GradStats, gradient_stats, loss_terms
from qwc.pipeline import CompileState, Pass


@dataclass
class Saliency:
    """The saliency factors a later pass reads: diag G_L [N] and diag Sigma_L [K] (float64, quantizer coordinates),
    for the full calibration set or a trajectory resample ``idx``."""
    source: str
    stats: GradStats

    def factors(self, fqn: str, idx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.stats.fisher_diag(fqn, self.source, idx), self.stats.sigma_diag(fqn, idx)

    def traj_factors(self, fqn: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-trajectory pieces: G sums [N_traj, N], x^2 sums [N_traj, K], token counts [N_traj]; for a resample
        with trajectory multiplicities c: G = c @ G_t / sum(c), Sigma = c @ S_t / (c @ tokens)."""
        return (self.stats.fisher_traj(fqn, self.source), self.stats.sumsq[fqn].double(),
                self.stats.tokens[fqn].double())

    @property
    def n_trajectories(self) -> int:
        return self.stats.n


def get(state: CompileState) -> Saliency:
    sal = state.cache.get("saliency")
    if sal is None:
        raise PipelineError("no saliency factors in the compile state: run the saliency pass first")
    if sal[0] != state.cache.get("transform_version", 0):
        raise PipelineError("the input transforms changed after the saliency pass: run saliency after rotation, "
                            "smoothing and outlier passes")
    return sal[1]


@dataclass(frozen=True)
class SaliencyPass(Pass):
    name = "saliency"
    keeps_weights = True
    requires = ("formats",)
    provides = ("saliency",)
    source: str = "joint"

    def __post_init__(self):
        if not isinstance(self.source, str) or not self.source:
            raise PipelineError(f"saliency: source must be {', '.join(SOURCES)} or a loss term of the arch, got "
                                f"{self.source!r}")

    def check_arch(self, arch) -> None:
        """A source is joint, fusion, activation or one of the arch's loss terms (its streams' names); compile calls
        this before any pass runs."""
        terms = loss_terms(arch)
        if self.source not in SOURCES and self.source not in terms:
            raise PipelineError(f"saliency: unknown source {self.source!r} (known: {', '.join(SOURCES)}, and the "
                                f"loss terms of arch {arch.name!r}: {', '.join(terms) or 'none'})")

    def run(self, state: CompileState) -> None:
        self.check_arch(state.arch)
        stats = gradient_stats(state, gradients=self.source != "activation")
        sal = Saliency(self.source, stats)
        lv, la = stats.lambda_v, stats.lambda_a
        tv, ta = stats.terms
        for fqn in state.linears:
            g, s = sal.factors(fqn)
            if not (torch.isfinite(g).all() and torch.isfinite(s).all()):
                raise PipelineError(f"saliency: non-finite factors for {fqn}")
            ev = {"source": self.source, "trajectories": stats.n, f"lambda_{tv}": lv, f"lambda_{ta}": la,
                  "fisher_trace": float(g.sum()), "sigma_trace": float(s.sum()),
                  "sensitivity": 0.5 * float(g.sum()) * float(s.sum())}
            if stats.with_gradients:   # keyed by the loss terms' own names (the plugin's streams)
                ev["cross_term"] = 2 * lv * la * float(stats.stat("gva", fqn).sum())
                ev[f"fisher_trace_{tv}"] = float(stats.stat("gv2", fqn).sum())
                ev[f"fisher_trace_{ta}"] = float(stats.stat("ga2", fqn).sum())
            state.plan.layers[fqn].evidence["saliency"] = ev
        state.cache["saliency"] = (state.cache.get("transform_version", 0), sal)

    def verify(self, state: CompileState) -> None:
        missing = [f for f in state.linears if "saliency" not in state.plan.layers[f].evidence]
        if missing:
            raise PipelineError(f"saliency: no evidence for {missing[:3]}")
