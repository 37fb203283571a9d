"""The scripted push2d expert, its oracle chunk policy, and action degradation (``crude_action``)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from .dynamics import _clip_norm, step_state
from .state import Push2DState
from .tasks import MAX_STEP, R_CONTACT, get_task

_EXPERT_TOL_FRAC = 0.7    # a puck this close (x tol) counts as placed: the expert moves on (next puck, withdraw).
# Its pushes still aim at distance 0. Was 0.35: a learner that lands pucks at ~0.75 tol then imitated "keep refining"
# forever and never started the second puck of push_long (docs/push2d.md).
_PUSH_COS = np.cos(np.deg2rad(22.0))
_PRE_GAP = 0.02           # stand-off behind the puck before pushing
_CLEAR = R_CONTACT + 0.012  # agent keeps this distance from pucks while navigating


def _perp(v):
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12), n[..., 0]


def expert_action(state: Push2DState) -> np.ndarray:
    """Scripted expert, batched: normalised actions [B, 2] (norm <= 1).

    Stateless (a function of the current state only, so it can label any visited state, e.g.
    for DART). Target = the first puck (in task order) that is not within 0.7*tol of its goal.
    Navigation mode: walk to a stand-off point behind the puck on the goal line, circling around
    any puck in the way. Push mode (agent behind the puck within 22 deg of the goal line):
    move so that the contact point after the move puts the puck exactly on the line, advancing
    ``min(MAX_STEP, remaining distance)`` -- the final push lands the puck on the goal.
    """
    spec = get_task(state.task)
    B, K = state.pucks.shape[:2]
    a = state.agent
    dists = state.distances()
    placed = dists <= _EXPERT_TOL_FRAC * spec.tol
    all_placed = placed.all(axis=1)
    tgt = np.where(all_placed, 0, np.argmin(placed, axis=1))   # first not-placed puck
    ar = np.arange(B)
    p = state.pucks[ar, tgt]
    g = state.goals[ar, tgt]
    u, dist = _unit(g - p)
    v = a - p
    vhat, vn = _unit(v)
    cosang = np.sum(vhat * -u, axis=-1)
    push_mode = (cosang > _PUSH_COS) & (vn < R_CONTACT + _PRE_GAP + 0.02)

    # push: agent target such that after the move it touches the puck displaced by s along u
    s = np.minimum(MAX_STEP, dist)
    push_tgt = p + u * (s - R_CONTACT)[:, None]
    act_push = (push_tgt - a) / MAX_STEP

    # navigate to the stand-off point, circling around pucks in the way
    pre = p - u * (R_CONTACT + _PRE_GAP)
    want = pre - a
    wdir, wlen = _unit(want)
    step_dir = wdir.copy()
    best = np.full(B, np.inf)
    for j in range(K):
        o = state.pucks[:, j]
        w = a - o
        what, wn = _unit(w)
        # does the straight segment a -> pre pass within _CLEAR of puck j?
        tproj = np.clip(np.sum((o - a) * want, -1) / np.maximum(np.sum(want * want, -1), 1e-12), 0, 1)
        closest = np.linalg.norm(a + tproj[:, None] * want - o, axis=-1)
        blocked = (closest < _CLEAR) & (wn < _CLEAR + 0.06) & (np.sum((o - a) * wdir, -1) > 0) & (wn < best)
        tang = _perp(what)
        tang = np.where((np.sum(tang * wdir, -1) < 0)[:, None], -tang, tang)
        radial = np.clip((_CLEAR + 0.008 - wn) / MAX_STEP, -0.6, 1.0)
        d = tang + radial[:, None] * what
        step_dir = np.where(blocked[:, None], _unit(d)[0], step_dir)
        best = np.where(blocked, wn, best)
    detour = np.isfinite(best)
    nav_len = np.where(detour, 1.0, np.minimum(1.0, wlen / MAX_STEP))
    act_nav = step_dir * nav_len[:, None]

    act = np.where(push_mode[:, None], act_push, act_nav)
    # everything placed: withdraw straight away from the nearest puck (the side we pushed from)
    near = np.argmin(np.linalg.norm(a[:, None] - state.pucks, axis=-1), axis=1)
    away, _ = _unit(a - state.pucks[ar, near])
    act = np.where(all_placed[:, None], away, act)
    act = np.where(state.done[:, None], 0.0, act)
    return _clip_norm(act)


class ExpertChunkPolicy:
    """Oracle chunk policy for :func:`rollout` (needs ``privileged=True``): simulates the expert
    forward from the true state and returns the next ``horizon`` expert actions [B, H, 2]."""

    def __init__(self, task, horizon: int = 16, noise_std: float = 0.0, quant_levels: Optional[int] = None,
                 seed: int = 0):
        self.task = get_task(task).name
        self.horizon = horizon
        self.noise_std = noise_std
        self.quant_levels = quant_levels
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs) -> np.ndarray:
        s = obs["state"].copy()
        out = []
        for _ in range(self.horizon):
            a = expert_action(s)
            a = crude_action(a, self.noise_std, self.quant_levels, self.rng)
            out.append(a)
            s = step_state(s, a)
        return np.stack(out, axis=1)


def crude_action(a: np.ndarray, noise_std: float = 0.0, quant_levels: Optional[int] = None,
                 rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """Degrade actions: per-component uniform quantisation of [-1, 1] to ``quant_levels`` levels
    and/or additive Gaussian noise (used to check that precision matters)."""
    a = np.asarray(a, np.float64)
    if quant_levels is not None:
        q = (quant_levels - 1) / 2.0
        a = np.round(np.clip(a, -1, 1) * q) / q
    if noise_std:
        a = a + noise_std * rng.standard_normal(a.shape)
    return _clip_norm(a)
