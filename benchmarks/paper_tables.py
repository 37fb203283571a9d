#!/usr/bin/env python
"""The paper's evaluation tables on qwc's shipped benchmark: baselines, matched-budget controls and ablations.

    python benchmarks/paper_tables.py --episodes N --seeds 42,43,44 --out docs/results.md

For every recipe and protocol seed r (the paper's end-to-end protocol, section 4.2):

* Fast-WAM (config ``tiny``) and LingBot-VA (config ``push2d``), each with its bundled push2d checkpoint: compile with
  seed r (D_cal^(r) = the calibration draw of protocol seed r, the replay / observational schedule passes profile on
  D_prof^(r) and audit on D_val^(r)), then ``qwc.evaluate.evaluate`` on push_short and push_long over the first N
  final-test initial states of D_test^(r) -- identical for every method -- under each model's released control loop,
  with the FP model as the reference of the open-loop action-chunk error (held-out D_val^(r) demonstration states).
  Without a bundled checkpoint a seeded random model is used and the document says so (success is then meaningless).
  LingBot-VA's emulated closed loop is the slower one (a persistent cache, 12 network calls a chunk), so it runs
  ``--lingbot-episodes`` episodes and, by default, the main table's recipes only (``--lingbot-recipes all`` adds the
  ablations). Recipes the compiler refuses for an arch get the compiler's reason.

Results are stored per (arch, recipe, seed) as small JSON files under ``--results`` (keyed by the pipeline, the
checkpoint and the settings; committed with the document, so the measurements outlive the machine that made them), so
an interrupted run resumes and ``--tables-only`` re-renders the document. Compiled artifacts go to ``--workdir``.
Numbers are mean +- sample std over the protocol seeds.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))   # its sibling modules

from paper_render import Results, render  # noqa: E402
from paper_rows import ARCHS, CONFIGS, TASKS, all_recipes, main_recipes  # noqa: E402

from qwc.executor import add_executor_args, executor_from_args  # noqa: E402


# --------------------------------------------------------------------------------------------------------------------
# one unit of work: compile one recipe for one arch and protocol seed, then evaluate it
# --------------------------------------------------------------------------------------------------------------------

def with_protocol_seed(pipeline: str, seed: int) -> str:
    """The schedule pass profiles D_prof / audits on D_val of the compile's protocol seed."""
    if "schedule{" in pipeline and "protocol_seed=" not in pipeline:
        return pipeline.replace("schedule{", f"schedule{{protocol_seed={seed},")
    return pipeline


def _sha(path: str) -> str:
    from qwc.compiler import _checkpoint_sha
    return _checkpoint_sha(path)


def checkpoint_for(arch: str, a) -> tuple[str, str]:
    """(checkpoint path, description): ``--checkpoint ARCH=PATH``, else the bundled trained checkpoint, else a seeded
    random model."""
    from qwc.benchmark import compile_benchmark
    from qwc.plugins import registry
    p = registry().arch(arch)
    cfg = CONFIGS[arch]
    given = dict(x.split("=", 1) for x in a.checkpoint)
    if arch in given:
        path = str(Path(getattr(a, "cwd", "."), given[arch]))     # as given, from the driver's directory
        return path, (f"trained checkpoint {given[arch]} (config `{cfg}`, sha256 "
                      f"{_sha(path)[:12]}; not the bundled one)")
    bench = compile_benchmark(registry(), arch, cfg)     # the benchmark that trained the bundled checkpoint
    bundled = bench.bundled_checkpoint(arch, cfg) if bench is not None else None
    if bundled:
        return bundled, f"bundled trained checkpoint {Path(bundled).name} (config `{cfg}`, sha256 {_sha(bundled)[:12]})"
    path = Path(a.workdir) / f"{arch}_{cfg}_random_seed0{'.pt' if arch == 'fastwam' else ''}"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        p.save(p.build(cfg, seed=0), path)
    return str(path), f"seeded random initialisation (seed 0) of the `{cfg}` config: no trained checkpoint of it exists"


def episodes_for(arch: str, a) -> int:
    return a.episodes if arch == "fastwam" else a.lingbot_episodes


