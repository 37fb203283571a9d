"""QuantPlan: every quantization decision and its evidence, serialised to plan.json with a versioned, strict schema.

The plan is the single source of truth: a backend reads the plan and the weights, nothing else. Loading validates
every field (unknown fields, wrong types, unknown formats, a newer schema version are PlanErrors naming the path).
"""
from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

from .errors import PlanError
from .formats import FORMATS

SCHEMA_VERSION = 1
ROTATIONS = ("hadamard", "hadamard_blockdiag")
ACTIVATION_FORMATS = ("nvfp4", "fp8_e4m3", "int4_g128", "int8", "bf16", "fp32")


@dataclass
class LayerPlan:
    fqn: str
    stream: str
    in_features: int
    out_features: int
    modes: list[str]
    w_format: str = "fp32"
    a_format: str = "fp32"            # activation format outside protected steps
    a_format_protected: Optional[str] = None  # activation format in the stream's protected steps (None: not a target)
    group: Optional[str] = None
    rotation: Optional[str] = None    # "hadamard" (R = H_n) or "hadamard_blockdiag"; fused into W, applied online
    smoothing: bool = False           # per-input-channel divisor s stored in the weights file
    outlier_channels: int = 0         # trailing input channels (after the permutation) on the BF16 path
    permuted: bool = False            # a channel permutation is stored in the weights file
    weight_method: str = "rtn"        # "rtn" or "gptq"
    evidence: dict = field(default_factory=dict)
    # optional fields, omitted from plan.json at their defaults (plans without them read and write unchanged)
    low_rank: int = 0                 # rank r of a BF16 low-rank branch (SVDQuant) on the transformed input; 0: none
    a_clip_ratio: float = 1.0         # clip ratio of the int4_g128 activation quantizer (Atom); other formats: 1.0
    # sub-layer weight precision (the element / column granularity ablation): the main part's weights selected by the
    # stored mask {fqn}.weight_hi_mask run w_hi_format, the rest w_format; activations stay at the layer's formats
    w_hi_format: Optional[str] = None
    w_hi_unit: Optional[str] = None   # "element" (mask [N, Km]) or "column" (mask [Km])
    w_hi_count: int = 0               # weight elements at w_hi_format
    # per-context outlier masks on one physical Linear that runs in several modes (LingBot-VA's shared backbone):
    # one weight copy per listed mode, each with its own outlier channels and permutation, stored under
    # {fqn}.copies.{mode}.* and selected at run time by the executing mode (qwc.runtime); bias and smoothing shared
    mode_copies: list[str] = field(default_factory=list)

    @property
    def w_hi_share(self) -> float:
        """The main part's share of weights at w_hi_format (0 without one)."""
        return self.w_hi_count / (self.out_features * (self.in_features - self.outlier_channels)) \
            if self.w_hi_format else 0.0


# LayerPlan fields left out of the JSON while they hold these defaults
OPTIONAL_DEFAULTS = {"low_rank": 0, "a_clip_ratio": 1.0, "w_hi_format": None, "w_hi_unit": None, "w_hi_count": 0,
                     "mode_copies": []}
HI_UNITS = ("element", "column")


@dataclass
class GroupPlan:
    id: str
    members: list[list[str]]          # [fqn, mode] pairs
    coupling: str
    dim: int
    exchangeable_depth: bool = False
    pooled: Optional[bool] = None     # outlier mask pooled across members (None: no mask decision made)
    evidence: dict = field(default_factory=dict)


@dataclass
class StreamSchedule:
    stream: str
    steps: int
    protected_steps: list[int] = field(default_factory=list)
    protected_format: Optional[str] = None
    method: str = "none"              # how the protected set was chosen: none, synthetic, observational, replay
    evidence: dict = field(default_factory=dict)


