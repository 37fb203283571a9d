"""The batched push2d episode state and the seeded sampling of initial states."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .tasks import R_AGENT, R_CONTACT, TaskSpec, get_task


@dataclass
class Push2DState:
    """Batched episode state (all arrays have leading batch dim B, float64 positions)."""

    task: str
    agent: np.ndarray             # [B, 2]
    vel: np.ndarray               # [B, 2] last executed normalised action
    pucks: np.ndarray             # [B, K, 2]
    goals: np.ndarray             # [B, K, 2]
    stage: np.ndarray             # [B] int: number of pucks placed in order
    pending_exit: np.ndarray      # [B] bool: current-stage puck was already inside when the stage began
    t: np.ndarray                 # [B] int: steps taken
    done: np.ndarray              # [B] bool
    success: np.ndarray           # [B] bool
    steps_to_success: np.ndarray  # [B] int, -1 if not (yet) successful
    seeds: np.ndarray             # [B] int

    @property
    def batch_size(self) -> int:
        return self.agent.shape[0]

    def copy(self) -> "Push2DState":
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).copy()
                                            for f in dataclasses.fields(self) if f.name != "task"})

    def select(self, idx) -> "Push2DState":
        idx = np.atleast_1d(np.asarray(idx))
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[idx].copy()
                                            for f in dataclasses.fields(self) if f.name != "task"})

    @staticmethod
    def concat(states: Sequence["Push2DState"]) -> "Push2DState":
        s0 = states[0]
        return dataclasses.replace(s0, **{f.name: np.concatenate([getattr(s, f.name) for s in states])
                                          for f in dataclasses.fields(s0) if f.name != "task"})

    def distances(self) -> np.ndarray:
        """[B, K] puck-to-goal distances."""
        return np.linalg.norm(self.pucks - self.goals, axis=-1)


def _seg_point_dist(a, b, p):
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - p))


def _sample_episode(seed: int, spec: TaskSpec):
    rng = np.random.default_rng(int(seed))
    lo, hi = 0.2, 0.8
    K = spec.num_pucks
    for _ in range(100000):
        pucks = rng.uniform(lo, hi, size=(K, 2))
        goals = rng.uniform(lo, hi, size=(K, 2))
        agent = rng.uniform(R_AGENT + 0.02, 1.0 - R_AGENT - 0.02, size=2)
        d = np.linalg.norm(pucks - goals, axis=-1)
        if np.any(d < spec.min_push) or np.any(d > spec.max_push):
            continue
        if np.any(np.linalg.norm(pucks - agent, axis=-1) < R_CONTACT + 0.04):
            continue
        ok = True
        for k in range(K):
            u = (goals[k] - pucks[k]) / d[k]
            start = pucks[k] - u * (R_CONTACT + 0.03)     # where the agent stands to push
            for j in range(K):
                if j == k:
                    continue
                # obstacle j sits at its start while k is handled if j > k, at its goal if j < k
                obst = pucks[j] if j > k else goals[j]
                if _seg_point_dist(start, goals[k], obst) < 0.22:
                    ok = False
                if np.linalg.norm(pucks[k] - obst) < 0.25:
                    ok = False
            for j in range(K):
                if j != k and np.linalg.norm(goals[k] - goals[j]) < 0.2:
                    ok = False
        if ok:
            return agent, pucks, goals
    raise RuntimeError(f"push2d: could not sample an initial state for seed {seed}")


def initial_state(seed: int, task="push_short") -> Push2DState:
    """Deterministic initial state (B=1) from ``np.random.default_rng(seed)``."""
    spec = get_task(task)
    agent, pucks, goals = _sample_episode(seed, spec)
    return Push2DState(
        task=spec.name, agent=agent[None].copy(), vel=np.zeros((1, 2)), pucks=pucks[None].copy(),
        goals=goals[None].copy(), stage=np.zeros(1, np.int64), pending_exit=np.zeros(1, bool),
        t=np.zeros(1, np.int64), done=np.zeros(1, bool), success=np.zeros(1, bool),
        steps_to_success=np.full(1, -1, np.int64), seeds=np.array([int(seed)], np.int64))


def initial_states(seeds: Sequence[int], task="push_short") -> Push2DState:
    """Batched initial states, one per seed (same as concatenating :func:`initial_state`)."""
    return Push2DState.concat([initial_state(s, task) for s in seeds])
