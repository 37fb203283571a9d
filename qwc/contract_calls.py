"""The contract checks that run the plugin's hooks (mode calls, policy, data hooks, step calls, snapshot/restore),
with forward hooks recording which Linears run in which mode and step. qwc.contract orchestrates them."""
from __future__ import annotations

import copy
import dataclasses
import math

import torch
from torch import nn

from . import runtime
from .arch import LinearSpec, ModeSpec, StepCall
from .contract_report import ContractReport, _Check, _overrides
from .errors import CalibrationError
from .schema import check_calibration_schema


class _Recorder:
    """Wraps each mode method of the model (an instance attribute shadowing the class's method) and hooks every
    nn.Linear: records which candidate ran inside which mode call, and the step context of each mode call."""

    def __init__(self, model: nn.Module, modes: list[ModeSpec]):
        self.model, self.modes = model, modes
        self.stack: list[ModeSpec] = []
        self.ran: dict[str, set[str]] = {}        # fqn -> modes it ran in
        self.outside: set[str] = set()            # Linears that ran outside every mode call
        self.calls: list[tuple[ModeSpec, runtime.StepContext | None]] = []
        self.recording_calls = False

    def _wrap(self, specs: list[ModeSpec]):
        fn = getattr(self.model, specs[0].method)

        def call(*args, **kwargs):
            ctx = runtime.current()   # modes that share one method: the step context says which one runs
            spec = next((m for m in specs if ctx is not None and m.name == ctx.mode), specs[0])
            if self.recording_calls:
                self.calls.append((spec, ctx))
            self.stack.append(spec)
            try:
                return fn(*args, **kwargs)
            finally:
                self.stack.pop()
        return call

    def _hook(self, fqn: str):
        def hook(mod, inputs):
            if self.stack:
                self.ran.setdefault(fqn, set()).add(self.stack[-1].name)
            else:
                self.outside.add(fqn)
        # it records a set (which modes a Linear ran in): one run per mode is all it needs to see, so an arch may
        # skip recomputing a result it keeps per mode (e.g. LingBot-VA's text K/V) under this hook
        hook.qwc_once_per_mode = True
        return hook

    def __enter__(self):
        self.handles = [m.register_forward_pre_hook(self._hook(n)) for n, m in self.model.named_modules()
                        if isinstance(m, nn.Linear)]
        self.shadowed = []
        by_method: dict[str, list[ModeSpec]] = {}
        for m in self.modes:
            by_method.setdefault(m.method, []).append(m)
        for method, specs in by_method.items():
            if method not in self.model.__dict__:
                object.__setattr__(self.model, method, self._wrap(specs))
                self.shadowed.append(method)
        return self

    def __exit__(self, *exc):
        for h in self.handles:
            h.remove()
        for name in self.shadowed:
            object.__delattr__(self.model, name)
        return False


def _finite(x) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in _tensors_deep(x) if t.is_floating_point())


def _run_modes(plugin, model, modes: list[ModeSpec], report: ContractReport) -> None:
    c = _Check(report)
    for m in modes:
        with c.hook("example_inputs", f"for mode {m.name!r}"):
            args = plugin.example_inputs(model, m.name, batch=1, seed=0)
        if c.failed:
            c.failed = False
            continue
        with c.hook("modes", f"when mode {m.name!r} ({type(model).__name__}.{m.method}) ran on example_inputs"):
            with torch.no_grad(), runtime.step_context(m.name, m.stream, 0):
                out = getattr(model, m.method)(*args)
            if not _finite(out):
                report.add("modes", f"mode {m.name!r} returned NaN or Inf on example_inputs", numeric=True)
    report.checked.append("mode calls")


def _stream_steps(rec: _Recorder) -> dict[str, set[int]]:
    steps: dict[str, set[int]] = {}
    for spec, ctx in rec.calls:
        if ctx is not None:
            steps.setdefault(ctx.stream, set()).add(ctx.step)
    return steps


def _fmt_steps(s: set[int]) -> str:
    s = sorted(s)
    if s == list(range(s[0], s[-1] + 1)):
        return f"steps {s[0]}..{s[-1]} ({len(s)} steps)" if len(s) > 1 else f"step {s[0]} (1 step)"
    return f"steps {s} ({len(s)} steps)"


