"""push2d geometry constants and the task specifications (``TASKS``: push_short, push_long)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

R_AGENT = 0.04
R_PUCK = 0.05
R_CONTACT = R_AGENT + R_PUCK
MAX_STEP = 0.015
RELEASE_GAP = 0.01   # success needs the agent withdrawn: |agent - puck| >= R_CONTACT + RELEASE_GAP
IMG = 64
PROPRIO_DIM = 4


@dataclass(frozen=True)
class TaskSpec:
    """A push2d task: how many pucks (placed in order), tolerance, horizon."""

    name: str
    task_id: int
    num_pucks: int
    tol: float           # success: |puck - goal| <= tol for every puck (simultaneously)
    max_steps: int       # horizon; episodes are cut there
    min_push: float      # initial puck-goal distance range (sampling)
    max_push: float


TASKS: Dict[str, TaskSpec] = {
    "push_short": TaskSpec("push_short", 0, 1, tol=0.02, max_steps=120, min_push=0.25, max_push=0.5),
    "push_long": TaskSpec("push_long", 1, 2, tol=0.02, max_steps=250, min_push=0.3, max_push=0.55),
}


def get_task(task) -> TaskSpec:
    if isinstance(task, TaskSpec):
        return task
    if task not in TASKS:
        raise ValueError(f"unknown push2d task {task!r}; known: {sorted(TASKS)}")
    return TASKS[task]
