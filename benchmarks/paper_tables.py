#!/usr/bin/env python
"""The paper's evaluation tables on qwc's shipped benchmark: baselines, matched-budget controls and ablations.

    python benchmarks/paper_tables.py --episodes N --seeds 42,43,44 --out docs/results.md

For every recipe and protocol seed r (the paper's end-to-end protocol, section 4.2):

* Fast-WAM (tiny, push2d): compile with seed r (D_cal^(r) = the calibration draw of protocol seed r, the replay /
  observational schedule passes profile on D_prof^(r) and audit on D_val^(r)), then ``qwc.evaluate.evaluate`` on
  push_short and push_long over the first N final-test initial states of D_test^(r) -- identical for every method --
  with the FP model as the reference of the open-loop action-chunk error (held-out D_val^(r) demonstration states).
  The checkpoint is the bundled push2d one (``FastWAMPlugin.bundled_checkpoint``) when present; without it a seeded
  random tiny model is used and the document says so (success is then meaningless).
* LingBot-VA (tiny): no closed-loop environment exists for it in qwc, so its rows are compile-only: the open-loop
  relative MSE of the action chunk against the FP model on held-out synthetic trajectories (seeded apart from D_cal),
  next to the FP model's own sampling-noise floor. Recipes that need rollouts (replay / observational schedules) or
  per-context masks on its shared weights cannot compile; the table gives the compiler's reason.

Results are cached per (arch, recipe, seed) under ``--workdir`` (keyed by the pipeline, the checkpoint and the
settings), so an interrupted run resumes and ``--tables-only`` re-renders the document. Numbers are mean +- sample
std over the protocol seeds.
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

# rows: (key, label, recipe).  The key names the row in the tables; several rows may share a recipe.
MAIN_ROWS = [("fp", "Full precision", "fp16"),
             ("rtn", "RTN (naive)", "rtn-w4a4"),
             ("gptq", "GPTQ", "gptq-w4a16"),
             ("smoothquant", "SmoothQuant", "smoothquant-w8a8"),
             ("svdquant", "SVDQuant", "svdquant-w4a4"),
             ("svdquant*", "SVDQuant*", "svdquant-matched"),
             ("atom", "Atom", "atom-w4a4"),
             ("atom*", "Atom*", "atom-matched"),
             ("quantwams", "QuantWAMs", "quantwams")]
LADDER = [("Base", "ablate-base", "-", "-", "-"), ("+ Shared basis", "ablate-shared", "x", "-", "-"),
          ("+ Joint (synthetic)", "ablate-joint", "x", "x", "-"), ("+ Replay (full)", "quantwams", "x", "x", "x")]
GROUPING = [("Per-context, no pooling", "ablate-group-per-context"), ("Paired attn.o pooling", "ablate-group-paired-o"),
            ("Unscreened global", "ablate-group-global"), ("Screened (full)", "quantwams")]
SALIENCY = [("Video-only", "ablate-sal-video"), ("Action-only", "ablate-sal-action"),
            ("Post-hoc fusion", "ablate-sal-fusion"), ("Activation (gradient-free)", "ablate-sal-activation"),
            ("Joint (full)", "quantwams")]
SCHEDULE = [("Synthetic Top-K", "ablate-joint"), ("Observational Top-K", "ablate-sched-observational"),
            ("Fixed-intervention replay (full)", "quantwams")]
TASKS = ("push_short", "push_long")
ARCHS = ("fastwam", "lingbot_va")


def all_recipes() -> list[str]:
    out = [r for _, _, r in MAIN_ROWS]
    for rows in (LADDER, GROUPING, SALIENCY, SCHEDULE):
        out += [row[1] for row in rows]
    return list(dict.fromkeys(out))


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


def checkpoint_for(arch: str, workdir: Path) -> tuple[str, str]:
    """(checkpoint path, description): the bundled trained checkpoint, else a seeded random tiny model."""
    from qwc.plugins import registry
    p = registry().arch(arch)
    bundled = getattr(p, "bundled_checkpoint", lambda c: None)("tiny")
    if bundled:
        return bundled, f"bundled trained checkpoint {Path(bundled).name} (sha256 {_sha(bundled)[:12]})"
    path = workdir / f"{arch}_tiny_random_seed0{'.pt' if arch == 'fastwam' else ''}"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        p.save(p.build("tiny", seed=0), path)
    return str(path), "seeded random initialisation (seed 0): no trained checkpoint exists for it"


def unit_key(arch, recipe, pipeline, seed, ckpt_sha, a) -> str:
    episodes = a.episodes if arch == "fastwam" else None      # compile-only rows do not run episodes
    blob = json.dumps([arch, recipe, pipeline, seed, ckpt_sha, episodes, a.calib_size, a.open_loop_trajectories,
                       list(TASKS)], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_unit(arch: str, recipe: str, seed: int, a) -> dict:
    import torch
    torch.set_num_threads(1)
    import qwc
    from qwc.errors import CapabilityError, PipelineError
    from qwc.plugins import registry
    reg = registry()
    workdir = Path(a.workdir)
    ckpt, ckpt_desc = checkpoint_for(arch, workdir)
    sha = _sha(ckpt)
    pipe = with_protocol_seed(reg.recipe(recipe).pipeline, seed)
    key = unit_key(arch, recipe, pipe, seed, sha, a)
    cache = workdir / "results" / f"{arch}__{recipe}__s{seed}__{key}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    res = {"arch": arch, "recipe": recipe, "seed": seed, "pipeline": pipe, "checkpoint": ckpt_desc,
           "checkpoint_sha256": sha}
    t0 = time.time()
    out = workdir / "artifacts" / arch / recipe / f"seed{seed}"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        precheck(reg, arch, pipe)
        art = qwc.compile(arch=arch, config="tiny", checkpoint=ckpt, recipe=recipe, pipeline=pipe, seed=seed,
                          out=out, force=True, progress=False, calib_size=a.calib_size)
    except (PipelineError, CapabilityError) as exc:     # the compiler refuses the recipe for this arch
        res.update(status="not compilable", error=f"{type(exc).__name__}: {exc}", wall_s=round(time.time() - t0, 1))
        _save(cache, res)
        return res
    res["compile_s"] = round(time.time() - t0, 1)
    res["plan"] = plan_summary(art.plan)
    p = reg.arch(arch)
    fp = p.load(ckpt, "tiny")
    if arch == "fastwam":
        from qwc.evaluate import evaluate
        res["tasks"] = {}
        for task in TASKS:
            r = evaluate(art, task=task, episodes=a.episodes, protocol_seeds=(seed,), progress=False, reference=fp,
                         open_loop_trajectories=a.open_loop_trajectories)
            res["tasks"][task] = {k: r[k] for k in ("success_mean", "final_dist_mean", "steps_to_success_mean",
                                                   "episodes_per_seed")}
            res["tasks"][task]["outcomes"] = r["per_seed"][0].get("outcomes")
            res["tasks"][task]["expert_chunk_rel_mse"] = r["per_seed"][0].get("expert_chunk_rel_mse")
            res["tasks"][task]["open_loop"] = r["per_seed"][0]["open_loop"]
    else:
        res["open_loop"] = synthetic_open_loop(p, qwc.load(art.path), fp, seed, a.open_loop_trajectories)
    res["status"] = "ok"
    res["wall_s"] = round(time.time() - t0, 1)
    _save(cache, res)
    return res


def precheck(reg, arch: str, pipeline: str) -> None:
    """Refusals the compiler would only reach after the calibration passes: a schedule method that needs rollouts on
    an arch without a rollout environment (the schedule pass's own check, raised up front)."""
    from types import SimpleNamespace
    from qwc.pipeline import build_passes
    for p in build_passes(reg, pipeline):
        if p.name == "schedule" and p.method != "synthetic":
            p._env(SimpleNamespace(arch=reg.arch(arch)))


def synthetic_open_loop(p, model, fp, seed: int, n: int) -> dict:
    """Relative MSE of the action chunk vs FP (same obs, noise seed 42) on n held-out synthetic trajectories, and
    the FP model's noise floor (noise seed 42 vs 43). The trajectories come from calibration_set's generator under a
    seed no protocol seed's D_cal uses (10000 + r)."""
    import torch
    trajs = p.calibration_set(fp, n, 10_000 + seed)
    num = den = floor = 0.0
    for t in trajs:
        obs = p.trajectory_obs(t)
        a, r, r2 = p.policy(model, obs, seed=42), p.policy(fp, obs, seed=42), p.policy(fp, obs, seed=43)
        num += float(((a - r) ** 2).sum())
        floor += float(((r2 - r) ** 2).sum())
        den += float((r ** 2).sum())
    return {"rel_mse": num / den, "noise_floor_rel_mse": floor / den, "trajectories": n}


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
            "allocation_jaccard": d.get("bit_allocation", {}).get("bootstrap", {}).get("jaccard_mean")}


