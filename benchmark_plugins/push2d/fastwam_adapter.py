"""Glue between the push2d benchmark and Fast-WAM: observation encoding, context, normalisation, policy, data.

This is the part of a deployed WAM that sits *outside* the quantized graph, like the real model's VAE and text
encoder: it is exact, deterministic and never quantized.

* Frames: uint8 ``[B, 64, 64, 3]`` (or ``[B, F, 64, 64, 3]``) -> latent ``[B, 48, F, 16, 16]`` by an exact, invertible
  4x4 space-to-depth (``pixel_unshuffle``), scaled affinely to [-1, 1] (``x / 127.5 - 1``). Channel ``c * 16 + 4 * i + j``
  of latent pixel ``(r, s)`` is colour ``c`` of image pixel ``(4 r + i, 4 s + j)``. :func:`decode_latents` inverts it
  bit-exactly. This matches the ``tiny`` Fast-WAM config (``latent_channels 48``, ``latent_h = latent_w = 16``); with
  its ``(1, 2, 2)`` patch one video token covers an 8x8-pixel tile at full resolution.
* Context: one fixed "text" embedding per task id, ``[text_len, text_dim]`` unit Gaussians from a seeded generator
  (the stand-in for a frozen text encoder applied to the task instruction).
* Proprio ``[agent_x, agent_y, vel_x, vel_y]``: positions mapped from [0, 1] to [-1, 1], velocities (already normalised
  actions) kept.
* Actions: the env's normalised displacements divided by :data:`ACTION_SCALE` for the model (roughly unit variance,
  matching the flow-matching noise), multiplied back for the env.

Data helpers: :func:`training_batch` turns push2d chunk examples (:meth:`qwc.benchmark_plugins.push2d.demos.ChunkDataset.get_batch` layout)
into the batch :meth:`FastWAMPlugin.loss` takes; :func:`calibration_set` regenerates the 32 calibration trajectories of
the paper's D_cal role from seeds (nothing big is bundled); :func:`make_policy_fn` wraps ``plugin.policy`` as a
:func:`qwc.benchmark_plugins.push2d.rollout` policy.
"""
from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..frames import LATENT_CHANNELS, LATENT_HW, SPACE_TO_DEPTH, decode_latents, encode_frames  # noqa: F401
from ..frames import model_device as _model_device
from . import IMG, TASKS, data_roles, get_task

__all__ = ["LATENT_CHANNELS", "LATENT_HW", "SPACE_TO_DEPTH", "ACTION_SCALE", "CONTEXT_SEED", "VIDEO_STRIDE",
           "encode_frames", "decode_latents", "task_context", "contexts_for", "normalize_proprio",
           "denormalize_proprio", "normalize_actions", "denormalize_actions", "policy_obs", "make_policy_fn",
           "training_batch", "chunk_examples", "chunk_example_index", "render_rows", "TRAIN_SEED_OFFSET",
           "collect_chunk_examples", "render_examples", "calibration_set", "CALIB_TASKS", "CALIB_POINTS"]

ACTION_SCALE = 0.75                            # env action = ACTION_SCALE * model action
CONTEXT_SEED = 0x7E57                          # seeds the per-task "text" embeddings
VIDEO_STRIDE = 8                               # chunk 16, 3 latent frames: future frames at t + 8 and t + 16
TRAIN_SEED_OFFSET = 1024                       # training demos use train_seeds(n, offset >= this): above every D_cal
CALIB_TASKS = ("push_short", "push_long")
CALIB_POINTS = 4                               # observation points per calibration trajectory


# --------------------------------------------------------------------------------------------------------------------
# Context, proprio, actions
# --------------------------------------------------------------------------------------------------------------------

def _text_shape(cfg_or_model):
    cfg = getattr(cfg_or_model, "cfg", cfg_or_model)
    return int(cfg.text_len), int(cfg.text_dim)


def task_context(task_id: int, text_len: int, text_dim: int) -> torch.Tensor:
    """The fixed "instruction embedding" of a push2d task id: [text_len, text_dim] seeded unit Gaussians."""
    g = torch.Generator().manual_seed(CONTEXT_SEED * 1000 + int(task_id))
    return torch.randn(text_len, text_dim, generator=g)


