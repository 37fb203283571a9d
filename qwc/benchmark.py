"""Benchmark plugins: what a closed-loop benchmark provides, and how the core finds one for an (arch, config) pair.

A benchmark owns its environments, tasks, scripted experts, data roles (D_cal / D_prof / D_val / D_test per protocol
seed), demonstrations, closed-loop rollouts and the adapters that turn its observations into a given arch's policy
inputs. It declares the (arch, configs) it supports; the core refuses any other pair with a message naming the
supported ones. The core knows no benchmark: benchmarks register through the ``qwc`` entry-point group
(hook ``qwc_benchmarks``) like archs, passes, backends and recipes, and the core calls only the hooks below.

Who uses what:

- ``qwc eval DIR --benchmark B`` (qwc.evaluate, the benchmark-independent protocol): ``data_roles``, ``rollout``,
  ``held_out_chunks`` (optional: the open-loop chunk errors), ``seed_metrics`` / ``summary_metrics`` (extra figures).
- ``qwc compile`` (qwc.compiler): the compile's benchmark (:func:`compile_benchmark`) gives the bundled checkpoint
  (``bundled_checkpoint``), D_cal (``calibration_set``), the data roles the calibration set must be disjoint from,
  and the closed-loop rollouts the schedule pass replays (``closed_loop``, recipe quantwams).
"""
from __future__ import annotations

from typing import Optional, Sequence

from .errors import BenchmarkError

__all__ = ["Benchmark", "BenchmarkError", "model_config", "compile_benchmark", "calibration_for", "has_closed_loop"]

class Benchmark:
    """Base class of a benchmark plugin (subclass it; a plain object with the same attributes works too)."""

    name: str = ""
    title: str = ""                   # the name in messages (default: name), e.g. "Meta-World"
    tasks: tuple = ()                 # task names
    default_tasks: tuple = ()         # what `qwc eval` runs without --task (default: every task)
    default_episodes: int = 256       # `qwc eval`'s default test episodes per protocol seed
    default_max_steps: Optional[int] = None   # an episode cap of `qwc eval` (None: the task's own horizon)
    closed_loop_task: Optional[str] = None    # the task the compile's schedule audit rolls out (None: the first)
    # the compile's default for its pairs when --calib names no benchmark (D_cal, rollouts, bundled checkpoint); a
    # benchmark whose simulator is an optional extra or slow to roll out says False: `--calib NAME` opts in
    compile_default: bool = True
    # episodes are independent rows of one lockstep batch whose policy noise is drawn through qwc.batch_rows, so a
    # batch cut into shards (`qwc eval --episode-batch`, `--executor ray`) gives the unsharded results
    shardable_episodes: bool = False
    supports: dict = {}               # arch name -> tuple of config names

    # --- what is supported -----------------------------------------------------------------------------------------
    def supports_pair(self, arch: str, config: Optional[str]) -> bool:
        return config in tuple(self.supports.get(arch, ()))

    def supported_text(self) -> str:
        return "; ".join(f"{a} (config {', '.join(c)})" for a, c in sorted(self.supports.items())) or "nothing"

    def check_supported(self, arch: str, config: Optional[str], what: str = "") -> None:
        """Refuse an (arch, config) pair this benchmark has no adapter for, naming what it supports."""
        if not self.supports_pair(arch, config):
            lead = f"{what}: " if what else ""
            raise BenchmarkError(f"{lead}benchmark {self.name!r} does not support arch {arch!r} config {config!r}; "
                                 f"it supports {self.supported_text()}")

    def check_task(self, task: str) -> str:
        if task not in self.tasks:
            raise BenchmarkError(f"unknown {self.title or self.name} task {task!r}; known: {list(self.tasks)}")
        return task

    def available(self) -> Optional[str]:
        """None when the benchmark can run here, else why not (e.g. its simulator extra is not installed)."""
        return None

    # --- hooks (override) ------------------------------------------------------------------------------------------
    def data_roles(self, protocol_seed: int, **sizes):
        """The disjoint initial-state seeds of protocol seed ``protocol_seed``: an object with list attributes
        ``cal``, ``prof``, ``val``, ``test`` (sizes ``n_cal``, ``n_prof``, ``n_val``, ``n_test``) and ``as_dict()``."""
        raise NotImplementedError

    def calibration_set(self, plugin, model, n: int, seed: int) -> list:
        """D_cal of protocol seed ``seed``: ``n`` trajectories in the arch's calibration schema
        (``plugin.calibration_schema(model)``), each with an int ``id`` and its initial-state ``seed``."""
        raise NotImplementedError

    def rollout(self, plugin, model, task: str, seeds: Sequence[int], *, execute_steps: Optional[int] = None,
                max_steps: Optional[int] = None, noise_seed: int = 42, progress: bool = False) -> dict:
        """Episodes from the initial-state ``seeds`` in lockstep under the arch's control loop, with the policy's
        sampling noise seeded by ``noise_seed`` at every call. Returns at least ``success`` [B] bool,
        ``steps_to_success`` [B] (-1 where failed) and ``policy_calls``."""
        raise NotImplementedError

    def closed_loop(self, plugin, model, seeds: Sequence[int], task: Optional[str] = None):
        """Per-episode success (bool array) of episodes from ``seeds``: the schedule pass's rollouts."""
        task = task or self.closed_loop_task or self.tasks[0]
        return self.rollout(plugin, model, task, list(seeds))["success"]

    held_out_chunks = None
    """Optional ``held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed) -> (model actions,
    expert actions, states)`` at held-out states (never a test state): enables the open-loop chunk errors."""

    def bundled_checkpoint(self, arch: str, config: str) -> Optional[str]:
        """A checkpoint of (arch, config) trained on this benchmark and shipped with it, or None."""
        return None

    def task_info(self, task: str, max_steps: Optional[int]) -> dict:
        """Figures of a task that `qwc eval` reports with its results (e.g. ``horizon``, ``tolerance``)."""
        return {"horizon": max_steps}

    def seed_metrics(self, result: dict) -> dict:
        """Extra per-protocol-seed figures from a ``rollout`` result (e.g. push2d's final puck-goal distance)."""
        return {}

    def summary_metrics(self, per_seed: list) -> dict:
        """Extra figures over the protocol seeds' entries."""
        return {}


