"""Rollout recording and fixed-intervention replay (paper section 3.3).

``record_calls`` wraps a model's execution-mode methods so that every inner denoising call of a rollout is stored
with its complete input state (deep-copied tensors: noisy sample, timestep, caches, context) and its step context.
``replay`` then scores each recorded state under a quantized model and the FP model on identical inputs, with the
snapshot restored (copied) before each branch, so a replayed branch never mutates the recording.
"""
from __future__ import annotations

import contextlib
import copy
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


@contextlib.contextmanager
def record_calls(model, modes, streams: set[str] | None = None):
    """Record every call of the given ModeSpecs' methods on ``model`` (optionally only for some streams)."""
    calls: list[RecordedCall] = []
    originals = {}
    for m in modes:
        fn = getattr(model, m.method)
        originals[m.method] = fn

        def wrapper(*args, _fn=fn, _m=m):
            ctx = runtime.require_current(f"recorded mode {_m.name}")
            if streams is None or ctx.stream in streams:
                calls.append(RecordedCall(ctx.mode, ctx.stream, ctx.step, _m.method, copy.deepcopy(args)))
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