def _check_policy(plugin, model, obs, modes, streams, rec: _Recorder, report: ContractReport) -> None:
    c = _Check(report)
    rec.recording_calls = True
    try:
        with c.hook("policy", "on trajectory_obs(calibration trajectory)"):
            out = plugin.policy(model, obs)
            if not isinstance(out, torch.Tensor):
                report.add("policy", f"returned a {type(out).__name__}, not an action-chunk tensor")
            elif not _finite(out):
                report.add("policy", "returned NaN or Inf", numeric=True)
    finally:
        rec.recording_calls = False
    if c.failed:
        return
    if not rec.calls:
        report.add("policy", f"called no mode method ({', '.join(m.method for m in modes)}) of the model")
    for spec, ctx in rec.calls:
        where = f"a call of mode {spec.name!r} ({type(model).__name__}.{spec.method})"
        if ctx is None:
            report.add("policy", f"{where} ran outside a step context (wrap it in "
                       f"qwc.runtime.step_context({spec.name!r}, {spec.stream!r}, step))")
        elif (ctx.mode, ctx.stream) != (spec.name, spec.stream):
            report.add("policy", f"{where} ran inside the step context of mode {ctx.mode!r} stream {ctx.stream!r}, "
                       f"not its own (mode {spec.name!r}, stream {spec.stream!r})")
    recorded = _stream_steps(rec)
    for s, n in streams.items():
        got = recorded.get(s)
        if not got:
            report.add("streams", f"declares stream {s!r} ({n} steps), but one policy call ran no step of it")
        elif got != set(range(n)):
            report.add("streams", f"declares {n} steps for stream {s!r}, but one policy call ran {_fmt_steps(got)}")
    for s in sorted(set(recorded) - set(streams)):
        if any(m.stream == s for m in modes):
            continue   # a mode's own stream outside the sampled ones (e.g. a cache commit) has no schedule
        report.add("streams", f"does not declare stream {s!r}, which the policy's step contexts use "
                   f"({_fmt_steps(recorded[s])})")
    report.checked.append("policy")


def _check_mode_membership(linears: dict[str, LinearSpec], rec: _Recorder, report: ContractReport,
                           ran_policy: bool) -> None:
    where = "a call of each mode" + (" and one policy call" if ran_policy else "")
    for fqn, spec in linears.items():
        ran = rec.ran.get(fqn, set())
        for m in spec.modes:
            if m not in ran:
                report.add("candidate_linears", f"{fqn!r} is declared for mode {m!r} but never runs in it "
                           f"(recorded on {where}; it ran in: {', '.join(sorted(ran)) or 'no mode'})")
        for m in sorted(ran - set(spec.modes)):
            report.add("candidate_linears", f"{fqn!r} runs in mode {m!r}, which its LinearSpec does not declare "
                       f"(declared: {', '.join(spec.modes)})")
        if fqn in rec.outside:
            report.add("policy", f"candidate Linear {fqn!r} ran outside every mode method "
                       f"({', '.join(sorted({m.method for m in rec.modes}))}): its calls have no mode to be "
                       f"quantized for")
    report.checked.append("mode membership")


def _check_obs(plugin, traj: dict, report: ContractReport):
    c = _Check(report)
    obs = None
    with c.hook("trajectory_obs", f"on calibration trajectory {traj.get('id')!r}"):
        obs = plugin.trajectory_obs(traj)
    if c.failed:
        return None
    if not isinstance(obs, dict):
        report.add("trajectory_obs", f"returned a {type(obs).__name__}, not a dict of policy inputs")
        return None
    if not _finite(obs):
        report.add("trajectory_obs", f"returned NaN or Inf for trajectory {traj.get('id')!r}")
    report.checked.append("trajectory_obs")
    return obs


