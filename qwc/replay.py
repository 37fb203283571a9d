"""Rollout recording and fixed-intervention replay (paper section 3.3).

``record_calls`` wraps a model's execution-mode methods so that every inner denoising call of a rollout is stored
with its complete input state (deep-copied tensors: noisy sample, timestep, caches, context) and its step context.
An arch may store a call's inputs compactly (``ArchPlugin.pack_call_args``: e.g. LingBot-VA keeps only the valid
slots of its K/V pool); the snapshot replay runs expands them back to the exact inputs.
``replay`` then scores each recorded state under a quantized model and the FP model on identical inputs, with the
snapshot restored (copied) before each branch, so a replayed branch never mutates the recording.

A recording may be kept on the host (``record_calls(placement="cpu")``, what a GPU compile's calibration recording
does: pinned CPU memory): each call's tensors are copied there (a copy, never a rounding) and the call remembers the
device it ran on (``RecordedCall.device``); ``snapshot()`` then brings one call's inputs back to that device, and a
packed leaf brings what it is read for (e.g. LingBot-VA's ``PackedSlots`` one layer at a time). The recording's
consumers get device tensors exactly when they run a call: a snapshot per replayed branch (qwc.calib, ``replay``),
block programs through qwc.blockcache's onloader.

A recording made with ``keep_outputs=True`` also keeps each call's output (a copy): that is the recorded model's own
output on the recorded inputs, so ``replay(..., outputs_of="q" | "fp")`` takes it for the branch of the model that
was recorded instead of running that model again on a copy of the same inputs (the same forward, the same result).
"""
from __future__ import annotations

import contextlib
import contextvars
import copy
import dataclasses
import math
import weakref
from dataclasses import dataclass

import torch

from . import runtime
from .errors import QwcError


@dataclass(frozen=True)
class RecordedCall:
    mode: str
    stream: str
    step: int
    method: str
    args: tuple                      # deep copies of the call's inputs (packed leaves possible): an immutable snapshot
    trajectory: int | None = None    # the calibration trajectory id, when recorded during calibration
    output: object = None            # a copy of the call's output (record_calls(keep_outputs=True)), else None
    device: str | None = None        # where the call ran, when its tensors are kept elsewhere (placement); else None

    def snapshot(self) -> tuple:
        """A private copy of the call's exact inputs (packed leaves expanded), on the device the call ran on."""
        memo: dict = {}
        if self.device is None:
            return tuple(a.unpack() if _packed(a) else copy.deepcopy(a, memo) for a in self.args)
        dev = torch.device(self.device)
        return tuple(a.unpack() if _packed(a) else _to_device(a, dev, memo) for a in self.args)

    def batch(self) -> int:
        a = self.args[0]
        return a.shape[0] if isinstance(a, torch.Tensor) else 1


def _packed(x) -> bool:
    return callable(getattr(x, "unpack", None))


def _to_device(x, dev: torch.device, memo: dict):
    """A private copy of ``x`` with every tensor on ``dev`` (one copy per tensor object, as deepcopy's memo)."""
    if isinstance(x, torch.Tensor):
        if id(x) not in memo:
            memo[id(x)] = x.to(dev, non_blocking=x.is_pinned(), copy=True)
        return memo[id(x)]
    if isinstance(x, (tuple, list)):
        return type(x)(_to_device(y, dev, memo) for y in x)
    if isinstance(x, dict):
        return {k: _to_device(v, dev, memo) for k, v in x.items()}
    return copy.deepcopy(x, memo)


def _device_of(args) -> str | None:
    t = next((a for a in _leaves(args) if isinstance(a, torch.Tensor)), None)
    if t is None:
        t = next((v for a in _leaves(args) if dataclasses.is_dataclass(a) for v in vars(a).values()
                  if isinstance(v, torch.Tensor)), None)
    return None if t is None else str(t.device)


