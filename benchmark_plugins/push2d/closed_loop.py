"""Closed-loop evaluation of a chunking policy on push2d (``rollout``)."""

from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence

import numpy as np

from .env import Push2DEnv
from .tasks import get_task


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
    if not isinstance(execute_steps, int) or isinstance(execute_steps, bool) or execute_steps < 1:
        raise ValueError(f"execute_steps must be a positive integer, got {execute_steps!r} (each policy call must "
                         f"advance the episode)")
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
        if chunk.shape[1] < 1:
            raise ValueError(f"policy_fn returned an empty chunk {chunk.shape}: the episode would never advance")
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