@dataclass
class QuantPlan:
    arch: str
    config: str
    recipe: str
    pipeline: list[str]
    layers: dict[str, LayerPlan] = field(default_factory=dict)
    bypass: list[str] = field(default_factory=list)   # non-candidate Linears, kept at full precision
    groups: dict[str, GroupPlan] = field(default_factory=dict)
    schedules: dict[str, StreamSchedule] = field(default_factory=dict)
    descriptors: dict = field(default_factory=dict)   # average bits etc.
    seed: int = 0
    schema_version: int = SCHEMA_VERSION

    # --- queries -------------------------------------------------------------------------------------------------
    def activation_format(self, fqn: str, stream: str, step: int) -> str:
        """The activation format of layer ``fqn`` while ``stream`` executes denoising step ``step``."""
        lp = self.layers[fqn]
        sched = self.schedules.get(stream)
        if lp.a_format_protected is not None and sched is not None and step in sched.protected_steps:
            return lp.a_format_protected
        return lp.a_format

    def step_dependent(self, fqn: str) -> bool:
        lp = self.layers[fqn]
        return lp.a_format_protected is not None and any(s.protected_steps for s in self.schedules.values())

    # --- validation ----------------------------------------------------------------------------------------------
    def validate(self) -> None:
        if self.schema_version != SCHEMA_VERSION:
            raise PlanError(f"plan schema_version {self.schema_version}, this qwc reads {SCHEMA_VERSION}")
        for fqn, lp in self.layers.items():
            where = f"layers[{fqn!r}]"
            if lp.fqn != fqn:
                raise PlanError(f"{where}.fqn is {lp.fqn!r}")
            _check_format(lp.w_format, f"{where}.w_format", tuple(FORMATS))
            _check_format(lp.a_format, f"{where}.a_format", ACTIVATION_FORMATS)
            if lp.a_format_protected is not None:
                _check_format(lp.a_format_protected, f"{where}.a_format_protected", ACTIVATION_FORMATS)
            if lp.rotation not in (None,) + ROTATIONS:
                raise PlanError(f"{where}.rotation: unknown rotation {lp.rotation!r} (known: {', '.join(ROTATIONS)})")
            if lp.weight_method not in ("rtn", "gptq"):
                raise PlanError(f"{where}.weight_method: unknown {lp.weight_method!r} (known: rtn, gptq)")
            if lp.in_features <= 0 or lp.out_features <= 0:
                raise PlanError(f"{where}: non-positive features {lp.in_features}x{lp.out_features}")
            if not 0 <= lp.outlier_channels < lp.in_features:
                raise PlanError(f"{where}.outlier_channels {lp.outlier_channels} outside [0, {lp.in_features})")
            if not 0 <= lp.low_rank <= min(lp.in_features, lp.out_features):
                raise PlanError(f"{where}.low_rank {lp.low_rank} outside [0, {min(lp.in_features, lp.out_features)}]")
            if not (math.isfinite(lp.a_clip_ratio) and 0.0 < lp.a_clip_ratio <= 1.0):
                raise PlanError(f"{where}.a_clip_ratio {lp.a_clip_ratio!r} outside (0, 1]")
            if lp.a_clip_ratio != 1.0 and "int4_g128" not in (lp.a_format, lp.a_format_protected):
                raise PlanError(f"{where}.a_clip_ratio {lp.a_clip_ratio} needs an int4_g128 activation format "
                                f"(a_format {lp.a_format!r})")
            if lp.w_hi_format is not None or lp.w_hi_unit is not None or lp.w_hi_count:
                _check_format(lp.w_hi_format, f"{where}.w_hi_format", tuple(FORMATS))
                if lp.w_hi_unit not in HI_UNITS:
                    raise PlanError(f"{where}.w_hi_unit {lp.w_hi_unit!r} (known: {', '.join(HI_UNITS)})")
                if lp.w_hi_format == lp.w_format:
                    raise PlanError(f"{where}.w_hi_format equals w_format {lp.w_format!r}")
                main = lp.out_features * (lp.in_features - lp.outlier_channels)
                if not 0 < lp.w_hi_count < main:
                    raise PlanError(f"{where}.w_hi_count {lp.w_hi_count} outside (0, {main}) (the main part's weights)")
            if lp.mode_copies:
                bad = [m for m in lp.mode_copies if m not in lp.modes]
                if bad or len(set(lp.mode_copies)) != len(lp.mode_copies) or len(lp.mode_copies) < 2:
                    raise PlanError(f"{where}.mode_copies {lp.mode_copies} must be two or more distinct modes of the "
                                    f"layer ({', '.join(lp.modes)})")
                if not (lp.permuted and lp.outlier_channels):
                    raise PlanError(f"{where}.mode_copies: per-mode weight copies carry per-mode outlier channels; "
                                    f"the layer has none")
                if lp.low_rank or lp.w_hi_format is not None:
                    raise PlanError(f"{where}.mode_copies cannot combine with a low-rank branch or sub-layer weight "
                                    f"precision (one weight coordinate system each)")
            if lp.group is not None and lp.group not in self.groups:
                raise PlanError(f"{where}.group {lp.group!r} is not a group of the plan")
        dup = set(self.bypass) & set(self.layers)
        if dup:
            raise PlanError(f"Linears both quantized and bypassed: {sorted(dup)[:5]}")
        for gid, g in self.groups.items():
            if g.id != gid:
                raise PlanError(f"groups[{gid!r}].id is {g.id!r}")
            for m in g.members:
                if len(m) != 2 or m[0] not in self.layers:
                    raise PlanError(f"groups[{gid!r}]: member {m!r} is not a [fqn, mode] pair of a planned layer")
        for name, s in self.schedules.items():
            where = f"schedules[{name!r}]"
            if s.stream != name:
                raise PlanError(f"{where}.stream is {s.stream!r}")
            if s.steps <= 0:
                raise PlanError(f"{where}.steps must be positive, got {s.steps}")
            bad = [t for t in s.protected_steps if not 0 <= t < s.steps]
            if bad or len(set(s.protected_steps)) != len(s.protected_steps):
                raise PlanError(f"{where}.protected_steps {s.protected_steps} must be distinct steps in [0, {s.steps})")
            if s.protected_format is not None:
                _check_format(s.protected_format, f"{where}.protected_format", ACTIVATION_FORMATS)
        _check_json(self.descriptors, "descriptors")

    # --- (de)serialisation ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for lp in d["layers"].values():
            for k, default in OPTIONAL_DEFAULTS.items():
                if k in lp and lp[k] == default and type(lp[k]) is type(default):
                    del lp[k]
        return d

    def to_json(self) -> str:
        self.validate()
        return json.dumps(self.to_dict(), indent=1, sort_keys=True, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Any) -> "QuantPlan":
        if not isinstance(d, dict):
            raise PlanError(f"plan: expected a JSON object, got {type(d).__name__}")
        ver = d.get("schema_version")
        if not isinstance(ver, int) or isinstance(ver, bool):
            raise PlanError(f"plan.schema_version: expected an integer, got {ver!r}")
        if ver > SCHEMA_VERSION:
            raise PlanError(f"plan schema_version {ver} is newer than this qwc ({SCHEMA_VERSION}); upgrade qwc")
        try:
            plan = _build(cls, d, "plan")
            plan.validate()
        except RecursionError:
            raise PlanError("plan: nested too deeply") from None
        return plan

    @classmethod
    def from_json(cls, text: str | bytes) -> "QuantPlan":
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
            raise PlanError(f"plan.json is not valid JSON: {type(exc).__name__}: {exc}") from None
        return cls.from_dict(d)


