"""push2d: qwc's closed-loop tabletop pushing benchmark (pure numpy, no physics engine).

What the task is
----------------
A unit-square table seen from above. A dark pusher disk (the *agent*, radius ``R_AGENT``) is
moved by 2-D continuous actions; coloured pucks (radius ``R_PUCK``) must be pushed into goal
regions of matching colour (a tinted disk of the puck's own radius, so a perfectly placed puck
exactly covers its goal and any residual error shows as a visible tinted crescent).

* ``push_short`` -- one red puck into the red goal.            tolerance 0.015, horizon 100 steps.
* ``push_long``  -- red puck A into goal A, *then* blue puck B into goal B; both must be inside
  their goals at the same time, with the same tight tolerance. Horizon 300 steps. This is the
  long-horizon multi-stage analogue of LIBERO-Long.

Actions are normalised displacements: ``a in R^2`` is clipped to ``|a| <= 1`` and the agent moves
by ``MAX_STEP * a`` (0.02 of the table width per step). Contact is kinematic and deterministic:
after the agent moves, any puck it overlaps is projected out *along the contact normal* (so
off-centre pushes make the puck slide sideways, like frictionless quasi-static pushing), pucks
push each other the same way, pucks and the agent never penetrate the walls, and a puck that is
blocked by a wall blocks the agent. A few substeps / projection sweeps keep it stable.

Why it is designed so (precision matters)
-----------------------------------------
The benchmark exists to compare post-training-quantised World Action Models by closed-loop task
success, so small action errors must have consequences:

* The success tolerance (puck centre within 0.015 of the goal centre, i.e. < 1 pixel at 64x64)
  is far smaller than the puck (0.05) and comparable to one action step (0.02).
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

import dataclasses
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

__all__ = [
    "R_AGENT", "R_PUCK", "MAX_STEP", "IMG", "TaskSpec", "TASKS", "get_task", "Push2DState",
    "initial_state", "initial_states", "step_state", "render", "Push2DEnv", "expert_action",
    "ExpertChunkPolicy", "rollout", "DataRoles", "data_roles", "train_seeds",
    "TRAIN_SEED_BASE", "EVAL_SEED_BASE",
]

R_AGENT = 0.04
R_PUCK = 0.05
R_CONTACT = R_AGENT + R_PUCK
MAX_STEP = 0.015
RELEASE_GAP = 0.01   # success needs the agent withdrawn: |agent - puck| >= R_CONTACT + RELEASE_GAP
IMG = 64
PROPRIO_DIM = 4

_SUBSTEPS = 2
_SWEEPS = 3

# Colours (RGB uint8).
_BG = np.array([236, 234, 226], np.float32)
_AGENT_COL = np.array([35, 35, 40], np.float32)
_PUCK_COLS = np.array([[214, 48, 40], [40, 86, 214]], np.float32)
_GOAL_COLS = np.array([[246, 178, 170], [170, 192, 246]], np.float32)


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
    "push_short": TaskSpec("push_short", 0, 1, tol=0.015, max_steps=120, min_push=0.25, max_push=0.5),
    "push_long": TaskSpec("push_long", 1, 2, tol=0.015, max_steps=250, min_push=0.3, max_push=0.55),
}


def get_task(task) -> TaskSpec:
    if isinstance(task, TaskSpec):
        return task
    if task not in TASKS:
        raise ValueError(f"unknown push2d task {task!r}; known: {sorted(TASKS)}")
    return TASKS[task]


# --------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# Dynamics
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# Rendering (vectorised, anti-aliased, patch-based)
# --------------------------------------------------------------------------------------------

_PAD = 3


def _blend_disks(canvas: np.ndarray, centers: np.ndarray, radius: float, color: np.ndarray) -> None:
    """Alpha-blend one disk per image into canvas [B, S, S, 3] uint8 (in place).

    Coverage of each pixel = clip(r - d + 0.5, 0, 1), d = distance (pixels) from the pixel centre
    to the disk centre: sub-pixel accurate anti-aliasing. Only a small patch around each disk is
    touched (flat gather / scatter), so the cost is independent of the image size.
    """
    B, S = canvas.shape[0], canvas.shape[1]
    rpx = radius * IMG
    P = int(np.ceil(2 * rpx + 3))
    cx = centers[:, 0] * IMG + _PAD
    cy = centers[:, 1] * IMG + _PAD
    x0 = np.clip(np.floor(cx - rpx - 1).astype(np.int64), 0, S - P)
    y0 = np.clip(np.floor(cy - rpx - 1).astype(np.int64), 0, S - P)
    ar = np.arange(P)
    dx = (x0[:, None] + ar + 0.5 - cx[:, None]).astype(np.float32)     # [B, P]
    dy = (y0[:, None] + ar + 0.5 - cy[:, None]).astype(np.float32)
    dist = np.sqrt(dy[:, :, None] * dy[:, :, None] + dx[:, None, :] * dx[:, None, :])  # [B, P, P]
    alpha = np.clip(np.float32(rpx + 0.5) - dist, 0.0, 1.0).reshape(B, 1, P * P)
    base = (np.arange(B) * S + y0) * S + x0                              # [B] top-left pixel
    off = np.arange(3)[:, None] + (((ar * S)[:, None] + ar[None, :]) * 3).reshape(1, -1)  # [3, P*P]
    idx = ((base * 3)[:, None, None] + off[None]).reshape(-1)            # byte indices
    flat = canvas.reshape(-1)
    patch = flat[idx].astype(np.float32).reshape(B, 3, P * P)
    patch += alpha * (color.astype(np.float32)[None, :, None] - patch)
    patch += 0.5
    flat[idx] = patch.reshape(-1).astype(np.uint8)


_BG_TILE = np.broadcast_to(_BG.astype(np.uint8), (IMG + 2 * _PAD, IMG + 2 * _PAD, 3)).copy()


def render(agent: np.ndarray, pucks: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Render [B, 64, 64, 3] uint8 images: goals (tinted), then pucks, then the agent."""
    B, K = pucks.shape[:2]
    S = IMG + 2 * _PAD
    canvas = np.empty((B, S, S, 3), np.uint8)
    canvas[:] = _BG_TILE
    for k in range(K):
        _blend_disks(canvas, goals[:, k], R_PUCK, _GOAL_COLS[k])
    for k in range(K):
        _blend_disks(canvas, pucks[:, k], R_PUCK, _PUCK_COLS[k])
    _blend_disks(canvas, agent, R_AGENT, _AGENT_COL)
    return np.ascontiguousarray(canvas[:, _PAD:_PAD + IMG, _PAD:_PAD + IMG])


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


