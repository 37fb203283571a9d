"""Passes, recipes and the pass manager.

A pass is a frozen dataclass: its fields are its options, ``requires`` / ``provides`` name the facts it needs and
establishes, and ``run(state)`` mutates the compile state (plan + transformed weights). Pipelines are written as
``name{opt=val,opt2=val}`` strings separated by commas (xDSL style). Requirements are checked before anything runs;
the plan is verified after every pass.

Block-sequential compilation: a pass with ``scope = "block"`` (rotate, smooth, outliers, reorder, gptq: the passes
that transform weights or need per-layer statistics) works on the compile unit ``state.active`` only
(``state.layer_names()``, ``state.active_groups()``; ``state.calibrate()`` then collects that unit's statistics).
The pass manager runs each maximal run of consecutive block passes as one sweep: for every unit in block order, every
pass of the run on that unit, then the unit's statistics are dropped before the next unit. Passes that are global by
nature (assign_formats, saliency, allocate_bits, schedule, ...) run on the whole model between sweeps: they need
per-layer scalars or the finished plan. ``state.block_inputs`` says what the next unit is calibrated on: "fp" (the
FP model's activations; the default, and the same statistics as a whole-model calibration) or "quantized" (the
units done so far run quantized, as the emulator would run them with the plan so far: the error of the earlier
blocks is part of a later block's calibration inputs). ``state.sequential = False`` runs a sweep as one unit
holding every Linear (a whole-model calibration: today's memory, the same results as "fp"). Within a sweep each
recorded calibration call's input to the next unit not done is cached (``state.block_cursor()``, qwc.blockcache), so
a unit's calibration runs only its own blocks; ``state.cache_blocks = False`` replays every call from its start.
"""
from __future__ import annotations

import dataclasses
import math
import re
import time
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from tqdm.auto import tqdm

from .arch import ArchPlugin, BlockDecl, GroupDecl, LinearSpec
from .blockcache import DEFAULT_BUDGET
from .calib import HessianTracker
from .emulation import DEFAULT_DECODED_CACHE_BYTES, structural_copy  # noqa: F401  (re-exported)
from .errors import CalibrationError, PipelineError, QwcError
from .layer_weights import LayerWeights  # noqa: F401  (re-exported: qwc.pipeline.LayerWeights)
from .plan import QuantPlan

INITIAL_FACTS = frozenset({"model", "calibration"})
BLOCK_INPUTS = ("fp", "quantized")


