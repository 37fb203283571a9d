"""push2d: qwc's closed-loop tabletop pushing benchmark (pure numpy, no physics engine).

What the task is
----------------
A unit-square table seen from above. A dark pusher disk (the *agent*, radius ``R_AGENT``) is
moved by 2-D continuous actions; coloured pucks (radius ``R_PUCK``) must be pushed into goal
regions of matching colour (a tinted disk of the puck's own radius, so a perfectly placed puck
exactly covers its goal and any residual error shows as a visible tinted crescent).

* ``push_short`` -- one red puck into the red goal.            tolerance 0.02, horizon 120 steps.
* ``push_long``  -- red puck A into goal A, *then* blue puck B into goal B; both must be inside
  their goals at the same time, with the same tight tolerance. Horizon 250 steps. This is the
  long-horizon multi-stage analogue of LIBERO-Long.

Actions are normalised displacements: ``a in R^2`` is clipped to ``|a| <= 1`` and the agent moves
by ``MAX_STEP * a`` (0.015 of the table width per step). Contact is kinematic and deterministic:
after the agent moves, any puck it overlaps is projected out *along the contact normal* (so
off-centre pushes make the puck slide sideways, like frictionless quasi-static pushing), pucks
push each other the same way, pucks and the agent never penetrate the walls, and a puck that is
blocked by a wall blocks the agent. A few substeps / projection sweeps keep it stable.

Why it is designed so (precision matters)
-----------------------------------------
The benchmark exists to compare post-training-quantised World Action Models by closed-loop task
success, so small action errors must have consequences:

* The success tolerance (puck centre within 0.02 of the goal centre, 1.3 pixels at 64x64)
  is far smaller than the puck (0.05) and comparable to one action step (0.015). (At 0.015 a
  3-level-quantised expert loses 21 points on push_long, at 0.02 12, at 0.025 2: 0.02 keeps
  precision decisive while leaving a small learned policy a margin.)
* Pushing is one-sided: a puck that overshoots its goal can only be recovered by walking all the
  way around it and pushing back, which costs many steps against a tight horizon. A sideways
  error rotates the push direction and needs re-alignment. Errors therefore cost time, and the
  long task compounds them over two stages.
* In ``push_long`` puck B only counts once puck A is placed (entering goal B before stage 1 does
  not count, B has to be brought in afterwards) and A must still be inside when B lands.

The scripted expert (:func:`expert_action`) succeeds on essentially every initial state; a crude
policy (the same expert with coarse action quantisation or large action noise) fails noticeably
more often on ``push_long`` -- see tests/test_push2d.py for the measured numbers.

Observations
------------
The table carries a printed coordinate gradient (red grows with x, blue with y, inside a light
band), as a real tabletop has landmarks: a model whose video side is translation-equivariant
(Fast-WAM's Conv3d patches with RoPE, which never reaches the attention values) can then read an
object's absolute position from the token that shows it.

``obs = {"image": uint8 [B, 64, 64, 3], "proprio": float32 [B, 4], "task_id": int64 [B], "t": int64 [B]}``.
The image is rendered with a signed-distance anti-aliasing rule (per-pixel coverage
``clip(r - d + 0.5, 0, 1)`` in pixel units), so object positions are recoverable from pixels to
well below a pixel. Image row = ``y * 64``, column = ``x * 64`` (y grows downwards).
``proprio = [agent_x, agent_y, vel_x, vel_y]`` where ``vel`` is the last executed normalised
action. ``task_id`` is 0 for push_short, 1 for push_long.

Everything is vectorised over a batch of episodes that run in lockstep; all per-episode
computations are elementwise, so a batched step equals per-episode steps exactly. Finished
episodes (success or horizon) stay frozen, keeping their flags.

Seeds: :func:`initial_state` draws an episode from ``np.random.default_rng(seed)`` (rejection
sampling with clearances that guarantee the expert's pushing lines and detours are collision
free). :func:`data_roles` splits initial-state seeds into the paper's data roles.
"""

from __future__ import annotations

# the package's API (and the few private names other modules use), re-exported from the modules that hold them
from .closed_loop import rollout
from .dynamics import _clip_norm, step_state  # noqa: F401
from .env import Push2DEnv
from .expert import ExpertChunkPolicy, crude_action, expert_action  # noqa: F401
from .rendering import _AGENT_COL, _BG, _GOAL_COLS, _PUCK_COLS, render  # noqa: F401
from .roles import EVAL_SEED_BASE, TRAIN_SEED_BASE, TRAIN_SEED_SPAN, DataRoles, data_roles, train_seeds  # noqa: F401
from .state import Push2DState, initial_state, initial_states
from .tasks import (IMG, MAX_STEP, PROPRIO_DIM, R_AGENT, R_CONTACT, R_PUCK, RELEASE_GAP, TASKS,  # noqa: F401
                    TaskSpec, get_task)

__all__ = [
    "R_AGENT", "R_PUCK", "MAX_STEP", "IMG", "TaskSpec", "TASKS", "get_task", "Push2DState",
    "initial_state", "initial_states", "step_state", "render", "Push2DEnv", "expert_action",
    "ExpertChunkPolicy", "rollout", "DataRoles", "data_roles", "train_seeds",
    "TRAIN_SEED_BASE", "EVAL_SEED_BASE",
]
