"""Rendering of benchmarks/paper_tables.py's cached units into docs/results.md: tables, orderings, notes."""
from __future__ import annotations

from paper_rows import GRANULARITY, GROUPING, LADDER, MAIN_ROWS, SALIENCY, SCHEDULE, TASKS, all_recipes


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
        if bad:
            return "not compilable", bad[0]["error"]
        if len(rs) < len(self.seeds):       # some seeds measured, others not yet: not a refusal
            have = [s for s, r in zip(self.seeds, self.get(arch, recipe)) if r is not None]
            return "partial", "seed " + ", ".join(map(str, have)) + " only"
        return "ok", None

    def success(self, recipe, task, arch="fastwam"):
        rs = self.get(arch, recipe)
        if any(r is None or r["status"] != "ok" for r in rs):
            return None
        return [r["tasks"][task]["success_mean"] for r in rs]

    def avg_success(self, recipe, arch="fastwam"):
        s = [self.success(recipe, t, arch) for t in TASKS]
        if any(x is None for x in s):
            return None
        return [(a + b) / 2 for a, b in zip(*s)]

    def dist(self, recipe, arch="fastwam"):
        """Final puck-goal distance, push_short / push_long, mean over seeds (a continuous closed-loop measure)."""
        out = []
        for t in TASKS:
            rs = self.get(arch, recipe)
            if any(r is None or r["status"] != "ok" for r in rs):
                return "-"
            out.append(sum(r["tasks"][t]["final_dist_mean"] for r in rs) / len(rs))
        return " / ".join(f"{x:.3f}" for x in out)

    def expert(self, recipe, arch="fastwam"):
        """Open-loop chunk error vs the scripted expert, push_short / push_long, mean over seeds."""
        rs = self.get(arch, recipe)
        if any(r is None or r["status"] != "ok" for r in rs):
            return "-"
        vals = []
        for t in TASKS:
            v = [r["tasks"][t].get("expert_chunk_rel_mse") for r in rs]
            if any(x is None for x in v):
                return "-"
            vals.append(sum(v) / len(v))
        return " / ".join(f"{x:.3f}" for x in vals)

    def cell(self, recipe, task=None, arch="fastwam"):
        v = self.avg_success(recipe, arch) if task is None else self.success(recipe, task, arch)
        if v is None:
            st, err = self.status(arch, recipe)
            return {"missing": "not run", "ok": "-", "partial": f"partial ({err})"}.get(st, "n/a")
        return _ms(v)

    def open_loop(self, arch, recipe, partial=False):
        """Per-seed open-loop errors and noise floors (``partial``: of the seeds measured so far)."""
        rs = self.get(arch, recipe)
        if partial and self.status(arch, recipe)[0] == "partial":
            rs = [r for r in rs if r is not None]
        if any(r is None or r["status"] != "ok" for r in rs):
            return None, None
        v = [sum(r["tasks"][t]["open_loop"]["rel_mse"] for t in TASKS) / len(TASKS) for r in rs]
        f = [sum(r["tasks"][t]["open_loop"]["noise_floor_rel_mse"] for t in TASKS) / len(TASKS) for r in rs]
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
        st, why = res.status(arch, recipe)
        if st == "partial":
            pv, _ = res.open_loop(arch, recipe, partial=True)
            return f"{sum(pv) / len(pv):.3g} ({why})", "-"
        return {"missing": "not run"}.get(st, "n/a"), "-"
    import numpy as np
    return _ms(v, scale=1.0, nd=None), f"{np.mean(f):.3g}"


ARCH_LABEL = {"fastwam": "Fast-WAM", "lingbot_va": "LingBot-VA"}