@dataclass
class CompileState:
    arch: ArchPlugin
    model: torch.nn.Module
    plan: QuantPlan
    linears: dict[str, LinearSpec]
    groups: list[GroupDecl]
    calibration: list[dict]
    seed: int = 0
    progress: bool = True
    weights: dict[str, LayerWeights] = field(default_factory=dict)
    facts: set[str] = field(default_factory=lambda: set(INITIAL_FACTS))
    cache: dict[str, Any] = field(default_factory=dict)   # shared intermediate results (e.g. calibration stats)
    pass_seconds: list[tuple[str, float]] = field(default_factory=list)  # wall time of each pass run (benchmarks)
    units: list[BlockDecl] = field(default_factory=list)  # compile units in block order (qwc.arch.compile_units)
    block_inputs: str = "fp"          # what a unit is calibrated on: "fp" or "quantized" outputs of earlier units
    sequential: bool = True           # False: a block sweep is one unit of every Linear (whole-model calibration)
    benchmark: Any = None             # the compile's benchmark plugin (rollouts, data roles), or None (qwc.benchmark)
    active: int | None = None         # the unit a block-scoped pass works on; None: every Linear
    hessians: HessianTracker = field(default_factory=HessianTracker)
    cache_blocks: bool = True         # False: every calibration replays the recorded calls from their start
    block_cache_bytes: int = DEFAULT_BUDGET    # cached block inputs kept in memory per sweep (qwc.blockcache)
    spill_dir: str | None = None      # where cached block inputs beyond that go (None: the system's temp dir)
    block_stats: list[dict] = field(default_factory=list)   # per sweep: block steps run, carries spilled, ...
    offload: Any = None               # a GPU compile's qwc.offload.BlockOffloader; None: the model is where it runs
    emulated_cache_bytes: int = DEFAULT_DECODED_CACHE_BYTES   # decoded layers an Emulation keeps per device
    # where the calibration recording is kept: True on the host (pinned CPU memory on CUDA; its calls are brought to
    # the device one at a time), False where the calls ran; None: on the host when the compile device is not the CPU
    recording_on_host: bool | None = None

    def layer_names(self) -> list[str]:
        """The candidate Linears a pass works on now (plan order): the active unit's, else all."""
        if self.active is None:
            return list(self.plan.layers)
        want = set(self.units[self.active].fqns)
        return [f for f in self.plan.layers if f in want]

    def active_groups(self) -> dict:
        """The plan's groups of the active unit (a group never spans units), else all."""
        if self.active is None:
            return self.plan.groups
        want = set(self.units[self.active].fqns)
        return {gid: g for gid, g in self.plan.groups.items() if g.members[0][0] in want}

    def recording(self):
        """The D_cal sampler's network calls, recorded once per compile (qwc.calib.record_calibration)."""
        if "calib_recording" not in self.cache:
            from .calib import record_calibration
            from .device import model_device
            unit_of = {f: i for i, u in enumerate(self.units) for f in u.fqns}
            host = self.recording_on_host
            if host is None:
                host = model_device(self.model).type != "cpu"
            self.cache["calib_recording"] = record_calibration(self.arch, self.model, self.calibration, unit_of,
                                                               self.progress, placement="cpu" if host else None)
        return self.cache["calib_recording"]

    def block_cursor(self):
        """The running sweep's cached block boundaries (qwc.blockcache.BlockCursor), made on first use; None outside
        a sweep."""
        if "sweep_done" not in self.cache or not self.cache_blocks:
            return None
        if "block_cursor" not in self.cache:
            from .blockcache import BlockCursor, BlockInputStore, recorded_storages
            rec = self.recording()
            store = BlockInputStore(self.block_cache_bytes, self.spill_dir, recorded_storages(rec.calls))
            cur = BlockCursor(self.arch, self.model, rec, self.units, self.arch.blocks(self.model), store,
                              lookahead=self.block_inputs == "fp")
            cur.done = self.cache["sweep_done"]
            self.cache["block_cursor"] = cur
        return self.cache["block_cursor"]

    def _end_sweep(self) -> None:
        cur = self.cache.pop("block_cursor", None)
        self.cache.pop("sweep_done", None)
        if cur is not None:
            cur.store.close()
            cur.onloader.close()
            self.block_stats.append({"units": len(self.units), "calls": len(cur.calls), "enters": cur.enters,
                                     "steps_run": cur.steps_run, "carries_spilled": cur.store.spilled,
                                     "spilled_bytes": cur.store.spilled_bytes,
                                     "peak_memory_bytes": cur.store.peak_bytes,
                                     "recording_copies": cur.onloader.copies,
                                     "recording_copied_bytes": cur.onloader.copied_bytes,
                                     "recording_peak_bytes": cur.onloader.peak_bytes})

    def input_transform(self, fqn: str, permute: bool = False):
        """The online transform of ``fqn``'s input the plan defines so far: x -> (x R) / s [-> [:, perm]]."""
        from . import hadamard
        lp, lw = self.plan.layers[fqn], self.weights[fqn]
        rot = lp.rotation
        smooth = lw.smooth if lp.smoothing else None
        perm = lw.perm if (permute and lp.permuted) else None
        if not (rot or smooth is not None or perm is not None):
            return None

        on = {}     # smooth / perm on the activations' device (the model may run on a GPU, the plan's tensors not)

        def at(t, dev):
            if t.device == dev:
                return t
            if (id(t), dev) not in on:
                on[(id(t), dev)] = t.to(dev)
            return on[(id(t), dev)]

        def f(x):
            if rot:
                x = hadamard.rotate(x, lp.in_features, block_diagonal=rot == "hadamard_blockdiag")
            if smooth is not None:
                x = x / at(smooth, x.device)
            if perm is not None:
                x = x.index_select(-1, at(perm, x.device))
            return x
        return f

    def calibrate(self, hessian_for=None, hessian_dtype=None):
        """Calibration statistics on the current transforms (cached until a pass changes the transforms or the
        unit is done): of the active unit's Linears from the recorded calls, else of every Linear. The Hessians of
        ``hessian_for`` accumulate in ``hessian_dtype`` (None: float64 on the CPU, fp32 on a GPU)."""
        from .calib import Calibrator
        unit = None if self.active is None else self.units[self.active].name
        key = ("calib", unit, self.cache.get("transform_version", 0), tuple(sorted(hessian_for or ())),
               hessian_dtype)
        if key not in self.cache:
            per_mode = {f for f in hessian_for or () if self.plan.layers[f].mode_copies}
            want = None if unit is None else set(self.units[self.active].fqns)
            fqns = [f for f in self.linears if want is None or f in want]
            cal = Calibrator(self.model, fqns, self.input_transform, set(hessian_for or ()), self.progress,
                             mode_hessian_for=per_mode, screen=self.activation_screen(), tracker=self.hessians,
                             hessian_dtype=hessian_dtype)
            stats = (cal.run(self.arch, self.calibration) if unit is None
                     else cal.run_recorded(self.recording(), self.active, self.block_cursor()))
            missing = [(f, m) for f in fqns for m in self.linears[f].modes if (f, m) not in stats.energy]
            if missing:   # a pass would otherwise meet a KeyError on the context it expects
                raise CalibrationError(f"{len(missing)} declared contexts (Linear, mode) never ran during calibration, "
                                       f"e.g. {missing[:3]}: the LinearSpec lists a mode the policy never runs it "
                                       f"in (`qwc check` names each)")
            self.cache[key] = stats
        return self.cache[key]

    def drop_statistics(self) -> None:
        """Forget every cached calibration statistic (a unit is done, or a sweep ends)."""
        for key in [k for k in self.cache if isinstance(k, tuple) and k and k[0] == "calib"]:
            del self.cache[key]

    def activation_screen(self):
        """The compile's one screen of calibration inputs for flushing / overflowing tokens (qwc.extremes)."""
        from .extremes import ActivationScreen
        return self.cache.setdefault("activation_screen", ActivationScreen(self))

    def emulated_model(self, protect=None):
        """The emulator's model of the plan and weights so far (qwc.emulation: the planned Linears hold their stored
        tensors); ``protect`` = (stream, steps, format, fqns) applies a trial schedule on a copy of the plan (the
        state's own plan is untouched). A pass that builds several should build them from one ``emulation()``."""
        return self.emulation().model(protect)

    def emulation(self):
        """The plan's Linears lowered once, for the emulated models of a pass (qwc.emulation.Emulation)."""
        from .emulation import Emulation
        return Emulation(self, self.emulated_cache_bytes)

    def transforms_changed(self) -> None:
        self.cache["transform_version"] = self.cache.get("transform_version", 0) + 1

    def bar(self, iterable, **kw):
        return tqdm(iterable, disable=not self.progress, leave=False, **kw)


