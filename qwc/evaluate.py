"""Closed-loop evaluation under the paper's protocol (QuantWAMs section 4.2) and the ``qwc eval`` subcommand.

The protocol is benchmark-independent; a benchmark plugin (qwc.benchmark, found by name in the registry) supplies
only environments, data roles and adapters. For every protocol seed ``s`` the final-test initial states are
``benchmark.data_roles(s).test`` (the first ``episodes`` of the role, so every compared method runs on identical
states), all episodes run batched in lockstep under the arch's control loop (``benchmark.rollout``: Fast-WAM executes
``execute_steps`` actions of each chunk, then replans), and the policy's sampling noise is fixed per call
(``noise_seed`` 42, as Fast-WAM's released loop seeds it). Results are the mean and the sample std over protocol
seeds, with the per-seed values, steps to success, the benchmark's own figures (push2d: the final puck-goal
distance) and, where the benchmark has held-out chunks, the open-loop action-chunk error against its scripted expert
and, when an FP reference model is given, against the reference on held-out states (expert demonstrations from the
D_val seeds of each protocol seed, never a test state), beside the reference's own noise floor (the same error
between two sampling-noise seeds of the reference). An (arch, config) pair the benchmark does not support is refused
before any episode runs, naming the supported pairs.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

__all__ = ["evaluate", "open_loop_error", "expert_chunk_error", "load_model", "format_table", "register_cli",
           "get_benchmark", "main"]

DEFAULT_SEEDS = (42, 43, 44)
DEFAULT_BENCHMARK = "push2d"


def get_benchmark(benchmark=DEFAULT_BENCHMARK):
    """A benchmark plugin by name from the registry (a Benchmark object is returned as it is)."""
    if not isinstance(benchmark, str):
        return benchmark
    from .plugins import registry
    return registry().benchmark(benchmark)


def sample_std(x) -> float:
    x = np.asarray(x, np.float64)
    return float(x.std(ddof=1)) if len(x) > 1 else 0.0


_sample_std = sample_std


def success_summary(per_seed: Sequence[dict]) -> dict:
    """The protocol's summary over protocol seeds of per-seed entries (``success``, ``steps_to_success`` or None):
    mean and sample std of success, the per-seed values, and steps to success over the seeds that had any."""
    sv = [e["success"] for e in per_seed]
    st = [e["steps_to_success"] for e in per_seed if e["steps_to_success"] is not None]
    return {"success_mean": float(np.mean(sv)), "success_std": _sample_std(sv), "success_per_seed": sv,
            "steps_to_success_mean": float(np.mean(st)) if st else None,
            "steps_to_success_std": _sample_std(st) if st else None}


def eval_device(device: Optional[str]) -> torch.device:
    """The evaluation device (default cpu); cuda without a CUDA device is an error, not a fallback."""
    from .device import cpu_or_cuda
    return cpu_or_cuda("cpu" if device is None else device, "qwc eval")


def load_model(model_or_artifact, plugin=None, config: Optional[str] = None, backend: str = "emulator",
               device: Optional[str] = None):
    """(model, plugin, description) from an nn.Module, an Artifact, an artifact directory or an FP checkpoint file.

    Artifacts are loaded with ``backend`` onto ``device`` (default cpu), FP checkpoints are moved there; a given
    nn.Module is used as it is."""
    from .plugins import registry
    obj = model_or_artifact
    dev = eval_device(device) if not isinstance(obj, torch.nn.Module) else None
    if isinstance(obj, torch.nn.Module):
        if plugin is None:
            art = getattr(obj, "qwc_artifact", None)
            if art is None:
                raise ValueError("evaluate: pass the arch plugin with a bare model")
            plugin = registry().arch(art.plan.arch)
        art = getattr(obj, "qwc_artifact", None)
        return obj, plugin, {"kind": "artifact" if art is not None else "model",
                             "path": str(art.path) if art is not None else None}
    from .artifact import Artifact
    where = {"backend": backend, "device": str(dev)}
    if isinstance(obj, Artifact):
        from . import load
        model = load(obj, backend=backend, device=dev)
        return model, plugin or registry().arch(obj.plan.arch), {"kind": "artifact", "path": str(obj.path),
                                                                   "recipe": obj.manifest.get("recipe"), **where}
    path = Path(obj)
    if path.is_dir() and not (path / "manifest.json").is_file() and (path / "transformer" / "config.json").is_file():
        plugin = plugin or registry().arch("lingbot_va")     # the diffusers folder layout of LingBot-VA
        model = plugin.load(str(path), config).to(dev)
        return model, plugin, {"kind": "checkpoint", "path": str(path), "recipe": "fp32", "device": str(dev)}
    if path.is_dir():
        from . import load
        model = load(path, backend=backend, device=dev)
        art = model.qwc_artifact
        return model, plugin or registry().arch(art.plan.arch), {"kind": "artifact", "path": str(path),
                                                                   "recipe": art.manifest.get("recipe"), **where}
    if path.is_file():
        plugin = plugin or registry().arch("fastwam")
        model = plugin.load(str(path), config).to(dev)
        return model, plugin, {"kind": "checkpoint", "path": str(path), "recipe": "fp32", "device": str(dev)}
    from .errors import QwcError
    raise QwcError(f"qwc eval: {obj} is neither an artifact directory nor a checkpoint (a Fast-WAM .pt file or a "
                   f"LingBot-VA folder with transformer/config.json)")


def _held_out_chunks(bench, plugin, model, task: str, protocol_seed: int, trajectories: int, noise_seed: int):
    """(model actions, expert actions, states) at held-out states, from the benchmark's ``held_out_chunks``."""
    hook = getattr(bench, "held_out_chunks", None)
    if hook is None:
        from .errors import BenchmarkError
        raise BenchmarkError(f"benchmark {bench.name!r} has no held-out chunks: the open-loop chunk errors (and "
                             f"--reference) are not available on it")
    return hook(plugin, model, task, protocol_seed, trajectories, noise_seed)


