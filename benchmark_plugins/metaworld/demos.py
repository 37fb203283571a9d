"""Meta-World expert demonstrations, regenerated from seeds and stored compactly (extra ``qwc[metaworld]``).

:func:`collect_demos` runs Meta-World's scripted policy for one task from each seed, all seeds in lockstep
(:class:`~qwc.benchmark_plugins.metaworld.env.MetaWorldBatch`), until success or the horizon. :class:`MetaWorldDemos` is the
flat record, laid out like push2d's :class:`qwc.benchmark_plugins.push2d.demos.Demos`: trajectory ``i`` has ``T_i`` actions, ``T_i + 1``
observations (proprio, states), and frames only at ``t % frame_stride == 0`` (``T_i // frame_stride + 1`` of them, the
costly part: a frame takes tens of ms to render on a CPU); everything is concatenated along time with per-trajectory
offsets and saved to one compressed ``.npz``. The actions stored are the ones executed (the expert's, clipped to the
action space), so a trajectory replays from its seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence

import numpy as np

from .env import ACTION_DIM, CAMERA, IMG, PROPRIO_DIM, STATE_DIM, ExpertPolicy, MetaWorldBatch

__all__ = ["MetaWorldDemos", "collect_demos", "DEMO_FORMAT_VERSION"]

DEMO_FORMAT_VERSION = 1


@dataclass
class MetaWorldDemos:
    task: str
    frame_stride: int
    ids: np.ndarray               # [N] int64, 0..N-1 in collection order
    seeds: np.ndarray             # [N] int64 episode seeds
    lengths: np.ndarray           # [N] int64 T_i
    success: np.ndarray           # [N] bool
    steps_to_success: np.ndarray  # [N] int64, -1 if failed
    proprio: np.ndarray           # [sum(T_i + 1), 4] float32
    states: np.ndarray            # [sum(T_i + 1), 39] float32 Meta-World state (what the expert acts on)
    actions: np.ndarray           # [sum T_i, 4] float32 executed actions
    frames: np.ndarray            # [sum F_i, H, W, 3] uint8, F_i = T_i // frame_stride + 1

    act_offsets: np.ndarray = field(init=False)
    obs_offsets: np.ndarray = field(init=False)
    frame_offsets: np.ndarray = field(init=False)

    def __post_init__(self):
        L = np.asarray(self.lengths, np.int64)
        self.act_offsets = np.concatenate([[0], np.cumsum(L)]).astype(np.int64)
        self.obs_offsets = np.concatenate([[0], np.cumsum(L + 1)]).astype(np.int64)
        self.frame_offsets = np.concatenate([[0], np.cumsum(L // self.frame_stride + 1)]).astype(np.int64)
        want = {"actions": (self.act_offsets[-1], ACTION_DIM), "proprio": (self.obs_offsets[-1], PROPRIO_DIM),
                "states": (self.obs_offsets[-1], STATE_DIM)}
        for name, shape in want.items():
            if getattr(self, name).shape != tuple(int(x) for x in shape):
                raise ValueError(f"MetaWorldDemos.{name}: shape {getattr(self, name).shape}, expected {shape}")
        if self.frames.shape[0] != int(self.frame_offsets[-1]) or self.frames.dtype != np.uint8:
            raise ValueError(f"MetaWorldDemos.frames: {self.frames.shape} {self.frames.dtype}, expected "
                             f"{int(self.frame_offsets[-1])} uint8 frames")

    def __len__(self) -> int:
        return len(self.seeds)

    def trajectory(self, i: int) -> Dict[str, np.ndarray]:
        a0, a1 = self.act_offsets[i:i + 2]
        o0, o1 = self.obs_offsets[i:i + 2]
        f0, f1 = self.frame_offsets[i:i + 2]
        return {"id": int(self.ids[i]), "seed": int(self.seeds[i]), "success": bool(self.success[i]),
                "frames": self.frames[f0:f1], "frame_t": np.arange(f1 - f0) * self.frame_stride,
                "proprio": self.proprio[o0:o1], "states": self.states[o0:o1], "actions": self.actions[a0:a1]}

    def save(self, path: str) -> None:
        np.savez_compressed(path, format_version=np.int64(DEMO_FORMAT_VERSION), task=np.array(self.task),
                            frame_stride=np.int64(self.frame_stride), ids=self.ids, seeds=self.seeds,
                            lengths=self.lengths, success=self.success, steps_to_success=self.steps_to_success,
                            proprio=self.proprio, states=self.states, actions=self.actions, frames=self.frames)

    @staticmethod
    def load(path: str) -> "MetaWorldDemos":
        with np.load(path, allow_pickle=False) as z:
            ver = int(z["format_version"])
            if ver != DEMO_FORMAT_VERSION:
                raise ValueError(f"{path}: Meta-World demo format version {ver}, expected {DEMO_FORMAT_VERSION}")
            kw = {k: z[k] for k in z.files if k not in ("format_version", "task", "frame_stride")}
            return MetaWorldDemos(task=str(z["task"]), frame_stride=int(z["frame_stride"]), **kw)


def collect_demos(task: str, seeds: Sequence[int], frame_stride: int = 1, img: int = IMG, camera: str = CAMERA,
                  max_steps: Optional[int] = None, shadows: bool = False) -> MetaWorldDemos:
    """Expert demonstrations of ``task`` from ``seeds`` (lockstep), frames every ``frame_stride`` steps."""
    seeds = [int(s) for s in seeds]
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    if len(set(seeds)) != len(seeds):
        raise ValueError("collect_demos: duplicate seeds")
    n = len(seeds)
    expert = ExpertPolicy(task)
    with MetaWorldBatch(task, n, img=img, camera=camera, render=True, max_steps=max_steps, shadows=shadows) as batch:
        obs = batch.reset(seeds)
        states, frames, actions = [[obs["state"][i]] for i in range(n)], [[obs["image"][i]] for i in range(n)], \
            [[] for _ in range(n)]
        t = 0
        while not batch.done.all():
            live = ~batch.done
            act = expert(obs)
            t += 1
            obs = batch.step(act, render=t % frame_stride == 0)[0]
            for i in np.flatnonzero(live):
                actions[i].append(act[i])
                states[i].append(obs["state"][i])
                if t % frame_stride == 0:
                    frames[i].append(obs["image"][i])
        success, steps = batch.success.copy(), batch.steps_to_success.copy()
    st = np.concatenate([np.stack(s) for s in states]).astype(np.float32)
    return MetaWorldDemos(
        task=task, frame_stride=int(frame_stride), ids=np.arange(n, dtype=np.int64),
        seeds=np.array(seeds, np.int64), lengths=np.array([len(a) for a in actions], np.int64), success=success,
        steps_to_success=steps, proprio=st[:, :PROPRIO_DIM].copy(), states=st,
        actions=np.concatenate([np.stack(a) if a else np.zeros((0, ACTION_DIM)) for a in actions]).astype(np.float32),
        frames=np.concatenate([np.stack(f) for f in frames]).astype(np.uint8))