class Pass:
    """Base of passes. Subclasses are frozen dataclasses and set ``name``, ``requires``, ``provides``; ``scope``
    "block" runs the pass once per compile unit in a block sweep (see the module docstring)."""
    name: ClassVar[str] = ""
    requires: ClassVar[tuple[str, ...]] = ()
    provides: ClassVar[tuple[str, ...]] = ()
    scope: ClassVar[str] = "model"
    # True: the pass assigns no weight tensor (state.weights keep the model's own, in their storage dtype); the memory
    # estimate then counts no working copies (qwc.memory). False, the default, is the safe assumption.
    keeps_weights: ClassVar[bool] = False

    def emulated_models(self) -> int:
        """How many emulated models of the whole plan (CompileState.emulated_model) the pass holds at once, for the
        memory estimate (qwc.memory: the models of one Emulation share its stored tensors and decoded cache)."""
        return 0

    def run(self, state: CompileState) -> None:
        raise NotImplementedError

    def verify(self, state: CompileState) -> None:
        """Invariants this pass guarantees (checked after it ran, in addition to plan validation)."""

    def spec(self) -> str:
        opts = ",".join(f"{f.name}={_fmt_value(getattr(self, f.name))}" for f in dataclasses.fields(self))
        return f"{self.name}{{{opts}}}" if opts else self.name


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


@dataclass(frozen=True)
class Recipe:
    name: str
    pipeline: str
    description: str = ""


_ITEM = re.compile(r"\s*([A-Za-z_][\w\-]*)\s*(?:\{([^{}]*)\})?\s*(?:,|$)")


