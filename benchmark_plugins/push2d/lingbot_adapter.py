"""Glue between the push2d benchmark and LingBot-VA: the released closed loop, training sequences, held-out chunks.

The observation encoding, the task "instruction embeddings" and the action normalisation are Fast-WAM's
(:mod:`qwc.benchmark_plugins.push2d.fastwam_adapter`): the exact 4x4 space-to-depth latents ``[B, 48, F, 16, 16]``, ``contexts_for`` and the
division by ``ACTION_SCALE``. What is LingBot-VA's own is the timeline of its persistent-cache control loop (the
released ``evaluation/robotwin/eval_polict_client_openpi.py`` + ``wan_va_server.py``):

* latent frame ``j`` is the observation at env step ``apf * j`` (``apf = action_per_frame``); the action slots of
  latent frame ``j >= 1`` are the actions executed at steps ``apf * (j - 1) .. apf * j - 1`` (the actions that lead
  to frame ``j``); frame 0's slots are the zero action condition;
* chunk ``c`` holds latent frames ``c F .. c F + F - 1`` (``F = frame_chunk``). Chunk 0 is conditioned on the first
  observation and executes only the actions of its frames 1..F-1 (``(F - 1) apf``); every later chunk executes all
  ``A = F apf`` of its actions. After executing a chunk, the observed keyframes (the frames at the chunk's latent-frame
  times: the last ``F`` frames ``apf`` steps apart, frame 0 = the first observation for chunk 0) and the executed
  actions are committed to the cache (``Rollout.commit``), and the next chunk is sampled against it;
* so chunk ``c`` is sampled at env step ``T_c = 0`` (``c = 0``) or ``apf (c F - 1)``, and
  :func:`qwc.benchmark_plugins.push2d.rollout` runs the loop with ``execute_steps = A``, ``n_hist = F``, ``hist_stride = apf``
  (:func:`rollout_kwargs`); :class:`ClosedLoopPolicy` keeps one :class:`Rollout` per episode batch (all episodes in
  lockstep) and checks that it is called at exactly those steps.

Committed actions are the executed ones, i.e. the chunk as the env applied it (norm-clipped to 1, as
:func:`qwc.benchmark_plugins.push2d.step_state` does), in model units.

Training data (:func:`collect_sequences`, :func:`chunk_table`, :func:`sequence_batch`): DART at the granularity of
chunks. Each chunk of a training trajectory is either executed exactly as the scripted expert would (clean) or with
Gaussian noise on every action (noisy, norm-clipped). A teacher-forced sequence of ``train_chunks`` chunks conditions
on everything that was executed and observed, but only clean chunks are scored: what a scored chunk denoises to is
then both the expert's clean chunk from that state and what its keyframes show (the action stream attends to the
chunk's own clean video, as in the released teacher forcing), while the noisy chunks put the states it starts from off
the expert's path.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from . import fastwam_adapter as W
from . import IMG, data_roles, get_task, render, rollout

__all__ = ["ChunkGeometry", "geometry", "rollout_kwargs", "ClosedLoopPolicy", "closed_loop", "ModelDriver",
           "collect_sequences",
           "chunk_table", "render_table", "sequence_starts", "sequence_rows", "sequence_batch", "teacher_forced_chunks",
           "held_out_chunks", "calibration_set"]


# --------------------------------------------------------------------------------------------------------------------
# The chunk timeline
# --------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ChunkGeometry:
    frame_chunk: int          # F: latent frames per chunk
    per_frame: int            # apf: actions per latent frame (= env steps between keyframes)

    @property
    def actions(self) -> int:
        """A: action slots per chunk."""
        return self.frame_chunk * self.per_frame

    def call_time(self, c: int) -> int:
        """Env step at which chunk c is sampled."""
        return 0 if c == 0 else self.per_frame * (c * self.frame_chunk - 1)

    def executed(self, c: int) -> int:
        """Actions of chunk c that are executed (chunk 0: not frame 0's condition slots)."""
        return self.actions - (self.per_frame if c == 0 else 0)

    def frame_times(self, c: int) -> np.ndarray:
        """Env steps of chunk c's latent frames (its keyframes)."""
        return self.per_frame * (c * self.frame_chunk + np.arange(self.frame_chunk))

    def slot_steps(self, c: int) -> np.ndarray:
        """Env step of each of chunk c's A action slots (negative: frame 0's condition slots)."""
        f = c * self.frame_chunk + np.arange(self.frame_chunk)
        return (self.per_frame * (f[:, None] - 1) + np.arange(self.per_frame)[None]).reshape(-1)

    def chunks_for(self, length: int) -> int:
        """Chunks sampled in an episode of ``length`` steps (the loop stops once the episode has ended)."""
        c = 0
        while self.call_time(c) < length:
            c += 1
        return c


def geometry(cfg_or_model) -> ChunkGeometry:
    cfg = getattr(cfg_or_model, "cfg", cfg_or_model)
    if tuple(cfg.used_action_channels) != (0, 1):
        raise ValueError(f"push2d has 2-D actions: the LingBot-VA config must use action channels (0, 1), got "
                         f"{tuple(cfg.used_action_channels)}")
    if (cfg.in_channels, cfg.latent_h, cfg.latent_w) != (W.LATENT_CHANNELS, W.LATENT_HW, W.LATENT_HW):
        raise ValueError(f"push2d latents are {W.LATENT_CHANNELS} x {W.LATENT_HW} x {W.LATENT_HW}; the LingBot-VA "
                         f"config has {cfg.in_channels} x {cfg.latent_h} x {cfg.latent_w}")
    return ChunkGeometry(int(cfg.frame_chunk), int(cfg.action_per_frame))


def rollout_kwargs(cfg_or_model) -> dict:
    """The :func:`qwc.benchmark_plugins.push2d.rollout` arguments of LingBot-VA's loop: execute whole chunks, keyframe history."""
    g = geometry(cfg_or_model)
    return {"execute_steps": g.actions, "n_hist": g.frame_chunk, "hist_stride": g.per_frame}


def _clip_executed(model_actions: torch.Tensor) -> torch.Tensor:
    """What the env executes, in model units: env action = ACTION_SCALE * a, clipped to norm <= 1."""
    env = W.denormalize_actions(model_actions)
    n = env.norm(dim=-1, keepdim=True)
    env = torch.where(n > 1.0, env / n.clamp_min(1e-12), env)
    return W.normalize_actions(env)


# --------------------------------------------------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------------------------------------------------

class ClosedLoopPolicy:
    """LingBot-VA's released control loop as a stateful :func:`qwc.benchmark_plugins.push2d.rollout` policy.

    A call with every episode at t = 0 starts a fresh :class:`Rollout` (one persistent cache for the batch); every
    later call first commits the previous chunk (the observed keyframes ``obs["frames"]`` and the executed actions),
    then samples the next chunk. Returns the chunk's executed actions in env units ``[B, n, 2]``. Run it with
    :func:`rollout_kwargs`; a call at any other step is an error (the cache would no longer match the episode).
    """

    def __init__(self, plugin, model, seed: int = 42):
        self.plugin, self.model, self.seed = plugin, model, int(seed)
        self.geo = geometry(model)
        self.state = None          # the Rollout of the current episode batch
        self.last = None           # model-unit actions [B, A, 2] of the last sampled chunk

    def __call__(self, obs: Dict[str, np.ndarray]) -> np.ndarray:
        geo, model = self.geo, self.model
        t = np.asarray(obs["t"])
        dev = W._model_device(model)
        if np.all(t == 0):
            lat = W.encode_frames(obs["image"]).to(dev)
            ctx = W.contexts_for(obs["task_id"], model.cfg).to(dev)
            self.state = self.plugin.start_rollout(model, {"latent": lat, "context": ctx}, seed=self.seed)
        else:
            if self.state is None:
                raise RuntimeError("LingBot-VA closed loop: first call at t > 0; an episode batch starts at t = 0")
            c = self.state.chunk + 1
            want = geo.call_time(c)
            active = np.asarray(obs.get("active", np.ones(len(t), bool)))
            if np.any(t[active] != want):
                raise RuntimeError(f"LingBot-VA closed loop: chunk {c} must be sampled at step {want} (after the whole "
                                   f"previous chunk ran), got t = {sorted(set(t[active].tolist()))}; run rollout with "
                                   f"{rollout_kwargs(model)}")
            frames = np.asarray(obs["frames"])
            if frames.ndim != 5 or frames.shape[1] != geo.frame_chunk:
                raise ValueError(f"LingBot-VA closed loop: obs['frames'] must hold the chunk's {geo.frame_chunk} "
                                 f"keyframes [B, {geo.frame_chunk}, {IMG}, {IMG}, 3], got {frames.shape}; run rollout "
                                 f"with {rollout_kwargs(model)}")
            keyframes = W.encode_frames(frames).to(dev)
            self.state.commit(model, keyframes, _clip_executed(self.last))
        with torch.no_grad():
            actions, _ = self.state.infer_chunk(model)
        self.last = actions
        out = actions[:, self.geo.actions - self.geo.executed(self.state.chunk):]
        return W.denormalize_actions(out).double().cpu().numpy()


def closed_loop(plugin, model, task, seeds: Sequence[int], seed: int = 42, progress: bool = False,
                max_steps: Optional[int] = None, execute_steps: Optional[int] = None) -> dict:
    """Run push2d episodes from ``seeds`` with LingBot-VA's loop; returns :func:`rollout`'s result dict."""
    kw = rollout_kwargs(model)
    if execute_steps is not None and int(execute_steps) != kw["execute_steps"]:
        raise ValueError(f"LingBot-VA's released loop executes every action of a chunk ({kw['execute_steps']} for "
                         f"config {getattr(model, 'qwc_config', '?')!r}) before committing it; execute_steps="
                         f"{execute_steps} is not supported")
    return rollout(ClosedLoopPolicy(plugin, model, seed), task, list(seeds), progress=progress, max_steps=max_steps,
                   **kw)


# --------------------------------------------------------------------------------------------------------------------
# Trajectories with expert labels at the chunk call times
# --------------------------------------------------------------------------------------------------------------------

def _snap(st) -> np.ndarray:
    return np.concatenate([st.agent, st.pucks.reshape(len(st.agent), -1)], axis=1).astype(np.float32)


class ModelDriver:
    """The learner driving :func:`collect_sequences` (DAgger): LingBot-VA's released loop, except that what is
    committed after a chunk is what the env *executed* (the expert's actions on the chunks the expert ran), so its
    cache always holds the true history of the episode, as it does in a rollout of its own.

    ``start(image, task_id)`` samples chunk 0 from the first observations; ``next(keyframes, executed)`` commits the
    previous chunk (keyframes uint8 [B, F, 64, 64, 3], executed env actions [B, A, 2] in its slots, chunk 0's
    condition slots zero) and samples the next. Both return the chunk's executed slots in env units [B, n, 2]."""

    def __init__(self, plugin, model, seed: int = 42):
        self.plugin, self.model, self.seed = plugin, model, int(seed)
        self.geo = geometry(model)
        self.state = None

    @torch.no_grad()
    def _sample(self) -> np.ndarray:
        actions, _ = self.state.infer_chunk(self.model)
        out = actions[:, self.geo.actions - self.geo.executed(self.state.chunk):]
        return W.denormalize_actions(out).double().cpu().numpy()

    def start(self, image: np.ndarray, task_id) -> np.ndarray:
        dev = W._model_device(self.model)
        lat = W.encode_frames(image).to(dev)
        ctx = W.contexts_for(np.full(len(image), int(task_id), np.int64), self.model.cfg).to(dev)
        self.state = self.plugin.start_rollout(self.model, {"latent": lat, "context": ctx}, seed=self.seed)
        return self._sample()

    def next(self, keyframes: np.ndarray, executed: np.ndarray) -> np.ndarray:
        if self.state is None:
            raise RuntimeError("ModelDriver.next before start")
        g = self.geo
        if keyframes.shape[1:] != (g.frame_chunk, IMG, IMG, 3) or executed.shape[1:] != (g.actions, 2):
            raise ValueError(f"ModelDriver.next: keyframes [B, {g.frame_chunk}, {IMG}, {IMG}, 3] and executed "
                             f"[B, {g.actions}, 2] expected, got {keyframes.shape} and {executed.shape}")
        dev = W._model_device(self.model)
        self.state.commit(self.model, W.encode_frames(keyframes).to(dev),
                          W.normalize_actions(executed.astype(np.float32)).to(dev))
        return self._sample()


def collect_sequences(task, seeds: Sequence[int], noise_std, geo: ChunkGeometry, noisy_frac: float = 0.5,
                      progress: bool = False, driver: Optional[ModelDriver] = None) -> dict:
    """Trajectories of ``seeds`` under chunk-granular DART: chunk c (the steps from its call time on that it executes)
    is noisy with probability ``noisy_frac`` where the trajectory's ``noise_std`` > 0 (every action = expert action +
    N(0, noise_std^2), norm-clipped), else clean (the expert's own actions). Seeded per trajectory (the noise streams of
    :func:`qwc.benchmark_plugins.push2d.demos.collect_demos`). Returns per trajectory ``states`` [L+1, 2+2K] (agent xy, puck xys at env
    steps 0..L), ``actions`` [L, 2] (executed, env units), ``noisy`` [n_c] bool (per chunk sampled inside the episode),
    and ``goals`` [N, K, 2], ``length`` [N], ``success`` [N], ``seeds``, ``task``, ``task_id``.

    With a ``driver`` (:class:`ModelDriver`, DAgger at the granularity of chunks, i.e. the original DAgger's mixture of
    the expert and the learner): a noisy chunk is executed by the driver (its chunk, plus the trajectory's noise where
    ``noise_std`` > 0) with probability ``noisy_frac`` whatever the noise std, so the clean chunks that are scored start
    from states the learner led to. The driver is called on the whole batch at every chunk's call time."""
    from .demos import _NOISE_TAG
    from . import _clip_norm, expert_action, initial_states, step_state
    spec = get_task(task)
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    noise = np.broadcast_to(np.asarray(noise_std, np.float64), (n,)).copy()
    rngs = [np.random.default_rng([s, _NOISE_TAG]) for s in seeds]
    n_max = geo.chunks_for(spec.max_steps)
    noisy = np.stack([(r.random(n_max) < noisy_frac) & (sd > 0 or driver is not None)
                      for r, sd in zip(rngs, noise)])   # [N, chunks]
    state = initial_states(seeds, spec)
    states, acts = [_snap(state)], []
    c = 0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=spec.max_steps, desc=f"lingbot sequences {spec.name} N={n}"
                   + (" (DAgger)" if driver is not None else ""), leave=False)
    if driver is not None:
        chunk = driver.start(render(state.agent, state.pucks, state.goals), spec.task_id)
    t = 0
    while t < spec.max_steps and not state.done.all():
        if c + 1 < n_max and t == geo.call_time(c + 1):
            c += 1
            if driver is not None:      # commit chunk c-1 as observed and executed, sample chunk c
                kf = _render_states(np.stack([states[k] for k in geo.frame_times(c - 1)], 1),
                                    np.repeat(state.goals[:, None], geo.frame_chunk, axis=1))
                ex = np.zeros((n, geo.actions, 2))
                steps = geo.slot_steps(c - 1)
                ok = steps >= 0
                ex[:, ok] = np.stack([acts[k] for k in steps[ok]], 1)
                chunk = driver.next(kf, ex)
        label = expert_action(state)
        eps = np.stack([r.standard_normal(2) for r in rngs])
        base = label if driver is None else chunk[:, t - geo.call_time(c)]      # what a noisy chunk perturbs
        a = np.where(noisy[:, c:c + 1], _clip_norm(base + noise[:, None] * eps), label)
        a = np.where(state.done[:, None], 0.0, a)          # finished episodes stand still (and are frozen anyway)
        state = step_state(state, a)
        states.append(_snap(state))
        acts.append(a.astype(np.float32))
        t += 1
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    S = np.stack(states, 1)
    A = np.stack(acts, 1) if acts else np.zeros((n, 0, 2), np.float32)
    L = state.t.copy()
    return {"task": spec.name, "task_id": spec.task_id, "seeds": np.asarray(seeds, np.int64),
            "success": state.success.copy(), "length": L, "goals": state.goals.astype(np.float32),
            "states": [S[i, :L[i] + 1] for i in range(n)], "actions": [A[i, :L[i]] for i in range(n)],
            "noisy": [noisy[i, :geo.chunks_for(int(L[i]))] for i in range(n)]}


