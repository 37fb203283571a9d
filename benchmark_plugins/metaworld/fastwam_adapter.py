"""Glue between the Meta-World MT1 benchmark and Fast-WAM (extra ``qwc[metaworld]``): encoding, context, policy, data.

Like :mod:`qwc.benchmark_plugins.push2d.fastwam_adapter` (push2d) this is the exact, never-quantized part of a deployed WAM outside the graph.

* Frames: the adapter's 64x64 uint8 corner frames -> latents ``[B, 48, F, 16, 16]`` by ``wam_adapter.encode_frames``
  (the exact 4x4 space-to-depth), the shapes of the ``metaworld`` Fast-WAM config (tiny's, 4-d actions, 7-d proprio).
* Context: one fixed "instruction embedding" per task name, ``[text_len, text_dim]`` unit Gaussians from a generator
  seeded by the task name (crc32), the stand-in for a frozen text encoder.
* Proprio (7-d): ``[hand_x, hand_y, hand_z, gripper_open, goal_x, goal_y, goal_z]``. The goal comes from the MT1
  state: MT1 observations include the goal position (the last 3 of the 39 entries; the adapter keeps the env fully
  observable), so the policy is told where to go and the frame shows the scene. Positions are normalised affinely
  with a fixed centre and scale (:data:`POS_CENTER`, :data:`POS_SCALE`, roughly the reachable workspace to [-1, 1]),
  the gripper opening from [0, 1] to [-1, 1].
* Actions: 4-d ``[dx, dy, dz, grip]`` in [-1, 1]; the model's actions are the env's divided by :data:`ACTION_SCALE`
  (1.0: they are already unit scale); chunks are clipped to [-1, 1] for the env.
* Control loop (:func:`rollout_wam`): as Fast-WAM's released loop, predict a chunk of ``chunk`` (16) actions, execute
  the first ``execute_steps`` (8), then replan from a new frame; frames are rendered only at replanning steps.
* Training data (:func:`collect_dart_demos`, :func:`training_examples`, :func:`training_batch`): DART-style
  trajectories (executed action = the scripted expert's + Gaussian noise, clipped) labelled with the clean expert
  action at every visited state; an example at time t is frame t (latent frame 0) plus the frames at t + 8 and t + 16
  (latent frames 1, 2; clamped to the trajectory's end) and the next 16 expert labels (padded by repeating the last
  label, with ``action_mask`` False on the padding).
* Data roles (:func:`seeds_for`): disjoint seed ranges for training, validation, calibration and the test seeds of
  each protocol seed.
"""
from __future__ import annotations

import zlib
from typing import Callable, Dict, Optional, Sequence

import numpy as np
import torch

from ..frames import LATENT_CHANNELS, LATENT_HW, encode_frames
from ..frames import model_device as _model_device

__all__ = ["CONFIG", "PROPRIO_DIM", "ACTION_SCALE", "POS_CENTER", "POS_SCALE", "VIDEO_STRIDE", "CONTEXT_SEED",
           "seeds_for", "task_context", "contexts_for", "proprio_from_state", "normalize_actions",
           "denormalize_actions", "policy_obs", "make_policy_fn", "rollout_wam", "evaluate", "TASKS",
           "collect_dart_demos",
           "training_examples", "training_batch", "calibration_set", "encode_frames", "LATENT_CHANNELS",
           "LATENT_HW"]

CONFIG = "metaworld"
PROPRIO_DIM = 7
ACTION_SCALE = 1.0
POS_CENTER = np.array([0.0, 0.7, 0.15], np.float32)
POS_SCALE = np.array([0.3, 0.2, 0.15], np.float32)
VIDEO_STRIDE = 8
CONTEXT_SEED = 0x3E7A

# data roles: disjoint seed ranges (sizes below 10,000 each)
TRAIN_BASE, VAL_BASE, CAL_BASE = 1_000_000, 70_000, 90_000
TEST_BASE = 10_000   # test seeds of protocol seed p: p * TEST_BASE + i  (p = 42, 43, 44: 420000.., 430000.., ...)


