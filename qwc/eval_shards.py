"""Closed-loop episodes sharded into fixed-size batches, one executor task per batch (``qwc eval --episode-batch N``).

The evaluation of a (task, protocol seed) runs its test episodes in lockstep as one batch. Sharded, batch k runs
episodes [kN, (k+1)N) of that batch on a worker, with the sampling noise of those rows of the full batch
(:mod:`qwc.batch_rows`), and the gathered per-episode results are concatenated in episode order: the same outcomes,
distances and steps as the unsharded run, bit for bit where the policy's kernels are row-independent (CPU: checked by
tests/test_executor.py). ``policy_calls`` is the largest of the shards' (the lockstep batch replans until its last
episode ends). Every shard's task is submitted before any is awaited, so all (task, seed) pairs fan out at once.

A worker loads the model from its path once and keeps it for the shards that follow (the path must be readable on
every node of a cluster). This module knows no benchmark: ``load`` and ``rollout`` (module-level functions, sent to
the workers by reference) say how a model is loaded and how a batch of episodes runs.
"""
from __future__ import annotations

import os
from typing import Callable, Optional, Sequence

import numpy as np

from . import batch_rows
from .errors import QwcError

__all__ = ["shards", "ShardedRollouts", "run_shard", "merge"]

PER_EPISODE = ("success", "final_dist", "final_dists", "steps_to_success", "steps", "stage", "seeds")
_MODELS: dict = {}          # per worker process: (path, mtime, config, backend, device) -> (model, plugin)


MIN_BATCH = 4      # below it, CPU GEMMs take other kernels (qwc.batch_rows): shards would not match one batch


def shards(n: int, batch: int) -> list:
    """[(lo, hi)] batches of ``batch`` episodes covering range(n), the last one shorter (and padded when run)."""
    if not isinstance(batch, int) or isinstance(batch, bool) or batch < MIN_BATCH:
        raise QwcError(f"--episode-batch must be {MIN_BATCH} or more episodes, got {batch!r}: smaller batches run other "
                       f"matrix kernels, and their results would not be those of the unsharded evaluation")
    return [(lo, min(lo + batch, n)) for lo in range(0, n, batch)]


def _model(load: Callable, source: dict):
    path = source["path"]
    try:
        stamp = os.stat(os.path.join(path, "manifest.json") if os.path.isdir(path) else path).st_mtime_ns
    except OSError:
        raise QwcError(f"qwc eval worker: cannot read {path} (on a cluster, every node must see the artifact at the "
                       f"same path)") from None
    key = (path, stamp, source.get("config"), source.get("backend"), source.get("device"))
    if key not in _MODELS:
        _MODELS.clear()                     # one model per worker at a time
        model, plugin, _ = load(path, None, source.get("config"), backend=source.get("backend", "emulator"),
                                device=source.get("device"))
        model.eval()
        _MODELS[key] = (model, plugin)
    return _MODELS[key]


def run_shard(load: Callable, rollout: Callable, source: dict, task: str, seeds: Sequence[int], lo: int, hi: int,
              batch: int, execute_steps: int, max_steps: Optional[int], noise_seed: int) -> dict:
    """Episodes [lo, hi) of the batch ``seeds`` (its initial-state seeds) with rows [lo, hi) of its noise, padded to
    ``batch`` episodes (or the whole batch where it is smaller) with copies of the last one (dropped)."""
    model, plugin = _model(load, source)
    pad = max(0, min(batch, len(seeds)) - (hi - lo))
    run = list(seeds[lo:hi]) + [seeds[hi - 1]] * pad
    with batch_rows.rows(lo, hi, len(seeds), pad):
        r = rollout(plugin, model, task, run, execute_steps, max_steps, False, noise_seed)
    out = {k: np.asarray(r[k])[:hi - lo] for k in PER_EPISODE if k in r}
    out["policy_calls"] = int(r["policy_calls"])
    return out


def merge(parts: Sequence[dict]) -> dict:
    """The shards' results as one batch's, in episode order."""
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "policy_calls"}
    out["policy_calls"] = max(p["policy_calls"] for p in parts)
    return out


class ShardedRollouts:
    """Runs every batch of every (task, protocol seed) through ``executor`` at construction; then, called like
    ``qwc.evaluate._rollout`` (the ``rollout`` argument of ``qwc.evaluate.evaluate``), returns the gathered result of
    the batch it is asked for. A batch that failed on its worker (after its retry) is an error naming it."""

    def __init__(self, executor, load: Callable, rollout: Callable, source: dict, batches: dict, batch: int,
                 execute_steps: int, max_steps: Optional[int], noise_seed: int, num_gpus: float = 0,
                 progress: bool = True):
        """``batches``: {(task, protocol seed): initial-state seeds of its test episodes}."""
        items, labels, where = [], [], []
        for (task, ps), seeds in batches.items():
            seeds = [int(s) for s in seeds]
            for lo, hi in shards(len(seeds), batch):
                items.append((load, rollout, source, task, seeds, lo, hi, batch, execute_steps, max_steps, noise_seed))
                labels.append(f"{task} seed {ps} episodes {lo}-{hi - 1}")
                where.append((task, tuple(seeds)))

        def note(o):
            s = o.value["success"]
            return f"({int(s.sum())}/{len(s)} succeeded)"
        outs = executor.map(run_shard, items, labels, num_cpus=1, num_gpus=num_gpus, what="episode batches",
                            progress=progress, note=note)
        bad = [o for o in outs if not o.ok]
        if bad:
            raise QwcError(f"qwc eval: {len(bad)} episode batch(es) failed after {bad[0].attempts} attempts: "
                           + "; ".join(f"{o.label}: {o.error.strip().splitlines()[-1]}" for o in bad)
                           + f"\n--- {bad[0].label}:\n{bad[0].error}")
        self._settings = (execute_steps, max_steps, noise_seed)
        self._done: dict = {}
        for w, o in zip(where, outs):
            self._done.setdefault(w, []).append(o.value)

    def __call__(self, plugin, model, task, seeds, execute_steps, max_steps, progress, noise_seed) -> dict:
        key = (task, tuple(int(s) for s in seeds))
        if (execute_steps, max_steps, noise_seed) != self._settings:
            raise QwcError(f"qwc eval: the sharded episodes ran with (execute_steps, max_steps, noise_seed) = "
                           f"{self._settings}, asked for {(execute_steps, max_steps, noise_seed)}")
        if key not in self._done:
            raise QwcError(f"qwc eval: no sharded episodes were run for {task} with these {len(seeds)} test states")
        return merge(self._done[key])