def main_table(res: Results, arch: str) -> list[str]:
    """The paper's main table for one arch: success per task, bits, memory, open-loop and closed-loop measures."""
    fpplan = res.plan(arch, "fp16")
    ref_bytes = fpplan["weight_bytes_bf16"] if fpplan else 1
    L = ["| Method | Precision | push_short ↑ | push_long ↑ | Average ↑ | W / A bits | Mem KiB (% BF16) ↓ | "
         "open-loop rel. MSE vs FP ↓ | noise floor | vs expert short / long ↓ | final dist short / long ↓ |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = MAIN_ROWS + ([("quantwams-synthetic", "QuantWAMs (synthetic schedule)", "quantwams-synthetic")]
                        if arch == "lingbot_va" else [])
    for key, label, recipe in rows:
        st, err = res.status(arch, recipe)
        if st == "missing" and key == "quantwams-synthetic":
            continue
        plan = res.plan(arch, recipe)
        ol, fl = _ol(res, arch, recipe)
        name = f"**{label}**" if key == "quantwams" else label
        if st == "not compilable":
            L.append(f"| {name} (`{recipe}`) | - | n/a: {_short(err)} | | | | | | | | |")
            continue
        L.append(f"| {name} (`{recipe}`) | {_precision(plan)} | {res.cell(recipe, 'push_short', arch)} | "
                 f"{res.cell(recipe, 'push_long', arch)} | {res.cell(recipe, None, arch)} | {_fmt_bits(plan)} | "
                 f"{_mem(plan, ref_bytes)} | {ol} | {fl} | {res.expert(recipe, arch)} | {res.dist(recipe, arch)} |")
    missing = [recipe for _, _, recipe in rows if any(r is None for r in res.get(arch, recipe))]
    if missing:
        L += ["", f"_Not run in this measurement: {', '.join(f'`{r}`' for r in missing)} (all or some of the seeds); the "
                  f"command above resumes from the cache and fills them._"]
    return L


def fp_note(res: Results, arch: str) -> str | None:
    """A warning where the FP model itself rarely succeeds (success cannot rank methods then)."""
    fp_succ = res.avg_success("fp16", arch)
    if fp_succ is None or max(fp_succ) >= 0.2:
        return None
    fs = {t: res.success("fp16", t, arch) for t in TASKS}
    return (f"**The FP {ARCH_LABEL[arch]} itself rarely succeeds (push_short "
            f"{100 * sum(fs['push_short']) / len(fs['push_short']):.1f}%, push_long "
            f"{100 * sum(fs['push_long']) / len(fs['push_long']):.1f}% over these episodes; docs/push2d.md says why), so "
            "success differences of a few episodes between methods are noise and closed-loop success cannot rank "
            "them.** The comparisons rest on the continuous measures: the open-loop chunk error against the FP model "
            "(quantization fidelity, same sampling noise), the chunk error against the scripted expert, and the "
            "closed-loop final puck-goal distance.")