def model_config(model) -> Optional[str]:
    """The config name of an FP model or of a model loaded from an artifact."""
    cfg = getattr(model, "qwc_config", None)
    if cfg is None and getattr(model, "qwc_artifact", None) is not None:
        cfg = model.qwc_artifact.plan.config
    return cfg


def has_closed_loop(benchmark) -> bool:
    """Whether ``benchmark`` runs closed-loop rollouts (overrides ``closed_loop`` or ``rollout`` of the base class)."""
    if benchmark is None or not callable(getattr(benchmark, "closed_loop", None)):
        return False
    if not isinstance(benchmark, Benchmark):
        return True
    cls = type(benchmark)
    return cls.closed_loop is not Benchmark.closed_loop or cls.rollout is not Benchmark.rollout


def compile_benchmark(reg, arch: str, config: Optional[str], name: Optional[str] = None):
    """The benchmark a compile of (arch, config) uses for D_cal, data roles, rollouts and the bundled checkpoint:
    the one named ``name`` (``--calib BENCHMARK``, told from a path by qwc.calib_source; refused if it does not
    support the pair), else the registered benchmark with ``compile_default`` that supports the pair, else None (the
    arch's own synthetic calibration set, no closed-loop rollouts). Two default benchmarks for one pair are an error
    naming both."""
    if name is not None:
        b = reg.benchmark(name)
        b.check_supported(arch, config, "qwc compile --calib")
        why = b.available()
        if why:
            raise BenchmarkError(f"qwc compile --calib {name}: {why}")
        return b
    if config is None:
        return None
    found = [b for b in reg.benchmarks_for(arch, config) if getattr(b, "compile_default", True)]
    if len(found) > 1:
        raise BenchmarkError(f"benchmarks {', '.join(repr(b.name) for b in found)} are each a compile default for "
                             f"{arch}/{config}: pass --calib with one of them")
    return found[0] if found else None


def calibration_for(plugin, model, n: int, seed: int, benchmark=None, reg=None) -> list:
    """The compile's default calibration set of ``model`` without ``--calib``: the D_cal of its compile benchmark
    (``benchmark``, else :func:`compile_benchmark` of its (arch, config)), else the arch's own ``calibration_set``."""
    if benchmark is None:
        from .plugins import registry
        benchmark = compile_benchmark(reg or registry(), plugin.name, model_config(model))
    if benchmark is not None:
        return benchmark.calibration_set(plugin, model, n, seed)
    return plugin.calibration_set(model, n, seed)
