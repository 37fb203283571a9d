"""qwc closed-loop benchmarks. ``push2d``: numpy tabletop pushing (push_short / push_long)."""

from .push2d import (IMG, MAX_STEP, R_AGENT, R_PUCK, TASKS, DataRoles, ExpertChunkPolicy, Push2DEnv,
                     Push2DState, TaskSpec, crude_action, data_roles, expert_action, get_task,
                     initial_state, initial_states, render, rollout, step_state, train_seeds)
from .demos import ChunkDataset, Demos, collect_demos

__all__ = ["IMG", "MAX_STEP", "R_AGENT", "R_PUCK", "TASKS", "DataRoles", "ExpertChunkPolicy", "Push2DEnv",
           "Push2DState", "TaskSpec", "crude_action", "data_roles", "expert_action", "get_task",
           "initial_state", "initial_states", "render", "rollout", "step_state", "train_seeds",
           "ChunkDataset", "Demos", "collect_demos"]
