"""clip: Atom's activation clipping: the int4_g128 activation quantizer takes its per-group scale from
``a`` * absmax instead of absmax (Atom: a_clip_ratio 0.9), trading clipped extremes for a finer grid.

``clip{a=0.9}`` sets ``LayerPlan.a_clip_ratio`` on every Linear whose activations run int4_g128 (8-bit and
floating-point activation formats are never clipped, also in a layer's protected steps). Weight clipping (Atom's
w_clip_ratio 0.85) belongs to the weight quantizer: ``gptq{clip=0.85}``. Run it after allocate_bits (an upgraded
layer no longer has int4 activations).
"""
from __future__ import annotations

from dataclasses import dataclass

from qwc.errors import PipelineError
from qwc.pipeline import CompileState, Pass


@dataclass(frozen=True)
class Clip(Pass):
    name = "clip"
    keeps_weights = True
    requires = ("formats",)
    provides = ("clipping",)
    a: float = 0.9

    def __post_init__(self):
        if not 0.0 < self.a <= 1.0:
            raise PipelineError(f"clip: a={self.a} must be in (0, 1]")

    def run(self, state: CompileState) -> None:
        hit = 0
        for fqn, lp in state.plan.layers.items():
            if lp.a_format == "int4_g128":
                lp.a_clip_ratio = float(self.a)
                lp.evidence["clip"] = {"a": float(self.a)}
                hit += 1
        if hit == 0:
            raise PipelineError("clip: no Linear has int4_g128 activations to clip (assign_formats{a=int4_g128})")