def contexts_for(task_ids, cfg_or_model) -> torch.Tensor:
    """[B] task ids (numpy or torch, any device) -> [B, text_len, text_dim] on the ids' device."""
    tl, td = _text_shape(cfg_or_model)
    table = torch.stack([task_context(t, tl, td) for t in range(len(TASKS))])
    if isinstance(task_ids, torch.Tensor):
        return table.to(task_ids.device)[task_ids.reshape(-1).long()]
    return table[torch.from_numpy(np.asarray(task_ids, np.int64).reshape(-1))]


def _float_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.float()
    return torch.from_numpy(np.array(x, np.float32))


def normalize_proprio(proprio) -> torch.Tensor:
    """[B, 4] [agent_x, agent_y, vel_x, vel_y] -> model proprio (positions to [-1, 1])."""
    p = _float_tensor(proprio).clone()
    p[..., :2] = p[..., :2] * 2.0 - 1.0
    return p


def denormalize_proprio(p: torch.Tensor) -> torch.Tensor:
    q = torch.as_tensor(p).clone().float()
    q[..., :2] = (q[..., :2] + 1.0) / 2.0
    return q


def normalize_actions(actions) -> torch.Tensor:
    return _float_tensor(actions) / ACTION_SCALE


def denormalize_actions(a: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(a).float() * ACTION_SCALE


# --------------------------------------------------------------------------------------------------------------------
# Policy
# --------------------------------------------------------------------------------------------------------------------

def policy_obs(obs: Dict[str, np.ndarray], cfg_or_model, device=None) -> Dict[str, torch.Tensor]:
    """push2d observation -> the dict FastWAMPlugin.policy takes (latent [B, 48, 1, 16, 16], context, proprio)."""
    out = {"latent": encode_frames(obs["image"]), "context": contexts_for(obs["task_id"], cfg_or_model),
           "proprio": normalize_proprio(obs["proprio"])}
    if device is not None:
        out = {k: v.to(device) for k, v in out.items()}
    return out


def make_policy_fn(plugin, model, seed: int = 42) -> Callable[[Dict[str, np.ndarray]], np.ndarray]:
    """A :func:`qwc.benchmark_plugins.push2d.rollout` policy: obs -> action chunks [B, H, 2] (float64, env units).

    Every call runs ``plugin.policy(model, ..., seed=seed)`` (one video prefill + the action denoising loop, each network
    call inside its step context), so the sampling noise is the same at every replan, as in the released loop.
    """
    cfg = model.cfg

    def policy_fn(obs):
        o = policy_obs(obs, cfg, _model_device(model))
        with torch.no_grad():
            chunk = plugin.policy(model, o, seed=seed)
        return denormalize_actions(chunk).double().cpu().numpy()

    return policy_fn


# --------------------------------------------------------------------------------------------------------------------
# Training batches and calibration trajectories
# --------------------------------------------------------------------------------------------------------------------

def training_batch(chunk_examples: Dict[str, np.ndarray], cfg=None, device=None) -> Dict[str, torch.Tensor]:
    """Chunk examples (ChunkDataset.get_batch layout: frames [B, n_hist, 64, 64, 3], future_frames [B, F-1, ...],
    proprio [B, 4], actions [B, H, 2], task_id [B]) -> the batch ``FastWAMPlugin.loss`` takes:
    video [B, 48, F, 16, 16] (frame 0 the current observed frame, 1.. the future frames at the chunk's video
    timesteps), actions [B, H, 2] (normalised), context [B, text_len, text_dim], proprio [B, 4] (normalised)."""
    if cfg is None:
        from qwc.arch_plugins.fastwam.plugin import CONFIGS
        cfg = CONFIGS["tiny"]
    cfg = getattr(cfg, "cfg", cfg)
    ex = chunk_examples
    if isinstance(ex["frames"], torch.Tensor):
        frames = torch.cat([ex["frames"][:, -1:], ex["future_frames"]], dim=1)
    else:
        frames = torch.from_numpy(np.concatenate([np.asarray(ex["frames"])[:, -1:], np.asarray(ex["future_frames"])],
                                                 axis=1))
    if device is not None:
        frames = frames.to(device, non_blocking=True)
    if frames.shape[1] != cfg.latent_frames:
        raise ValueError(f"training_batch: {frames.shape[1]} frames (1 observed + {frames.shape[1] - 1} future), the "
                         f"config has latent_frames={cfg.latent_frames}")
    actions = normalize_actions(ex["actions"])
    if actions.shape[1] != cfg.chunk:
        raise ValueError(f"training_batch: action chunks of {actions.shape[1]}, the config has chunk={cfg.chunk}")
    batch = {"video": encode_frames(frames), "actions": actions, "context": contexts_for(ex["task_id"], cfg),
             "proprio": normalize_proprio(ex["proprio"])}
    if device is not None:
        batch = {k: v.to(device) for k, v in batch.items()}
    return batch


def chunk_example_index(demos, traj: Sequence[int], t: Sequence[int], horizon: int = 16,
                        video_stride: int = VIDEO_STRIDE) -> Dict[str, np.ndarray]:
    """Index part of :func:`chunk_examples`: ``rows`` [n, 1 + horizon // video_stride] (rows of ``demos.states`` /
    ``demos.proprio`` of the observed and the future frames), ``actions`` [n, horizon, 2], ``action_mask``,
    ``proprio`` [n, 4]."""
    d = demos
    traj = np.asarray(traj, np.int64)
    t = np.asarray(t, np.int64)
    n_fut = horizon // video_stride
    T = d.lengths[traj]
    times = np.minimum(t[:, None] + video_stride * np.arange(n_fut + 1)[None], T[:, None])     # [n, 1 + n_fut]
    rows = d.obs_offsets[traj][:, None] + times
    ar = np.arange(horizon)
    mask = (t[:, None] + ar[None]) < T[:, None]
    idx = np.where(mask, d.act_offsets[traj][:, None] + t[:, None] + ar[None], 0)
    acts = np.where(mask[..., None], d.actions[idx], 0.0).astype(np.float32)
    return {"rows": rows, "actions": acts, "action_mask": mask, "proprio": d.proprio[rows[:, 0]]}


def render_rows(demos, rows) -> np.ndarray:
    """Frames [*rows.shape, 64, 64, 3] of the given rows of ``demos.states`` (rendered, not stored)."""
    from . import render
    d = demos
    rows = np.asarray(rows, np.int64)
    K = d.goals.shape[1]
    traj = np.searchsorted(d.obs_offsets, rows.reshape(-1), side="right") - 1
    st = d.states[rows.reshape(-1)].astype(np.float64)
    imgs = render(st[:, :2], st[:, 2:].reshape(-1, K, 2), d.goals[traj].astype(np.float64))
    return imgs.reshape(*rows.shape, IMG, IMG, 3)


def chunk_examples(demos, traj: Sequence[int], t: Sequence[int], horizon: int = 16,
                   video_stride: int = VIDEO_STRIDE) -> Dict[str, np.ndarray]:
    """Chunk examples (ChunkDataset.get_batch layout, n_hist = 1) at arbitrary (trajectory, time) pairs, rendering the
    frames from the demos' stored states, so demos collected without frames (a large frame_stride) still work.

    Future frames sit at t + video_stride * (j + 1), clamped to the trajectory's end; actions past the end are zero
    (the agent stands still) with ``action_mask`` False."""
    ix = chunk_example_index(demos, traj, t, horizon, video_stride)
    imgs = render_rows(demos, ix["rows"])
    n = len(ix["rows"])
    return {"frames": imgs[:, :1], "future_frames": imgs[:, 1:], "proprio": ix["proprio"], "actions": ix["actions"],
            "action_mask": ix["action_mask"], "task_id": np.full(n, demos.task_id, np.int64),
            "traj": np.asarray(traj, np.int64).copy(), "t": np.asarray(t, np.int64).copy()}


def collect_chunk_examples(task, seeds: Sequence[int], noise_std=0.0, horizon: int = 16,
                           video_stride: int = VIDEO_STRIDE, progress: bool = False,
                           driver: Optional[Callable[[Dict[str, np.ndarray]], np.ndarray]] = None,
                           execute_steps: int = 8) -> Dict[str, np.ndarray]:
    """DART-style data with *expert-chunk* labels, as flat per-example arrays (one example per visited state).

    The trajectories are run like :func:`qwc.benchmark_plugins.push2d.demos.collect_demos` (executed action = clean expert action +
    N(0, noise_std^2), clipped; the same per-seed noise streams), but every visited state is labelled with the chunk
    the scripted expert would execute *open loop from that exact state* (``horizon`` clean expert steps simulated from a
    copy of the full state), and the future frames are the states of that clean rollout at ``t + video_stride * j``.
    So the label is a deterministic function of the state (a trajectory's own later labels are not: they answer the
    noise injected after t). With ``noise_std = 0`` the labels equal the demo's own next actions.

    With a ``driver`` (a :func:`qwc.benchmark_plugins.push2d.rollout` chunk policy, e.g. :func:`make_policy_fn` of the model being
    trained) the executed actions are the driver's instead of the expert's, in the released loop's rhythm (a chunk
    every ``execute_steps`` steps, called on the whole batch), plus the same noise: DAgger, the states the *learner*
    visits, labelled by the expert. ``success`` / ``lengths`` then describe the driver's episodes.

    Returns ``state`` [M, 2 + 2K] (agent xy, puck xys at t), ``future_states`` [M, F-1, 2 + 2K], ``goals`` [M, K, 2],
    ``proprio`` [M, 4], ``actions`` [M, horizon, 2], ``traj`` [M], ``t`` [M], ``task_id`` [M], and per trajectory
    ``seeds``, ``success``, ``lengths``."""
    from .demos import _NOISE_TAG
    from . import _clip_norm, expert_action, initial_states, step_state
    spec = get_task(task)
    seeds = [int(x) for x in seeds]
    n = len(seeds)
    noise = np.broadcast_to(np.asarray(noise_std, np.float64), (n,)).copy()
    rngs = [np.random.default_rng([s_, _NOISE_TAG]) for s_ in seeds]
    state = initial_states(seeds, spec)
    K = spec.num_pucks
    snap = lambda st: np.concatenate([st.agent, st.pucks.reshape(len(st.agent), 2 * K)], axis=1).astype(np.float32)
    n_fut = horizon // video_stride
    rec = {k: [] for k in ("state", "future_states", "proprio", "actions", "traj", "t")}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=spec.max_steps, desc=f"expert-chunk data {spec.name} N={n}", leave=False)
    t = 0
    while t < spec.max_steps and not state.done.all():
        live = np.flatnonzero(~state.done)
        sub = state.select(live)
        sim, acts, fut = sub.copy(), [], []
        for k in range(horizon):
            a = expert_action(sim)
            acts.append(a)
            sim = step_state(sim, a)
            if (k + 1) % video_stride == 0:
                fut.append(snap(sim))
        rec["state"].append(snap(sub))
        rec["future_states"].append(np.stack(fut[:n_fut], axis=1))
        rec["proprio"].append(np.concatenate([sub.agent, sub.vel], axis=1).astype(np.float32))
        rec["actions"].append(np.stack(acts, axis=1).astype(np.float32))
        rec["traj"].append(live)
        rec["t"].append(np.full(len(live), t))
        if driver is None:
            label = expert_action(state)
        else:
            if t % execute_steps == 0:
                chunk = np.asarray(driver(_driver_obs(state, spec)), np.float64)
                if chunk.shape[:1] + chunk.shape[2:] != (n, 2) or chunk.shape[1] < execute_steps:
                    raise ValueError(f"collect_chunk_examples: driver returned chunks of shape {chunk.shape}; "
                                     f"expected [{n}, >= {execute_steps}, 2]")
            label = chunk[:, t % execute_steps]
        eps = np.stack([r.standard_normal(2) for r in rngs])
        state = step_state(state, _clip_norm(label + noise[:, None] * eps))
        t += 1
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    out = {k: np.concatenate(v) for k, v in rec.items()}
    out["goals"] = state.goals[out["traj"]].astype(np.float32)
    out["task_id"] = np.full(len(out["traj"]), spec.task_id, np.int64)
    out.update(seeds=np.asarray(seeds, np.int64), success=state.success.copy(), lengths=state.t.copy())
    return out


