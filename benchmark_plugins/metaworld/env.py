"""Meta-World (v3, MT1 tasks) as a qwc closed-loop benchmark: the optional extra ``qwc[metaworld]``.

``pip install 'qwc[metaworld]'`` brings ``metaworld==3.1.1`` (which pins ``mujoco==3.3.0``). Nothing here imports
metaworld at module import time; the first call that needs it (:func:`require_metaworld`) raises an ``ImportError``
naming the extra when it is missing.

Conventions
-----------
* Tasks: :data:`TASKS`, Meta-World v3 names (``"reach-v3"``, ...). One env is one MT1 task with the goal observable
  (the 39-d state ends with the goal position, as MT1 builds it).
* Seeded resets: an episode's initial state (object and goal positions, Meta-World's ``rand_vec``) is drawn from the
  env's own generator seeded by the episode seed, so it is a function of the seed alone, whatever ran before on the
  same env. (MT1 instead fixes 50 goals drawn from the global numpy generator; this adapter does not touch it.)
* Frames: ``rgb_array`` from the fixed ``corner`` camera, :data:`IMG` x :data:`IMG` uint8. That camera's ``xyaxes``
  put its image-up axis pointing down in the world, so its raw image is the upright view turned by 180 degrees;
  :meth:`MetaWorldEnv.render` turns it back (both axes reversed, not a mirror flip), giving the usual corner view with
  the robot on the right and the table below. Shadows and floor reflections are off by default (``shadows=True``
  keeps Meta-World's look): on a CPU (Mesa llvmpipe) they cost most of a frame's time, see docs/benchmarks-sim.md.
  Rendering needs an off-screen GL: ``MUJOCO_GL`` defaults to ``egl``
  here (``osmesa`` works too where ``libosmesa6`` is installed).
* Proprio ``[hand_x, hand_y, hand_z, gripper_open]`` (the first 4 entries of the state; the opening in [0, 1]).
* Actions: 4-d ``[dx, dy, dz, grip]`` in ``[-1, 1]`` (clipped here, as the env's action space says).
* Success: ``info["success"]`` of the step. An episode ends at its first success or at the horizon (Meta-World's
  ``max_path_length``, 500, unless given); :class:`MetaWorldBatch` keeps finished episodes frozen, like push2d.
* Expert: Meta-World's own scripted policy for the task (``metaworld.policies.ENV_POLICY_MAP``), acting on the state.
"""
from __future__ import annotations

import atexit
import os
import warnings
import weakref
from typing import Dict, Optional, Sequence

import numpy as np

__all__ = ["TASKS", "IMG", "CAMERA", "PROPRIO_DIM", "ACTION_DIM", "STATE_DIM", "EXTRA", "require_metaworld",
           "MetaWorldEnv", "MetaWorldBatch", "ExpertPolicy", "rollout"]

TASKS = ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "button-press-v3")
IMG = 64
CAMERA = "corner"
PROPRIO_DIM = 4
ACTION_DIM = 4
STATE_DIM = 39
EXTRA = "qwc[metaworld]"


def require_metaworld():
    """Import and return ``metaworld`` (setting ``MUJOCO_GL=egl`` unless set), or fail naming the extra."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import metaworld
        import metaworld.env_dict  # noqa: F401
        import metaworld.policies  # noqa: F401
    except ImportError as e:
        raise ImportError(f"the Meta-World benchmark needs the optional extra {EXTRA} "
                          f"(pip install '{EXTRA}', i.e. metaworld==3.1.1): {e}") from e
    return metaworld


_LIVE: "weakref.WeakSet[MetaWorldEnv]" = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_live() -> None:
    for env in list(_LIVE):
        env.close()


def _track(env) -> None:
    """Close rendering envs at exit before the GL display goes (else every context's teardown raises noisily)."""
    global _ATEXIT_REGISTERED
    _LIVE.add(env)
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_live)
        _ATEXIT_REGISTERED = True


def _check_task(task: str, names) -> str:
    if task not in names:
        raise ValueError(f"unknown Meta-World task {task!r}; v3 names look like 'reach-v3' (qwc's set: {TASKS})")
    return task