_MODE_STREAMS: dict = {}


def _mode_streams(plan) -> dict:
    if plan.arch not in _MODE_STREAMS:
        from qwc.plugins import registry
        p = registry().arch(plan.arch)
        _MODE_STREAMS[plan.arch] = {m.name: (m.stream, m.calls_per_policy_step)
                                    for m in p.modes(p.build(plan.config, device="meta"))}
    return _MODE_STREAMS[plan.arch]


def granularity_refusals() -> dict:
    """allocate_bits{granularity=element|column} cannot be assigned in a plan: the compiler's refusal, verbatim."""
    from qwc.errors import QwcError
    from qwc.pipeline import build_passes
    from qwc.plugins import registry
    from qwc.recipes import GRANULARITY_PIPELINES
    out = {}
    for g, pipe in GRANULARITY_PIPELINES.items():
        try:
            build_passes(registry(), pipe)
            out[g] = None
        except QwcError as exc:
            out[g] = str(exc)
    return out


# --------------------------------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------------------------------

def _ms(vals, scale=100.0, nd=1):
    import numpy as np
    v = np.asarray(vals, np.float64) * scale
    if not len(v):
        return "-"
    sd = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    if nd is None:                      # significant digits (open-loop errors span decades)
        return f"{v.mean():.3g} ± {sd:.2g}"
    return f"{v.mean():.{nd}f} ± {sd:.{nd}f}"