def expert_chunk_error(plugin, model, task: str, protocol_seed: int = 42, trajectories: int = 16,
                       noise_seed: int = 42, benchmark=DEFAULT_BENCHMARK) -> dict:
    """Relative MSE of the model's action chunks vs the scripted expert's clean chunks on held-out states (clean
    expert demos of the D_val seeds, 4 points each): a closed-loop-free check of how well the policy imitates."""
    a, expert, states = _held_out_chunks(get_benchmark(benchmark), plugin, model, task, protocol_seed, trajectories,
                                         noise_seed)
    return {"rel_mse": float(np.mean((a - expert) ** 2) / np.mean(expert ** 2)), "states": int(states)}


def open_loop_error(plugin, model, reference, task: str, protocol_seed: int = 42, trajectories: int = 32,
                    noise_seed: int = 42, ref_plugin=None, benchmark=DEFAULT_BENCHMARK) -> dict:
    """Relative MSE of the model's action chunks vs the reference's (same obs, same noise seed) on held-out states,
    and the reference's noise floor (reference with ``noise_seed`` vs ``noise_seed + 1``)."""
    ref_plugin = ref_plugin or plugin
    if ref_plugin.name != plugin.name:
        from .errors import QwcError
        raise QwcError(f"open-loop error: the reference is a {ref_plugin.name} model, the evaluated one "
                       f"{plugin.name}: chunks are only comparable within one arch")
    bench = get_benchmark(benchmark)
    a, _, states = _held_out_chunks(bench, plugin, model, task, protocol_seed, trajectories, noise_seed)
    r = _held_out_chunks(bench, ref_plugin, reference, task, protocol_seed, trajectories, noise_seed)[0]
    r2 = _held_out_chunks(bench, ref_plugin, reference, task, protocol_seed, trajectories, noise_seed + 1)[0]
    den = float(np.mean(r ** 2))
    return {"rel_mse": float(np.mean((a - r) ** 2) / den), "mse": float(np.mean((a - r) ** 2)),
            "noise_floor_rel_mse": float(np.mean((r2 - r) ** 2) / den), "states": int(states)}


