"""The Meta-World MT1 benchmark plugin (optional extra ``qwc[metaworld]``): MT1 tasks with scripted experts, data
roles, D_cal, the closed loop, and the Fast-WAM adapter (config ``metaworld``; fastwam_adapter.py).

Not a compile default (``compile_default = False``): its simulator is an optional extra and its rollouts are slow, so
``qwc compile --arch fastwam --config metaworld`` keeps the arch's synthetic calibration and recipe
quantwams-synthetic; ``--calib metaworld`` opts in (D_cal from clean expert demos of the calibration seeds, the
bundled reach-v3 checkpoint in ``data/`` when no --checkpoint is given, and Meta-World rollouts for quantwams).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

from qwc.benchmark import Benchmark
from qwc.plugins import hookimpl

TASKS = ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "button-press-v3")   # MT1 tasks with experts
CONFIG = "metaworld"
DATA = Path(__file__).resolve().parent / "data"
CHECKPOINT = DATA / "fastwam_metaworld_reach.pt"
PROF_OFFSET = 5000    # D_prof: the validation range from 70,000 + 5,000 (disjoint from D_val for n_val <= 5,000)


@dataclass(frozen=True)
class MetaWorldRoles:
    protocol_seed: int
    cal: List[int]
    prof: List[int]
    val: List[int]
    test: List[int]

    def as_dict(self):
        return {"cal": self.cal, "prof": self.prof, "val": self.val, "test": self.test}


class MetaWorld(Benchmark):
    name = "metaworld"
    title = "Meta-World"
    tasks = TASKS
    default_tasks = ("reach-v3",)
    default_episodes = 50
    default_max_steps = 200
    closed_loop_task = "reach-v3"
    compile_default = False
    supports = {"fastwam": (CONFIG,)}

    def available(self) -> Optional[str]:
        try:
            from .env import require_metaworld
            require_metaworld()
        except ImportError as e:
            return str(e)
        return None

    def data_roles(self, protocol_seed: int, n_cal: int = 32, n_prof: int = 32, n_val: int = 64,
                   n_test: int = 50) -> MetaWorldRoles:
        from .fastwam_adapter import seeds_for
        return MetaWorldRoles(protocol_seed, seeds_for("cal", n_cal), seeds_for("val", n_prof, offset=PROF_OFFSET),
                              seeds_for("val", n_val), seeds_for("test", n_test, protocol_seed))

    def calibration_set(self, plugin, model, n: int, seed: int, task: Optional[str] = None) -> list:
        """D_cal: clean expert demos of the calibration seeds (90,000 + i; the same for every protocol seed)."""
        from qwc.benchmark import model_config
        self.check_supported(plugin.name, model_config(model), "metaworld")
        from .fastwam_adapter import calibration_set
        return calibration_set(model, task or self.closed_loop_task, n)

    def rollout(self, plugin, model, task: str, seeds: Sequence[int], *, execute_steps: Optional[int] = None,
                max_steps: Optional[int] = None, noise_seed: int = 42, progress: bool = False) -> dict:
        from qwc.benchmark import model_config
        self.check_supported(plugin.name, model_config(model), "metaworld")
        from .fastwam_adapter import make_policy_fn, rollout_wam
        seeds = list(seeds)
        r = rollout_wam(make_policy_fn(plugin, model, self.check_task(task), seed=noise_seed), task, seeds,
                        8 if execute_steps is None else execute_steps,
                        self.default_max_steps if max_steps is None else max_steps)
        r["seeds"] = seeds
        return r

    def bundled_checkpoint(self, arch: str, config: str) -> Optional[str]:
        if self.supports_pair(arch, config) and CHECKPOINT.is_file():
            return str(CHECKPOINT)
        return None

    def seed_metrics(self, result: dict) -> dict:
        return {"seeds": [result["seeds"][0], result["seeds"][-1]]}

    def task_info(self, task: str, max_steps: Optional[int]) -> dict:
        return {"horizon": self.default_max_steps if max_steps is None else int(max_steps)}


@hookimpl
def qwc_benchmarks():
    return [MetaWorld()]
