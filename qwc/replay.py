"""Rollout recording and fixed-intervention replay (paper section 3.3).

``record_calls`` wraps a model's execution-mode methods so that every inner denoising call of a rollout is stored
with its complete input state (deep-copied tensors: noisy sample, timestep, caches, context) and its step context.
``replay`` then scores each recorded state under a quantized model and the FP model on identical inputs, with the
snapshot restored (copied) before each branch, so a replayed branch never mutates the recording.
"""
from __future__ import annotations

import contextlib
import copy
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
    args: tuple                      # deep copies of the call's inputs: an immutable snapshot

    def snapshot(self) -> tuple:
        return copy.deepcopy(self.args)


class SnapshotStore:
    """Deep copies of call inputs, one copy per (tensor, version) while that tensor lives.

    Consecutive calls often read a large tensor that did not change between them (LingBot-VA's persistent KV cache is
    read by every denoising step of a chunk and written only at its end): their snapshots share one copy. A tensor is
    the same input again only if it is the same live object (a weak reference, so a freed tensor's reused id never
    matches) at the same ``_version`` (bumped by every in-place write), so a snapshot stays the exact input of its
    call; replay copies it again before each branch, so the shared copy is never mutated.
    """

    def __init__(self):
        self._copies: dict[tuple[int, int], tuple[weakref.ref, torch.Tensor]] = {}

    def copy(self, args):
        tensors = [a for a in _leaves(args) if isinstance(a, torch.Tensor)]
        memo = {}
        for t in tensors:
            hit = self._copies.get((id(t), t._version))
            if hit is not None and hit[0]() is t:
                memo[id(t)] = hit[1]
        out = copy.deepcopy(args, memo)
        for t in tensors:
            if id(t) in memo and (id(t), t._version) not in self._copies:
                self._copies[(id(t), t._version)] = (weakref.ref(t), memo[id(t)])
        return out


def _leaves(x):
    if isinstance(x, (tuple, list)):
        for y in x:
            yield from _leaves(y)
    else:
        yield x


@contextlib.contextmanager
def record_calls(model, modes, streams: set[str] | None = None):
    """Record every call of the given ModeSpecs' methods on ``model`` (optionally only for some streams)."""
    calls: list[RecordedCall] = []
    store = SnapshotStore()
    originals = {}
    for m in modes:
        fn = getattr(model, m.method)
        originals[m.method] = fn

        def wrapper(*args, _fn=fn, _m=m):
            ctx = runtime.require_current(f"recorded mode {_m.name}")
            if streams is None or ctx.stream in streams:
                calls.append(RecordedCall(ctx.mode, ctx.stream, ctx.step, _m.method, store.copy(args)))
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


@torch.no_grad()
def replay(calls: list[RecordedCall], model_q, model_fp, stream: str, steps: int) -> list[float]:
    """S(t): mean over recorded calls at step t of ||f_q(x_t) - f_fp(x_t)||^2 (per sample), for t < steps."""
    sums, counts = [0.0] * steps, [0] * steps
    for c in calls:
        if c.stream != stream:
            continue
        if not 0 <= c.step < steps:
            raise QwcError(f"recorded call at step {c.step} outside the {stream} stream's {steps} steps")
        outs = []
        for m in (model_q, model_fp):
            args = c.snapshot()   # restore the complete snapshot before each branch
            with runtime.step_context(c.mode, c.stream, c.step):
                outs.append(getattr(m, c.method)(*args))
        batch = c.args[0].shape[0] if isinstance(c.args[0], torch.Tensor) else 1
        sums[c.step] += _sqdist(outs[0], outs[1]) / batch
        counts[c.step] += 1
    missing = [t for t in range(steps) if counts[t] == 0]
    if missing:
        raise QwcError(f"no recorded {stream} calls at steps {missing}: cannot profile them")
    return [s / n for s, n in zip(sums, counts)]