def evaluate(model_or_artifact, plugin=None, task: Optional[str] = None, episodes: Optional[int] = None,
             protocol_seeds: Sequence[int] = DEFAULT_SEEDS, execute_steps: int = 8, progress: bool = True,
             reference=None, noise_seed: int = 42, open_loop_trajectories: int = 32,
             keep_outcomes: bool = True, max_steps: Optional[int] = None, expert_error: Optional[bool] = None,
             backend: str = "emulator", device: Optional[str] = None, benchmark=DEFAULT_BENCHMARK,
             rollout=None) -> dict:
    """Closed-loop evaluation of one task of ``benchmark`` (a name or a Benchmark; default push2d) under the paper's
    protocol; returns a JSON-able dict.

    ``model_or_artifact``: an FP or loaded quantized model (with ``plugin``), an Artifact, an artifact directory
    (loaded with the emulator backend) or an FP checkpoint file. ``task``: default the benchmark's first task;
    ``episodes``: default the benchmark's ``default_episodes``. ``reference`` (same kinds, usually the FP model)
    enables the open-loop action-chunk error. Keys: success_mean, success_std (sample std over protocol seeds),
    success_per_seed, per_seed (success, steps_to_success, outcomes and the benchmark's figures per seed),
    steps_to_success_mean/std (over successful episodes), expert_chunk_rel_mse (``expert_error``: default where the
    benchmark has held-out chunks), open_loop (or None), the benchmark's summary figures (push2d: final_dist_mean/std)
    and the protocol settings. ``max_steps`` cuts episodes before the task's horizon (smoke tests only; not the
    protocol). ``backend`` and ``device`` place what is loaded here (artifacts, checkpoints; the reference too); a
    given model runs where it is.
    ``rollout``: runs the episodes instead of the benchmark's ``rollout``, with its arguments (``qwc eval
    --episode-batch``: qwc.eval_shards.ShardedRollouts, the batches gathered from an executor).
    """
    from .benchmark import model_config
    from .errors import BenchmarkError
    t0 = time.time()
    bench = get_benchmark(benchmark)
    episodes = bench.default_episodes if episodes is None else episodes
    check_protocol(episodes, protocol_seeds, execute_steps, max_steps, noise_seed)
    task = bench.check_task(task or bench.tasks[0])
    has_chunks = getattr(bench, "held_out_chunks", None) is not None
    if expert_error and not has_chunks or reference is not None and not has_chunks:
        _held_out_chunks(bench, None, None, task, 0, 0, 0)      # raises, naming the benchmark
    expert_error = has_chunks if expert_error is None else expert_error
    why = bench.available()
    if why:
        raise BenchmarkError(f"benchmark {bench.name!r} cannot run here: {why}")
    model, plugin, desc = load_model(model_or_artifact, plugin, backend=backend, device=device)
    bench.check_supported(plugin.name, model_config(model), f"evaluating on {bench.name}")
    ref = None
    if reference is not None:
        ref, ref_plugin, ref_desc = load_model(reference, plugin, device=device)
    model.eval()
    bar = None
    seeds = [int(s) for s in protocol_seeds]
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seeds), desc=f"eval {bench.name} {task}", leave=False)
    per_seed = []
    for ps in seeds:
        test = bench.data_roles(ps, n_test=episodes).test
        r = (rollout or bench.rollout)(plugin, model, task, test, execute_steps=execute_steps, max_steps=max_steps,
                                     noise_seed=noise_seed, progress=progress)
        succ = np.asarray(r["success"], bool)
        sts = np.asarray(r["steps_to_success"])[succ]
        entry = {"protocol_seed": ps, "episodes": int(len(test)), "success": float(succ.mean()),
                 "steps_to_success": float(sts.mean()) if len(sts) else None,
                 "policy_calls": int(r["policy_calls"]), **bench.seed_metrics(r)}
        if keep_outcomes:
            entry["outcomes"] = "".join("1" if s else "0" for s in succ)
        if expert_error:
            entry["expert_chunk_rel_mse"] = expert_chunk_error(plugin, model, task, ps, 16, noise_seed,
                                                               bench)["rel_mse"]
        if ref is not None:
            entry["open_loop"] = open_loop_error(plugin, model, ref, task, ps, open_loop_trajectories,
                                                 noise_seed, ref_plugin, bench)
        per_seed.append(entry)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{entry['success']:.3f}")
    if bar is not None:
        bar.close()
    out = {"benchmark": bench.name, "task": task, "episodes_per_seed": int(episodes), "protocol_seeds": seeds,
           "execute_steps": int(execute_steps), "noise_seed": int(noise_seed),
           **bench.task_info(task, max_steps), "model": desc,
           **success_summary(per_seed), **bench.summary_metrics(per_seed),
           "expert_chunk_rel_mse": (float(np.mean([e["expert_chunk_rel_mse"] for e in per_seed]))
                                    if expert_error else None),
           "per_seed": per_seed, "open_loop": None, "wall_s": None}
    if ref is not None:
        ol = [e["open_loop"] for e in per_seed]
        out["reference"] = ref_desc
        out["open_loop"] = {"rel_mse_mean": float(np.mean([o["rel_mse"] for o in ol])),
                            "rel_mse_std": sample_std([o["rel_mse"] for o in ol]),
                            "noise_floor_rel_mse_mean": float(np.mean([o["noise_floor_rel_mse"] for o in ol])),
                            "states_per_seed": ol[0]["states"], "held_out_role": "val"}
    out["wall_s"] = round(time.time() - t0, 1)
    return out