# --------------------------------------------------------------------------------------------
# Scripted expert
# --------------------------------------------------------------------------------------------

_EXPERT_TOL_FRAC = 0.35   # expert aims for |puck-goal| <= 0.35 * tol before moving on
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
    for DART). Target = the first puck (in task order) that is not within 0.35*tol of its goal.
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


# --------------------------------------------------------------------------------------------
# Closed-loop evaluation
# --------------------------------------------------------------------------------------------

def rollout(policy_fn: Callable[[Dict[str, np.ndarray]], np.ndarray], task, seeds: Sequence[int],
            execute_steps: int = 8, max_steps: Optional[int] = None, progress: bool = True,
            n_hist: int = 1, hist_stride: int = 1, privileged: bool = False,
            record_frames: bool = False) -> Dict[str, np.ndarray]:
    """Closed-loop evaluation of a chunking policy on all ``seeds`` in lockstep.

    ``policy_fn(obs) -> [B, H, 2]`` with ``obs = {"image" [B,64,64,3] (current frame),
    "frames" [B, n_hist, 64, 64, 3] (oldest..current, ``hist_stride`` steps apart, clamped at t=0),
    "proprio" [B,4], "task_id" [B], "t" [B], "active" [B] bool}`` (+ ``"state"`` if privileged).
    The policy is always called on the full batch (finished episodes included, their actions are
    ignored), so results do not depend on which other episodes have finished. The first
    ``execute_steps`` actions of each chunk are executed, then the policy replans.

    Returns dict: success [B] bool, final_dist [B] (mean puck-goal distance at the end),
    final_dists [B, K], steps_to_success [B] (-1 if failed), steps [B], stage [B], seeds [B],
    policy_calls (int) and, if ``record_frames``, frames [T+1, B, 64, 64, 3].
    """
    spec = get_task(task)
    horizon = spec.max_steps if max_steps is None else int(max_steps)
    env = Push2DEnv(spec, len(seeds))
    obs = env.reset(seeds)
    B = env.num_envs
    hist_len = (n_hist - 1) * hist_stride + 1
    hist = [obs["image"]] * hist_len
    frames = [obs["image"]] if record_frames else None
    calls = 0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=horizon, desc=f"rollout {spec.name} B={B}", leave=False)
    t = 0
    while t < horizon and not env.state.done.all():
        o = dict(obs)
        o["frames"] = np.stack(hist[::-1][::hist_stride][::-1], axis=1) if n_hist > 1 else obs["image"][:, None]
        o["active"] = ~env.state.done
        if privileged:
            o["state"] = env.state.copy()
        chunk = np.asarray(policy_fn(o), np.float64)
        calls += 1
        if chunk.ndim != 3 or chunk.shape[0] != B or chunk.shape[2] != 2:
            raise ValueError(f"policy_fn must return [B, H, 2], got {chunk.shape}")
        n_exec = min(execute_steps, chunk.shape[1], horizon - t)
        for i in range(n_exec):
            obs, _, done, _ = env.step(chunk[:, i])
            hist = hist[1:] + [obs["image"]]
            if record_frames:
                frames.append(obs["image"])
            t += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{env.state.success.mean():.2f}")
            if done.all():
                break
    if bar is not None:
        bar.close()
    s = env.state
    d = s.distances()
    out = {"success": s.success.copy(), "final_dist": d.mean(-1), "final_dists": d,
           "steps_to_success": s.steps_to_success.copy(), "steps": s.t.copy(), "stage": s.stage.copy(),
           "seeds": s.seeds.copy(), "policy_calls": calls}
    if record_frames:
        out["frames"] = np.stack(frames)
    return out