class MetaWorldEnv:
    """One MT1 task, goal observable, with seeded resets and small corner-camera frames."""

    def __init__(self, task: str, img: int = IMG, camera: str = CAMERA, render: bool = True,
                 max_steps: Optional[int] = None, shadows: bool = False):
        mw = require_metaworld()
        classes = mw.env_dict.ALL_V3_ENVIRONMENTS
        self.task = _check_task(task, classes)
        self.img, self.camera, self.rendering = int(img), camera, bool(render)
        env = classes[task](render_mode="rgb_array" if render else None, camera_name=camera, width=self.img,
                            height=self.img)
        env._partially_observable = False          # MT1: the goal is part of the state
        del env.sawyer_observation_space           # cached for the partially observable layout at construction
        env._set_task_called = True
        env._freeze_rand_vec = False               # a new initial state at every reset ...
        env.seeded_rand_vec = True                 # ... drawn from env.np_random, i.e. from the episode seed
        self._env, self._closed = env, False
        if render:
            self._gl_setup(shadows)
        self.horizon = int(env.max_path_length if max_steps is None else max_steps)
        if not 0 < self.horizon <= env.max_path_length:
            raise ValueError(f"max_steps must be in [1, {env.max_path_length}] for {task}, got {max_steps}")
        self.t = 0
        self.state: Optional[np.ndarray] = None

    def reset(self, seed: int) -> Dict[str, np.ndarray]:
        self._env.seed(int(seed))
        self.state, _ = self._env.reset()
        self.t = 0
        return self.observe()

    def step(self, action, render: Optional[bool] = None):
        """Execute one action; returns ``(obs, reward, success, info)`` (``render`` as in :meth:`observe`)."""
        if self.state is None:
            raise RuntimeError(f"{self.task}: step() before reset()")
        if self.t >= self.horizon:
            raise RuntimeError(f"{self.task}: step() past the horizon ({self.horizon}); reset first")
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (ACTION_DIM,) or not np.isfinite(a).all():
            raise ValueError(f"{self.task}: expected a finite {ACTION_DIM}-d action, got {a}")
        self.state, reward, _, _, info = self._env.step(np.clip(a, -1.0, 1.0))
        self.t += 1
        return self.observe(render), float(reward), bool(info["success"]), info

    def _gl_setup(self, shadows: bool) -> None:
        import mujoco
        viewer = self._env.mujoco_renderer._get_viewer("rgb_array")    # gymnasium's off-screen viewer (cached)
        if not shadows:
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        _track(self)             # after the first GL context exists, so its atexit hook runs before EGL's teardown

    def render(self) -> np.ndarray:
        if not self.rendering:
            raise RuntimeError(f"{self.task}: env built with render=False")
        # gymnasium makes an env's GL context current only at creation; with several envs alive (a batch), or after
        # another env's context was freed, the current one may be a different env's or none: make this one current
        self._env.mujoco_renderer._get_viewer("rgb_array").make_context_current()
        frame = self._env.render()
        if frame is None or frame.shape != (self.img, self.img, 3) or frame.dtype != np.uint8:
            raise RuntimeError(f"{self.task}: unexpected frame from Meta-World: "
                               f"{None if frame is None else (frame.shape, frame.dtype)}")
        return np.ascontiguousarray(frame[::-1, ::-1])   # the corner camera's image is turned by 180 degrees

    def observe(self, render: Optional[bool] = None) -> Dict[str, np.ndarray]:
        """``{"state", "proprio", "t"}`` plus ``"image"`` when rendering (``render=None``: as the env was built)."""
        s = np.asarray(self.state, np.float64)
        obs = {"state": s, "proprio": s[:PROPRIO_DIM].astype(np.float32), "t": np.int64(self.t)}
        if self.rendering if render is None else render:
            obs["image"] = self.render()
        return obs

    def close(self) -> None:
        """Free the GL resources in this env's own context (not in whichever is current), then close the env."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        viewer = getattr(self._env.mujoco_renderer, "_viewers", {}).get("rgb_array")
        if viewer is not None and getattr(viewer, "con", None) is not None:
            # MjrContext frees its GL objects by id in the *current* context when garbage-collected; left to the
            # collector it would delete a newer env's framebuffers (seen: all-black frames from the next env)
            viewer.make_context_current()
            viewer.con.free()
        self._env.close()

    def __del__(self):
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class MetaWorldBatch:
    """A list of :class:`MetaWorldEnv` of one task stepped in lockstep, so a batched policy can drive them.

    Observations are stacked (``image [B, H, W, 3]``, ``proprio [B, 4]``, ``state [B, 39]``, ``t [B]``). Episodes that
    have succeeded or reached the horizon are frozen: not stepped again, their last observation and flags kept.
    """

    def __init__(self, task: str, n: int, img: int = IMG, camera: str = CAMERA, render: bool = True,
                 max_steps: Optional[int] = None, shadows: bool = False):
        if n < 1:
            raise ValueError(f"batch size must be >= 1, got {n}")
        self.task = task
        self.envs = [MetaWorldEnv(task, img, camera, render, max_steps, shadows) for _ in range(n)]
        self.horizon = self.envs[0].horizon
        self.success = np.zeros(n, bool)
        self.steps_to_success = np.full(n, -1, np.int64)
        self._last = None

    def __len__(self) -> int:
        return len(self.envs)

    @property
    def done(self) -> np.ndarray:
        return self.success | np.array([e.t >= e.horizon for e in self.envs])

    def reset(self, seeds: Sequence[int]) -> Dict[str, np.ndarray]:
        if len(seeds) != len(self.envs):
            raise ValueError(f"{len(seeds)} seeds for a batch of {len(self.envs)}")
        self.success[:] = False
        self.steps_to_success[:] = -1
        self._last = [e.reset(s) for e, s in zip(self.envs, seeds)]
        return self._stack()

    def step(self, actions, render: Optional[bool] = None):
        """Step the live episodes; returns ``(obs, reward [B], success [B], done [B])`` (reward 0 where frozen).

        ``render=False`` skips rendering for this step (the obs then has no ``"image"``; frames cost ~80 ms each).
        """
        if self._last is None:
            raise RuntimeError("MetaWorldBatch.step() before reset()")
        actions = np.asarray(actions, np.float32)
        if actions.shape != (len(self.envs), ACTION_DIM):
            raise ValueError(f"expected actions [{len(self.envs)}, {ACTION_DIM}], got {actions.shape}")
        reward = np.zeros(len(self.envs), np.float32)
        live = ~self.done
        for i, env in enumerate(self.envs):
            if live[i]:
                self._last[i], reward[i], ok, _ = env.step(actions[i], render=render)
                if ok:
                    self.success[i] = True
                    self.steps_to_success[i] = env.t
            elif (env.rendering if render is None else render) and "image" not in self._last[i]:
                self._last[i] = env.observe(render=True)          # frozen: its frame does not change
        return self._stack(render), reward, self.success.copy(), self.done

    def close(self) -> None:
        for e in self.envs:
            e.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _stack(self, render: Optional[bool] = None) -> Dict[str, np.ndarray]:
        keys = [k for k in self._last[0] if k != "image" or (self.envs[0].rendering if render is None else render)]
        return {k: np.stack([o[k] for o in self._last]) for k in keys}


class ExpertPolicy:
    """Meta-World's scripted policy for ``task``, batched: ``state [B, 39]`` (or an obs dict) -> actions [B, 4]."""

    def __init__(self, task: str):
        mw = require_metaworld()
        self.task = _check_task(task, mw.policies.ENV_POLICY_MAP)
        self._policy = mw.policies.ENV_POLICY_MAP[task]()

    def __call__(self, obs) -> np.ndarray:
        states = np.asarray(obs["state"] if isinstance(obs, dict) else obs, np.float64)
        if states.ndim != 2 or states.shape[1] != STATE_DIM:
            raise ValueError(f"expert expects states [B, {STATE_DIM}], got {states.shape}")
        with warnings.catch_warnings():     # its gains exceed 1 by design ("Constant(s) may be too high"); clipped here
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            actions = np.stack([self._policy.get_action(s) for s in states])
        return np.clip(actions, -1.0, 1.0).astype(np.float32)


def rollout(batch: MetaWorldBatch, policy, seeds: Sequence[int], render: Optional[bool] = None) -> Dict:
    """Run ``policy(obs) -> actions [B, 4]`` from ``seeds`` until every episode is done; returns outcomes."""
    obs = batch.reset(seeds)
    while not batch.done.all():
        obs = batch.step(policy(obs), render=render)[0]
    return {"success": batch.success.copy(), "steps_to_success": batch.steps_to_success.copy()}