def unit_key(arch, recipe, pipeline, seed, ckpt_sha, a) -> str:
    blob = json.dumps([arch, CONFIGS[arch], recipe, pipeline, seed, ckpt_sha, episodes_for(arch, a), a.calib_size,
                       a.open_loop_trajectories, list(TASKS)], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def unit_cache(arch: str, recipe: str, seed: int, a) -> tuple[Path, str, str, str, str]:
    """(result file, checkpoint, its description, its sha256, the seeded pipeline) of a unit."""
    from qwc.plugins import registry
    ckpt, ckpt_desc = checkpoint_for(arch, a)
    sha = _sha(ckpt)
    pipe = with_protocol_seed(registry().recipe(recipe).pipeline, seed)
    key = unit_key(arch, recipe, pipe, seed, sha, a)
    return Path(a.results) / f"{arch}__{recipe}__s{seed}__{key}.json", ckpt, ckpt_desc, sha, pipe


def cached_unit(arch: str, recipe: str, seed: int, a) -> dict | None:
    """The committed result of a unit where one exists for the current settings (resumption), else None."""
    cache = unit_cache(arch, recipe, seed, a)[0]
    if cache.exists():
        res = json.loads(cache.read_text())
        # the key holds no code version: a refusal stays cached until the compiler is asked again (--retry-refused)
        if not (a.retry_refused and res.get("status") == "not compilable"):
            return res
    return None


def run_unit(arch: str, recipe: str, seed: int, a) -> dict:
    """Compile one recipe for one arch and protocol seed, evaluate it on every task (the compile is shared by the
    evaluations), store the result; a cached result is returned as it is. Raises on anything but a refusal."""
    import torch
    torch.set_num_threads(1)
    import qwc
    from qwc.errors import CapabilityError, PipelineError
    from qwc.plugins import registry
    reg = registry()
    workdir = Path(a.workdir)
    cached = cached_unit(arch, recipe, seed, a)
    if cached is not None:
        return cached
    cache, ckpt, ckpt_desc, sha, pipe = unit_cache(arch, recipe, seed, a)
    res = {"arch": arch, "recipe": recipe, "seed": seed, "pipeline": pipe, "checkpoint": ckpt_desc,
           "checkpoint_sha256": sha, "torch": torch.__version__, "cpu": platform.processor() or platform.machine()}
    t0 = time.time()
    out = workdir / "artifacts" / arch / recipe / f"seed{seed}"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        precheck(reg, arch, pipe)
        art = qwc.compile(arch=arch, config=CONFIGS[arch], checkpoint=ckpt, recipe=recipe, pipeline=pipe, seed=seed,
                          out=out, force=True, progress=False, calib_size=a.calib_size)
    except (PipelineError, CapabilityError) as exc:     # the compiler refuses the recipe for this arch
        res.update(status="not compilable", error=f"{type(exc).__name__}: {exc}", wall_s=round(time.time() - t0, 1))
        _save(cache, res)
        return res
    res["compile_s"] = round(time.time() - t0, 1)
    res["plan"] = plan_summary(art.plan)
    fp = reg.arch(arch).load(ckpt, CONFIGS[arch])
    from qwc.evaluate import evaluate
    res["tasks"] = {}
    for task in TASKS:
        r = evaluate(art, task=task, episodes=episodes_for(arch, a), protocol_seeds=(seed,), progress=False,
                     reference=fp, open_loop_trajectories=a.open_loop_trajectories)
        res["tasks"][task] = {k: r[k] for k in ("success_mean", "final_dist_mean", "steps_to_success_mean",
                                               "episodes_per_seed")}
        res["tasks"][task]["outcomes"] = r["per_seed"][0].get("outcomes")
        res["tasks"][task]["expert_chunk_rel_mse"] = r["per_seed"][0].get("expert_chunk_rel_mse")
        res["tasks"][task]["open_loop"] = r["per_seed"][0]["open_loop"]
    res["status"] = "ok"
    res["wall_s"] = round(time.time() - t0, 1)
    _save(cache, res)
    return res


def precheck(reg, arch: str, pipeline: str) -> None:
    """Refusals the compiler would only reach after the calibration passes: a schedule method that needs rollouts on
    an arch without a rollout environment (the schedule pass's own check, raised up front)."""
    from types import SimpleNamespace
    from qwc.benchmark import compile_benchmark
    from qwc.pipeline import build_passes
    for p in build_passes(reg, pipeline):
        if p.name == "schedule" and p.method != "synthetic":
            p._env(SimpleNamespace(arch=reg.arch(arch), model=SimpleNamespace(qwc_config=CONFIGS[arch]),
                                   benchmark=compile_benchmark(reg, arch, CONFIGS[arch])))


def _save(path: Path, res: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1, sort_keys=True))
    os.replace(tmp, path)


