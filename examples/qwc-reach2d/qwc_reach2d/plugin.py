"""reach2d: move a disk onto a goal dot. An example qwc benchmark plugin, written against qwc's public API only
(qwc.benchmark.Benchmark, qwc.plugins.hookimpl).

Environment: the unit square; the agent (radius 0.04) moves by ``MAX_STEP * clip_norm(action)`` per step; success when
its centre is within ``TOL`` of the goal; horizon ``HORIZON`` steps. Episodes from a seed: agent and goal uniform in
[0.15, 0.85]^2, at least 0.3 apart. Frames: 64x64 RGB, light table, dark agent disk, red goal dot.

Adapter for Fast-WAM (config tiny): frames -> latents [B, 48, 1, 16, 16] by the exact 4x4 space-to-depth, scaled to
[-1, 1]; context: one seeded [text_len, text_dim] embedding of the task; proprio [agent_x, agent_y, vel_x, vel_y]
(positions to [-1, 1]); model actions x 0.75 = env actions. The control loop: execute 8 actions of each 16-action
chunk, then replan (Fast-WAM's released loop).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from qwc.benchmark import Benchmark, model_config
from qwc.plugins import hookimpl

IMG, MAX_STEP, TOL, HORIZON, R_AGENT = 64, 0.015, 0.03, 80, 0.04
ACTION_SCALE, EXECUTE, CONTEXT_SEED = 0.75, 8, 0xD07
_ROLE_BASE = {"cal": 1_000, "prof": 2_000_000, "val": 3_000_000, "test": 4_000_000}


@dataclass(frozen=True)
class Roles:
    protocol_seed: int
    cal: List[int]
    prof: List[int]
    val: List[int]
    test: List[int]

    def as_dict(self):
        return {"cal": self.cal, "prof": self.prof, "val": self.val, "test": self.test}


def initial(seeds):
    """Agent and goal positions [B, 2] of the episodes with these seeds."""
    agent, goal = [], []
    for s in seeds:
        rng = np.random.default_rng([int(s), 0x5EA])
        for _ in range(1000):           # bounded rejection sampling
            a, g = rng.uniform(0.15, 0.85, 2), rng.uniform(0.15, 0.85, 2)
            if np.linalg.norm(a - g) >= 0.3:
                break
        agent.append(a)
        goal.append(g)
    return np.array(agent), np.array(goal)


def render(agent, goal):
    """uint8 frames [B, 64, 64, 3]: the agent's disk over the goal dot (pixel centres, hard edges)."""
    c = (np.arange(IMG) + 0.5) / IMG
    yy, xx = np.meshgrid(c, c, indexing="ij")
    img = np.full((len(agent), IMG, IMG, 3), 225, np.uint8)
    dg = np.hypot(xx[None] - goal[:, 0, None, None], yy[None] - goal[:, 1, None, None])
    img[dg < TOL] = (214, 48, 40)
    da = np.hypot(xx[None] - agent[:, 0, None, None], yy[None] - agent[:, 1, None, None])
    img[da < R_AGENT] = (35, 35, 40)
    return img


def expert(agent, goal, horizon=16):
    """The scripted expert's chunk [B, horizon, 2] (env units): straight at the goal, slowing down at it."""
    out, a = [], agent.copy()
    for _ in range(horizon):
        d = goal - a
        step = d / MAX_STEP
        n = np.maximum(1.0, np.linalg.norm(step, axis=-1, keepdims=True))
        out.append(step / n)
        a = a + MAX_STEP * out[-1]
    return np.stack(out, 1)


def _obs(model, agent, goal, vel):
    cfg = model.cfg
    x = torch.from_numpy(render(agent, goal)).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    latent = F.pixel_unshuffle(x, 4)[:, :, None]                                   # [B, 48, 1, 16, 16]
    g = torch.Generator().manual_seed(CONTEXT_SEED)
    ctx = torch.randn(cfg.text_len, cfg.text_dim, generator=g).expand(len(agent), -1, -1).contiguous()
    proprio = torch.from_numpy(np.concatenate([agent * 2 - 1, vel], 1)).float()
    dev = next(model.parameters()).device
    return {"latent": latent.to(dev), "context": ctx.to(dev), "proprio": proprio.to(dev)}


