"""assign_formats: set every targeted candidate Linear's weight and activation format (round to nearest at lowering)."""
from __future__ import annotations

from dataclasses import dataclass

from qwc.errors import PipelineError
from qwc.formats import get_format
from qwc.pipeline import CompileState, Pass
from qwc.plan import ACTIVATION_FORMATS

# formats whose block must divide in_features; int4_g128 zero-pads the main part's last group of 128 instead
# (a partial group: the padding leaves the group's absmax unchanged), so any K works -- K < 128 is one group per row
BLOCKED = {"nvfp4": 16}


@dataclass(frozen=True)
class AssignFormats(Pass):
    name = "assign_formats"
    keeps_weights = True
    provides = ("formats",)
    w: str = "nvfp4"
    a: str = "nvfp4"
    streams: str = "all"     # "all" or a '+'-joined list of streams, e.g. "action" or "video+action"

    def __post_init__(self):
        get_format(self.w)
        if self.a not in ACTIVATION_FORMATS:
            raise PipelineError(f"assign_formats: unknown activation format {self.a!r} "
                                f"(known: {', '.join(ACTIVATION_FORMATS)})")

    def run(self, state: CompileState) -> None:
        wanted = None if self.streams == "all" else set(self.streams.split("+"))
        known = {spec.stream for spec in state.linears.values()}
        if wanted is not None and not wanted <= known:
            raise PipelineError(f"assign_formats: unknown stream(s) {sorted(wanted - known)} "
                                f"(this model has {', '.join(sorted(known))})")
        hit = 0
        for fqn, spec in state.linears.items():
            if wanted is not None and spec.stream not in wanted:
                continue
            for fmt in {self.w, self.a}:
                block = BLOCKED.get(fmt)
                if block and spec.in_features % block:
                    raise PipelineError(f"assign_formats: {fqn} has in_features {spec.in_features}, not divisible by "
                                        f"the {fmt} block size {block}")
            lp = state.plan.layers[fqn]
            lp.w_format, lp.a_format = self.w, self.a
            hit += 1
        if hit == 0:
            raise PipelineError(f"assign_formats: streams={self.streams!r} selects no candidate Linear")

    def verify(self, state: CompileState) -> None:
        for fqn in state.linears:
            if fqn not in state.plan.layers:
                raise PipelineError(f"candidate Linear {fqn} has no plan entry")