def format_table(results: Sequence[dict]) -> str:
    """One row per task: success mean +- std, per-seed values, final distance, steps to success, open-loop chunk
    error vs the scripted expert and (with a reference) vs the reference model."""
    hdr = (f"{'task':<11} {'episodes':>8} {'success':>15}  {'per seed':<22} {'final dist':>10} {'steps':>7} "
           f"{'vs expert':>9} {'open-loop rel MSE vs ref':>26}")
    lines = [hdr, "-" * len(hdr)]
    for r in results:
        ps = " ".join(f"{v:.3f}" for v in r["success_per_seed"])
        st = f"{r['steps_to_success_mean']:.1f}" if r["steps_to_success_mean"] is not None else "-"
        ol = r.get("open_loop")
        ol_s = f"{ol['rel_mse_mean']:.4f} (floor {ol['noise_floor_rel_mse_mean']:.3f})" if ol else "-"
        n = f"{r['episodes_per_seed']}x{len(r['protocol_seeds'])}"
        ex = r.get("expert_chunk_rel_mse")
        ex_s = f"{ex:.3f}" if ex is not None else "-"
        fd = r.get("final_dist_mean")
        fd_s = f"{fd:.4f}" if fd is not None else "-"
        lines.append(f"{r['task']:<11} {n:>8} {r['success_mean']:>7.3f} +- {r['success_std']:.3f}  {ps:<22} "
                     f"{fd_s:>10} {st:>7} {ex_s:>9} {ol_s:>26}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------------------

def _parse_seeds(s: str) -> list:
    from .errors import QwcError
    try:
        seeds = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise QwcError(f"--seeds must be comma-separated integers, got {s!r}") from None
    if not seeds:
        raise QwcError(f"--seeds names no protocol seed (got {s!r}); give e.g. --seeds 42,43,44")
    return seeds


def check_protocol(episodes, protocol_seeds, execute_steps, max_steps=None, noise_seed=42) -> None:
    """The evaluation protocol's numbers, checked before any model is loaded: a positive episode count, one or
    more distinct non-negative protocol seeds (a repeated seed would count its episodes twice in the mean and the
    std), a positive execute_steps (0 would replan forever without moving), a positive max_steps where given and a
    non-negative noise seed."""
    import numbers
    from .errors import QwcError

    def is_int(v):
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)
    if not is_int(episodes) or episodes < 1:
        raise QwcError(f"episodes must be a positive number of test episodes per protocol seed, got {episodes!r}")
    seeds = list(protocol_seeds)
    if not seeds:
        raise QwcError("no protocol seed given: the protocol's mean and std need one or more seeds")
    bad = [s for s in seeds if not is_int(s) or s < 0]
    if bad:
        raise QwcError(f"protocol seeds must be non-negative integers, got {bad}")
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise QwcError(f"protocol seeds repeat: {dup} (each seed's episodes would count twice)")
    if not is_int(execute_steps) or execute_steps < 1:
        raise QwcError(f"execute_steps must be a positive number of actions per chunk, got {execute_steps!r}")
    if max_steps is not None and (not is_int(max_steps) or max_steps < 1):
        raise QwcError(f"max_steps must be a positive number of environment steps, got {max_steps!r}")
    if not is_int(noise_seed) or noise_seed < 0:
        raise QwcError(f"noise_seed must be a non-negative integer, got {noise_seed!r}")