def seeds_for(role: str, n: int, protocol_seed: int = 42, offset: int = 0) -> list:
    """Episode seeds of a data role: ``train`` (1,000,000 + i), ``val`` (70,000 + i), ``cal`` (90,000 + i) or
    ``test`` (protocol_seed * 10,000 + i); the ranges are disjoint for n + offset <= 10,000 and protocol seeds >= 10."""
    if n + offset > TEST_BASE:
        raise ValueError(f"at most {TEST_BASE} seeds per role, got {n} + offset {offset}")
    base = {"train": TRAIN_BASE, "val": VAL_BASE, "cal": CAL_BASE}.get(role)
    if role == "test":
        if protocol_seed < 10:
            raise ValueError("test protocol seeds must be >= 10 (below, they overlap the other roles)")
        base = int(protocol_seed) * TEST_BASE
    if base is None:
        raise ValueError(f"unknown data role {role!r}")
    return [base + offset + i for i in range(n)]


# --------------------------------------------------------------------------------------------------------------------
# Context, proprio, actions
# --------------------------------------------------------------------------------------------------------------------

def task_context(task: str, text_len: int, text_dim: int) -> torch.Tensor:
    """The fixed "instruction embedding" of a Meta-World task name: [text_len, text_dim] seeded unit Gaussians."""
    g = torch.Generator().manual_seed(CONTEXT_SEED * 2 ** 32 + zlib.crc32(task.encode()))
    return torch.randn(text_len, text_dim, generator=g)


def contexts_for(task: str, n: int, cfg_or_model) -> torch.Tensor:
    cfg = getattr(cfg_or_model, "cfg", cfg_or_model)
    return task_context(task, int(cfg.text_len), int(cfg.text_dim)).unsqueeze(0).expand(n, -1, -1).contiguous()


def proprio_from_state(states) -> torch.Tensor:
    """MT1 states [B, 39] -> model proprio [B, 7]: hand xyz, gripper, goal xyz (state[-3:]), normalised."""
    s = np.asarray(states, np.float32)
    if s.ndim != 2 or s.shape[1] != 39:
        raise ValueError(f"expected MT1 states [B, 39], got {s.shape}")
    hand = (s[:, :3] - POS_CENTER) / POS_SCALE
    grip = s[:, 3:4] * 2.0 - 1.0
    goal = (s[:, -3:] - POS_CENTER) / POS_SCALE
    return torch.from_numpy(np.concatenate([hand, grip, goal], axis=1).astype(np.float32))


def normalize_actions(actions) -> torch.Tensor:
    a = actions if isinstance(actions, torch.Tensor) else torch.from_numpy(np.array(actions, np.float32))
    return a.float() / ACTION_SCALE


def denormalize_actions(a) -> torch.Tensor:
    return (torch.as_tensor(a).float() * ACTION_SCALE).clamp(-1.0, 1.0)


# --------------------------------------------------------------------------------------------------------------------
# Policy and closed loop
# --------------------------------------------------------------------------------------------------------------------

def policy_obs(obs: Dict[str, np.ndarray], task: str, cfg_or_model, device=None) -> Dict[str, torch.Tensor]:
    """Batched Meta-World observation (image [B, 64, 64, 3], state [B, 39]) -> FastWAMPlugin.policy's inputs."""
    n = len(obs["state"])
    out = {"latent": encode_frames(obs["image"]), "context": contexts_for(task, n, cfg_or_model),
           "proprio": proprio_from_state(obs["state"])}
    if device is not None:
        out = {k: v.to(device) for k, v in out.items()}
    return out


def make_policy_fn(plugin, model, task: str, seed: int = 42) -> Callable[[Dict[str, np.ndarray]], np.ndarray]:
    """obs -> action chunks [B, chunk, 4] (float32, env units, clipped): one ``plugin.policy`` call per replan, the
    sampling noise seeded with ``seed`` at every call (as the released loop does)."""
    def policy_fn(obs):
        o = policy_obs(obs, task, model.cfg, _model_device(model))
        with torch.no_grad():
            chunk = plugin.policy(model, o, seed=seed)
        return denormalize_actions(chunk).cpu().numpy().astype(np.float32)

    return policy_fn


