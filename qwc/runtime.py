"""Run-time step context: which execution mode, stream and denoising step is executing.

Samplers wrap every network call in ``step_context(...)``; quantized Linears read it to pick their activation format
from the plan's per-stream schedule. A quantized Linear whose format depends on the step refuses to run outside a
context instead of guessing a step.
"""
from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass

import torch

from .errors import QwcError


@dataclass(frozen=True)
class StepContext:
    mode: str           # execution mode, e.g. "video_prefill", "action_denoise"
    stream: str         # stream whose schedule applies, e.g. "video", "action"
    step: int           # denoising step index within the stream's loop, 0-based
    trajectory: int | None = None  # calibration trajectory id, when calibrating


_current: contextvars.ContextVar[StepContext | None] = contextvars.ContextVar("qwc_step", default=None)


def current() -> StepContext | None:
    return _current.get()


def require_current(who: str) -> StepContext:
    ctx = _current.get()
    if ctx is None:
        raise QwcError(f"{who} was called outside a step context; its activation format depends on the denoising step "
                       f"(wrap the call in qwc.runtime.step_context(mode, stream, step))")
    return ctx


@contextlib.contextmanager
def step_context(mode: str, stream: str, step: int, trajectory: int | None = None):
    token = _current.set(StepContext(mode, stream, int(step), trajectory))
    try:
        yield _current.get()
    finally:
        _current.reset(token)


@contextlib.contextmanager
def trajectory_context(trajectory: int):
    """Tag nested step contexts with a calibration trajectory id (used by the calibrator)."""
    token = _traj.set(int(trajectory))
    try:
        yield
    finally:
        _traj.reset(token)


_traj: contextvars.ContextVar[int | None] = contextvars.ContextVar("qwc_traj", default=None)


def current_trajectory() -> int | None:
    return _traj.get()


_checkpointing: contextvars.ContextVar[bool] = contextvars.ContextVar("qwc_checkpoint_blocks", default=False)


@contextlib.contextmanager
def checkpoint_blocks(enabled: bool = True):
    """Inside, ``block(...)`` calls under autograd run through torch.utils.checkpoint: a block's activations are not
    kept for the backward but recomputed there (the co-training gradients at full size, qwc.gradients)."""
    token = _checkpointing.set(bool(enabled))
    try:
        yield
    finally:
        _checkpointing.reset(token)


def block(fn, *args):
    """One transformer block of a training forward, ``fn(*args)``; checkpointed inside ``checkpoint_blocks()``."""
    if _checkpointing.get() and torch.is_grad_enabled():
        from torch.utils.checkpoint import checkpoint
        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)
