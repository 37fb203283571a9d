"""Closed-loop evaluation under the paper's protocol (QuantWAMs section 4.2) and the ``qwc eval`` subcommand.

For every protocol seed ``s`` the final-test initial states are ``data_roles(s).test`` (the first ``episodes`` of the
role, so every compared method runs on identical states), all episodes run batched in lockstep, the policy's sampling
noise is fixed per call (``noise_seed`` 42, as Fast-WAM's released loop seeds it), and Fast-WAM's control loop is
followed: execute ``execute_steps`` actions of each chunk, then replan. Results are the mean and the sample std over
protocol seeds, with the per-seed values, the final puck-goal distance, steps to success and, when an FP reference
model is given, the open-loop action-chunk error against it on held-out states (expert demonstrations from the D_val
seeds of each protocol seed, never a test state), beside the reference's own noise floor (the same error between two
sampling-noise seeds of the reference).
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

__all__ = ["evaluate", "open_loop_error", "expert_chunk_error", "load_model", "format_table", "register_cli",
           "BENCHMARKS", "main"]

BENCHMARKS = ("push2d", "metaworld")   # metaworld: the optional extra qwc[metaworld], MT1 tasks
DEFAULT_SEEDS = (42, 43, 44)


def _sample_std(x) -> float:
    x = np.asarray(x, np.float64)
    return float(x.std(ddof=1)) if len(x) > 1 else 0.0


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


def _held_out_obs(task: str, protocol_seed: int, trajectories: int):
    """Observation batch at held-out states: clean expert demos of the D_val seeds, 4 points per trajectory."""
    from .bench import wam_adapter as W
    from .bench.demos import collect_demos
    from .bench.push2d import data_roles
    seeds = data_roles(protocol_seed, n_val=trajectories).val
    demos = collect_demos(task, seeds, noise_std=0.0, frame_stride=10 ** 6)
    tr, ts = [], []
    for i in range(len(demos)):
        t = W.calibration_points(int(demos.lengths[i]))
        tr.append(np.full(len(t), i))
        ts.append(t)
    ex = W.chunk_examples(demos, np.concatenate(tr), np.concatenate(ts))
    obs = {"image": ex["frames"][:, 0], "proprio": ex["proprio"], "task_id": ex["task_id"], "t": ex["t"]}
    return obs, ex["actions"].astype(np.float64)


def _held_out_chunks(plugin, model, task: str, protocol_seed: int, trajectories: int, noise_seed: int):
    """(model actions, expert actions, states) at held-out states: the plugin's ``push2d_held_out_chunks`` where it
    has one (LingBot-VA: chunks sampled against the cache of a demo's true history), else the policy at 4 points of
    each clean expert demo of the D_val seeds."""
    hook = getattr(plugin, "push2d_held_out_chunks", None)
    if hook is not None:
        return hook(model, task, protocol_seed, trajectories, noise_seed)
    from .bench.wam_adapter import make_policy_fn
    obs, expert = _held_out_obs(task, protocol_seed, trajectories)
    return make_policy_fn(plugin, model, seed=noise_seed)(obs), expert, len(expert)


def _rollout(plugin, model, task: str, seeds, execute_steps: int, max_steps, progress: bool, noise_seed: int):
    """push2d episodes under the arch's released control loop: the plugin's ``push2d_rollout`` where it has one
    (LingBot-VA: persistent cache, commit after every chunk), else execute ``execute_steps`` and replan."""
    hook = getattr(plugin, "push2d_rollout", None)
    if hook is not None:
        return hook(model, task, seeds, seed=noise_seed, execute_steps=execute_steps, max_steps=max_steps,
                    progress=progress)
    from .bench.push2d import rollout
    from .bench.wam_adapter import make_policy_fn
    return rollout(make_policy_fn(plugin, model, seed=noise_seed), task, seeds, execute_steps=execute_steps,
                   max_steps=max_steps, progress=progress)


def expert_chunk_error(plugin, model, task: str, protocol_seed: int = 42, trajectories: int = 16,
                       noise_seed: int = 42) -> dict:
    """Relative MSE of the model's action chunks vs the scripted expert's clean chunks on held-out states (clean
    expert demos of the D_val seeds, 4 points each): a closed-loop-free check of how well the policy imitates."""
    a, expert, states = _held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed)
    return {"rel_mse": float(np.mean((a - expert) ** 2) / np.mean(expert ** 2)), "states": int(states)}


def open_loop_error(plugin, model, reference, task: str, protocol_seed: int = 42, trajectories: int = 32,
                    noise_seed: int = 42, ref_plugin=None) -> dict:
    """Relative MSE of the model's action chunks vs the reference's (same obs, same noise seed) on held-out states,
    and the reference's noise floor (reference with ``noise_seed`` vs ``noise_seed + 1``)."""
    ref_plugin = ref_plugin or plugin
    if ref_plugin.name != plugin.name:
        from .errors import QwcError
        raise QwcError(f"open-loop error: the reference is a {ref_plugin.name} model, the evaluated one "
                       f"{plugin.name}: chunks are only comparable within one arch")
    a, _, states = _held_out_chunks(plugin, model, task, protocol_seed, trajectories, noise_seed)
    r = _held_out_chunks(ref_plugin, reference, task, protocol_seed, trajectories, noise_seed)[0]
    r2 = _held_out_chunks(ref_plugin, reference, task, protocol_seed, trajectories, noise_seed + 1)[0]
    den = float(np.mean(r ** 2))
    return {"rel_mse": float(np.mean((a - r) ** 2) / den), "mse": float(np.mean((a - r) ** 2)),
            "noise_floor_rel_mse": float(np.mean((r2 - r) ** 2) / den), "states": int(states)}


def evaluate(model_or_artifact, plugin=None, task: str = "push_short", episodes: int = 256,
             protocol_seeds: Sequence[int] = DEFAULT_SEEDS, execute_steps: int = 8, progress: bool = True,
             reference=None, noise_seed: int = 42, open_loop_trajectories: int = 32,
             keep_outcomes: bool = True, max_steps: Optional[int] = None, expert_error: bool = True,
             backend: str = "emulator", device: Optional[str] = None, rollout=None) -> dict:
    """Closed-loop push2d evaluation of one task under the paper's protocol; returns a JSON-able dict.

    ``model_or_artifact``: an FP or loaded quantized model (with ``plugin``), an Artifact, an artifact directory
    (loaded with the emulator backend) or an FP checkpoint file. ``reference`` (same kinds, usually the FP model)
    enables the open-loop action-chunk error. Keys: success_mean, success_std (sample std over protocol seeds),
    success_per_seed, per_seed (success, final_dist, steps_to_success, outcomes per seed), final_dist_mean/std,
    steps_to_success_mean/std (over successful episodes), open_loop (or None) and the protocol settings.
    ``max_steps`` cuts episodes before the task's horizon (smoke tests only; not the protocol). ``backend`` and
    ``device`` place what is loaded here (artifacts, checkpoints; the reference too); a given model runs where it is.
    ``rollout``: runs the episodes instead of :func:`_rollout`, with its arguments (``qwc eval --episode-batch``:
    qwc.eval_shards.ShardedRollouts, the batches gathered from an executor).
    """
    from .bench.push2d import data_roles, get_task
    t0 = time.time()
    check_protocol(episodes, protocol_seeds, execute_steps, max_steps, noise_seed)
    spec = get_task(task)
    model, plugin, desc = load_model(model_or_artifact, plugin, backend=backend, device=device)
    ref = None
    if reference is not None:
        ref, ref_plugin, ref_desc = load_model(reference, plugin, device=device)
    model.eval()
    bar = None
    seeds = [int(s) for s in protocol_seeds]
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seeds), desc=f"eval push2d {spec.name}", leave=False)
    per_seed = []
    for ps in seeds:
        test = data_roles(ps, n_test=episodes).test
        r = (rollout or _rollout)(plugin, model, spec.name, test, execute_steps, max_steps, progress, noise_seed)
        succ = r["success"]
        sts = r["steps_to_success"][succ]
        entry = {"protocol_seed": ps, "episodes": int(len(test)), "success": float(succ.mean()),
                 "final_dist": float(np.mean(r["final_dist"])),
                 "final_dist_median": float(np.median(r["final_dist"])),
                 "steps_to_success": float(sts.mean()) if len(sts) else None,
                 "stage_mean": float(np.mean(r["stage"])), "policy_calls": int(r["policy_calls"])}
        if keep_outcomes:
            entry["outcomes"] = "".join("1" if s else "0" for s in succ)
        if expert_error:
            entry["expert_chunk_rel_mse"] = expert_chunk_error(plugin, model, spec.name, ps, 16, noise_seed)["rel_mse"]
        if ref is not None:
            entry["open_loop"] = open_loop_error(plugin, model, ref, spec.name, ps, open_loop_trajectories,
                                                 noise_seed, ref_plugin)
        per_seed.append(entry)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{entry['success']:.3f}")
    if bar is not None:
        bar.close()
    fd = [e["final_dist"] for e in per_seed]
    out = {"benchmark": "push2d", "task": spec.name, "episodes_per_seed": int(episodes), "protocol_seeds": seeds,
           "execute_steps": int(execute_steps), "noise_seed": int(noise_seed),
           "horizon": spec.max_steps if max_steps is None else int(max_steps),
           "tolerance": spec.tol, "model": desc,
           **success_summary(per_seed),
           "final_dist_mean": float(np.mean(fd)), "final_dist_std": _sample_std(fd),
           "expert_chunk_rel_mse": (float(np.mean([e["expert_chunk_rel_mse"] for e in per_seed]))
                                    if expert_error else None),
           "per_seed": per_seed, "open_loop": None, "wall_s": None}
    if ref is not None:
        ol = [e["open_loop"] for e in per_seed]
        out["reference"] = ref_desc
        out["open_loop"] = {"rel_mse_mean": float(np.mean([o["rel_mse"] for o in ol])),
                            "rel_mse_std": _sample_std([o["rel_mse"] for o in ol]),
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
    from .errors import QwcError
    if a.benchmark not in BENCHMARKS:
        raise QwcError(f"unknown benchmark {a.benchmark!r}; known: {list(BENCHMARKS)}")
    if a.json:      # checked before the (long) evaluation: never a file qwc did not write, never inside an input
        from .outdir import check_result_file
        check_result_file(a.json, EVAL_FORMAT, inputs=[a.dir, a.reference])
    default_episodes = 50 if a.benchmark == "metaworld" else 256
    a.episodes = default_episodes if a.episodes is None else a.episodes
    check_protocol(a.episodes, _parse_seeds(a.seeds), a.execute_steps, a.max_steps, a.noise_seed)
    if a.benchmark == "metaworld":
        if _fans_out(a):
            raise QwcError("qwc eval --benchmark metaworld: --executor / --workers / --episode-batch shard push2d "
                           "episodes only")
        return _cmd_eval_metaworld(a)
    from .bench.push2d import TASKS
    tasks = sorted(TASKS) if a.task in (None, "all") else [a.task]
    for t in tasks:
        if t not in TASKS:
            raise QwcError(f"unknown push2d task {t!r}; known: {sorted(TASKS)}")
    sharded = _sharded_rollouts(a, tasks) if _fans_out(a) else None      # first: a bad --ray-address fails at once
    model, plugin, desc = load_model(a.dir, None, a.config, backend=a.backend, device=a.device)
    ref = load_model(a.reference, None, a.config, device=a.device)[0] if a.reference else None
    results = [evaluate(model, plugin, t, a.episodes, _parse_seeds(a.seeds), a.execute_steps, not a.quiet, ref,
                        a.noise_seed, max_steps=a.max_steps, rollout=sharded) for t in tasks]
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


def _sharded_rollouts(a, tasks):
    """Every test episode of every (task, protocol seed) in batches of --episode-batch (default: all of a seed's on
    the local executor, 32 on Ray), one executor task each, gathered before the evaluation reads them."""
    from .bench.push2d import data_roles
    from .eval_shards import ShardedRollouts
    from .executor import executor_from_args
    batch = a.episode_batch or (a.episodes if a.executor == "local" else 32)
    batches = {(t, ps): data_roles(ps, n_test=a.episodes).test for t in tasks for ps in _parse_seeds(a.seeds)}
    source = {"path": str(Path(a.dir).resolve()), "config": a.config, "backend": a.backend, "device": a.device}
    with executor_from_args(a) as ex:
        gpus = a.gpus_per_task if a.gpus_per_task is not None else (1 if a.device == "cuda" else 0)
        return ShardedRollouts(ex, load_model, _rollout, source, batches, batch, a.execute_steps, a.max_steps,
                               a.noise_seed, num_gpus=gpus, progress=not a.quiet)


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


def _cmd_eval_metaworld(a) -> int:
    """``qwc eval DIR --benchmark metaworld --task reach-v3``: the MT1 closed loop (qwc.bench.metaworld_wam.evaluate)."""
    from .errors import QwcError
    from .bench import metaworld_wam as M
    tasks = list(M.TASKS) if a.task == "all" else [a.task or "reach-v3"]
    for t in tasks:
        if t not in M.TASKS:
            raise QwcError(f"unknown Meta-World task {t!r}; known: {list(M.TASKS)}")
    if a.reference:
        raise QwcError("qwc eval --benchmark metaworld: --reference (the open-loop chunk error) is push2d-only")
    model, plugin, desc = load_model(a.dir, None, a.config or (None if Path(a.dir).is_dir() else M.CONFIG),
                                     backend=a.backend, device=a.device)
    if plugin.name != "fastwam":
        raise QwcError(f"qwc eval --benchmark metaworld: runs Fast-WAM ({M.CONFIG!r} config) models, got {plugin.name}")
    try:
        results = [M.evaluate(model, plugin, t, a.episodes, _parse_seeds(a.seeds),
                              a.execute_steps, a.max_steps or 200, a.noise_seed, not a.quiet) for t in tasks]
    except ValueError as e:
        raise QwcError(f"qwc eval --benchmark metaworld: {e}") from None
    for r in results:
        r["model"] = {"kind": desc["kind"], "path": str(a.dir)}
    return _report(a, results)


def argparse_suppress():
    import argparse
    return argparse.SUPPRESS


def register_cli(subparsers) -> None:
    """Add ``qwc eval DIR --benchmark push2d [--task T] [--episodes N] [--seeds 42,43,44] [--json PATH]
    [--reference FP_DIR]`` to a ``qwc`` argparse subparsers object."""
    e = subparsers.add_parser("eval", help="closed-loop evaluation of an artifact under the paper's protocol")
    e.add_argument("dir", help="artifact directory (loaded with --backend) or an FP checkpoint .pt")
    e.add_argument("--benchmark", default="push2d", choices=BENCHMARKS)
    e.add_argument("--task", default=None, help="push2d: push_short, push_long or all (default: all); metaworld: an "
                                                 "MT1 task such as reach-v3 (the default) or all")
    e.add_argument("--episodes", type=int, default=None,
                   help="test episodes per protocol seed (default: 256 on push2d, 50 on metaworld)")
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