def render(res: Results, meta: dict) -> str:
    L = []
    A = L.append
    A("# Results: baselines, matched-budget controls and ablations on push2d (tiny Fast-WAM, tiny LingBot-VA)")
    A("")
    A("Regenerate (resumes from the per-unit results under `--results`, committed beside this document):")
    A("")
    A("```")
    A(meta["command"])
    A("```")
    A("")
    A(f"- Measured {meta['date']} at commit `{meta['commit']}` on {meta['machine']}; {meta['wall']}.")
    A(f"- Protocol seeds {', '.join(map(str, meta['seeds']))}: for each seed r every recipe is recompiled on "
      f"D_cal^(r) ({meta['calib_size']} trajectories; replay / observational schedules profile on D_prof^(r), 32 "
      f"rollouts, and audit on D_val^(r), 64 episodes) and evaluated on the same first final-test initial states of "
      f"D_test^(r) per task and seed: **{meta['episodes']} for Fast-WAM, {meta['lingbot_episodes']} for LingBot-VA** "
      f"({meta['episodes'] * len(meta['seeds'])} / {meta['lingbot_episodes'] * len(meta['seeds'])} episodes per "
      f"task and method; the paper uses 500 per LIBERO suite and seed). Success is mean ± sample std over the seeds, "
      f"in percent.")
    A(f"- Fast-WAM checkpoint: {meta['checkpoint']['fastwam']}.")
    A(f"- LingBot-VA checkpoint: {meta['checkpoint']['lingbot_va']}.")
    for arch in ("fastwam", "lingbot_va"):
        if "random" in meta["checkpoint"][arch]:
            A(f"- **The {ARCH_LABEL[arch]} model is untrained: closed-loop success is not meaningful in this run**.")
        note = fp_note(res, arch)
        if note:
            A(f"- {note}")
    A("- push_short is the single-stage task, push_long the two-stage long-horizon one (the LIBERO-Long analogue the "
      "paper's ablations use). Open-loop error: relative MSE of the action chunk against the FP model with the same "
      "sampling noise, on held-out D_val^(r) demonstration states (LingBot-VA: teacher-forced along them, the cache "
      "holding the demo's true history), averaged over the two tasks; the FP model's own noise floor (two noise "
      "seeds) is given beside it.")
    A("- Bits are the paper's nominal descriptor: W = count average over the candidate Linears; A = count average "
      "including the BF16 outlier bypass and the protected-step fractions (16 for A16). Mem = emulated weight bytes "
      "of the targeted Linears (codes + scales + BF16 outliers + low-rank branch, `plan.descriptors`), in KiB and as "
      "a share of their BF16 size. Peak activation memory and speedups are not measured here (CPU emulator).")
    A("")
    A("## Fast-WAM on push2d (cf. the paper's Fast-WAM table)")
    A("")
    L += main_table(res, "fastwam")
    A("")
    A(ordering_notes(res, "fastwam"))
    A("")
    A("## LingBot-VA on push2d (config `push2d`; cf. the paper's LingBot-VA table)")
    A("")
    A("The released loop (persistent K/V cache; the observed keyframes and executed actions committed after every "
      "chunk). Recipes with per-context outlier masks run one weight copy per mode on its shared backbone "
      "(caveats below); a recipe the compiler refuses gets its reason.")
    A("")
    L += main_table(res, "lingbot_va")
    A("")
    A(ordering_notes(res, "lingbot_va"))
    A("")
    # --- ladder
    A("## Cumulative ladder (push2d; cf. the paper's LIBERO-Long ladder)")
    A("")
    A("| Configuration | Shared basis | Joint | Replay | Fast-WAM push_long ↑ | Fast-WAM push_short ↑ | "
      "Fast-WAM open-loop ↓ | LingBot-VA open-loop ↓ |")
    A("|---|---|---|---|---|---|---|---|")
    for label, recipe, sb, j, rp in LADDER:
        lb = _lb_ol(res, recipe)
        A(f"| {label} (`{recipe}`) | {sb} | {j} | {rp} | {res.cell(recipe, 'push_long')} | "
          f"{res.cell(recipe, 'push_short')} | {_ol(res, 'fastwam', recipe)[0]} | {lb} |")
    A("")
    # --- structural
    A("## Matched-budget structural ablations (Fast-WAM; LingBot-VA in the last column)")
    A("")
    A("| Ablation variant | push_long ↑ | push_short ↑ | open-loop ↓ | LingBot-VA open-loop ↓ |")
    A("|---|---|---|---|---|")
    A("| *Mask grouping* | | | | |")
    for label, recipe in GROUPING:
        lb = _lb_ol(res, recipe)
        A(f"| {label} (`{recipe}`) | {res.cell(recipe, 'push_long')} | {res.cell(recipe, 'push_short')} | "
          f"{_ol(res, 'fastwam', recipe)[0]} | {lb} |")
    A("| *Weight-allocation granularity* (RTN weights, synthetic schedule) | | | | |")
    for label, recipe in GRANULARITY:
        A(f"| {label} (`{recipe}`, W / A bits {_fmt_bits(res.plan('fastwam', recipe))}) | {res.cell(recipe, 'push_long')} | "
          f"{res.cell(recipe, 'push_short')} | {_ol(res, 'fastwam', recipe)[0]} | {_lb_ol(res, recipe)} |")
    A("")
    jac = [r["plan"]["allocation_jaccard"] for r in res.get("fastwam", "quantwams")
           if r is not None and r["status"] == "ok" and r["plan"].get("allocation_jaccard")]
    if jac:
        A("Selection stability under trajectory-level bootstrap (quantwams' allocation, 100 resamples of D_cal, mean "
          "Jaccard of the top-20% selection with the full-data one, mean over seeds): " + ", ".join(
              f"{g} {sum(j[g] for j in jac) / len(jac):.3f}" for g in ("element", "column", "layer")) + ".")
        A("")
    A("Granularity: each unit gets the same 20% count budget of its own units (weights, input columns, Linears) at "
      "FP8, with round-to-nearest weights (GPTQ quantizes one format per Linear) and the synthetic schedule, so only "
      "the unit differs. A Linear has one activation format, so element and column allocation upgrade weights only "
      "(W8 weights inside W4A4 Linears, run by the emulator; the Triton backend and the ONNX export refuse them), "
      "while the layer level runs its selected Linears W8A8 (hence its higher activation bits in the row); the "
      "weights-only layer row (`allocate_bits{upgrade=w}`) is the control with the same activations as the element "
      "and column rows.")
    A("")
    # --- saliency / schedule
    A("## Matched-budget saliency-source and schedule-selection ablations (Fast-WAM; LingBot-VA in the last columns)")
    A("")
    A("| Ablation variant | push_long ↑ | push_short ↑ | open-loop ↓ | protected steps (seed "
      + ", ".join(map(str, res.seeds)) + "; a = action, v = video step) | LingBot-VA open-loop ↓ | "
      "LingBot-VA protected steps |")
    A("|---|---|---|---|---|---|---|")
    A("| *Saliency source* | | | | | | |")
    for label, recipe in SALIENCY:
        A(f"| {label} (`{recipe}`) | {res.cell(recipe, 'push_long')} | {res.cell(recipe, 'push_short')} | "
          f"{_ol(res, 'fastwam', recipe)[0]} | {_steps(res, recipe)} | {_lb_ol(res, recipe)} | "
          f"{_steps(res, recipe, 'lingbot_va')} |")
    A("| *Schedule selection* | | | | | | |")
    for label, recipe in SCHEDULE:
        A(f"| {label} (`{recipe}`) | {res.cell(recipe, 'push_long')} | {res.cell(recipe, 'push_short')} | "
          f"{_ol(res, 'fastwam', recipe)[0]} | {_steps(res, recipe)} | {_lb_ol(res, recipe)} | "
          f"{_steps(res, recipe, 'lingbot_va')} |")
    A("")
    note = lingbot_ablation_note(res)
    if note:
        A(note)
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