class Reach2D(Benchmark):
    name = "reach2d"
    tasks = ("reach_dot",)
    default_episodes = 64
    compile_default = False      # push2d is the tiny Fast-WAM's compile default; `--calib reach2d` opts in
    supports = {"fastwam": ("tiny",)}

    def data_roles(self, protocol_seed, n_cal=32, n_prof=32, n_val=64, n_test=64):
        def role(r, n):
            return [_ROLE_BASE[r] + (0 if r == "cal" else protocol_seed * 10_000) + i for i in range(n)]
        return Roles(protocol_seed, role("cal", n_cal), role("prof", n_prof), role("val", n_val), role("test", n_test))

    def rollout(self, plugin, model, task, seeds: Sequence[int], *, execute_steps: Optional[int] = None,
                max_steps: Optional[int] = None, noise_seed: int = 42, progress: bool = False) -> dict:
        self.check_supported(plugin.name, model_config(model), "reach2d")
        self.check_task(task)
        k = EXECUTE if execute_steps is None else execute_steps
        horizon = HORIZON if max_steps is None else max_steps
        agent, goal = initial(seeds)
        vel = np.zeros_like(agent)
        done = np.zeros(len(seeds), bool)
        steps = np.full(len(seeds), -1)
        calls, t = 0, 0
        while t < horizon and not done.all():
            with torch.no_grad():
                chunk = plugin.policy(model, _obs(model, agent, goal, vel), seed=noise_seed)
            calls += 1
            acts = chunk.double().cpu().numpy() * ACTION_SCALE
            for j in range(min(k, acts.shape[1], horizon - t)):
                a = acts[:, j]
                a = a / np.maximum(1.0, np.linalg.norm(a, axis=-1, keepdims=True))
                live = ~done
                agent[live] = np.clip(agent[live] + MAX_STEP * a[live], 0.0, 1.0)
                vel[live] = a[live]
                t += 1
                hit = live & (np.linalg.norm(agent - goal, axis=-1) < TOL)
                steps[hit] = t
                done |= hit
        return {"success": done.copy(), "steps_to_success": steps, "policy_calls": calls,
                "final_dist": np.linalg.norm(agent - goal, axis=-1)}

    def calibration_set(self, plugin, model, n, seed):
        """D_cal: the expert's first chunk from n calibration initial states, in Fast-WAM's calibration schema."""
        self.check_supported(plugin.name, model_config(model), "reach2d")
        cfg = model.cfg
        seeds = self.data_roles(seed, n_cal=n).cal
        agent, goal = initial(seeds)
        out = []
        for i, s in enumerate(seeds):
            a, g = agent[i:i + 1], goal[i:i + 1]
            chunk = expert(a, g, cfg.chunk)
            path = a + MAX_STEP * np.cumsum(chunk, 1)[0]
            frames = [a] + [path[min(len(path) - 1, (f * cfg.chunk) // (cfg.latent_frames - 1) - 1)][None]
                            for f in range(1, cfg.latent_frames)]
            lat = torch.cat([_obs(model, p, g, np.zeros((1, 2)))["latent"] for p in frames], 2).cpu()
            o = _obs(model, a, g, np.zeros((1, 2)))
            out.append({"id": i, "seed": int(s), "video": lat,
                        "actions": torch.from_numpy(chunk / ACTION_SCALE).float(),
                        "context": o["context"].cpu(), "proprio": o["proprio"].cpu()})
        return out

    def seed_metrics(self, result):
        return {"final_dist": float(np.mean(result["final_dist"]))}

    def task_info(self, task, max_steps):
        return {"horizon": HORIZON if max_steps is None else int(max_steps), "tolerance": TOL}


@hookimpl
def qwc_benchmarks():
    return [Reach2D()]