def rollout_wam(policy_fn, task: str, seeds: Sequence[int], execute_steps: int = 8, max_steps: Optional[int] = None,
                batch=None) -> Dict:
    """Closed loop on MT1 ``task`` from ``seeds`` (lockstep): every ``execute_steps`` steps the live episodes get a
    new chunk from ``policy_fn`` (called on the live ones only), whose first ``execute_steps`` actions are executed.
    An episode ends at its first success or the horizon (500, or ``max_steps``). Returns success [B],
    steps_to_success [B] (-1 when failed), policy_calls, frames (rendered)."""
    from .env import MetaWorldBatch
    if not isinstance(execute_steps, int) or isinstance(execute_steps, bool) or execute_steps < 1:
        raise ValueError(f"execute_steps must be a positive integer, got {execute_steps!r}")
    own = batch is None
    if own:
        batch = MetaWorldBatch(task, len(seeds), render=True, max_steps=max_steps)
    try:
        obs = batch.reset(list(seeds))
        n = len(seeds)
        chunk = np.zeros((n, 1, 4), np.float32)
        k, calls, frames = 0, 0, n
        while not batch.done.all():
            if k % execute_steps == 0:
                live = np.flatnonzero(~batch.done)
                sub = {key: v[live] for key, v in obs.items()}
                c = policy_fn(sub)
                if c.shape[1] < execute_steps:
                    raise ValueError(f"policy returned chunks of {c.shape[1]} < execute_steps {execute_steps}")
                if chunk.shape[1] != c.shape[1]:
                    chunk = np.zeros((n,) + c.shape[1:], np.float32)
                chunk[live] = c
                calls += 1
            j = k % execute_steps
            render = (k + 1) % execute_steps == 0
            obs = batch.step(chunk[:, j], render=render)[0]
            frames += int((~batch.done).sum()) if render else 0
            k += 1
        return {"success": batch.success.copy(), "steps_to_success": batch.steps_to_success.copy(),
                "policy_calls": calls, "frames": frames}
    finally:
        if own:
            batch.close()


TASKS = ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "button-press-v3")   # MT1 tasks with experts


def evaluate(model, plugin, task: str = "reach-v3", episodes: int = 50, protocol_seeds: Sequence[int] = (42, 43, 44),
             execute_steps: int = 8, max_steps: Optional[int] = 200, noise_seed: int = 42,
             progress: bool = True) -> Dict:
    """Closed-loop MT1 evaluation under the paper's protocol: ``qwc.evaluate.evaluate`` on the Meta-World benchmark
    plugin (per protocol seed the ``episodes`` test seeds ``seeds_for("test", episodes, p)``, disjoint from training,
    validation and calibration seeds, identical for every method, in lockstep, noise seed fixed per call)."""
    from qwc.evaluate import evaluate as protocol
    return protocol(model, plugin, task, episodes, protocol_seeds, execute_steps, progress, noise_seed=noise_seed,
                    max_steps=max_steps, benchmark="metaworld")


# --------------------------------------------------------------------------------------------------------------------
# Demonstrations, training batches, calibration
# --------------------------------------------------------------------------------------------------------------------

def collect_dart_demos(task: str, seeds: Sequence[int], noise_std=0.0, max_steps: int = 200, tail: int = 16,
                       noise_tag: int = 0xDA27, progress: bool = False) -> list:
    """DART-style demos of ``task``: executed action = clip(expert(state) + noise_std * N(0, 1)), the label at every
    visited state the clean (clipped) expert action; frames rendered at every step (uint8, kept in memory).

    Each trajectory runs until ``tail`` steps after its first success (so the chunks of its last states are real
    expert actions, the arm holding at the goal) or ``max_steps``. Returns one dict per seed: ``seed``, ``noise``,
    ``frames`` [T + 1, 64, 64, 3], ``states`` [T + 1, 39], ``labels`` [T, 4], ``executed`` [T, 4], ``success_t``
    (steps to first success, -1 if none), ``T``. The noise stream is per seed (``default_rng([seed, noise_tag])``)."""
    from .env import ExpertPolicy, MetaWorldEnv
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    noise = np.broadcast_to(np.asarray(noise_std, np.float64), (n,)).copy()
    expert = ExpertPolicy(task)
    envs = [MetaWorldEnv(task, render=True, max_steps=max_steps) for _ in range(n)]
    rngs = [np.random.default_rng([s, noise_tag]) for s in seeds]
    try:
        obs = [e.reset(s) for e, s in zip(envs, seeds)]
        rec = [{"seed": s, "noise": float(noise[i]), "frames": [obs[i]["image"]], "states": [obs[i]["state"]],
                "labels": [], "executed": [], "success_t": -1} for i, s in enumerate(seeds)]
        live = np.ones(n, bool)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=max_steps, desc=f"dart demos {task} N={n}", leave=False)
        t = 0
        while live.any():
            idx = np.flatnonzero(live)
            labels = expert(np.stack([obs[i]["state"] for i in idx]))
            for j, i in enumerate(idx):
                a = np.clip(labels[j] + noise[i] * rngs[i].standard_normal(4), -1.0, 1.0).astype(np.float32)
                obs[i], _, ok, _ = envs[i].step(a)
                r = rec[i]
                r["labels"].append(labels[j])
                r["executed"].append(a)
                r["frames"].append(obs[i]["image"])
                r["states"].append(obs[i]["state"])
                if ok and r["success_t"] < 0:
                    r["success_t"] = envs[i].t
                if envs[i].t >= envs[i].horizon or (r["success_t"] >= 0 and envs[i].t >= r["success_t"] + tail):
                    live[i] = False
            t += 1
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        for e in envs:
            e.close()
    out = []
    for r in rec:
        out.append({"seed": r["seed"], "noise": r["noise"], "frames": np.stack(r["frames"]).astype(np.uint8),
                    "states": np.stack(r["states"]).astype(np.float32),
                    "labels": np.stack(r["labels"]).astype(np.float32),
                    "executed": np.stack(r["executed"]).astype(np.float32), "success_t": int(r["success_t"]),
                    "T": len(r["labels"])})
    return out