def _cmd_eval(a) -> int:
    from .benchmark import model_config
    from .errors import BenchmarkError, QwcError
    bench = get_benchmark(a.benchmark)          # unknown: an error naming the registered benchmarks
    if a.json:      # checked before the (long) evaluation: never a file qwc did not write, never inside an input
        from .outdir import check_result_file
        check_result_file(a.json, EVAL_FORMAT, inputs=[a.dir, a.reference])
    a.episodes = bench.default_episodes if a.episodes is None else a.episodes
    seeds = _parse_seeds(a.seeds)
    check_protocol(a.episodes, seeds, a.execute_steps, a.max_steps, a.noise_seed)
    tasks = list(bench.default_tasks or bench.tasks) if a.task is None else (
        list(bench.tasks) if a.task == "all" else [a.task])
    tasks = [bench.check_task(t) for t in tasks]
    if a.reference and getattr(bench, "held_out_chunks", None) is None:
        raise QwcError(f"qwc eval --benchmark {bench.name}: --reference (the open-loop chunk error) needs held-out "
                       f"chunks, which this benchmark does not provide")
    why = bench.available()
    if why:
        raise BenchmarkError(f"qwc eval --benchmark {bench.name}: {why}")
    if _fans_out(a) and not bench.shardable_episodes:
        raise QwcError(f"qwc eval --benchmark {bench.name}: --executor / --workers / --episode-batch shard the "
                       f"episodes of a benchmark that declares shardable_episodes; {bench.name} does not")
    sharded = _sharded_rollouts(a, bench, tasks, seeds) if _fans_out(a) else None   # a bad --ray-address fails now
    model, plugin, desc = load_model(a.dir, None, a.config, backend=a.backend, device=a.device)
    bench.check_supported(plugin.name, model_config(model), f"qwc eval --benchmark {bench.name}")
    ref = load_model(a.reference, None, a.config, device=a.device)[0] if a.reference else None
    results = [evaluate(model, plugin, t, a.episodes, seeds, a.execute_steps, not a.quiet, ref,
                        a.noise_seed, max_steps=a.max_steps, benchmark=bench, rollout=sharded)
               for t in tasks]
    for r in results:
        r["model"] = {"kind": desc["kind"], "path": str(a.dir), "backend": desc.get("backend"),
                      "device": desc["device"]}
        if a.reference:
            r["reference"] = {"path": str(a.reference)}
    return _report(a, results)


def _fans_out(a) -> bool:
    """Whether the episodes go through an executor (--executor ray, --workers or --episode-batch given)."""
    return (getattr(a, "executor", "local") != "local" or getattr(a, "episode_batch", None) is not None
            or getattr(a, "workers", None) is not None)


def _sharded_rollouts(a, bench, tasks, seeds):
    """Every test episode of every (task, protocol seed) in batches of --episode-batch (default: all of a seed's on
    the local executor, 32 on Ray), one executor task each, gathered before the evaluation reads them."""
    import functools
    from .eval_shards import ShardedRollouts
    from .executor import executor_from_args
    batch = a.episode_batch or (a.episodes if a.executor == "local" else 32)
    batches = {(t, ps): bench.data_roles(ps, n_test=a.episodes).test for t in tasks for ps in seeds}
    source = {"path": str(Path(a.dir).resolve()), "config": a.config, "backend": a.backend, "device": a.device}
    run = functools.partial(benchmark_rollout, bench.name)     # sent to the workers by reference
    with executor_from_args(a) as ex:
        gpus = a.gpus_per_task if a.gpus_per_task is not None else (1 if a.device == "cuda" else 0)
        return ShardedRollouts(ex, load_model, run, source, batches, batch, a.execute_steps, a.max_steps,
                               a.noise_seed, num_gpus=gpus, progress=not a.quiet)