def plan_summary(plan) -> dict:
    """Nominal bits (the paper's descriptor: count averages over the candidate Linears, activations including the
    BF16 outlier bypass and the protected-step fractions) and emulated weight memory of the targeted Linears."""
    from qwc.formats import get_format
    layers = list(plan.layers.values())
    d = plan.descriptors
    streams = {s: (len(sc.protected_steps) / sc.steps if sc.steps else 0.0) for s, sc in plan.schedules.items()}
    a_bits = []
    modes = _mode_streams(plan)
    for lp in layers:
        # the share of this Linear's calls that run protected: its modes' streams' protected-step shares, weighted by
        # the modes' calls per policy step
        calls = [(modes[m][1], streams.get(modes[m][0], 0.0)) for m in lp.modes if m in modes]
        frac = sum(c * f for c, f in calls) / max(sum(c for c, _ in calls), 1)
        lo = min(get_format(lp.a_format).bits, 16)
        hi = min(get_format(lp.a_format_protected).bits, 16) if lp.a_format_protected else lo
        k = lp.outlier_channels / lp.in_features
        a_bits.append((1 - k) * (lo * (1 - frac) + hi * frac) + 16 * k)
    w = d.get("weight_bytes_quantized", 0) + d.get("low_rank_bytes", 0)
    if all(lp.w_format == "fp32" for lp in layers):      # the FP reference row: its nominal FP16 / BF16 weights
        w = d.get("weight_bytes_bf16")
    return {"w_bits": d.get("avg_weight_bits_by_count"), "a_bits": sum(a_bits) / max(len(a_bits), 1),
            "w_formats": sorted({lp.w_format for lp in layers}), "a_formats": sorted({lp.a_format for lp in layers}),
            "weight_bytes": w, "weight_bytes_bf16": d.get("weight_bytes_bf16"),
            "low_rank_bytes": d.get("low_rank_bytes", 0), "linears": len(layers),
            "w8_linears": sum(get_format(lp.w_format).bits == 8 for lp in layers),
            "outlier_channels": sum(lp.outlier_channels for lp in layers),
            "protected": {s: sc.protected_steps for s, sc in plan.schedules.items() if sc.protected_steps},
            "schedule_method": {s: sc.method for s, sc in plan.schedules.items() if sc.protected_steps},
            "schedule_evidence": {s: {"incumbent": sc.evidence.get("incumbent"), "T_replay": sc.evidence.get("T_replay"),
                                      "protected_steps": sc.protected_steps,
                                      "decision": sc.evidence.get("audit", {}).get("decision")}
                                  for s, sc in plan.schedules.items() if sc.method == "replay"},
            "allocation_jaccard": d.get("bit_allocation", {}).get("bootstrap", {}).get("jaccard_mean")}


_MODE_STREAMS: dict = {}


def _mode_streams(plan) -> dict:
    if plan.arch not in _MODE_STREAMS:
        from qwc.plugins import registry
        p = registry().arch(plan.arch)
        _MODE_STREAMS[plan.arch] = {m.name: (m.stream, m.calls_per_policy_step)
                                    for m in p.modes(p.build(plan.config, device="meta"))}
    return _MODE_STREAMS[plan.arch]


