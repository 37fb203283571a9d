"""The vectorised push2d environment (``Push2DEnv``) and its observations."""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import numpy as np

from .dynamics import step_state
from .rendering import render
from .state import Push2DState, initial_states
from .tasks import TaskSpec, get_task


def _obs(state: Push2DState, spec: TaskSpec, with_image: bool = True) -> Dict[str, np.ndarray]:
    obs = {
        "proprio": np.concatenate([state.agent, state.vel], axis=-1).astype(np.float32),
        "task_id": np.full(state.batch_size, spec.task_id, np.int64),
        "t": state.t.copy(),
    }
    if with_image:
        obs["image"] = render(state.agent, state.pucks, state.goals)
    return obs


# --------------------------------------------------------------------------------------------
# Vectorised environment
# --------------------------------------------------------------------------------------------

class Push2DEnv:
    """Batched push2d environment: all ``num_envs`` episodes step in lockstep.

    >>> env = Push2DEnv("push_long", num_envs=4)
    >>> obs = env.reset([0, 1, 2, 3])
    >>> obs, reward, done, info = env.step(np.zeros((4, 2)))
    """

    def __init__(self, task="push_short", num_envs: int = 1, seed: int = 0, render_images: bool = True):
        self.spec = get_task(task)
        self.task = self.spec.name
        self.num_envs = int(num_envs)
        self.seed = int(seed)
        self.render_images = render_images
        self.state: Optional[Push2DState] = None

    def reset(self, seeds: Optional[Sequence[int]] = None) -> Dict[str, np.ndarray]:
        """Reset all episodes; default seeds ``seed, seed+1, ...``."""
        if seeds is None:
            seeds = list(range(self.seed, self.seed + self.num_envs))
        seeds = [int(s) for s in seeds]
        self.num_envs = len(seeds)
        self.state = initial_states(seeds, self.spec)
        return self.observe()

    def set_state(self, state: Push2DState) -> Dict[str, np.ndarray]:
        self.state = state.copy()
        self.num_envs = state.batch_size
        return self.observe()

    def observe(self) -> Dict[str, np.ndarray]:
        return _obs(self.state, self.spec, self.render_images)

    def step(self, actions: np.ndarray):
        """actions [B, 2] normalised (clipped to norm 1). Returns (obs, reward, done, info)."""
        if self.state is None:
            raise RuntimeError("Push2DEnv.step before reset")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape {(self.num_envs, 2)}, got {actions.shape}")
        prev_success = self.state.success
        self.state = step_state(self.state, actions)
        reward = (self.state.success & ~prev_success).astype(np.float32)
        return self.observe(), reward, self.state.done.copy(), self.info()

    def info(self) -> Dict[str, np.ndarray]:
        s = self.state
        d = s.distances()
        return {"success": s.success.copy(), "dist": d.mean(-1), "dists": d, "stage": s.stage.copy(),
                "t": s.t.copy(), "steps_to_success": s.steps_to_success.copy()}