class Results:
    def __init__(self, rows: list[dict], seeds: list[int]):
        self.by = {}
        for r in rows:
            self.by.setdefault((r["arch"], r["recipe"]), {})[r["seed"]] = r
        self.seeds = seeds

    def get(self, arch, recipe):
        return [self.by.get((arch, recipe), {}).get(s) for s in self.seeds]

    def status(self, arch, recipe):
        rs = [r for r in self.get(arch, recipe) if r is not None]
        if not rs:
            return "missing", None
        bad = [r for r in rs if r["status"] != "ok"]
        return ("ok", None) if not bad else ("not compilable", bad[0]["error"])

    def success(self, recipe, task):
        rs = self.get("fastwam", recipe)
        if any(r is None or r["status"] != "ok" for r in rs):
            return None
        return [r["tasks"][task]["success_mean"] for r in rs]

    def avg_success(self, recipe):
        s = [self.success(recipe, t) for t in TASKS]
        if any(x is None for x in s):
            return None
        return [(a + b) / 2 for a, b in zip(*s)]

    def dist(self, recipe):
        """Final puck-goal distance, push_short / push_long, mean over seeds (a continuous closed-loop measure)."""
        out = []
        for t in TASKS:
            rs = self.get("fastwam", recipe)
            if any(r is None or r["status"] != "ok" for r in rs):
                return "-"
            out.append(sum(r["tasks"][t]["final_dist_mean"] for r in rs) / len(rs))
        return " / ".join(f"{x:.3f}" for x in out)

    def expert(self, recipe):
        """Open-loop chunk error vs the scripted expert, push_short / push_long, mean over seeds."""
        rs = self.get("fastwam", recipe)
        if any(r is None or r["status"] != "ok" for r in rs):
            return "-"
        vals = []
        for t in TASKS:
            v = [r["tasks"][t].get("expert_chunk_rel_mse") for r in rs]
            if any(x is None for x in v):
                return "-"
            vals.append(sum(v) / len(v))
        return " / ".join(f"{x:.3f}" for x in vals)

    def cell(self, recipe, task=None):
        v = self.avg_success(recipe) if task is None else self.success(recipe, task)
        if v is None:
            st, err = self.status("fastwam", recipe)
            return {"missing": "not run", "ok": "-"}.get(st, "n/a")
        return _ms(v)

    def open_loop(self, arch, recipe):
        rs = self.get(arch, recipe)
        if any(r is None or r["status"] != "ok" for r in rs):
            return None, None
        if arch == "fastwam":
            v = [sum(r["tasks"][t]["open_loop"]["rel_mse"] for t in TASKS) / len(TASKS) for r in rs]
            f = [sum(r["tasks"][t]["open_loop"]["noise_floor_rel_mse"] for t in TASKS) / len(TASKS) for r in rs]
        else:
            v = [r["open_loop"]["rel_mse"] for r in rs]
            f = [r["open_loop"]["noise_floor_rel_mse"] for r in rs]
        return v, f

    def plan(self, arch, recipe):
        rs = [r for r in self.get(arch, recipe) if r is not None and r["status"] == "ok"]
        return rs[0]["plan"] if rs else None


def _precision(plan) -> str:
    if plan is None:
        return "-"
    wb, ab = plan["w_bits"], plan["a_bits"]
    if plan["w_formats"] == ["fp32"]:
        return "FP32 (ref.)"
    w = "W4" if wb < 6 else "W8"
    a = {"bf16": "A16", "fp32": "A32"}.get(plan["a_formats"][0], "A4" if ab < 6 else "A8") \
        if len(plan["a_formats"]) == 1 else ("A4" if ab < 6 else "A8")
    return w + a


def _fmt_bits(plan):
    return "-" if plan is None else f"{min(plan['w_bits'], 16):.1f} / {plan['a_bits']:.2f}"


def _mem(plan, ref_bytes):
    if plan is None:
        return "-"
    kib = plan["weight_bytes"] / 1024
    return f"{kib:.0f} ({100 * plan['weight_bytes'] / ref_bytes:.0f}%)"


def _ol(res, arch, recipe):
    v, f = res.open_loop(arch, recipe)
    if v is None:
        return ("not run" if res.status(arch, recipe)[0] == "missing" else "n/a"), "-"
    import numpy as np
    return _ms(v, scale=1.0, nd=None), f"{np.mean(f):.3g}"


