"""push2d dynamics: kinematic, deterministic contact resolution and the batched step (success / stage logic)."""

from __future__ import annotations

import numpy as np

from .state import Push2DState
from .tasks import MAX_STEP, R_AGENT, R_CONTACT, R_PUCK, RELEASE_GAP, get_task

_SUBSTEPS = 2
_SWEEPS = 3


def _clip_norm(a: np.ndarray, m: float = 1.0) -> np.ndarray:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a * np.minimum(1.0, m / np.maximum(n, 1e-12))


def _resolve(agent: np.ndarray, pucks: np.ndarray) -> None:
    """In-place contact projection: agent pushes pucks, pucks push pucks, walls block both."""
    K = pucks.shape[1]
    lo_a, hi_a = R_AGENT, 1.0 - R_AGENT
    lo_p, hi_p = R_PUCK, 1.0 - R_PUCK
    np.clip(agent, lo_a, hi_a, out=agent)
    for _ in range(_SWEEPS):
        for k in range(K):
            d = pucks[:, k] - agent
            n = np.linalg.norm(d, axis=-1)
            pen = R_CONTACT - n
            hit = pen > 0
            if np.any(hit):
                safe = np.where(n > 1e-9, n, 1.0)
                dirn = np.where((n > 1e-9)[:, None], d / safe[:, None], np.array([1.0, 0.0]))
                pucks[:, k] += np.where(hit[:, None], dirn * pen[:, None], 0.0)
        for k in range(K):
            for j in range(k + 1, K):
                d = pucks[:, j] - pucks[:, k]
                n = np.linalg.norm(d, axis=-1)
                pen = 2 * R_PUCK - n
                hit = pen > 0
                if np.any(hit):
                    safe = np.where(n > 1e-9, n, 1.0)
                    dirn = np.where((n > 1e-9)[:, None], d / safe[:, None], np.array([1.0, 0.0]))
                    corr = np.where(hit[:, None], dirn * (0.5 * pen)[:, None], 0.0)
                    pucks[:, j] += corr
                    pucks[:, k] -= corr
        np.clip(pucks, lo_p, hi_p, out=pucks)
        # a puck blocked (by a wall or another puck) blocks the agent
        for k in range(K):
            d = agent - pucks[:, k]
            n = np.linalg.norm(d, axis=-1)
            pen = R_CONTACT - n
            hit = pen > 1e-12
            if np.any(hit):
                safe = np.where(n > 1e-9, n, 1.0)
                dirn = np.where((n > 1e-9)[:, None], d / safe[:, None], np.array([-1.0, 0.0]))
                agent += np.where(hit[:, None], dirn * pen[:, None], 0.0)
        np.clip(agent, lo_a, hi_a, out=agent)


def step_state(state: Push2DState, actions: np.ndarray) -> Push2DState:
    """One environment step for every episode (returns a new state; finished episodes frozen)."""
    spec = get_task(state.task)
    s = state.copy()
    act = _clip_norm(np.nan_to_num(np.asarray(actions, np.float64).reshape(-1, 2)))
    live = ~s.done
    act = np.where(live[:, None], act, 0.0)
    for _ in range(_SUBSTEPS):
        s.agent += act * (MAX_STEP / _SUBSTEPS)
        _resolve(s.agent, s.pucks)
    s.vel = np.where(live[:, None], act, s.vel)
    s.t = s.t + live.astype(np.int64)

    # stage machine: puck k only counts once pucks 0..k-1 are placed, and must enter its goal
    # after that moment; earlier pucks must still be inside.
    K = spec.num_pucks
    inside = s.distances() <= spec.tol                      # [B, K]
    for _ in range(K):
        cur = np.minimum(s.stage, K - 1)
        in_cur = inside[np.arange(len(cur)), cur]
        s.pending_exit &= in_cur                            # left the goal once -> armed
        allin = np.cumprod(inside, axis=1).astype(bool)
        prev_ok = (cur == 0) | allin[np.arange(len(cur)), np.maximum(cur - 1, 0)]
        adv = live & (s.stage < K) & in_cur & ~s.pending_exit & prev_ok
        s.stage = s.stage + adv
        # entering a new stage with its puck already inside: must leave first
        nxt = np.minimum(s.stage, K - 1)
        s.pending_exit = np.where(adv, inside[np.arange(len(nxt)), nxt] & (s.stage < K), s.pending_exit)
    released = (np.linalg.norm(s.agent[:, None] - s.pucks, axis=-1) >= R_CONTACT + RELEASE_GAP).all(1)
    newly = live & (s.stage >= K) & inside.all(1) & released & ~s.success
    s.success = s.success | newly
    s.steps_to_success = np.where(newly, s.t, s.steps_to_success)
    s.done = s.done | s.success | (s.t >= spec.max_steps)
    return s