def parse_pipeline(text: str) -> list[tuple[str, dict[str, str]]]:
    """'a{x=1,y=b},c' -> [('a', {'x': '1', 'y': 'b'}), ('c', {})]."""
    out, pos, text = [], 0, text.strip()
    while pos < len(text):
        m = _ITEM.match(text, pos)
        if not m or m.end() == pos:
            raise PipelineError(f"cannot parse pipeline at position {pos}: {text[pos:pos + 40]!r}")
        opts = {}
        for kv in filter(None, (s.strip() for s in (m.group(2) or "").split(","))):
            if "=" not in kv:
                raise PipelineError(f"pass {m.group(1)!r}: option {kv!r} is not key=value")
            k, v = kv.split("=", 1)
            if k.strip() in opts:
                raise PipelineError(f"pass {m.group(1)!r}: option {k.strip()!r} given twice")
            opts[k.strip()] = v.strip()
        out.append((m.group(1), opts))
        pos = m.end()
    if not out:
        raise PipelineError("empty pipeline")
    return out


def _convert(pass_name: str, fld: dataclasses.Field, raw: str, hint: Any) -> Any:
    tp = hint
    if typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if raw.lower() in ("none", "null"):
            return None
        tp = args[0]
    try:
        if tp is bool:
            if raw.lower() in ("true", "1", "yes"):
                return True
            if raw.lower() in ("false", "0", "no"):
                return False
            raise ValueError(raw)
        if tp is int:
            return int(raw)
        if tp is float:
            v = float(raw)
            if not math.isfinite(v):
                raise PipelineError(f"pass {pass_name!r}: option {fld.name}={raw!r} must be a finite number")
            return v
        if tp is str:
            return raw
    except ValueError:
        raise PipelineError(f"pass {pass_name!r}: option {fld.name}={raw!r} is not a valid "
                            f"{getattr(tp, '__name__', tp)}") from None
    raise PipelineError(f"pass {pass_name!r}: option {fld.name} has unsupported type {tp}")


def instantiate(registry, name: str, opts: dict[str, str]) -> Pass:
    cls = registry.pass_(name)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(opts) - set(fields))
    if unknown:
        raise PipelineError(f"pass {name!r}: unknown option(s) {unknown} (options: {', '.join(fields) or 'none'})")
    hints = typing.get_type_hints(cls)
    kwargs = {k: _convert(name, fields[k], v, hints[k]) for k, v in opts.items()}
    try:
        return cls(**kwargs)
    except QwcError:
        raise
    except (TypeError, ValueError) as exc:
        raise PipelineError(f"pass {name!r}: {exc}") from None


def build_passes(registry, pipeline: str) -> list[Pass]:
    passes = [instantiate(registry, n, o) for n, o in parse_pipeline(pipeline)]
    check_requirements(passes)
    return passes


MAX_REPEATS = 100_000     # the largest repeat count (bootstrap resamples, rollouts) an option may ask for


def check_options(p: Pass) -> None:
    """The checks every pass gets, whatever its own ``__post_init__`` does: each float option finite (NaN and +-Inf
    never pass a range check by accident), each int option a true int, each bool a bool. Called for pipeline
    strings and for passes built in Python alike (PassManager)."""
    hints = typing.get_type_hints(type(p))
    for f in dataclasses.fields(p):
        v, tp = getattr(p, f.name), hints.get(f.name)
        if typing.get_origin(tp) is typing.Union and v is None:
            continue
        if typing.get_origin(tp) is typing.Union:
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        if tp is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PipelineError(f"pass {p.name!r}: option {f.name}={v!r} must be a finite number")
        elif tp is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise PipelineError(f"pass {p.name!r}: option {f.name}={v!r} must be an integer")
        elif tp is bool and not isinstance(v, bool):
            raise PipelineError(f"pass {p.name!r}: option {f.name}={v!r} must be true or false")