def _lb_ol(res, recipe):
    """LingBot-VA's open-loop cell; a refusal carries the compiler's reason."""
    lb = _ol(res, "lingbot_va", recipe)[0]
    return "n/a: " + _short(res.status("lingbot_va", recipe)[1]) if lb == "n/a" else lb


def _steps(res, recipe, arch="fastwam"):
    if res.status(arch, recipe)[0] == "missing":
        return "-"
    out = []
    for r in res.get(arch, recipe):
        if r is None or r["status"] != "ok":
            out.append("-")
        else:
            out.append(" ".join(f"{stream[0]}{','.join(map(str, steps))}"      # a9 = action step 9, v4 = video 4
                                for stream, steps in sorted(r["plan"]["protected"].items()) if steps) or "none")
    return " / ".join(out)


def lingbot_ablation_note(res: Results) -> str | None:
    """LingBot-VA's ablation rows ranked by open-loop error (its FP model solves nothing, so success cannot rank
    them), with the weight memory where per-mode copies change it; generated from the measurements."""
    import numpy as np
    seen, rows = set(), []
    for label, recipe, *_ in LADDER + GROUPING + GRANULARITY + SALIENCY + SCHEDULE:
        if recipe in seen:
            continue
        seen.add(recipe)
        v, _ = res.open_loop("lingbot_va", recipe, partial=True)
        if v is not None:
            plan = res.plan("lingbot_va", recipe)
            part = res.status("lingbot_va", recipe)
            tag = f" ({part[1]})" if part[0] == "partial" else ""
            rows.append((float(np.mean(v)), f"`{recipe}` {np.mean(v):.3g}{tag}", plan, recipe))
    if len(rows) < 2:
        return None
    text = ("LingBot-VA ablation rows by open-loop error vs FP (lower is closer; mean over the seeds measured): "
            + " < ".join(r[1] for r in sorted(rows, key=lambda r: r[0])) + ".")
    ref = res.plan("lingbot_va", "quantwams")
    copied = [(f"`{rc}`", p["weight_bytes"]) for _, _, p, rc in rows
              if p and ref and p["weight_bytes"] > 1.5 * ref["weight_bytes"]]
    if copied:
        text += (" Per-mode weight copies (per-context masks on the shared weights) hold " + ", ".join(
            f"{r} {b / 1024:.0f} KiB" for r, b in copied) + f" of targeted weights, against QuantWAMs' "
            f"{ref['weight_bytes'] / 1024:.0f} KiB.")
    return text