# --------------------------------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=256,
                    help="Fast-WAM's final-test episodes per task and protocol seed")
    ap.add_argument("--lingbot-episodes", type=int, default=32,
                    help="LingBot-VA's final-test episodes per task and protocol seed")
    ap.add_argument("--lingbot-recipes", default="main",
                    help="LingBot-VA's recipes: main (the main table + quantwams-synthetic), all, or a list")
    ap.add_argument("--seeds", default="42,43,44", help="protocol seeds")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--workdir", default="runs/paper_tables", help="compiled artifacts")
    ap.add_argument("--results", default="benchmarks/results/paper_tables",
                    help="the per-unit results (JSON, committed): what the document is rendered from")
    ap.add_argument("--calib-size", type=int, default=32, help="|D_cal| trajectories")
    ap.add_argument("--open-loop-trajectories", type=int, default=32)
    ap.add_argument("--archs", default=",".join(ARCHS))
    ap.add_argument("--checkpoint", action="append", default=[], metavar="ARCH=PATH",
                    help="evaluate this checkpoint of ARCH instead of the bundled one (repeatable)")
    ap.add_argument("--recipes", default="all", help="comma-separated subset (default: every table row)")
    add_executor_args(ap, "compile + evaluate units")
    ap.add_argument("--jobs", type=int, default=None, metavar="N",
                    help="the same as --executor local --workers N (kept for the commands already written down)")
    ap.add_argument("--retry-refused", action="store_true",
                    help="compile again the units cached as 'not compilable' (after a compiler change)")
    ap.add_argument("--tables-only", action="store_true", help="render the document from the --results files, run nothing")
    a = ap.parse_args(argv)
    # workers (Ray's above all) do not run in this directory: every path they get is absolute
    a.results, a.workdir, a.cwd = str(Path(a.results).resolve()), str(Path(a.workdir).resolve()), os.getcwd()
    if a.jobs is not None:
        if a.executor != "local" or (a.workers is not None and a.workers != a.jobs):
            ap.error("--jobs N is --executor local --workers N: give one or the other")
        a.workers = a.jobs
    for x in a.checkpoint:
        if "=" not in x or x.split("=", 1)[0] not in ARCHS:
            ap.error(f"--checkpoint {x!r}: expected ARCH=PATH with ARCH one of {', '.join(ARCHS)}")
        if not Path(x.split("=", 1)[1]).exists():       # before any unit runs, not inside a worker
            ap.error(f"--checkpoint {x}: no such file or folder")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    archs = [x for x in a.archs.split(",") if x]
    recipes = all_recipes() if a.recipes == "all" else a.recipes.split(",")
    lb = {"main": main_recipes(), "all": list(dict.fromkeys(all_recipes() + main_recipes()))}
    recipes_lb = lb.get(a.lingbot_recipes, a.lingbot_recipes.split(","))
    if a.recipes != "all":                  # an explicit subset applies to both archs
        recipes_lb = [r for r in recipes_lb if r in recipes] or recipes
    workdir = Path(a.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    units = [(arch, r, s) for arch in archs for r in (recipes if arch == "fastwam" else recipes_lb) for s in seeds]
    main = set(main_recipes())
    units.sort(key=lambda u: u[1] not in main)      # the main tables of both archs first, then the ablations
    failed = []
    if not a.tables_only:
        from qwc.errors import QwcError
        try:
            failed = run_units(units, a)
        except QwcError as exc:         # an executor that cannot start (no Ray, an unreachable --ray-address)
            print(f"paper_tables: error: {exc}", file=sys.stderr)
            return 2
    # render from every cached unit of the current settings
    rows = load_cached(a, archs, recipes, recipes_lb, seeds)
    meta = {"command": "OMP_NUM_THREADS=1 python benchmarks/paper_tables.py " + " ".join(
                f"--{k.replace('_', '-')} {v}" for k, v in (("episodes", a.episodes),
                                                            ("lingbot_episodes", a.lingbot_episodes),
                                                            ("lingbot_recipes", a.lingbot_recipes),
                                                            ("seeds", a.seeds), ("out", a.out)))
            + "".join(f" --checkpoint {x}" for x in a.checkpoint) + _executor_flags(a),
            "date": datetime.date.today().isoformat(), "commit": _commit(),
            "machine": f"{platform.machine()} CPU, torch threads 1, torch "
                       + " / ".join(sorted({r.get("torch", "unrecorded") for r in rows})),
            "seeds": seeds, "episodes": a.episodes, "lingbot_episodes": a.lingbot_episodes,
            "calib_size": a.calib_size, "wall": _wall(rows),
            "checkpoint": {arch: checkpoint_for(arch, a)[1] for arch in ARCHS},
            "audits": schedule_audits(rows)}
    text = render(Results(rows, seeds), meta)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(f"wrote {a.out} ({len(rows)} units, {time.time() - t0:.0f} s)")
    if failed:
        print(f"{len(failed)} unit(s) failed (not stored; a rerun runs them again):", file=sys.stderr)
        for o in failed:
            print(f"--- {o.label} ({o.attempts} attempts):\n{o.error}", file=sys.stderr)
        return 1
    return 0


def run_units(units, a) -> list:
    """Run the units that have no stored result through the executor (one task per unit: compile once, evaluate
    every task); returns the failed ones' outcomes (each retried once first)."""
    todo = [u for u in units if cached_unit(*u, a) is None]    # resumption: stored results are not run again
    if len(todo) < len(units):
        print(f"{len(units) - len(todo)} of {len(units)} units have stored results under {a.results}; "
              f"running {len(todo)}", flush=True)
    if not todo:
        return []
    here = str(Path(__file__).resolve().parent)
    with executor_from_args(a, pythonpath=[here, str(ROOT)]) as ex:
        gpus = a.gpus_per_task if a.gpus_per_task is not None else (1 if ex.gpus() else 0)
        outs = ex.map(run_unit, [(*u, a) for u in todo], labels=[f"{u[0]} {u[1]} seed {u[2]}" for u in todo],
                      num_cpus=1, num_gpus=gpus, what="units", note=lambda o: _tag(o.value))
    return [o for o in outs if not o.ok]


def _executor_flags(a) -> str:
    if a.executor == "ray":
        return " --executor ray" + (f" --ray-address {a.ray_address}" if a.ray_address else "")
    return f" --jobs {a.workers}" if (a.workers or 1) > 1 else ""


def schedule_audits(rows) -> list:
    """Per seed, what the replay schedule pass of Fast-WAM's ``quantwams`` decided (kept in its unit result)."""
    out = []
    for r in sorted(rows, key=lambda r: r["seed"]):
        if r["arch"] != "fastwam" or r["recipe"] != "quantwams" or r.get("status") != "ok":
            continue
        for stream, e in sorted(r["plan"].get("schedule_evidence", {}).items()):
            out.append(f"seed {r['seed']} {stream}: synthetic incumbent {e.get('incumbent')}, replay top-K "
                       f"{e.get('T_replay')}, protected {e.get('protected_steps')} "
                       f"({e.get('decision') or 'no audit recorded'})")
    return out


def _tag(r: dict) -> str:
    if r["status"] != "ok":
        return f"{r['status']} ({r.get('error', '')[:160]})"
    return " ".join(f"{t}={100 * v['success_mean']:.1f}" for t, v in r.get("tasks", {}).items())


def load_cached(a, archs, recipes, recipes_lb, seeds):
    from qwc.plugins import registry
    reg = registry()
    rows = []
    for arch in archs:
        sha = _sha(checkpoint_for(arch, a)[0])
        for r in (recipes if arch == "fastwam" else recipes_lb):
            for s in seeds:
                pipe = with_protocol_seed(reg.recipe(r).pipeline, s)
                f = Path(a.results) / f"{arch}__{r}__s{s}__{unit_key(arch, r, pipe, s, sha, a)}.json"
                if f.exists():
                    rows.append(json.loads(f.read_text()))
    return rows


def _wall(rows):
    s = sum(r.get("wall_s", 0) for r in rows)
    return f"{s / 3600:.1f} h of single-thread compute in {len(rows)} compile + evaluate units"


def _commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.strip() or "?"
    except OSError:
        return "?"


if __name__ == "__main__":
    sys.exit(main())