def benchmark_rollout(name, plugin, model, task, seeds, execute_steps, max_steps, progress, noise_seed) -> dict:
    """One batch of episodes of benchmark ``name`` (found in the registry: on a worker too), positional as
    qwc.eval_shards.run_shard calls it."""
    return get_benchmark(name).rollout(plugin, model, task, seeds, execute_steps=execute_steps, max_steps=max_steps,
                                       noise_seed=noise_seed, progress=progress)


EVAL_FORMAT = "qwc-eval"     # the "format" of a `qwc eval --json` file: the only kind of file --json overwrites


def _report(a, results) -> int:
    """Print the table of ``qwc eval``'s results and write them as JSON where asked."""
    print(format_table(results))
    if a.json:
        from .outdir import write_result_file
        payload = results[0] if len(results) == 1 else {"benchmark": a.benchmark, "results": results}
        write_result_file(Path(a.json), json.dumps(dict(payload, format=EVAL_FORMAT), indent=1, sort_keys=True))
        print(f"wrote {a.json}")
    return 0


def argparse_suppress():
    import argparse
    return argparse.SUPPRESS


def register_cli(subparsers) -> None:
    """Add ``qwc eval DIR [--benchmark B] [--task T] [--episodes N] [--seeds 42,43,44] [--json PATH]
    [--reference FP_DIR]`` to a ``qwc`` argparse subparsers object (B: a registered benchmark, default push2d)."""
    e = subparsers.add_parser("eval", help="closed-loop evaluation of an artifact under the paper's protocol")
    e.add_argument("dir", help="artifact directory (loaded with --backend) or an FP checkpoint .pt")
    e.add_argument("--benchmark", default=DEFAULT_BENCHMARK,
                   help="a registered benchmark (`qwc plugins` lists them): push2d (default), metaworld, ...")
    e.add_argument("--task", default=None, help="a task of the benchmark or all (default: the benchmark's default "
                                                 "tasks; push2d: all, metaworld: reach-v3)")
    e.add_argument("--episodes", type=int, default=None,
                   help="test episodes per protocol seed (default: the benchmark's; push2d 256, metaworld 50)")
    e.add_argument("--seeds", default="42,43,44", help="protocol seeds")
    e.add_argument("--execute-steps", type=int, default=8, help="actions executed per chunk before replanning")
    e.add_argument("--noise-seed", type=int, default=42, help="sampling-noise seed of every policy call")
    e.add_argument("--reference", default=None, help="FP artifact or checkpoint: adds the open-loop chunk error")
    e.add_argument("--config", default=None, help="arch config when DIR is a checkpoint file")
    e.add_argument("--json", default=None, help="write the results as JSON here")
    e.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                   help="where the model runs (default cpu; cuda needs a CUDA device)")
    e.add_argument("--backend", default="emulator", help="backend that loads an artifact DIR (emulator, triton)")
    e.add_argument("--max-steps", type=int, default=None, help=argparse_suppress())
    e.add_argument("--quiet", action="store_true", help="no progress bars")
    e.add_argument("--episode-batch", type=int, default=None, metavar="N",
                   help="push2d: run each protocol seed's episodes in batches of N, one executor task per batch "
                        "(the same results as one batch; default: one batch locally, 32 on Ray)")
    from .executor import add_executor_args
    add_executor_args(e, "episode batches")
    e.set_defaults(fn=_cmd_eval)


def main(argv=None) -> int:
    """``python -m qwc.evaluate DIR ...``: the same as ``qwc eval DIR ...``."""
    import argparse
    import sys
    from .errors import QwcError
    p = argparse.ArgumentParser(prog="python -m qwc.evaluate")
    sub = p.add_subparsers(dest="cmd", required=True)
    register_cli(sub)
    a = p.parse_args(["eval"] + list(sys.argv[1:] if argv is None else argv))
    try:
        return a.fn(a)
    except QwcError as exc:
        print(f"qwc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
