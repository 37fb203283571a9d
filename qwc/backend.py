"""The backend contract: capabilities, a strict plan check, and loading an artifact into a runnable model."""
from __future__ import annotations

from dataclasses import dataclass

from .errors import CapabilityError
from .plan import QuantPlan


@dataclass(frozen=True)
class Capabilities:
    w_formats: tuple[str, ...]
    a_formats: tuple[str, ...]
    devices: tuple[str, ...]
    rotation: bool = True
    smoothing: bool = True
    outliers: bool = True
    step_schedules: bool = True
    low_rank: bool = False            # a BF16 low-rank branch beside the quantized GEMM (LayerPlan.low_rank)
    activation_clipping: bool = False  # int4_g128 activation clip ratios below 1 (LayerPlan.a_clip_ratio)
    mode_copies: bool = False         # per-mode weight copies of one Linear, picked by the executing mode
    notes: str = ""


class Backend:
    name: str = ""
    capabilities: Capabilities

    def check(self, plan: QuantPlan) -> None:
        """Raise CapabilityError naming the first layer (and feature) this backend cannot run."""
        cap = self.capabilities
        for fqn, lp in plan.layers.items():
            if lp.w_format not in cap.w_formats:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: weight format {lp.w_format!r} "
                                      f"(supported: {', '.join(cap.w_formats)})")
            for a in filter(None, (lp.a_format, lp.a_format_protected)):
                if a not in cap.a_formats:
                    raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: activation format {a!r} "
                                          f"(supported: {', '.join(cap.a_formats)})")
            if lp.rotation and not cap.rotation:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: online rotation unsupported")
            if lp.smoothing and not cap.smoothing:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: smoothing unsupported")
            if lp.outlier_channels and not cap.outliers:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: BF16 outlier channels unsupported")
            if lp.low_rank and not cap.low_rank:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: low-rank branch (rank "
                                      f"{lp.low_rank}) unsupported")
            if lp.a_clip_ratio != 1.0 and not cap.activation_clipping:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: activation clip ratio "
                                      f"{lp.a_clip_ratio} unsupported")
            if lp.mode_copies and not cap.mode_copies:
                raise CapabilityError(f"backend {self.name!r} cannot run {fqn}: per-mode weight copies "
                                      f"({', '.join(lp.mode_copies)}; per-context outlier masks on a shared Linear) "
                                      f"unsupported")
        if not cap.step_schedules and any(s.protected_steps for s in plan.schedules.values()):
            raise CapabilityError(f"backend {self.name!r} cannot run step-indexed schedules")

    def load(self, artifact, **kwargs):
        raise NotImplementedError