def render(res: Results, meta: dict) -> str:
    L = []
    A = L.append
    fpplan = res.plan("fastwam", "fp16")
    ref_bytes = fpplan["weight_bytes_bf16"] if fpplan else 1
    A("# Results: baselines, matched-budget controls and ablations on push2d (tiny Fast-WAM, tiny LingBot-VA)")
    A("")
    A("Regenerate (resumes from the cache under `--workdir`):")
    A("")
    A("```")
    A(meta["command"])
    A("```")
    A("")
    A(f"- Measured {meta['date']} at commit `{meta['commit']}` on {meta['machine']}; {meta['wall']}.")
    A(f"- Protocol seeds {', '.join(map(str, meta['seeds']))}: for each seed r every recipe is recompiled on "
      f"D_cal^(r) ({meta['calib_size']} trajectories; replay / observational schedules profile on D_prof^(r), 32 "
      f"rollouts, and audit on D_val^(r), 64 episodes) and evaluated on the same first **{meta['episodes']} "
      f"final-test initial states of D_test^(r) per task and seed** ({meta['episodes'] * len(meta['seeds'])} "
      f"episodes per task and method; the paper uses 500 per LIBERO suite and seed). Success is mean ± sample std "
      f"over the seeds, in percent.")
    A(f"- Fast-WAM checkpoint: {meta['checkpoint']['fastwam']}.")
    A(f"- LingBot-VA checkpoint: {meta['checkpoint']['lingbot_va']}.")
    if "random" in meta["checkpoint"]["fastwam"]:
        A("- **The Fast-WAM model is untrained: closed-loop success is not meaningful in this run** (every method, "
          "FP included, fails); re-run once `qwc/data/fastwam_push2d.pt` exists.")
    fp_succ = res.avg_success("fp16")
    if fp_succ is not None and max(fp_succ) < 0.2:
        fs = {t: res.success("fp16", t) for t in TASKS}
        A(f"- **The FP model itself rarely succeeds (push_short {100 * sum(fs['push_short']) / len(fs['push_short']):.1f}%, "
          f"push_long {100 * sum(fs['push_long']) / len(fs['push_long']):.1f}% over these episodes; see docs/push2d.md: "
          "the bundled checkpoint misses its training targets), so success differences of a few episodes between "
          "methods are noise and closed-loop success cannot rank them.** The comparisons rest on the continuous "
          "measures: the open-loop chunk error against the FP model (quantization fidelity, same sampling noise), the "
          "chunk error against the scripted expert, and the closed-loop final puck-goal distance. Re-run the command "
          "once a checkpoint that solves the tasks is bundled; the success columns and the ordering notes are "
          "generated from the measurements.")
    A("- push_short is the single-stage task, push_long the two-stage long-horizon one (the LIBERO-Long analogue the "
      "paper's ablations use). Open-loop error: relative MSE of the action chunk against the FP model with the same "
      "sampling noise, on held-out D_val^(r) demonstration states, averaged over the two tasks; the FP model's own "
      "noise floor (two noise seeds) is given beside it.")
    A("- Bits are the paper's nominal descriptor: W = count average over the candidate Linears; A = count average "
      "including the BF16 outlier bypass and the protected-step fractions (16 for A16). Mem = emulated weight bytes "
      "of the targeted Linears (codes + scales + BF16 outliers + low-rank branch, `plan.descriptors`), in KiB and as "
      "a share of their BF16 size. Peak activation memory and speedups are not measured here (CPU emulator).")
    A("")
    # --- table 1
    A("## Fast-WAM on push2d (cf. the paper's Fast-WAM table)")
    A("")
    A("| Method | Precision | push_short ↑ | push_long ↑ | Average ↑ | W / A bits | Mem KiB (% BF16) ↓ | "
      "open-loop rel. MSE vs FP ↓ | noise floor | vs expert short / long ↓ | final dist short / long ↓ |")
    A("|---|---|---|---|---|---|---|---|---|---|---|")
    for key, label, recipe in MAIN_ROWS:
        plan = res.plan("fastwam", recipe)
        ol, fl = _ol(res, "fastwam", recipe)
        name = f"**{label}**" if key == "quantwams" else label
        A(f"| {name} (`{recipe}`) | {_precision(plan)} | {res.cell(recipe, 'push_short')} | "
          f"{res.cell(recipe, 'push_long')} | {res.cell(recipe)} | {_fmt_bits(plan)} | {_mem(plan, ref_bytes)} | "
          f"{ol} | {fl} | {res.expert(recipe)} | {res.dist(recipe)} |")
    A("")
    A(ordering_notes(res))
    A("")
    # --- table 2
    A("## LingBot-VA (compile-only: no closed-loop environment exists for it in qwc)")
    A("")
    A("Closed-loop success is not reported (N/A): qwc has no rollout environment for LingBot-VA, so the rows give "
      "the open-loop action-chunk error against the FP model on held-out synthetic trajectories (seeded apart from "
      "every D_cal) instead. Recipes that need rollouts or per-context weights cannot compile; the reason is the "
      "compiler's.")
    A("")
    lb_fp = res.plan("lingbot_va", "fp16")
    lb_ref = lb_fp["weight_bytes_bf16"] if lb_fp else 1
    A("| Method | Precision | W / A bits | Mem KiB (% BF16) | open-loop rel. MSE ↓ | noise floor | status |")
    A("|---|---|---|---|---|---|---|")
    lb_rows = [(label, recipe) for _, label, recipe in MAIN_ROWS] + [("QuantWAMs (synthetic schedule)",
                                                                       "quantwams-synthetic")]
    for label, recipe in lb_rows:
        st, err = res.status("lingbot_va", recipe)
        plan = res.plan("lingbot_va", recipe)
        ol, fl = _ol(res, "lingbot_va", recipe)
        A(f"| {label} (`{recipe}`) | {_precision(plan)} | {_fmt_bits(plan)} | {_mem(plan, lb_ref)} | {ol} | {fl} | "
          f"{st if st == 'ok' else _short(err)} |")
    A("")
    # --- ladder
    A("## Cumulative ladder (push2d; cf. the paper's LIBERO-Long ladder)")
    A("")
    A("| Configuration | Shared basis | Joint | Replay | Fast-WAM push_long ↑ | Fast-WAM push_short ↑ | "
      "Fast-WAM open-loop ↓ | LingBot-VA open-loop ↓ |")
    A("|---|---|---|---|---|---|---|---|")
    for label, recipe, sb, j, rp in LADDER:
        lb = _ol(res, "lingbot_va", recipe)[0]
        if lb == "n/a":
            lb = "n/a: " + _short(res.status("lingbot_va", recipe)[1])
        A(f"| {label} (`{recipe}`) | {sb} | {j} | {rp} | {res.cell(recipe, 'push_long')} | "
          f"{res.cell(recipe, 'push_short')} | {_ol(res, 'fastwam', recipe)[0]} | {lb} |")
    A("")
    # --- structural
    A("## Matched-budget structural ablations (Fast-WAM)")
    A("")
    A("| Ablation variant | push_long ↑ | push_short ↑ | open-loop ↓ | LingBot-VA open-loop ↓ |")
    A("|---|---|---|---|---|")
    A("| *Mask grouping* | | | | |")
    for label, recipe in GROUPING:
        lb = _ol(res, "lingbot_va", recipe)[0]
        if lb == "n/a":
            lb = "n/a: " + _short(res.status("lingbot_va", recipe)[1])
        A(f"| {label} (`{recipe}`) | {res.cell(recipe, 'push_long')} | {res.cell(recipe, 'push_short')} | "
          f"{_ol(res, 'fastwam', recipe)[0]} | {lb} |")
    A("| *Weight-allocation granularity* | | | | |")
    for g, msg in meta["granularity"].items():
        A(f"| {g.capitalize()} (`allocate_bits{{granularity={g}}}`) | not expressible | not expressible | - | "
          f"not expressible |")
    A(f"| Layer (full, `quantwams`) | {res.cell('quantwams', 'push_long')} | {res.cell('quantwams', 'push_short')} | "
      f"{_ol(res, 'fastwam', 'quantwams')[0]} | n/a |")
    A("")
    jac = [r["plan"]["allocation_jaccard"] for r in res.get("fastwam", "quantwams")
           if r is not None and r["status"] == "ok" and r["plan"].get("allocation_jaccard")]
    if jac:
        A("Selection stability under trajectory-level bootstrap (quantwams' allocation, 100 resamples of D_cal, mean "
          "Jaccard of the top-20% selection with the full-data one, mean over seeds): " + ", ".join(
              f"{g} {sum(j[g] for j in jac) / len(jac):.3f}" for g in ("element", "column", "layer")) + ".")
        A("")
    m = meta["granularity"].get("element")
    if m:
        A(f"Element / column allocation: the compiler refuses both (element: \"{m}\"). The plan holds one weight "
          f"format per Linear, so those rows of the paper cannot be run by qwc; the element and column scores only "
          f"feed the bootstrap stability analysis (`plan.descriptors['bit_allocation']['bootstrap']`: mean "
          f"Jaccard of the selection per granularity) and GPTQ's column order.")
    A("")
    # --- saliency / schedule
    A("## Matched-budget saliency-source and schedule-selection ablations (Fast-WAM)")
    A("")
    A("| Ablation variant | push_long ↑ | push_short ↑ | open-loop ↓ | protected steps (seed 42, 43, 44) |")
    A("|---|---|---|---|---|")
    A("| *Saliency source* | | | | |")
    for label, recipe in SALIENCY:
        A(f"| {label} (`{recipe}`) | {res.cell(recipe, 'push_long')} | {res.cell(recipe, 'push_short')} | "
          f"{_ol(res, 'fastwam', recipe)[0]} | {_steps(res, recipe)} |")
    A("| *Schedule selection* | | | | |")
    for label, recipe in SCHEDULE:
        A(f"| {label} (`{recipe}`) | {res.cell(recipe, 'push_long')} | {res.cell(recipe, 'push_short')} | "
          f"{_ol(res, 'fastwam', recipe)[0]} | {_steps(res, recipe)} |")
    A("")
    if meta.get("audits"):
        A("What the replay audit decided (`quantwams`' plan.json, `schedules.*.evidence`; step indices count the "
          "denoising steps from 0): " + "; ".join(meta["audits"]) + ".")
        A("")
    # --- per seed
    A("## Per-seed success (Fast-WAM; push_short / push_long, percent)")
    A("")
    A("| Recipe | " + " | ".join(f"seed {s}" for s in res.seeds) + " | compile s (mean) |")
    A("|---|" + "---|" * (len(res.seeds) + 1))
    for recipe in all_recipes():
        rs = res.get("fastwam", recipe)
        cells = []
        for r in rs:
            if r is None:
                cells.append("missing")
            elif r["status"] != "ok":
                cells.append("n/a")
            else:
                cells.append(" / ".join(f"{100 * r['tasks'][t]['success_mean']:.1f}" for t in TASKS))
        cs = [r.get("compile_s", 0) for r in rs if r is not None and r["status"] == "ok"]
        A(f"| `{recipe}` | " + " | ".join(cells) + f" | {sum(cs) / max(len(cs), 1):.0f} |")
    A("")
    A(RECIPE_NOTES)
    return "\n".join(L) + "\n"