def _driver_obs(state, spec) -> Dict[str, np.ndarray]:
    """The observation a rollout policy sees (Push2DEnv.observe's fields, ``frames`` with one frame)."""
    from . import render
    img = render(state.agent, state.pucks, state.goals)
    return {"image": img, "frames": img[:, None], "proprio": np.concatenate([state.agent, state.vel], 1).astype(np.float32),
            "task_id": np.full(state.batch_size, spec.task_id, np.int64), "t": state.t.copy(), "active": ~state.done}


def render_examples(ex: Dict[str, np.ndarray], idx=None) -> Dict[str, np.ndarray]:
    """Chunk examples (``training_batch`` layout) from :func:`collect_chunk_examples` arrays, frames rendered."""
    from . import render
    idx = np.arange(len(ex["traj"])) if idx is None else np.asarray(idx)
    st = np.concatenate([ex["state"][idx][:, None], ex["future_states"][idx]], axis=1).astype(np.float64)
    n, f = st.shape[:2]
    K = ex["goals"].shape[1]
    goals = np.repeat(ex["goals"][idx].astype(np.float64)[:, None], f, axis=1)
    imgs = render(st[..., :2].reshape(-1, 2), st[..., 2:].reshape(-1, K, 2), goals.reshape(-1, K, 2))
    imgs = imgs.reshape(n, f, IMG, IMG, 3)
    return {"frames": imgs[:, :1], "future_frames": imgs[:, 1:], "proprio": ex["proprio"][idx],
            "actions": ex["actions"][idx], "task_id": ex["task_id"][idx]}


