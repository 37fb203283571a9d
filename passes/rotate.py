"""rotate: one orthonormal Hadamard rotation R per admissible group, fused into the weights offline (W <- W R) and
applied to the activations online (x <- x R) by the backend, so x W^T is unchanged up to float rounding."""
from __future__ import annotations

from dataclasses import dataclass

from qwc import hadamard
from qwc.errors import PipelineError
from qwc.pipeline import CompileState, Pass


@dataclass(frozen=True)
class Rotate(Pass):
    name = "rotate"
    requires = ("formats",)
    provides = ("rotation",)
    scope = "block"
    block_diagonal: bool = False   # allow block-diagonal Hadamard for sizes with no construction

    def run(self, state: CompileState) -> None:
        for gid, g in state.active_groups().items():
            if not self.block_diagonal and not hadamard.is_supported(g.dim):
                raise PipelineError(f"rotate: group {gid!r} has input dim {g.dim}, which has no Hadamard "
                                    f"construction ({hadamard.supported_sizes_note()}); pass "
                                    f"rotate{{block_diagonal=true}} to use a block-diagonal one")
        kind = "hadamard_blockdiag" if self.block_diagonal else "hadamard"
        for fqn in state.layer_names():
            lp = state.plan.layers[fqn]
            if lp.rotation is not None:
                raise PipelineError(f"rotate: {fqn} is already rotated ({lp.rotation})")
            if lp.smoothing or lp.permuted:
                raise PipelineError(f"rotate: {fqn} was smoothed or permuted before rotation; rotate first")
            lw = state.weights[fqn]
            lw.weight = hadamard.apply_hadamard(lw.weight.double(), lp.in_features,   # back in storage dtype
                                                block_diagonal=self.block_diagonal).to(lw.weight.dtype)
            lp.rotation = kind if not hadamard.is_supported(lp.in_features) else "hadamard"
            lp.evidence["rotation"] = {"kind": lp.rotation, "size": lp.in_features,
                                       "block": lp.in_features if hadamard.is_supported(lp.in_features)
                                       else hadamard.largest_supported_divisor(lp.in_features)}
        state.transforms_changed()

    def verify(self, state: CompileState) -> None:
        missing = [f for f, lp in state.plan.layers.items() if lp.rotation is None]
        if missing:
            raise PipelineError(f"rotate left Linears unrotated: {missing[:3]}")