class HostArena:
    """Host buffers for the copies of a recording kept on the host: chunks of ``chunk_bytes`` (a power of two; a
    larger tensor gets a chunk of its own), each copy a contiguous view into the first chunk with room. Pinned
    chunks (``pin``) because torch's pinned allocator rounds every allocation up to a power of two: one per copy
    would cost up to twice the recording's bytes, the chunks cost their tails only. ``bytes``: the chunks'."""

    ALIGN = 64

    def __init__(self, pin: bool, chunk_bytes: int = 1 << 30):
        self.pin, self.chunk_bytes = pin, int(chunk_bytes)
        self._chunks: list[list] = []       # [buffer (uint8), bytes used]
        self.bytes = 0

    def empty(self, shape, dtype: torch.dtype) -> torch.Tensor:
        n = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        need = -(-max(n, 1) // self.ALIGN) * self.ALIGN
        chunk = next((c for c in self._chunks if c[0].numel() - c[1] >= need), None)
        if chunk is None:
            size = max(self.chunk_bytes, need)
            chunk = [torch.empty(size, dtype=torch.uint8, pin_memory=self.pin), 0]
            self._chunks.append(chunk)
            self.bytes += size
        off = chunk[1]
        chunk[1] += need
        return chunk[0][off:off + n].view(dtype).view(shape)


class SnapshotStore:
    """Deep copies of call inputs, one copy per (tensor, version) while that tensor lives.

    Consecutive calls often read a large tensor that did not change between them (LingBot-VA's persistent KV cache is
    read by every denoising step of a chunk and written only at its end): their snapshots share one copy. A tensor is
    the same input again only if it is the same live object (a weak reference, so a freed tensor's reused id never
    matches) at the same ``_version`` (bumped by every in-place write), so a snapshot stays the exact input of its
    call; replay copies it again before each branch, so the shared copy is never mutated.

    ``placement`` (a device, e.g. "cpu"; None: where each input is): every copy, and every packed leaf's tensors
    (a dataclass's tensor fields), is made on that device, in pinned memory when it is the CPU and the input is on
    CUDA (copied, not converted: the same dtype and values). ``placed_bytes``: the bytes copied there.
    """

    def __init__(self, placement: str | torch.device | None = None):
        self._copies: dict[tuple[int, int], tuple[weakref.ref, torch.Tensor]] = {}
        self._shared: dict[tuple, tuple[list, object]] = {}
        self.placement = None if placement is None else torch.device(placement)
        self._placed: dict[int, object] = {}      # id -> a packed leaf already on the placement (kept alive here)
        self.placed_bytes = 0
        self.arena: HostArena | None = None       # the pinned host chunks of the copies from CUDA

    def _place(self, t: torch.Tensor) -> torch.Tensor:
        if self.placement.type == "cpu" and t.device.type == "cuda" and t.is_contiguous():
            if self.arena is None:
                self.arena = HostArena(pin=True)
            out = self.arena.empty(t.shape, t.dtype)
        else:       # (a strided CUDA tensor keeps its strides: empty_like, pinned on its own)
            out = torch.empty_like(t, device=self.placement,
                                   pin_memory=self.placement.type == "cpu" and t.device.type == "cuda")
        out.copy_(t.detach())
        self.placed_bytes += out.numel() * out.element_size()
        return out

    def _place_packed(self, obj):
        """``obj`` (a packed leaf) with its tensor fields on the placement; one copy per packed object."""
        if id(obj) in self._placed and self._placed[id(obj)] is obj:
            return obj
        if not dataclasses.is_dataclass(obj):
            raise QwcError(f"recording placement {self.placement}: the packed call argument "
                           f"{type(obj).__name__} is not a dataclass, so its tensors cannot be placed")
        new = dataclasses.replace(obj, **{f.name: self._place(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                                           if isinstance(getattr(obj, f.name), torch.Tensor)})
        self._placed[id(new)] = new
        return new

    def _place_value(self, val):
        if self.placement is None:
            return val
        if isinstance(val, torch.Tensor):
            return self._place(val)
        return self._place_packed(val) if _packed(val) else val

    def shared(self, tensors: tuple, make):
        """``make()`` once per (live tensors, versions) key: a packed form of unchanged inputs is shared by calls."""
        key = tuple((id(t), t._version) for t in tensors)
        hit = self._shared.get(key)
        if hit is not None and all(r() is t for r, t in zip(hit[0], tensors)):
            return hit[1]
        val = self._place_value(make())
        self._shared[key] = ([weakref.ref(t) for t in tensors], val)
        return val

    def copy(self, args):
        tensors = [a for a in _leaves(args) if isinstance(a, torch.Tensor)]
        memo = {id(a): self._place_value(a) for a in _leaves(args) if _packed(a)}   # packed: private already
        for t in tensors:
            hit = self._copies.get((id(t), t._version))
            if hit is not None and hit[0]() is t:
                memo[id(t)] = hit[1]
            elif self.placement is not None and id(t) not in memo:
                memo[id(t)] = self._place(t)
        out = copy.deepcopy(args, memo)
        for t in tensors:       # an entry of a freed tensor whose id and version this one reuses is replaced
            key = (id(t), t._version)
            if id(t) in memo and (key not in self._copies or self._copies[key][0]() is not t):
                self._copies[key] = (weakref.ref(t), memo[id(t)])
        return out


def _leaves(x):
    if isinstance(x, (tuple, list)):
        for y in x:
            yield from _leaves(y)
    else:
        yield x


_recording: contextvars.ContextVar[int | None] = contextvars.ContextVar("qwc_recorded_call", default=None)


def current_recorded_call() -> int | None:
    """The index (in its recording) of the recorded call now executing, None outside one."""
    return _recording.get()


def _autocast_on(out) -> bool:
    """Whether autocast is on for the device of a call's output (its kept output would then not be a plain forward's,
    and replay runs the branch instead)."""
    t = out if isinstance(out, torch.Tensor) else next((v for v in _leaves(out) if isinstance(v, torch.Tensor)), None)
    return t is not None and torch.is_autocast_enabled(t.device.type)


def _detached_copy(x):
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, (tuple, list)):
        return type(x)(_detached_copy(y) for y in x)
    raise QwcError(f"cannot keep call outputs of type {type(x).__name__}")


@contextlib.contextmanager
def record_calls(model, modes, streams: set[str] | None = None, arch=None, keep_outputs: bool = False,
                 placement: str | torch.device | None = None):
    """Record every call of the given ModeSpecs' methods on ``model`` (optionally only for some streams); ``arch``'s
    ``pack_call_args`` stores the inputs compactly, and the calibration trajectory id is kept with each call.
    ``keep_outputs``: each RecordedCall also keeps a copy of the call's output (``replay``'s ``outputs_of``).
    ``placement``: the device the recorded inputs are kept on (SnapshotStore; None: where they are); each call then
    records the device it ran on, where ``snapshot()`` brings its inputs back."""
    calls: list[RecordedCall] = []
    store = SnapshotStore(placement)
    pack = getattr(arch, "pack_call_args", None)
    originals = {}
    for m in modes:
        fn = getattr(model, m.method)
        originals[m.method] = fn

        def wrapper(*args, _fn=fn, _m=m):
            ctx = runtime.require_current(f"recorded mode {_m.name}")
            if streams is None or ctx.stream in streams:
                kept = pack(ctx.mode, args, store) if pack is not None else args
                calls.append(RecordedCall(ctx.mode, ctx.stream, ctx.step, _m.method, store.copy(kept),
                                          runtime.current_trajectory(),
                                          device=None if placement is None else _device_of(args)))
                token = _recording.set(len(calls) - 1)
                try:
                    out = _fn(*args)
                finally:
                    _recording.reset(token)
                if keep_outputs and not _autocast_on(out):   # a copy: a sampler's in-place update cannot reach it
                    calls[-1] = dataclasses.replace(calls[-1], output=_detached_copy(out))
                return out
            return _fn(*args)
        setattr(model, m.method, wrapper)
    try:
        yield calls
    finally:
        for name in originals:
            delattr(model, name)   # drop the instance attribute: the class method shows through again


def _sqdist(a, b) -> float:
    if isinstance(a, torch.Tensor):
        return float(((a.float() - b.float()) ** 2).sum())
    if isinstance(a, (tuple, list)):
        return sum(_sqdist(x, y) for x, y in zip(a, b))
    raise QwcError(f"cannot compare call outputs of type {type(a).__name__}")


def _in_dtype(x, dtype: torch.dtype):
    """A call's inputs with every floating tensor in the model's dtype: a GPU compile records its calibration calls
    under bf16 autocast (qwc.device.forward_precision), while the replay runs both models in their own dtype."""
    if isinstance(x, torch.Tensor):
        return x.to(dtype) if x.is_floating_point() and x.dtype != dtype else x
    if isinstance(x, (tuple, list)):
        return type(x)(_in_dtype(v, dtype) for v in x)
    if isinstance(x, dict):
        return {k: _in_dtype(v, dtype) for k, v in x.items()}
    return x


def _runs_as_recorded(x, dtype: torch.dtype) -> bool:
    """Whether a recorded call's inputs ``x`` reach the model exactly as recorded in a replay (no dtype cast by
    ``_in_dtype``, no packed leaf to expand), so that the call's kept output is what the replayed branch computes."""
    if isinstance(x, torch.Tensor):
        return not (x.is_floating_point() and x.dtype != dtype)
    if isinstance(x, (tuple, list)):
        return all(_runs_as_recorded(v, dtype) for v in x)
    if isinstance(x, dict):
        return all(_runs_as_recorded(v, dtype) for v in x.values())
    return not callable(getattr(x, "unpack", None))


def _param_dtype(model) -> torch.dtype:
    p = next(iter(model.parameters()), None)
    return torch.float32 if p is None else p.dtype


@torch.no_grad()
def replay(calls: list[RecordedCall], model_q, model_fp, stream: str, steps: int,
           outputs_of: str | None = None) -> list[float]:
    """S(t): mean over recorded calls at step t of ||f_q(x_t) - f_fp(x_t)||^2 (per sample), for t < steps.

    ``outputs_of`` ("q" or "fp"): the calls were recorded on that model with ``keep_outputs=True``, so its branch is
    the kept output instead of a second run of the same forward, wherever that forward would see exactly the
    recorded inputs (no dtype cast, no packed leaf) with autocast off (then and now); elsewhere (and for a call
    without a kept output) the branch runs."""
    if outputs_of not in (None, "q", "fp"):
        raise QwcError(f"replay: outputs_of={outputs_of!r} must be None, 'q' or 'fp'")
    sums, counts = [0.0] * steps, [0] * steps
    dtype = _param_dtype(model_fp)
    for c in calls:
        if c.stream != stream:
            continue
        if not 0 <= c.step < steps:
            raise QwcError(f"recorded call at step {c.step} outside the {stream} stream's {steps} steps")
        outs = []
        for branch, m in (("q", model_q), ("fp", model_fp)):
            if branch == outputs_of and c.output is not None and _runs_as_recorded(c.args, dtype) \
                    and not _autocast_on(c.output):
                outs.append(c.output)
                continue
            args = _in_dtype(c.snapshot(), dtype)   # restore the complete snapshot before each branch
            with runtime.step_context(c.mode, c.stream, c.step):
                outs.append(getattr(m, c.method)(*args))
        sums[c.step] += _sqdist(outs[0], outs[1]) / c.batch()
        counts[c.step] += 1
    missing = [t for t in range(steps) if counts[t] == 0]
    if missing:
        raise QwcError(f"no recorded {stream} calls at steps {missing}: cannot profile them")
    return [s / n for s, n in zip(sums, counts)]
