"""`qwc report DIR`: plots of the evidence in an artifact's plan (matplotlib, PNG files)."""
from __future__ import annotations

import json
from pathlib import Path

from .artifact import claimed_output, manifest_digest, read_artifact, sha256_file
from .errors import QwcError
from .outdir import REPORT, staging


def _plt():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise QwcError("qwc report needs matplotlib: pip install 'qwc[report]'") from None
    return plt


def report(artifact_dir, out=None) -> list[Path]:
    """Plot the plan's evidence into ``out`` (default ``<artifact>-report``): written to a temporary sibling and
    renamed into place with ``qwc_report.json`` (the PNGs' sha256); an existing ``out`` is replaced only when it is
    such a report or empty. Returns the PNG paths."""
    art = read_artifact(artifact_dir)
    out = Path(out) if out else Path(str(art.path).rstrip("/") + "-report")
    plt = _plt()
    with claimed_output(out, False, [art.path], kind=REPORT, replace_without_force=True):
        with staging(out, REPORT) as (tmp, written):
            names = _plot(art, plt, tmp, written)
            man = {"format": REPORT.format, "artifact": str(art.path),
                   "files": {n: sha256_file(tmp / n) for n in sorted(names)}}
            man["manifest_sha256"] = manifest_digest(man)
            written.add(REPORT.manifest)
            (tmp / REPORT.manifest).write_text(json.dumps(man, indent=1, sort_keys=True) + "\n")
    return [out / n for n in names]


def _plot(art, plt, out: Path, written: set) -> list[str]:
    plan = art.plan
    names = []

    def save(fig, name):
        written.add(name)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        names.append(name)

    groups = [g for g in plan.groups.values() if "curves" in g.evidence.get("outliers", {})]
    if groups:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
        for g in groups:
            c = g.evidence["outliers"]["curves"]
            line, = a1.plot(c["N"], c["risk_ratio_measured"], "o-", label=f"{g.id} measured")
            a1.plot(c["N"], c["risk_ratio_predicted"], "--", color=line.get_color(), label=f"{g.id} predicted")
            a2.plot(c["N"], c["recovered_topk_energy_pooled"], "o-", color=line.get_color(), label=f"{g.id} pooled")
            a2.plot(c["N"], c["recovered_topk_energy_per_context"], "x:", color=line.get_color(),
                    label=f"{g.id} per-context")
        a1.axhline(1.0, color="grey", lw=0.8)
        a1.set(xlabel="calibration trajectories N", ylabel="pooled / per-context risk R(N)",
               title="R(N) vs 1/M + (M-1)/M N/N*")
        a2.set(xlabel="calibration trajectories N", ylabel="recovered Top-K energy", title="mask recovery (bootstrap)")
        for a in (a1, a2):
            a.legend(fontsize=6)
        save(fig, "outlier_pooling.png")
        # Top-K mask IoU across depth between the two streams of cross-stream groups (Fast-WAM's paired o), the
        # streams named as the plugin names them, in the order of the group declaration's members
        by_stream: dict = {}
        for g in groups:
            masks = g.evidence["outliers"].get("context_masks", {})
            for fqn, mode in g.members:
                if f"{fqn}|{mode}" not in masks:
                    continue
                depth = plan.layers[fqn].evidence.get("depth")
                depth = depth if depth is not None else _depth(fqn)
                by_stream.setdefault(plan.layers[fqn].stream, {})[depth] = set(masks[f"{fqn}|{mode}"])
        order = list(by_stream)
        if len(order) == 2:
            import numpy as np
            (s0, vid), (s1, act) = ((s, by_stream[s]) for s in order)
            dv, da = sorted(vid), sorted(act)
            mat = np.array([[len(vid[i] & act[j]) / max(len(vid[i] | act[j]), 1) for j in da] for i in dv])
            fig, ax = plt.subplots(figsize=(5, 4))
            im = ax.imshow(mat, vmin=0, vmax=1, cmap="viridis")
            ax.set(xlabel=f"{s1} self_attn.o depth", ylabel=f"{s0} self_attn.o depth", title="Top-K mask IoU",
                   xticks=range(len(da)), yticks=range(len(dv)), xticklabels=da, yticklabels=dv)
            fig.colorbar(im)
            save(fig, f"outlier_iou_{s0}_{s1}.png")
    scheds = [s for s in plan.schedules.values() if s.evidence]
    if scheds:
        fig, axes = plt.subplots(1, len(scheds), figsize=(5.5 * len(scheds), 4), squeeze=False)
        for ax, s in zip(axes[0], scheds):
            ev = s.evidence
            for key, style in (("S_syn", "o-"), ("S_obs", "s-"), ("S_replay", "^-"), ("delta_prof", "x:")):
                if key in ev:
                    ax.plot(range(len(ev[key])), ev[key], style, label=key)
            for t in s.protected_steps:
                ax.axvline(t, color="red", alpha=0.3)
            ax.set(xlabel="denoising step", ylabel="||f_q - f_fp||^2", yscale="log",
                   title=f"{s.stream}: protected {s.protected_steps} ({s.method})")
            ax.legend(fontsize=7)
        save(fig, "schedule_profiles.png")
    benefit = [(f, lp.evidence["allocation"]["benefit"]) for f, lp in plan.layers.items()
               if isinstance(lp.evidence.get("allocation"), dict) and "benefit" in lp.evidence["allocation"]]
    if benefit:
        fig, ax = plt.subplots(figsize=(max(6, len(benefit) * 0.12), 4))
        ax.bar(range(len(benefit)), [b for _, b in benefit],
               color=["tab:red" if plan.layers[f].w_format != "nvfp4" else "tab:blue" for f, _ in benefit])
        ax.set(yscale="log", xlabel="candidate Linear", ylabel="benefit B_L", title="weight-bit allocation (red: W8)")
        save(fig, "allocation.png")
    if not names:
        raise QwcError(f"{art.path}: the plan holds no diagnostics to plot (recipe {plan.recipe})")
    return names


def _depth(fqn: str):
    parts = fqn.split(".")
    return int(parts[parts.index("blocks") + 1]) if "blocks" in parts else None