# --------------------------------------------------------------------------------------------
# Data roles (paper protocol)
# --------------------------------------------------------------------------------------------

TRAIN_SEED_BASE = 0               # training demonstrations: seeds [0, 1_000_000)
TRAIN_SEED_SPAN = 1_000_000
EVAL_SEED_BASE = 10_000_000       # held-out roles: prof / val / test sub-ranges above this
_ROLE_SPAN = 10_000_000
_ROLE_INDEX = {"prof": 1, "val": 2, "test": 3}


def train_seeds(n: int, offset: int = 0) -> List[int]:
    """Initial-state seeds of the training demonstrations: ``TRAIN_SEED_BASE + offset + [0, n)``."""
    if offset + n > TRAIN_SEED_SPAN:
        raise ValueError("training seed range exhausted")
    return list(range(TRAIN_SEED_BASE + offset, TRAIN_SEED_BASE + offset + n))


@dataclass(frozen=True)
class DataRoles:
    protocol_seed: int
    cal: List[int]    # calibration: a subset of the training-demo seeds
    prof: List[int]   # profiling / sensitivity
    val: List[int]    # method selection / early stopping
    test: List[int]   # final closed-loop evaluation (same for every method given protocol_seed)

    def as_dict(self) -> Dict[str, List[int]]:
        return {"cal": self.cal, "prof": self.prof, "val": self.val, "test": self.test}


def _unique_draws(rng: np.random.Generator, n: int, base: int, span: int) -> List[int]:
    """n distinct integers from [base, base+span); prefix-stable in n."""
    out: List[int] = []
    seen = set()
    while len(out) < n:
        for x in rng.integers(0, span, size=max(16, n)):
            x = int(x)
            if x not in seen:
                seen.add(x)
                out.append(base + x)
                if len(out) == n:
                    break
    return out


def data_roles(protocol_seed: int, n_cal: int = 32, n_prof: int = 32, n_val: int = 64, n_test: int = 256,
               train_pool: Optional[Sequence[int]] = None) -> DataRoles:
    """Disjoint initial-state seed lists for D_cal, D_prof, D_val, D_test.

    * D_cal is drawn (without replacement) from ``train_pool`` -- the seeds of the training
      demonstrations actually collected (default ``train_seeds(1024)``): calibration uses
      training-distribution trajectories.
    * D_prof, D_val, D_test come from disjoint held-out sub-ranges ``EVAL_SEED_BASE + r*1e7 + [0,1e7)``
      that never overlap the training range, each from its own random stream keyed by
      (protocol_seed, role), so each role is a prefix-stable function of protocol_seed and its size
      only: the test set is the same for every method given the protocol seed.
    """
    if not isinstance(protocol_seed, (int, np.integer)) or isinstance(protocol_seed, bool) or protocol_seed < 0:
        raise ValueError(f"protocol_seed must be a non-negative integer, got {protocol_seed!r}")
    for name, n in (("n_cal", n_cal), ("n_prof", n_prof), ("n_val", n_val), ("n_test", n_test)):
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"{name}={n!r} must be a non-negative integer")
    pool = np.asarray(train_seeds(1024) if train_pool is None else list(train_pool), np.int64)
    if len(np.unique(pool)) != len(pool):
        raise ValueError("train_pool repeats seeds: one trajectory would appear twice in D_cal")
    if n_cal > len(pool):
        raise ValueError(f"n_cal={n_cal} exceeds the training pool ({len(pool)})")
    if np.any((pool < TRAIN_SEED_BASE) | (pool >= TRAIN_SEED_BASE + TRAIN_SEED_SPAN)):
        raise ValueError("train_pool seeds must lie in the training range")
    rng_cal = np.random.default_rng([int(protocol_seed), 0, 0x9A1])
    cal = [int(x) for x in pool[rng_cal.permutation(len(pool))[:n_cal]]]
    roles = {}
    for name, n in (("prof", n_prof), ("val", n_val), ("test", n_test)):
        r = _ROLE_INDEX[name]
        rng = np.random.default_rng([int(protocol_seed), r, 0x9A1])
        roles[name] = _unique_draws(rng, n, EVAL_SEED_BASE + r * _ROLE_SPAN, _ROLE_SPAN)
    return DataRoles(int(protocol_seed), cal, roles["prof"], roles["val"], roles["test"])