def _short(err, n=140):
    if not err:
        return "-"
    e = err.replace("|", "/").replace("\n", " ")
    return e if len(e) <= n else e[:n] + "..."


def ordering_notes(res: Results, arch: str = "fastwam") -> str:
    """What the measurements show, generated from them: the ordering by average success and QuantWAMs against
    every other row (a difference within the larger seed std is called a tie)."""
    import numpy as np
    rows = []
    for key, label, recipe in MAIN_ROWS:
        v = res.avg_success(recipe, arch)
        if v is not None:
            rows.append((label, recipe, float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0))
    if not rows:
        return "_No closed-loop results yet._"
    order = sorted(rows, key=lambda r: -r[2])
    text = f"{order[0][0]} {100 * order[0][2]:.1f}" if order else ""
    for prev, cur in zip(order, order[1:]):    # "=" where the shown values tie
        rel = "=" if f"{100 * prev[2]:.1f}" == f"{100 * cur[2]:.1f}" else ">"
        text += f" {rel} {cur[0]} {100 * cur[2]:.1f}"
    out = ["Ordering by average success (measured): " + text + "."]
    ol = []
    for key, label, recipe in MAIN_ROWS:
        v, _ = res.open_loop(arch, recipe)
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

Ablations swap one component of the full pipeline (`qwc/recipes.py`): the ladder's base uses per-context masks, post-hoc fusion saliency and the synthetic schedule; grouping, saliency source and schedule method variants keep everything else of `quantwams`; the granularity rows (`ablate-gran-element|column|layer-w|layer`) share `quantwams`' passes with round-to-nearest weights instead of GPTQ and the synthetic schedule, and differ only in the allocation unit (and, for the W8A8 layer row, in the upgraded Linears' activations).

## Caveats (what these tables do and do not show)

- Scale: tiny models (Fast-WAM: 2 layers per expert, dims 64-256, 40 candidate Linears; LingBot-VA `push2d`: 3 shared layers, D 128, 30 Linears) on push2d, not the released checkpoints on RoboTwin / LIBERO. Quantization error on dims this small behaves differently (e.g. an INT4 group of 128 is the whole row of the action expert's 64-dim inputs, 2% outliers are 1-5 channels).
- Mask grouping on Fast-WAM: qwc's admissible groups are per depth (`exchangeable_depth` off; `qwc.compile` does not expose it), and the only multi-member groups are the paired `self_attn.o` of each block. So `paired_o` and `global` pool exactly the same groups (their plans are identical), and the ladder's Base -> + Shared basis step changes only those pairs' masks, where the screen pools. The paper's across-depth global collapse is not run.
- LingBot-VA: every Linear serves all three modes with one weight, so per-context masks (ladder base, per-context grouping, and paired-o grouping, which pools only paired attn.o groups, of which a single-stream backbone has none) get one weight copy per mode (`LayerPlan.mode_copies`, each with its own outlier mask and GPTQ fit, run by the emulator on the executing mode): three times the weight memory of the targeted Linears (the note under the saliency / schedule table gives it). Its rows run fewer episodes than Fast-WAM's (`--lingbot-episodes`): its emulated closed loop is several times slower on the CPU.
- Atom's keeper channels run at BF16 here (Atom's own options are INT8 or FP16); SVDQuant's 4-bit path is NVFP4 (its INT4 path uses group-64 scales, not a qwc format).
- Memory is the emulated weight footprint of the targeted Linears; the paper's Mem is measured peak weight + activation memory on GPU. No speedups are measured (CPU emulator).
"""