def _render_states(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """states [..., 2+2K], goals [..., K, 2] (same leading shape) -> uint8 frames [..., 64, 64, 3]."""
    lead = states.shape[:-1]
    K = goals.shape[-2]
    s = states.reshape(-1, states.shape[-1]).astype(np.float64)
    g = goals.reshape(-1, K, 2).astype(np.float64)
    return render(s[:, :2], s[:, 2:].reshape(-1, K, 2), g).reshape(*lead, IMG, IMG, 3)


def chunk_table(data: dict, geo: ChunkGeometry, pad: int) -> dict:
    """One row per (trajectory, chunk): the chunks sampled inside the episode plus ``pad`` chunks past its end (the
    frozen final state, standing still), so every training sequence is a run of consecutive rows.

    ``states`` [R, F, 2+2K] (the chunk's observed keyframes), ``actions`` [R, A, 2] (the executed actions in the
    chunk's slots, env units; chunk 0's frame-0 condition slots are zero), ``scored`` [R] (sampled inside the episode
    and executed clean), ``traj`` / ``chunk`` [R], ``first_row`` [N] (row of each trajectory's chunk 0),
    ``n_chunks`` [N], ``goals`` [N, K, 2], ``task_id``."""
    A = geo.actions
    rows = {k: [] for k in ("states", "actions", "scored", "traj", "chunk")}
    first_row, r = [], 0
    for i, (st, ac, noisy) in enumerate(zip(data["states"], data["actions"], data["noisy"])):
        L = len(ac)
        first_row.append(r)
        for c in range(len(noisy) + pad):
            steps = geo.slot_steps(c)
            ok = (steps >= 0) & (steps < L)
            a = np.zeros((A, 2), np.float32)
            a[ok] = ac[steps[ok]]
            for k, v in (("states", st[np.minimum(geo.frame_times(c), L)]), ("actions", a),
                         ("scored", c < len(noisy) and not noisy[c]), ("traj", i), ("chunk", c)):
                rows[k].append(v)
            r += 1
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["states"] = out["states"].astype(np.float32)
    out.update(first_row=np.asarray(first_row, np.int64), goals=data["goals"], task_id=int(data["task_id"]),
               n_chunks=np.asarray([len(x) for x in data["noisy"]], np.int64))
    return out


def render_table(table: dict) -> np.ndarray:
    """Frames of a chunk table's keyframes: uint8 [R, F, 64, 64, 3]."""
    goals = np.repeat(table["goals"][table["traj"]][:, None], table["states"].shape[1], axis=1)
    return _render_states(table["states"], goals)


def sequence_starts(table: dict, chunks: int) -> np.ndarray:
    """[M, 2] (trajectory, first chunk) of every training sequence of ``chunks`` chunks that scores at least one
    chunk (a mid-episode first chunk is history only: it sees no observation)."""
    out = []
    for i, n in enumerate(table["n_chunks"]):
        sc = table["scored"][table["first_row"][i]:table["first_row"][i] + int(n) + chunks]
        for s in range(int(n)):
            if sc[s + (0 if s == 0 else 1):s + chunks].any():
                out.append((i, s))
    return np.asarray(out, np.int64).reshape(-1, 2)


def sequence_rows(table: dict, starts: np.ndarray, chunks: int):
    """(rows [M, chunks] of the chunk table, first_chunk [M] bool, chunk_weight [M, chunks]) of the sequences."""
    starts = np.asarray(starts, np.int64).reshape(-1, 2)
    rows = table["first_row"][starts[:, 0]][:, None] + starts[:, 1:2] + np.arange(chunks)[None]
    if rows.max(initial=0) >= len(table["traj"]) or np.any(table["traj"][rows] != starts[:, :1]):
        raise ValueError(f"sequence of {chunks} chunks runs past its trajectory's rows (chunk table padded too little)")
    first = starts[:, 1] == 0
    weight = table["scored"][rows].astype(np.float32)
    weight[:, 0] *= first                     # a mid-episode first chunk sees no observation: history only
    return rows, first, weight


def sequence_batch(table: dict, starts: np.ndarray, cfg, device=None, frames=None) -> Dict[str, torch.Tensor]:
    """Batch for ``LingBotVAPlugin.loss``: the teacher-forced sequences of ``cfg.train_chunks`` chunks from
    ``starts`` [M, 2] (trajectory, first chunk): ``video`` (observed keyframes), ``actions`` (executed, model units),
    ``first_chunk``, ``chunk_weight`` and the task ``context``. Frames are rendered here, or gathered from ``frames``
    (:func:`render_table` output, a numpy array or a uint8 tensor on ``device``)."""
    n = int(cfg.train_chunks)
    rows, first, weight = sequence_rows(table, starts, n)
    m = len(rows)
    flat = rows.reshape(-1)
    if frames is None:
        st = table["states"][flat]
        f = _render_states(st, np.repeat(table["goals"][table["traj"][flat]][:, None], st.shape[1], axis=1))
    elif isinstance(frames, torch.Tensor):
        f = frames[torch.from_numpy(flat).to(frames.device)]
    else:
        f = frames[flat]
    batch = {"video": W.encode_frames(f.reshape(m, -1, IMG, IMG, 3)),
             "actions": W.normalize_actions(table["actions"][rows].reshape(m, -1, 2)),
             "context": W.contexts_for(np.full(m, table["task_id"]), cfg),
             "first_chunk": torch.from_numpy(first), "chunk_weight": torch.from_numpy(weight)}
    if device is not None:
        batch = {k: v.to(device) for k, v in batch.items()}
    return batch


# --------------------------------------------------------------------------------------------------------------------
# Teacher-forced chunks along expert demonstrations (open-loop chunk error), calibration trajectories
# --------------------------------------------------------------------------------------------------------------------

def _episode_tensors(data: dict, i: int, geo: ChunkGeometry, chunks: int):
    """Observed keyframes [C, chunks*F, H, W] (latents) and executed actions [chunks*A, 2] (model units) of
    trajectory i's first ``chunks`` chunks (frozen final state / zero actions past its end)."""
    st, ac = data["states"][i], data["actions"][i]
    L = len(ac)
    times = np.concatenate([geo.frame_times(c) for c in range(chunks)])
    frames = _render_states(st[np.minimum(times, L)], np.repeat(data["goals"][i][None], len(times), 0))
    steps = np.concatenate([geo.slot_steps(c) for c in range(chunks)])
    ok = (steps >= 0) & (steps < L)
    acts = np.zeros((len(steps), 2), np.float32)
    acts[ok] = ac[steps[ok]]
    return W.encode_frames(frames[None])[0], W.normalize_actions(acts)


@torch.no_grad()
def teacher_forced_chunks(plugin, model, data: dict, seed: int = 42):
    """Replay expert trajectories (batched) through the persistent-cache loop: at every chunk, sample it against the
    cache of the true history, then commit the trajectory's own keyframes and actions. Returns (model actions [M, 2],
    trajectory actions [M, 2], chunks scored) over every executed action slot of every chunk that runs entirely
    inside its episode, in env units."""
    geo = geometry(model)
    dev = W._model_device(model)
    n = len(data["states"])
    lengths = np.asarray(data["length"])
    n_chunks = max(geo.chunks_for(int(L)) for L in lengths)
    ep = [_episode_tensors(data, i, geo, n_chunks) for i in range(n)]
    video = torch.stack([v for v, _ in ep]).to(dev)          # [B, C, n*F, H, W]
    acts = torch.stack([a for _, a in ep]).to(dev)           # [B, n*A, 2]
    ctx = W.contexts_for(np.full(n, data["task_id"]), model.cfg).to(dev)
    r = plugin.start_rollout(model, {"latent": video[:, :, :1], "context": ctx}, seed=seed)
    F, A = geo.frame_chunk, geo.actions
    pred, ref, scored = [], [], 0
    for c in range(n_chunks):
        a, _ = r.infer_chunk(model)
        k = A - geo.executed(c)
        inside = torch.from_numpy(geo.call_time(c) + geo.executed(c) <= lengths)
        if inside.any():
            pred.append(a[inside.to(dev), k:].reshape(-1, 2).cpu())
            ref.append(acts[inside.to(dev), c * A + k:(c + 1) * A].reshape(-1, 2).cpu())
            scored += int(inside.sum())
        r.commit(model, video[:, :, c * F:(c + 1) * F], acts[:, c * A:(c + 1) * A])
    p = W.denormalize_actions(torch.cat(pred)).double().numpy()
    e = W.denormalize_actions(torch.cat(ref)).double().numpy()
    return p, e, scored


def held_out_chunks(plugin, model, task: str, protocol_seed: int, trajectories: int, noise_seed: int = 42):
    """(model actions, expert actions, chunks) along clean expert demos of the D_val seeds of ``protocol_seed``."""
    seeds = data_roles(protocol_seed, n_val=trajectories).val
    data = collect_sequences(task, seeds, 0.0, geometry(model))
    return teacher_forced_chunks(plugin, model, data, seed=noise_seed)


def calibration_set(plugin, model, n: int = 32, protocol_seed: int = 42, tasks: Sequence[str] = W.CALIB_TASKS,
                    max_chunks: int = 12) -> List[dict]:
    """The paper's D_cal for LingBot-VA: ``n`` clean expert demos of the D_cal seeds of ``data_roles(protocol_seed)``
    (trajectory i on task ``tasks[i % len(tasks)]``), each as one episode of its first chunks (all of them, at most
    ``max_chunks``): observed keyframes ``video`` [1, 48, k*F, 16, 16] (frame 0 = the first observation), executed
    actions ``actions`` [1, k*A, 2] (model units), the task context; the format ``LingBotVAPlugin.trajectory_obs``
    replays (every chunk but the last as history, then the last is sampled)."""
    cfg = model.cfg
    geo = geometry(model)
    cal = data_roles(protocol_seed, n_cal=n).cal
    out: List[Optional[dict]] = [None] * len(cal)
    by_task: Dict[str, list] = {}
    for i, s in enumerate(cal):
        by_task.setdefault(get_task(tasks[i % len(tasks)]).name, []).append((i, s))
    for task, items in by_task.items():
        data = collect_sequences(task, [s for _, s in items], 0.0, geo)
        for j, (i, s) in enumerate(items):
            k = min(max_chunks, geo.chunks_for(int(data["length"][j])))
            video, acts = _episode_tensors(data, j, geo, k)
            ctx = W.contexts_for(np.array([data["task_id"]]), cfg)
            out[i] = {"id": i, "seed": int(s), "task": task, "frame_chunk": geo.frame_chunk,
                      "action_tokens": geo.actions, "video": video[None], "actions": acts[None], "context": ctx,
                      "neg_context": torch.zeros_like(ctx)}
    return out
