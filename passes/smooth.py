"""smooth: SmoothQuant's per-input-channel diagonal S on the (rotated) activations, fused into the weights.

s_j = max|X_j|^alpha / max|W_j|^(1 - alpha); the quantizer sees x / s and the weight W diag(s). Coordinates keep
their identity, so smoothing never breaks a group's shared basis. Contexts that share one physical Linear (several
execution modes) share one S by default, computed on the channel max over their modes; per-context scales would need
one weight copy per context, and the plan records what that would cost.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from qwc.errors import PipelineError
from qwc.pipeline import CompileState, Pass

S_MIN, S_MAX = 1e-4, 1e4


@dataclass(frozen=True)
class Smooth(Pass):
    name = "smooth"
    requires = ("formats",)
    provides = ("smoothing",)
    scope = "block"
    alpha: float = 0.5
    per_context: bool = False

    def __post_init__(self):
        if not 0.0 <= self.alpha <= 1.0:
            raise PipelineError(f"smooth: alpha={self.alpha} outside [0, 1]")

    def run(self, state: CompileState) -> None:
        stats = state.calibrate()
        for fqn in state.layer_names():
            lp = state.plan.layers[fqn]
            if lp.smoothing:
                raise PipelineError(f"smooth: {fqn} is already smoothed")
            contexts = stats.contexts(fqn)
            copies = len(contexts)
            wbytes = lp.in_features * lp.out_features * 2  # BF16 bytes of one extra copy, as a yardstick
            if self.per_context and copies > 1:
                raise PipelineError(f"smooth{{per_context=true}}: {fqn} runs in {copies} contexts "
                                    f"({', '.join(m for _, m in contexts)}); per-context scales need one weight copy "
                                    f"per context ({(copies - 1) * wbytes} extra BF16 bytes), which no qwc backend "
                                    f"executes yet")
            lw = state.weights[fqn]
            xmax = stats.absmax_over_modes(fqn).double()
            wmax = lw.weight.abs().amax(0).double()       # |.| and max are exact in the storage dtype
            s = xmax.pow(self.alpha) / wmax.clamp_min(1e-12).pow(1 - self.alpha)
            s = torch.where((xmax > 0) & (wmax > 0), s, torch.ones_like(s)).clamp(S_MIN, S_MAX)
            lw.weight = (lw.weight.double() * s).to(lw.weight.dtype)     # back in storage dtype
            lw.smooth = s.float()
            lp.smoothing = True
            lp.evidence["smoothing"] = {"alpha": self.alpha, "shared_over_contexts": copies,
                                        "extra_bytes_if_per_context": (copies - 1) * wbytes,
                                        "s_min": float(s.min()), "s_max": float(s.max())}
        state.transforms_changed()