def _steps(res, recipe):
    out = []
    for r in res.get("fastwam", recipe):
        if r is None or r["status"] != "ok":
            out.append("-")
        else:
            out.append(",".join(str(t) for s in r["plan"]["protected"].values() for t in s) or "none")
    return " / ".join(out)


def _short(err, n=140):
    if not err:
        return "-"
    e = err.replace("|", "/").replace("\n", " ")
    return e if len(e) <= n else e[:n] + "..."


def ordering_notes(res: Results) -> str:
    """What the measurements show, generated from them: the ordering by average success and QuantWAMs against
    every other row (a difference within the larger seed std is called a tie)."""
    import numpy as np
    rows = []
    for key, label, recipe in MAIN_ROWS:
        v = res.avg_success(recipe)
        if v is not None:
            rows.append((label, recipe, float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0))
    if not rows:
        return "_No closed-loop results yet._"
    order = sorted(rows, key=lambda r: -r[2])
    out = ["Ordering by average success (measured): " + " > ".join(f"{l} {100 * m:.1f}" for l, _, m, _ in order)
           + "."]
    ol = []
    for key, label, recipe in MAIN_ROWS:
        v, _ = res.open_loop("fastwam", recipe)
        if v is not None and recipe != "fp16":
            ol.append((label, recipe, float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0))
    if ol:
        out.append("Ordering by open-loop error vs FP (lower is closer to FP): " + " < ".join(
            f"{l} {m:.3g}" for l, _, m, _ in sorted(ol, key=lambda r: r[2])) + ".")
        q = next((r for r in ol if r[1] == "quantwams"), None)
        if q is not None:
            closer = [l for l, rc, m, sd in ol if rc != "quantwams" and m + max(sd, q[3]) < q[2]]
            if closer:
                out.append(f"**Closer to FP than QuantWAMs in open loop (beyond the seed std): {', '.join(closer)}.**")
    if max(m for _, _, m, _ in rows) == 0.0:
        return "\n".join(f"- {x}" for x in out)
    q = next((r for r in rows if r[1] == "quantwams"), None)
    if q is None:
        return out[0]
    for label, recipe, m, sd in rows:
        if recipe == "quantwams":
            continue
        d = 100 * (q[2] - m)
        tol = 100 * max(q[3], sd)
        if recipe == "fp16":
            out.append(f"QuantWAMs vs FP: {d:+.1f} points.")
        elif d > tol:
            out.append(f"QuantWAMs beats {label} by {d:.1f} points (beyond the seed std {tol:.1f}).")
        elif d < -tol:
            out.append(f"**QuantWAMs does not beat {label}**: {label} is {-d:.1f} points higher (seed std "
                       f"{tol:.1f}).")
        else:
            out.append(f"**QuantWAMs does not clearly beat {label}**: {d:+.1f} points, within the seed std "
                       f"{tol:.1f}.")
    return "\n".join(f"- {x}" for x in out)