def _check_loss(plugin, model, traj: dict, streams: dict[str, int], report: ContractReport) -> None:
    weights = getattr(plugin, "loss_weights", None)
    if not isinstance(weights, dict) or len(weights) != 2:
        report.add("loss_weights", f"must map the two co-training loss terms (the world-model and the action "
                   f"objective, each named by one of the arch's streams) to their training-time weights, got "
                   f"{weights!r}")
        return
    for k, w in weights.items():
        if streams and k not in streams:
            report.add("loss_weights", f"term {k!r} is not a stream of streams() ({', '.join(streams)}): loss "
                       f"terms are named by the plugin's own streams")
        if not isinstance(w, (int, float)) or isinstance(w, bool) or not math.isfinite(w) or w <= 0:
            report.add("loss_weights", f"weight of {k!r} must be a positive finite number, got {w!r}")
    c = _Check(report)
    losses = None
    with c.hook("loss", f"on calibration trajectory {traj.get('id')!r}"):
        with torch.no_grad():
            losses = plugin.loss(model, traj, generator=torch.Generator().manual_seed(0))
    if c.failed:
        return
    if not isinstance(losses, dict):
        report.add("loss", f"returned a {type(losses).__name__}, not a dict of loss terms")
        return
    want = set(weights) | {"total"}
    if set(losses) != want:
        report.add("loss", f"returned keys {sorted(losses)}, expected {sorted(want)} (the loss_weights terms and "
                   f"'total')")
    vals = {}
    for k in sorted(want & set(losses)):
        v = losses[k]
        if not isinstance(v, torch.Tensor) or v.numel() != 1:
            what = f"a tensor of shape {tuple(v.shape)}" if isinstance(v, torch.Tensor) else type(v).__name__
            report.add("loss", f"term {k!r} is {what}, not a scalar tensor")
        elif not torch.isfinite(v).all():
            report.add("loss", f"term {k!r} is NaN or Inf", numeric=True)
        else:
            vals[k] = float(v)
    if set(vals) == want:
        mix = sum(float(w) * vals[k] for k, w in weights.items())
        if not math.isclose(vals["total"], mix, rel_tol=1e-4, abs_tol=1e-6):
            report.add("loss", f"'total' ({vals['total']:.6g}) is not the loss_weights combination "
                       f"({' + '.join(f'{w}*{vals[k]:.6g}' for k, w in weights.items())} = {mix:.6g})")
    report.checked.append("loss")


def check_calibration_set(plugin, model, report: ContractReport, n: int = 2, seed: int = 0) -> list[dict]:
    """calibration_set(model, n, seed): n dicts with unique int ids, finite tensors, the same for the same seed."""
    c = _Check(report)
    cal = None
    with c.hook("calibration_set", f"for n={n}, seed={seed}"):
        cal = plugin.calibration_set(model, n, seed)
        again = plugin.calibration_set(model, n, seed)
    if c.failed:
        return []
    if not isinstance(cal, list) or not all(isinstance(t, dict) for t in cal):
        report.add("calibration_set", f"returned a {type(cal).__name__}, not a list of trajectory dicts")
        return []
    if len(cal) != n:
        report.add("calibration_set", f"returned {len(cal)} trajectories for n={n}")
    ids = [t.get("id") for t in cal]
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in ids) or len(set(ids)) != len(ids):
        report.add("calibration_set", f"trajectory ids must be unique ints, got {ids}")
    for t in cal:
        if not _finite(t):
            report.add("calibration_set", f"trajectory {t.get('id')!r} holds NaN or Inf")
    if not _equal(cal, again):
        report.add("calibration_set", f"two calls with seed={seed} returned different trajectories (draw every "
                   f"random number from a generator seeded by the seed)")
    report.checked.append("calibration_set")
    if _overrides(plugin, "calibration_schema"):
        with c.hook("calibration_schema"):
            try:
                check_calibration_schema(plugin, model, cal)
            except CalibrationError as exc:
                report.add("calibration_schema", f"calibration_set(n={n}, seed={seed}) does not match it: {exc}")
        report.checked.append("calibration_schema")
    return cal