def training_examples(demos: list, traj: Sequence[int], t: Sequence[int], chunk: int = 16,
                      video_stride: int = VIDEO_STRIDE, n_future: int = 2) -> Dict[str, np.ndarray]:
    """Examples at (trajectory, time) pairs: ``frames`` [n, 1 + n_future, 64, 64, 3] (t, t + 8, t + 16, clamped to
    the trajectory's end), ``states`` [n, 39] at t, ``actions`` [n, chunk, 4] (the next ``chunk`` expert labels,
    padded by repeating the last), ``action_mask`` [n, chunk]."""
    frames, states, acts, mask = [], [], [], []
    for i, ti in zip(traj, t):
        d = demos[int(i)]
        T, ti = d["T"], int(ti)
        ft = np.minimum(ti + video_stride * np.arange(n_future + 1), T)
        frames.append(d["frames"][ft])
        states.append(d["states"][ti])
        k = ti + np.arange(chunk)
        acts.append(d["labels"][np.minimum(k, T - 1)])
        mask.append(k < T)
    return {"frames": np.stack(frames), "states": np.stack(states), "actions": np.stack(acts),
            "action_mask": np.stack(mask)}


def training_batch(examples: Dict[str, np.ndarray], task: str, cfg, device=None) -> Dict[str, torch.Tensor]:
    """:func:`training_examples` output -> the batch ``FastWAMPlugin.loss`` takes (video [B, 48, 3, 16, 16], actions
    [B, 16, 4] normalised, context [B, text_len, text_dim], proprio [B, 7])."""
    cfg = getattr(cfg, "cfg", cfg)
    fr = examples["frames"]
    if fr.shape[1] != cfg.latent_frames:
        raise ValueError(f"training_batch: {fr.shape[1]} frames, the config has latent_frames={cfg.latent_frames}")
    if examples["actions"].shape[1:] != (cfg.chunk, cfg.action_size):
        raise ValueError(f"training_batch: actions {examples['actions'].shape}, the config has chunk {cfg.chunk} x "
                         f"{cfg.action_size}")
    n = len(fr)
    batch = {"video": encode_frames(fr), "actions": normalize_actions(examples["actions"]),
             "context": contexts_for(task, n, cfg), "proprio": proprio_from_state(examples["states"])}
    if device is not None:
        batch = {k: v.to(device) for k, v in batch.items()}
    return batch


def calibration_set(model, task: str, n: int = 32, points: int = 4, max_steps: int = 200) -> list:
    """D_cal for a ``metaworld`` model: clean expert demos of the ``cal`` seeds (disjoint from train / val / test),
    ``points`` observation points per trajectory, evenly spaced up to its first success; in FastWAMPlugin's
    calibration format (``id``, ``seed``, ``video`` [P, 48, 3, 16, 16], ``actions``, ``context``, ``proprio``).
    Save with ``torch.save`` and pass the path as ``qwc.compile(..., calib=path)``."""
    cfg = model.cfg
    seeds = seeds_for("cal", n)
    demos = collect_dart_demos(task, seeds, 0.0, max_steps=max_steps)
    out = []
    for i, d in enumerate(demos):
        end = d["success_t"] if d["success_t"] > 0 else d["T"]
        ts = np.unique(np.floor(np.arange(points) * end / points).astype(np.int64))
        ex = training_examples(demos, np.full(len(ts), i), ts, cfg.chunk, cfg.chunk // (cfg.latent_frames - 1),
                               cfg.latent_frames - 1)
        out.append({"id": i, "seed": int(d["seed"]), **training_batch(ex, task, cfg)})
    return out