RECIPE_NOTES = """## What each row runs

| Row | Recipe pipeline (qwc passes) | Notes |
|---|---|---|
| GPTQ | `assign_formats{w=int4_g128,a=bf16},gptq` | INT4 group-128 weights by GPTQ (damp 0.01, lazy blocks of 128, act-order with group-contiguous scale blocks, dynamic group scales), BF16 activations. |
| SmoothQuant | `assign_formats{w=int8,a=int8},smooth{alpha=0.5}` | alpha 0.5, INT8 per-output-channel weights (RTN), INT8 per-token dynamic activations. |
| SVDQuant | `assign_formats{w=nvfp4,a=nvfp4},smooth{alpha=0.5},low_rank{rank=32,ref_dim=3072}` | Smoothing, a BF16 low-rank branch on the smoothed weight (input and [T, r] intermediate in BF16), the residual RTN in **NVFP4 W4A4** (SVDQuant's Blackwell path, the same 4-bit grid as QuantWAMs, so the comparison isolates the method). Rank 32 is SVDQuant's at dim 3072; scaled per Linear, r = max(1, round(32 min(N, K) / 3072)) = 1 on these tiny Linears (dims 64-256), which keeps the branch's parameter share (~6-9%) -- an unscaled rank 32 would hold a quarter to a half of each weight in BF16. |
| SVDQuant* | `... smooth, reorder{fraction=0.02,sort=false}, low_rank, saliency{source=activation}, allocate_bits{budget=0.2}, schedule{method=synthetic}` | SVDQuant's quantizer with QuantWAMs' budget: 2% BF16 outlier channels (by calibration square-sum), top 20% of Linears by count at FP8 W8A8 (chosen by the gradient-free activation saliency), the arch's protected steps (1 of 10 action steps at FP8) chosen by the synthetic D_cal profile. |
| Atom | `assign_formats{w=int4_g128,a=int4_g128},reorder{fraction=0.03125},clip{a=0.9},gptq{order=natural,clip=0.85}` | INT4 group-128 weights and per-token activations, Atom's reorder (all channels sorted by calibration square-sum, the top 1/32 -- Atom's 128 of 4096 -- kept on the BF16 path; Atom's keeper may be INT8 or FP16), activation clip 0.9, GPTQ weights with clip 0.85 on the reordered columns. On K < 128 (the action expert's 64-dim inputs) a group is the whole row. |
| Atom* | `... reorder{fraction=0.02}, saliency{source=activation}, allocate_bits{lo=int4_g128,hi=int8}, clip, gptq, schedule{method=synthetic,protected=int8}` | Atom's quantizer with QuantWAMs' budget: 2% reordered outliers, top 20% at INT8 W8A8, the protected steps at INT8 activations. |
| QuantWAMs | `assign_formats{w=nvfp4,a=nvfp4},rotate,smooth{alpha=0.5},outliers{rho=0.02,grouping=screened},saliency{source=joint},allocate_bits{budget=0.2,granularity=layer},gptq,schedule{method=replay}` | The full method. The matched controls get the same counts but neither the co-training gradients nor D_prof / D_val rollouts (the paper's calibration-information note). |

Ablations swap one component of the full pipeline (`qwc/recipes.py`): the ladder's base uses per-context masks, post-hoc fusion saliency and the synthetic schedule; grouping, saliency source and schedule method variants keep everything else of `quantwams`.

## Caveats (what these tables do and do not show)

- Scale: tiny models (Fast-WAM: 2 layers per expert, dims 64-256, 40 candidate Linears; LingBot-VA: 2 shared layers, 20 Linears) on push2d, not the released checkpoints on RoboTwin / LIBERO. Quantization error on dims this small behaves differently (e.g. an INT4 group of 128 is the whole row of the action expert's 64-dim inputs, 2% outliers are 1-5 channels).
- Mask grouping on Fast-WAM: qwc's admissible groups are per depth (`exchangeable_depth` off; `qwc.compile` does not expose it), and the only multi-member groups are the paired `self_attn.o` of each block. So `paired_o` and `global` pool exactly the same groups (their plans are identical), and the ladder's Base -> + Shared basis step changes only those pairs' masks, where the screen pools. The paper's across-depth global collapse is not run.
- LingBot-VA: every Linear serves all three modes with one weight, so per-context masks (ladder base, per-context grouping) need a weight copy per mode, which no qwc backend executes: the compiler refuses them. Replay and observational schedules need rollouts, which qwc has for push2d's Fast-WAM only.
- Atom's keeper channels run at BF16 here (Atom's own options are INT8 or FP16); SVDQuant's 4-bit path is NVFP4 (its INT4 path uses group-64 scales, not a qwc format).
- Memory is the emulated weight footprint of the targeted Linears; the paper's Mem is measured peak weight + activation memory on GPU. No speedups are measured (CPU emulator).
"""