def _check_step_calls(plugin, model, modes: list[ModeSpec], report: ContractReport) -> None:
    """control_step_calls, where the plugin overrides it: StepCalls of declared modes that run in their context."""
    if not _overrides(plugin, "control_step_calls"):
        return
    c = _Check(report)
    calls: list = []
    with c.hook("control_step_calls", "for batch=1, seed=0"):
        with torch.no_grad():
            calls = list(plugin.control_step_calls(model, batch=1, seed=0))
    if c.failed:
        return
    by_name = {m.name: m for m in modes}
    if not calls:
        report.add("control_step_calls", "returned no call")
    for i, call in enumerate(calls):
        if not isinstance(call, StepCall):
            report.add("control_step_calls", f"call #{i} is {call!r:.80}, not a qwc.arch.StepCall")
            continue
        m = by_name.get(call.mode)
        if m is None or (m.method, m.stream) != (call.method, call.stream):
            want = f"mode {m.name!r} runs {m.method!r} in stream {m.stream!r}" if m else \
                f"modes: {', '.join(by_name)}"
            report.add("control_step_calls", f"call #{i} (mode {call.mode!r}, stream {call.stream!r}, method "
                       f"{call.method!r}) is not a declared mode's ({want})")
            continue
        with c.hook("control_step_calls", f"when call #{i} ({call.mode!r} step {call.step}) ran"):
            with torch.no_grad(), runtime.step_context(call.mode, call.stream, call.step):
                out = getattr(model, call.method)(*call.args)
            if not _finite(out):
                report.add("control_step_calls", f"call #{i} ({call.mode!r} step {call.step}) returned NaN or "
                           f"Inf", numeric=True)
    report.checked.append("control_step_calls")


def _equal(a, b) -> bool:
    """Bit-identical structural equality of tensors, containers, dataclasses and plain objects."""
    if type(a) is not type(b):
        return False
    if isinstance(a, torch.Tensor):
        return (a.dtype == b.dtype and a.shape == b.shape and a.device == b.device
                and bool(torch.equal(a.view(torch.uint8) if a.numel() else a, b.view(torch.uint8) if b.numel() else b)))
    if isinstance(a, torch.Generator):
        return torch.equal(a.get_state(), b.get_state())
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return all(_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (int, float, str, bool, bytes, type(None))) or not hasattr(a, "__dict__"):
        return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))
    return _equal(vars(a), vars(b))


def _check_snapshot(plugin, model, obs, report: ContractReport) -> None:
    c = _Check(report)
    state = None
    start = getattr(plugin, "start_rollout", None)
    with c.hook("start_rollout" if callable(start) else "trajectory_obs"):
        state = start(model, obs) if callable(start) else copy.deepcopy(obs)
    if c.failed:
        return
    ref = copy.deepcopy(state)
    with c.hook("snapshot"):
        snap = plugin.snapshot(state)
    if c.failed:
        return
    with c.hook("restore"):
        back = plugin.restore(snap)
        if not _equal(back, ref):
            report.add("restore", "restore(snapshot(state)) differs from state (the round trip must be "
                       "bit-identical)")
        ptrs = {t.data_ptr() for t in _tensors_deep(snap) if t.numel()}
        shared = [t for t in _tensors_deep(back) if t.numel() and t.data_ptr() in ptrs]
        if shared:
            report.add("restore", f"the restored state shares {len(shared)} tensor(s) with the snapshot: a replayed "
                       f"branch would mutate the recording")
        weights = {t.untyped_storage().data_ptr() for t in list(model.parameters()) + list(model.buffers())}
        with torch.no_grad():
            for t in _tensors_deep(back):   # mutate the restored copy (never the model's own tensors): the
                if t.is_floating_point() and t.numel() and t.untyped_storage().data_ptr() not in weights:
                    t.add_(1.0)             # snapshot must not see it
        if not _equal(plugin.restore(snap), ref):
            report.add("snapshot", "a snapshot changed when a state restored from it was mutated (snapshot() must "
                       "be an immutable deep copy)")
    report.checked.append("snapshot/restore")


def _tensors_deep(x, seen=None):
    seen = set() if seen is None else seen
    if id(x) in seen:
        return
    seen.add(id(x))
    if isinstance(x, torch.Tensor):
        yield x
    elif isinstance(x, dict):
        for v in x.values():
            yield from _tensors_deep(v, seen)
    elif isinstance(x, (list, tuple)):
        for v in x:
            yield from _tensors_deep(v, seen)
    elif dataclasses.is_dataclass(x) and not isinstance(x, type):
        for f in dataclasses.fields(x):
            yield from _tensors_deep(getattr(x, f.name), seen)
    elif hasattr(x, "__dict__") and not isinstance(x, (type, nn.Module)):
        yield from _tensors_deep(vars(x), seen)


# --- entry points ------------------------------------------------------------------------------------------------