def calibration_points(length: int, points: int = CALIB_POINTS) -> np.ndarray:
    """Observation times of a calibration trajectory of ``length`` actions: evenly spaced over [0, length)."""
    return np.unique(np.floor(np.arange(points) * length / points).astype(np.int64))


def calibration_set(plugin, model, n: int = 32, protocol_seed: int = 42, tasks: Sequence[str] = CALIB_TASKS,
                    points: int = CALIB_POINTS) -> list:
    """The paper's D_cal: ``n`` calibration trajectories from clean expert demonstrations of the D_cal seeds of
    ``data_roles(protocol_seed, n_cal=n)`` (trajectory i on task ``tasks[i % len(tasks)]``), regenerated from seeds.

    Same dict format as ``FastWAMPlugin.calibration_set``: ``id``, ``seed``, ``video`` [P, 48, F, 16, 16], ``actions``
    [P, chunk, 2], ``context`` [P, text_len, text_dim], ``proprio`` [P, 4], where the P observation points of a
    trajectory are its leading batch dim (``plugin.trajectory_obs`` takes frame 0 of each as the policy input)."""
    from .demos import collect_demos
    cfg = model.cfg
    cal = data_roles(protocol_seed, n_cal=n).cal
    horizon, vstride = cfg.chunk, cfg.chunk // max(cfg.latent_frames - 1, 1)
    by_task: Dict[str, list] = {}
    for i, seed in enumerate(cal):
        by_task.setdefault(get_task(tasks[i % len(tasks)]).name, []).append((i, seed))
    out = [None] * len(cal)
    for task, items in by_task.items():
        demos = collect_demos(task, [s for _, s in items], noise_std=0.0, frame_stride=10 ** 6)
        for j, (i, seed) in enumerate(items):
            ts = calibration_points(int(demos.lengths[j]), points)
            ex = chunk_examples(demos, np.full(len(ts), j), ts, horizon=horizon, video_stride=vstride)
            b = training_batch(ex, cfg)
            out[i] = {"id": i, "seed": int(seed), **b}
    return out


def held_out_obs(task: str, protocol_seed: int, trajectories: int):
    """Observation batch at held-out states: clean expert demos of the D_val seeds, 4 points per trajectory; with
    the expert's clean chunks there (float64, env units)."""
    from .demos import collect_demos
    seeds = data_roles(protocol_seed, n_val=trajectories).val
    demos = collect_demos(task, seeds, noise_std=0.0, frame_stride=10 ** 6)
    tr, ts = [], []
    for i in range(len(demos)):
        t = calibration_points(int(demos.lengths[i]))
        tr.append(np.full(len(t), i))
        ts.append(t)
    ex = chunk_examples(demos, np.concatenate(tr), np.concatenate(ts))
    obs = {"image": ex["frames"][:, 0], "proprio": ex["proprio"], "task_id": ex["task_id"], "t": ex["t"]}
    return obs, ex["actions"].astype(np.float64)


def held_out_chunks(plugin, model, task: str, protocol_seed: int, trajectories: int, noise_seed: int = 42):
    """(model actions, expert actions, states): the policy at 4 points of each clean expert demo of the D_val seeds."""
    obs, expert = held_out_obs(task, protocol_seed, trajectories)
    return make_policy_fn(plugin, model, seed=noise_seed)(obs), expert, len(expert)
