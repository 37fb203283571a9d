"""push2d demonstrations (DART-style) and action-chunk training examples.

:func:`collect_demos` runs the scripted expert on a batch of initial-state seeds in lockstep.
With ``noise_std > 0`` the *executed* action is the clean expert action plus Gaussian noise
(DART, Laskey et al. 2017), while the *label* stored is the clean expert action at the visited
state; the trajectories therefore visit perturbed states and record how the expert recovers from
them, which is what a closed-loop imitation policy needs. The noise stream of each trajectory is
keyed by (seed, noise tag) only, so a trajectory does not depend on which other seeds were
collected with it.

Storage (:class:`Demos`) is a flat, compact record: trajectory ``i`` has ``T_i`` steps,
observations at t = 0..T_i (T_i + 1 entries: proprio, states) and actions at t = 0..T_i-1;
frames are kept for t % frame_stride == 0 only. Everything concatenates along time with
per-trajectory offsets, and saves to / loads from one compressed ``.npz``.

:class:`ChunkDataset` turns demos into WAM training examples at time t: a short frame history,
proprio, the next H expert actions (zero-padded past the end, with a mask) and the future frames
at the chunk's video timesteps (for the video-prediction loss).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Union

import numpy as np

from . import Push2DEnv, crude_action, expert_action, get_task, _clip_norm

__all__ = ["Demos", "collect_demos", "ChunkDataset", "DEMO_FORMAT_VERSION"]

DEMO_FORMAT_VERSION = 1
_NOISE_TAG = 0xDA27


@dataclass
class Demos:
    """Flat record of N trajectories (see module docstring for the layout)."""

    task: str
    frame_stride: int
    ids: np.ndarray            # [N] int64 trajectory ids (0..N-1 in collection order)
    seeds: np.ndarray          # [N] int64 initial-state seeds
    lengths: np.ndarray        # [N] int64 T_i (number of actions)
    noise_std: np.ndarray      # [N] float32 executed-action noise scale
    success: np.ndarray        # [N] bool
    steps_to_success: np.ndarray  # [N] int64, -1 if failed
    final_dist: np.ndarray     # [N] float32
    proprio: np.ndarray        # [sum(T_i+1), 4] float32
    states: np.ndarray         # [sum(T_i+1), 2+2K] float32 (agent xy, puck xys) for probes/debugging
    actions: np.ndarray        # [sum T_i, 2] float32 clean expert labels
    exec_actions: np.ndarray   # [sum T_i, 2] float32 actions actually executed
    frames: np.ndarray         # [sum F_i, 64, 64, 3] uint8, F_i = T_i // frame_stride + 1
    goals: np.ndarray          # [N, K, 2] float32

    # derived offsets
    obs_offsets: np.ndarray = field(init=False)
    act_offsets: np.ndarray = field(init=False)
    frame_offsets: np.ndarray = field(init=False)

    def __post_init__(self):
        L = self.lengths.astype(np.int64)
        self.act_offsets = np.concatenate([[0], np.cumsum(L)]).astype(np.int64)
        self.obs_offsets = np.concatenate([[0], np.cumsum(L + 1)]).astype(np.int64)
        self.frame_offsets = np.concatenate([[0], np.cumsum(L // self.frame_stride + 1)]).astype(np.int64)
        n_f = int(self.frame_offsets[-1])
        if self.frames.shape[0] != n_f or self.actions.shape[0] != int(self.act_offsets[-1]) \
                or self.proprio.shape[0] != int(self.obs_offsets[-1]):
            raise ValueError("Demos arrays are inconsistent with lengths / frame_stride")

    def __len__(self) -> int:
        return len(self.seeds)

    @property
    def task_id(self) -> int:
        return get_task(self.task).task_id

    def frame_at(self, i: int, t) -> np.ndarray:
        """Frame(s) of trajectory i at time(s) t, clamped to [0, last stored frame]."""
        t = np.clip(np.asarray(t), 0, int(self.lengths[i]))
        k = np.minimum(t // self.frame_stride, int(self.lengths[i]) // self.frame_stride)
        return self.frames[self.frame_offsets[i] + k]

    def trajectory(self, i: int) -> Dict[str, np.ndarray]:
        a0, a1 = self.act_offsets[i], self.act_offsets[i + 1]
        o0, o1 = self.obs_offsets[i], self.obs_offsets[i + 1]
        f0, f1 = self.frame_offsets[i], self.frame_offsets[i + 1]
        return {"id": int(self.ids[i]), "seed": int(self.seeds[i]), "success": bool(self.success[i]),
                "frames": self.frames[f0:f1], "frame_t": np.arange(f1 - f0) * self.frame_stride,
                "proprio": self.proprio[o0:o1], "states": self.states[o0:o1],
                "actions": self.actions[a0:a1], "exec_actions": self.exec_actions[a0:a1],
                "goals": self.goals[i]}

    def save(self, path: str) -> None:
        np.savez_compressed(
            path, format_version=np.int64(DEMO_FORMAT_VERSION), task=np.array(self.task),
            frame_stride=np.int64(self.frame_stride), ids=self.ids, seeds=self.seeds, lengths=self.lengths,
            noise_std=self.noise_std, success=self.success, steps_to_success=self.steps_to_success,
            final_dist=self.final_dist, proprio=self.proprio, states=self.states, actions=self.actions,
            exec_actions=self.exec_actions, frames=self.frames, goals=self.goals)

    @staticmethod
    def load(path: str) -> "Demos":
        with np.load(path, allow_pickle=False) as z:
            ver = int(z["format_version"])
            if ver != DEMO_FORMAT_VERSION:
                raise ValueError(f"{path}: demo format version {ver}, expected {DEMO_FORMAT_VERSION}")
            kw = {k: z[k] for k in z.files if k not in ("format_version", "task", "frame_stride")}
            return Demos(task=str(z["task"]), frame_stride=int(z["frame_stride"]), **kw)


def collect_demos(task, seeds: Sequence[int], noise_std: Union[float, Sequence[float]] = 0.0,
                  frame_stride: int = 1, max_steps: Optional[int] = None, quant_levels: Optional[int] = None,
                  progress: bool = False) -> Demos:
    """Run the scripted expert from each seed (batched, lockstep) and record demonstrations.

    ``noise_std`` (scalar or one per seed): executed action = clean expert action + N(0, s^2)
    (clipped to norm 1); the stored label is the clean expert action. Episodes end at success or
    the task horizon (or ``max_steps``). ``quant_levels`` additionally degrades the executed action
    (for building deliberately crude data; labels stay clean).
    """
    spec = get_task(task)
    seeds = [int(s) for s in seeds]
    N = len(seeds)
    if frame_stride < 1:
        raise ValueError("frame_stride must be >= 1")
    noise = np.broadcast_to(np.asarray(noise_std, np.float64), (N,)).copy()
    horizon = spec.max_steps if max_steps is None else int(max_steps)
    env = Push2DEnv(spec, N)
    obs = env.reset(seeds)
    rngs = [np.random.default_rng([s, _NOISE_TAG]) for s in seeds]
    K = spec.num_pucks

    def snap(st):
        return np.concatenate([st.agent, st.pucks.reshape(N, 2 * K)], axis=1).astype(np.float32)

    imgs, props, states, acts, execs, alive = [obs["image"]], [obs["proprio"]], [snap(env.state)], [], [], []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=horizon, desc=f"demos {spec.name} N={N}", leave=False)
    t = 0
    while t < horizon and not env.state.done.all():
        live = ~env.state.done
        label = expert_action(env.state)
        eps = np.stack([r.standard_normal(2) for r in rngs])     # per-trajectory stream
        ex = label + noise[:, None] * eps
        if quant_levels is not None:
            ex = crude_action(ex, 0.0, quant_levels)
        ex = _clip_norm(ex)
        obs, _, _, _ = env.step(ex)
        t += 1
        acts.append(label.astype(np.float32))
        execs.append(ex.astype(np.float32))
        alive.append(live)
        imgs.append(obs["image"] if t % frame_stride == 0 else None)
        props.append(obs["proprio"])
        states.append(snap(env.state))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    s = env.state
    lengths = s.t.astype(np.int64)
    P_, S_, A_, E_, F_ = [], [], [], [], []
    for i in range(N):
        T = int(lengths[i])
        P_.append(np.stack([props[j][i] for j in range(T + 1)]))
        S_.append(np.stack([states[j][i] for j in range(T + 1)]))
        A_.append(np.stack([acts[j][i] for j in range(T)]) if T else np.zeros((0, 2), np.float32))
        E_.append(np.stack([execs[j][i] for j in range(T)]) if T else np.zeros((0, 2), np.float32))
        F_.append(np.stack([imgs[j][i] for j in range(0, T + 1, frame_stride)]))
    d = s.distances()
    return Demos(task=spec.name, frame_stride=int(frame_stride), ids=np.arange(N, dtype=np.int64),
                 seeds=np.asarray(seeds, np.int64), lengths=lengths, noise_std=noise.astype(np.float32),
                 success=s.success.copy(), steps_to_success=s.steps_to_success.copy(),
                 final_dist=d.mean(-1).astype(np.float32), proprio=np.concatenate(P_),
                 states=np.concatenate(S_), actions=np.concatenate(A_), exec_actions=np.concatenate(E_),
                 frames=np.concatenate(F_), goals=s.goals.astype(np.float32))


class ChunkDataset:
    """Action-chunk / video-prediction training examples from :class:`Demos` (lazy, numpy).

    Example at (trajectory i, time t), t a multiple of ``demos.frame_stride``:

    * ``frames``        [n_hist, 64, 64, 3] uint8: frames at t - (n_hist-1-j)*hist_stride (oldest..
      current; clamped at 0) -- same layout as ``rollout(..., n_hist, hist_stride)`` passes.
    * ``proprio``       [4] float32 at t.
    * ``actions``       [H, 2] float32 expert labels a_t..a_{t+H-1}; zero past the end of the
      trajectory (the agent stays still), ``action_mask`` [H] marks real steps.
    * ``future_frames`` [H // video_stride, 64, 64, 3] uint8 at t + video_stride*(j+1) (clamped to
      the last frame): the chunk's video timesteps.
    * ``task_id``, ``traj``, ``t``.

    ``hist_stride`` and ``video_stride`` must be multiples of the demos' frame_stride.
    ``successful_only`` drops failed trajectories (default True).
    """

    def __init__(self, demos: Demos, horizon: int = 16, n_hist: int = 1, hist_stride: int = 4,
                 video_stride: int = 4, successful_only: bool = True, t_stride: Optional[int] = None):
        k = demos.frame_stride
        if hist_stride % k or video_stride % k:
            raise ValueError(f"hist_stride/video_stride must be multiples of frame_stride={k}")
        if horizon % video_stride:
            raise ValueError("horizon must be a multiple of video_stride")
        t_stride = k if t_stride is None else t_stride
        if t_stride % k:
            raise ValueError("t_stride must be a multiple of frame_stride")
        self.demos, self.horizon, self.n_hist = demos, horizon, n_hist
        self.hist_stride, self.video_stride = hist_stride, video_stride
        trajs, times = [], []
        for i in range(len(demos)):
            if successful_only and not demos.success[i]:
                continue
            T = int(demos.lengths[i])
            ts = np.arange(0, T, t_stride)
            trajs.append(np.full(len(ts), i))
            times.append(ts)
        self.traj = np.concatenate(trajs).astype(np.int64) if trajs else np.zeros(0, np.int64)
        self.t = np.concatenate(times).astype(np.int64) if times else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.t)

    def get_batch(self, idx) -> Dict[str, np.ndarray]:
        d = self.demos
        idx = np.atleast_1d(np.asarray(idx))
        H, vs = self.horizon, self.video_stride
        hist_off = -(self.n_hist - 1 - np.arange(self.n_hist)) * self.hist_stride
        fut_off = vs * (np.arange(H // vs) + 1)
        frames, fut, prop, acts, mask = [], [], [], [], []
        for j in idx:
            i, t = int(self.traj[j]), int(self.t[j])
            T = int(d.lengths[i])
            frames.append(d.frame_at(i, t + hist_off))
            fut.append(d.frame_at(i, t + fut_off))
            prop.append(d.proprio[d.obs_offsets[i] + t])
            n = min(H, T - t)
            a = np.zeros((H, 2), np.float32)
            a[:n] = d.actions[d.act_offsets[i] + t: d.act_offsets[i] + t + n]
            m = np.zeros(H, bool)
            m[:n] = True
            acts.append(a)
            mask.append(m)
        return {"frames": np.stack(frames), "future_frames": np.stack(fut), "proprio": np.stack(prop),
                "actions": np.stack(acts), "action_mask": np.stack(mask),
                "task_id": np.full(len(idx), d.task_id, np.int64), "traj": self.traj[idx].copy(),
                "t": self.t[idx].copy()}

    def __getitem__(self, j) -> Dict[str, np.ndarray]:
        return {k: v[0] for k, v in self.get_batch([j]).items()}

    def sample(self, rng: np.random.Generator, batch_size: int) -> Dict[str, np.ndarray]:
        return self.get_batch(rng.integers(0, len(self), size=batch_size))