def check_range(pass_name: str, option: str, value, lo=None, hi=None, lo_open=False, hi_open=False,
                why: str = "") -> None:
    """Raise a PipelineError unless lo <= value <= hi (open ends with ``lo_open`` / ``hi_open``); NaN never passes."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value == value
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        rng = f"{'(' if lo_open or lo is None else '['}{lo_s}, {hi_s}{')' if hi_open or hi is None else ']'}"
        raise PipelineError(f"{pass_name}: {option}={value!r} must be in {rng}" + (f" ({why})" if why else ""))


def check_requirements(passes: list[Pass]) -> None:
    facts = set(INITIAL_FACTS)
    for i, p in enumerate(passes):
        check_options(p)
        missing = [r for r in p.requires if r not in facts]
        if missing:
            providers = [q.name for q in passes[i + 1:] if set(missing) & set(q.provides)]
            hint = f" (provided later by {providers}: reorder the pipeline)" if providers else ""
            raise PipelineError(f"pass {p.name!r} (position {i}) requires {missing}, which no earlier pass "
                                f"provides{hint}")
        facts.update(p.provides)


class PassManager:
    def __init__(self, passes: list[Pass]):
        check_requirements(passes)
        self.passes = passes

    def run(self, state: CompileState) -> CompileState:
        if state.block_inputs not in BLOCK_INPUTS:
            raise PipelineError(f"block_inputs={state.block_inputs!r} (known: {', '.join(BLOCK_INPUTS)})")
        bar = tqdm(total=len(self.passes), disable=not state.progress, desc="passes", leave=False)
        i = 0
        try:
            while i < len(self.passes):
                j = i + 1
                if self.passes[i].scope == "block":
                    while j < len(self.passes) and self.passes[j].scope == "block":
                        j += 1
                    bar.set_postfix_str("+".join(p.name for p in self.passes[i:j]))
                    seconds = self._sweep(state, self.passes[i:j])
                else:
                    bar.set_postfix_str(self.passes[i].name)
                    t0 = time.perf_counter()
                    self.passes[i].run(state)
                    seconds = [time.perf_counter() - t0]
                for p, s in zip(self.passes[i:j], seconds):
                    state.pass_seconds.append((p.name, s))
                    self._verify(state, p)
                bar.update(j - i)
                i = j
        finally:
            bar.close()
            state.cache.pop("calib_recording", None)
        return state

    @staticmethod
    def _verify(state: CompileState, p: Pass) -> None:
        state.facts.update(p.provides)
        try:
            state.plan.validate()
            p.verify(state)
        except QwcError as exc:
            raise PipelineError(f"verification after pass {p.name!r} failed: {exc}") from exc

    @staticmethod
    def _sweep(state: CompileState, passes: list[Pass]) -> list[float]:
        """Every pass of ``passes`` on one compile unit after the other (block order); returns each pass's wall
        time summed over the units."""
        seconds = [0.0] * len(passes)

        def run(k, p):
            t0 = time.perf_counter()
            p.run(state)
            seconds[k] += time.perf_counter() - t0
        units = state.units
        if not units:                   # no candidate Linear at all: the passes still run (and check) once
            for k, p in enumerate(passes):
                run(k, p)
            return seconds
        if not state.sequential:
            state.units = [BlockDecl("all", tuple(f for u in units for f in u.fqns))]
            state.cache.pop("calib_recording", None)
        swapped: list = []
        state.cache["sweep_done"] = done = set()     # the units done: the cached block boundaries move past them
        try:
            for u in range(len(state.units)):
                state.active = u
                for k, p in enumerate(passes):
                    run(k, p)
                state.drop_statistics()
                if state.block_inputs == "quantized" and u + 1 < len(state.units):
                    swapped += _swap_quantized(state, state.units[u].fqns)
                done.add(u)
        finally:
            state.active = None
            state.drop_statistics()
            state._end_sweep()
            for parent, child, module in reversed(swapped):
                setattr(parent, child, module)
            if not state.sequential:
                state.units = units
                state.cache.pop("calib_recording", None)
        return seconds


def _swap_quantized(state: CompileState, fqns) -> list:
    """Replace ``fqns``' Linears of the model by their emulated quantized modules (plan and weights so far), in
    place; returns (parent, name, original) for the restore."""
    from qwc.backends.emulator.backend import quantize_layers
    from .lowering import lower_layer
    tensors = {}
    for f in fqns:
        tensors.update(lower_layer(state.plan.layers[f], state.weights[f]))
    out = []
    for f in fqns:
        parent_name, _, child = f.rpartition(".")
        parent = state.model.get_submodule(parent_name) if parent_name else state.model
        out.append((parent, child, getattr(parent, child)))
    quantize_layers(state.model, state.plan, tensors, fqns)
    if state.offload is not None:       # the swapped-in modules are on the host with the masters: hook them
        state.offload.attach(state.model)
    return out
