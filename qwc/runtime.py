"""Run-time step context: which execution mode, stream and denoising step is executing.

Samplers wrap every network call in ``step_context(...)``; quantized Linears read it to pick their activation format
from the plan's per-stream schedule. A quantized Linear whose format depends on the step refuses to run outside a
context instead of guessing a step.
"""
from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass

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
