"""The push2d benchmark plugin: qwc's own numpy tabletop (push_short, push_long), its data roles, D_cal, closed-loop
rollouts, held-out chunks, and the adapters for Fast-WAM (config tiny) and LingBot-VA (configs push2d, push2d_p2).

The bundled checkpoints it trained live in ``data/`` beside this file (scripts/train_fastwam_push2d.py,
scripts/train_lingbot_push2d.py write them; scripts/bundle_push2d_checkpoint.py bundles a Fast-WAM lineage).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from qwc.benchmark import Benchmark
from qwc.plugins import hookimpl

from . import TASKS, data_roles, get_task

DATA = Path(__file__).resolve().parent / "data"
FASTWAM_CHECKPOINT = DATA / "fastwam_push2d.pt"
LINGBOT_CHECKPOINT = DATA / "lingbot_va_push2d"


class _FastWAM:
    """Fast-WAM's loop: execute ``execute_steps`` actions of each chunk, then replan (fastwam_adapter)."""

    @staticmethod
    def rollout(plugin, model, task, seeds, execute_steps, max_steps, noise_seed, progress):
        from . import rollout
        from .fastwam_adapter import make_policy_fn
        kw = {} if execute_steps is None else {"execute_steps": execute_steps}
        return rollout(make_policy_fn(plugin, model, seed=noise_seed), task, list(seeds), max_steps=max_steps,
                       progress=progress, **kw)

    @staticmethod
    def calibration_set(plugin, model, n, seed):
        from .fastwam_adapter import calibration_set
        return calibration_set(plugin, model, n, protocol_seed=seed)

    @staticmethod
    def held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed):
        from .fastwam_adapter import held_out_chunks
        return held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed)

    @staticmethod
    def bundled_checkpoint(config):
        return str(FASTWAM_CHECKPOINT) if FASTWAM_CHECKPOINT.is_file() else None


class _LingBotVA:
    """LingBot-VA's released loop: a persistent cache per episode batch, commit after every chunk (lingbot_adapter)."""

    @staticmethod
    def rollout(plugin, model, task, seeds, execute_steps, max_steps, noise_seed, progress):
        from .lingbot_adapter import closed_loop
        return closed_loop(plugin, model, task, list(seeds), seed=noise_seed, progress=progress, max_steps=max_steps,
                           execute_steps=execute_steps)

    @staticmethod
    def calibration_set(plugin, model, n, seed):
        from .lingbot_adapter import calibration_set
        return calibration_set(plugin, model, n, protocol_seed=seed)

    @staticmethod
    def held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed):
        from .lingbot_adapter import held_out_chunks
        return held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed)

    @staticmethod
    def bundled_checkpoint(config):
        """The bundled folder, for the config its config.json names (the loader's own resolution: a config.json
        matching no config is an error, not a guess); the other push2d config has none."""
        from qwc.arch_plugins.lingbot_va import checkpoint as ckpt
        from qwc.arch_plugins.lingbot_va.plugin import CONFIGS
        tdir = LINGBOT_CHECKPOINT / "transformer"
        if (tdir / "config.json").is_file() and ckpt.resolve_config(
                ckpt.read_config(str(tdir)), CONFIGS, None, f"bundled LingBot-VA {tdir}") == config:
            return str(LINGBOT_CHECKPOINT)
        return None


ADAPTERS = {"fastwam": (_FastWAM, ("tiny",)), "lingbot_va": (_LingBotVA, ("push2d", "push2d_p2"))}


class Push2D(Benchmark):
    name = "push2d"
    tasks = tuple(TASKS)
    default_tasks = tuple(sorted(TASKS))
    default_episodes = 256
    closed_loop_task = "push_long"
    shardable_episodes = True     # lockstep batches, noise through qwc.batch_rows (tests/test_executor.py)
    supports = {arch: configs for arch, (_, configs) in ADAPTERS.items()}

    def _adapter(self, plugin, model):
        from qwc.benchmark import model_config
        self.check_supported(plugin.name, model_config(model), "push2d")
        return ADAPTERS[plugin.name][0]

    def check_task(self, task: str) -> str:
        if task not in TASKS:
            from qwc.errors import BenchmarkError
            raise BenchmarkError(f"unknown push2d task {task!r}; known: {sorted(TASKS)}")
        return get_task(task).name

    def data_roles(self, protocol_seed: int, **sizes):
        return data_roles(protocol_seed, **sizes)

    def calibration_set(self, plugin, model, n: int, seed: int) -> list:
        """D_cal: clean expert trajectories of the D_cal seeds of protocol seed ``seed``."""
        return self._adapter(plugin, model).calibration_set(plugin, model, n, seed)

    def rollout(self, plugin, model, task: str, seeds: Sequence[int], *, execute_steps: Optional[int] = None,
                max_steps: Optional[int] = None, noise_seed: int = 42, progress: bool = False) -> dict:
        return self._adapter(plugin, model).rollout(plugin, model, task, seeds, execute_steps, max_steps, noise_seed,
                                                    progress)

    def held_out_chunks(self, plugin, model, task, protocol_seed, trajectories, noise_seed=42):
        return self._adapter(plugin, model).held_out_chunks(plugin, model, task, protocol_seed, trajectories,
                                                            noise_seed)

    def bundled_checkpoint(self, arch: str, config: str) -> Optional[str]:
        if not self.supports_pair(arch, config):
            return None
        return ADAPTERS[arch][0].bundled_checkpoint(config)

    def seed_metrics(self, result: dict) -> dict:
        return {"final_dist": float(np.mean(result["final_dist"])),
                "final_dist_median": float(np.median(result["final_dist"])),
                "stage_mean": float(np.mean(result["stage"]))}

    def summary_metrics(self, per_seed: list) -> dict:
        from qwc.evaluate import sample_std
        fd = [e["final_dist"] for e in per_seed]
        return {"final_dist_mean": float(np.mean(fd)), "final_dist_std": sample_std(fd)}

    def task_info(self, task: str, max_steps: Optional[int]) -> dict:
        spec = get_task(task)
        return {"horizon": spec.max_steps if max_steps is None else int(max_steps), "tolerance": spec.tol}


@hookimpl
def qwc_benchmarks():
    return [Push2D()]