# --------------------------------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=256, help="final-test episodes per task and protocol seed")
    ap.add_argument("--seeds", default="42,43,44", help="protocol seeds")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--workdir", default="runs/paper_tables", help="artifacts and the per-unit result cache")
    ap.add_argument("--calib-size", type=int, default=32, help="|D_cal| trajectories")
    ap.add_argument("--open-loop-trajectories", type=int, default=32)
    ap.add_argument("--archs", default=",".join(ARCHS))
    ap.add_argument("--recipes", default="all", help="comma-separated subset (default: every table row)")
    ap.add_argument("--jobs", type=int, default=1, help="parallel worker processes (one thread each)")
    ap.add_argument("--tables-only", action="store_true", help="render the document from the cache, run nothing")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    archs = [x for x in a.archs.split(",") if x]
    recipes = all_recipes() if a.recipes == "all" else a.recipes.split(",")
    if "lingbot_va" in archs and "quantwams-synthetic" not in recipes and a.recipes == "all":
        recipes_lb = recipes + ["quantwams-synthetic"]
    else:
        recipes_lb = recipes
    workdir = Path(a.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    units = [(arch, r, s) for arch in archs for r in (recipes if arch == "fastwam" else recipes_lb) for s in seeds]
    rows = []
    if not a.tables_only:
        if a.jobs > 1:
            import multiprocessing as mp
            with mp.get_context("spawn").Pool(a.jobs) as pool:
                futs = [pool.apply_async(_safe_unit, (u, a)) for u in units]
                for u, f in zip(units, futs):
                    rows.append(f.get())
                    _progress(rows[-1], len(rows), len(units), t0)
        else:
            for u in units:
                rows.append(_safe_unit(u, a))
                _progress(rows[-1], len(rows), len(units), t0)
    # render from every cached unit of the current settings
    rows = load_cached(workdir, a, archs, recipes, recipes_lb, seeds)
    meta = {"command": "OMP_NUM_THREADS=1 python benchmarks/paper_tables.py " + " ".join(
                f"--{k.replace('_', '-')} {v}" for k, v in (("episodes", a.episodes), ("seeds", a.seeds),
                                                            ("out", a.out)))
            + (f" --jobs {a.jobs}" if a.jobs > 1 else ""),
            "date": datetime.date.today().isoformat(), "commit": _commit(),
            "machine": f"{platform.machine()} CPU, torch threads 1", "seeds": seeds, "episodes": a.episodes,
            "calib_size": a.calib_size, "wall": _wall(rows),
            "checkpoint": {arch: checkpoint_for(arch, workdir)[1] for arch in ARCHS},
            "granularity": granularity_refusals(), "audits": schedule_audits(workdir, seeds)}
    text = render(Results(rows, seeds), meta)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(f"wrote {a.out} ({len(rows)} units, {time.time() - t0:.0f} s)")
    return 0


def schedule_audits(workdir: Path, seeds) -> list:
    """Per seed, what the replay schedule pass of ``quantwams`` decided (from the compiled artifacts' plan.json)."""
    out = []
    for sd in seeds:
        f = workdir / "artifacts" / "fastwam" / "quantwams" / f"seed{sd}" / "plan.json"
        if not f.exists():
            continue
        for stream, sc in json.loads(f.read_text())["schedules"].items():
            e = sc.get("evidence", {})
            if sc.get("method") == "replay":
                out.append(f"seed {sd} {stream}: synthetic incumbent {e.get('incumbent')}, replay top-K "
                           f"{e.get('T_replay')}, protected {sc.get('protected_steps')} "
                           f"({e.get('audit', {}).get('decision', 'no audit recorded')})")
    return out


def _safe_unit(u, a):
    try:
        return run_unit(*u, a)
    except Exception:
        arch, recipe, seed = u
        return {"arch": arch, "recipe": recipe, "seed": seed, "status": "error", "error": traceback.format_exc()}


def _progress(r, i, n, t0):
    tag = r["status"] if r["status"] != "ok" else (
        " ".join(f"{t}={100 * v['success_mean']:.1f}" for t, v in r.get("tasks", {}).items())
        or f"ol={r.get('open_loop', {}).get('rel_mse', float('nan')):.4f}")
    print(f"[{i}/{n} {time.time() - t0:.0f}s] {r['arch']} {r['recipe']} seed {r['seed']}: {tag}"
          + (f" ({r.get('error', '')[:160]})" if r["status"] != "ok" else ""), flush=True)


def load_cached(workdir, a, archs, recipes, recipes_lb, seeds):
    from qwc.plugins import registry
    reg = registry()
    rows = []
    for arch in archs:
        _, _ = checkpoint_for(arch, workdir)
        sha = _sha(checkpoint_for(arch, workdir)[0])
        for r in (recipes if arch == "fastwam" else recipes_lb):
            for s in seeds:
                pipe = with_protocol_seed(reg.recipe(r).pipeline, s)
                f = workdir / "results" / f"{arch}__{r}__s{s}__{unit_key(arch, r, pipe, s, sha, a)}.json"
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