def _check_format(name: Any, where: str, allowed: tuple) -> None:
    if name not in allowed:
        raise PlanError(f"{where}: unknown format {name!r} (known: {', '.join(allowed)})")


def _check_json(v: Any, where: str) -> None:
    if isinstance(v, float) and not math.isfinite(v):
        raise PlanError(f"{where}: non-finite number")
    if isinstance(v, dict):
        for k, x in v.items():
            if not isinstance(k, str):
                raise PlanError(f"{where}: non-string key {k!r}")
            _check_json(x, f"{where}.{k}")
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _check_json(x, f"{where}[{i}]")
    elif not isinstance(v, (str, int, float, bool, type(None))):
        raise PlanError(f"{where}: {type(v).__name__} is not JSON")


_NESTED = {"layers": LayerPlan, "groups": GroupPlan, "schedules": StreamSchedule}


def _build(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise PlanError(f"{where}: expected an object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise PlanError(f"{where}: unknown field(s) {unknown}")
    required = [n for n, f in fields.items()
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in d]
    if missing:
        raise PlanError(f"{where}: missing field(s) {missing}")
    kwargs = {}
    for name, value in d.items():
        path = f"{where}.{name}"
        if cls is QuantPlan and name in _NESTED:
            if not isinstance(value, dict):
                raise PlanError(f"{path}: expected an object, got {type(value).__name__}")
            kwargs[name] = {k: _build(_NESTED[name], v, f"{path}[{k!r}]") for k, v in value.items()}
        else:
            _check_type(value, hints[name], path)
            kwargs[name] = value
    return cls(**kwargs)


def _check_type(value: Any, tp: Any, path: str) -> None:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union:
        if value is None and type(None) in args:
            return
        tp = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(tp), typing.get_args(tp)
    ok = True
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif tp is str:
        ok = isinstance(value, str)
    elif origin is list or tp is list:
        ok = isinstance(value, list)
        if ok and args:
            for i, x in enumerate(value):
                _check_type(x, args[0], f"{path}[{i}]")
    elif origin is dict or tp is dict:
        ok = isinstance(value, dict)
        if ok:
            _check_json(value, path)
    if not ok:
        raise PlanError(f"{path}: expected {getattr(tp, '__name__', tp)}, got {type(value).__name__} ({value!r:.60})")
