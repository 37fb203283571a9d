"""A pass and a recipe that ship with the plugin, registered through the same hooks as the arch (qwc_passes,
qwc_recipes). Pass and recipe names are global across every installed package, so they carry the package's prefix."""
from __future__ import annotations

from dataclasses import dataclass

from qwc.errors import PipelineError
from qwc.formats import get_format
from qwc.pipeline import CompileState, Pass, Recipe
from qwc.plan import ACTIVATION_FORMATS

BLOCKED = {"nvfp4": 16, "int4_g128": 128}   # formats whose blocks run along the reduction dimension


@dataclass(frozen=True)
class RoleFormats(Pass):
    """toywam_role_formats{role=R,stream=S,w=W,a=A}: set the weight / activation format of every candidate Linear
    whose LinearSpec has role R (and stream S, unless S is "all"). Runs after a pass that assigned formats to every
    Linear; selecting nothing is an error, never a silent no-op."""
    name = "toywam_role_formats"
    requires = ("formats",)
    provides = ("formats",)
    role: str = ""
    stream: str = "all"
    w: str = "fp8_e4m3"
    a: str = "fp8_e4m3"

    def __post_init__(self):
        if not self.role:
            raise PipelineError("toywam_role_formats: option role is required (e.g. role=ffn.2)")
        get_format(self.w)
        if self.a not in ACTIVATION_FORMATS:
            raise PipelineError(f"toywam_role_formats: unknown activation format {self.a!r} "
                                f"(known: {', '.join(ACTIVATION_FORMATS)})")

    def _selected(self, state: CompileState) -> list[str]:
        return [f for f, s in state.linears.items()
                if s.role == self.role and (self.stream == "all" or s.stream == self.stream)]

    def run(self, state: CompileState) -> None:
        hit = self._selected(state)
        if not hit:
            roles = sorted({(s.stream, s.role) for s in state.linears.values()})
            raise PipelineError(f"toywam_role_formats: role={self.role!r} stream={self.stream!r} selects no candidate "
                                f"Linear (this model has (stream, role): {roles})")
        for fqn in hit:
            spec = state.linears[fqn]
            for fmt in {self.w, self.a}:
                block = BLOCKED.get(fmt)
                if block and spec.in_features % block:
                    raise PipelineError(f"toywam_role_formats: {fqn} has in_features {spec.in_features}, not "
                                        f"divisible by the {fmt} block size {block}")
            lp = state.plan.layers[fqn]
            lp.w_format, lp.a_format = self.w, self.a
            lp.evidence["toywam_role_formats"] = {"role": self.role, "stream": self.stream}

    def verify(self, state: CompileState) -> None:
        for fqn in self._selected(state):
            lp = state.plan.layers[fqn]
            if (lp.w_format, lp.a_format) != (self.w, self.a):
                raise PipelineError(f"toywam_role_formats: {fqn} has formats {lp.w_format}/{lp.a_format} after the "
                                    f"pass, expected {self.w}/{self.a}")


RECIPES = [
    Recipe("toywam-quantwams",
           "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth{alpha=0.5},outliers{rho=0.02,grouping=screened},"
           "saliency{source=joint},allocate_bits{budget=0.2,granularity=layer},gptq,schedule{method=synthetic}",
           "The QuantWAMs pipeline for an arch without a closed-loop environment: the step schedule is chosen on the "
           "synthetic profile (the FP sampler's own states) instead of replayed rollouts."),
    Recipe("toywam-mixed", "assign_formats{w=nvfp4,a=nvfp4},toywam_role_formats{role=ffn.2,stream=action}",
           "NVFP4 W4A4 by round to nearest, except the action expert's FFN down-projections at FP8 W8A8 "
           "(needs an arch with stream-'action' Linears of role 'ffn.2', e.g. toywam or fastwam)."),
]
