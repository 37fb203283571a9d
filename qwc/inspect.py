"""Readable summaries: `qwc inspect` (artifacts) and `qwc archs` (architectures)."""
from __future__ import annotations

from torch import nn

from .artifact import Artifact
from .plugins import registry


def inspect_json(art: Artifact) -> dict:
    plan = art.plan
    layers = [{"fqn": lp.fqn, "stream": lp.stream, "in_features": lp.in_features, "out_features": lp.out_features,
               "w_format": lp.w_format, "a_format": lp.a_format, "a_format_protected": lp.a_format_protected,
               "outlier_channels": lp.outlier_channels, "group": lp.group, "rotation": lp.rotation,
               "smoothing": lp.smoothing, "weight_method": lp.weight_method, "modes": lp.modes,
               **({"w_hi_format": lp.w_hi_format, "w_hi_unit": lp.w_hi_unit, "w_hi_count": lp.w_hi_count,
                   "w_hi_share": lp.w_hi_share} if lp.w_hi_format else {}),
               **({"mode_copies": lp.mode_copies} if lp.mode_copies else {})}
              for lp in plan.layers.values()]
    schedules = {s.stream: {"steps": s.steps, "protected_steps": s.protected_steps,
                            "protected_format": s.protected_format, "method": s.method}
                 for s in plan.schedules.values()}
    return {"path": str(art.path), "arch": plan.arch, "config": plan.config, "recipe": plan.recipe,
            "pipeline": plan.pipeline, "backend": art.manifest.get("backend"), "layers": layers,
            "bypass": plan.bypass, "groups": {g.id: {"coupling": g.coupling, "members": len(g.members), "dim": g.dim,
                                                     "pooled": g.pooled} for g in plan.groups.values()},
            "schedules": schedules, "descriptors": plan.descriptors}


def inspect_text(art: Artifact) -> str:
    info = inspect_json(art)
    d = info["descriptors"]
    out = [f"artifact {info['path']}",
           f"  arch {info['arch']} / {info['config']}   recipe {info['recipe']}   backend {info['backend']}",
           f"  pipeline: {' -> '.join(info['pipeline'])}",
           f"  {d['linears']} quantized Linears, {len(info['bypass'])} kept at full precision; "
           f"avg bits W {d['avg_weight_bits_by_count']:.2f} / A {d['avg_activation_bits_by_count']:.2f} (by count)",
           f"  weight memory of the quantized Linears: {d['weight_bytes_quantized'] / 2**20:.3f} MiB "
           f"(BF16: {d['weight_bytes_bf16'] / 2**20:.3f} MiB, "
           f"{100 * d['weight_bytes_quantized'] / max(d['weight_bytes_bf16'], 1):.1f}%)", ""]
    hdr = f"  {'fqn':<44} {'stream':<7} {'in->out':>11} {'W':<9} {'A':<16} {'outl':>4} {'group':<22}"
    mixed = [l for l in info["layers"] if l.get("w_hi_format")]
    out += [hdr, "  " + "-" * (len(hdr) - 2)]
    for l in info["layers"]:
        a = l["a_format"] + (f"|{l['a_format_protected']}" if l["a_format_protected"] else "")
        out.append(f"  {l['fqn'][-44:]:<44} {l['stream']:<7} {str(l['in_features']) + '->' + str(l['out_features']):>11} "
                   f"{l['w_format']:<9} {a:<16} {l['outlier_channels']:>4} {str(l['group'])[-22:]:<22}")
    copied = [l for l in info["layers"] if l.get("mode_copies")]
    if copied:   # per-context outlier masks on shared weights
        out += ["", f"  {len(copied)} Linears hold one weight copy per mode (per-context outlier masks, emulator "
                    f"only): modes {', '.join(copied[0]['mode_copies'])}"
                + ("" if all(l["mode_copies"] == copied[0]["mode_copies"] for l in copied) else " (and others)")]
    if mixed:    # the granularity ablation: part of a Linear's weights at a second format
        out += ["", f"  {len(mixed)} Linears mix weight formats (emulator only):"]
        out += [f"    {l['fqn'][-44:]:<44} {l['w_hi_share']:7.2%} of the weights at {l['w_hi_format']} "
                f"({l['w_hi_unit']}s), the rest {l['w_format']}" for l in mixed]
    out.append("")
    out.append("  schedules:")
    for s, v in info["schedules"].items():
        out.append(f"    {s:<8} {v['steps']:>3} steps, protected {v['protected_steps'] or 'none'}"
                   f"{' at ' + v['protected_format'] if v['protected_format'] else ''} (chosen by: {v['method']})")
    return "\n".join(out)


def arch_summary(name: str, config: str) -> dict:
    arch = registry().arch(name)
    arch.get_config(config)
    model = arch.build(config, device="meta")
    linears = arch.candidate_linears(model)
    groups = arch.groups(model)
    sd = model.state_dict()
    streams = {}
    mode_stream = {m.name: m.stream for m in arch.modes(model)}
    for stream, steps in arch.streams(model).items():
        mine = [l for l in linears if any(mode_stream[m] == stream for m in l.modes)]
        streams[stream] = {"steps": steps, "candidate_linears": len(mine),
                           "candidate_fqns": [l.fqn for l in mine]}
    # parameters per stream: by the owning expert module where the arch names one, else the whole model
    for stream in streams:
        sub = getattr(arch, "stream_module", lambda m, s: None)(model, stream)
        streams[stream]["parameters"] = sum(p.numel() for p in (sub or model).parameters())
    all_linears = [n for n, m in model.named_modules() if isinstance(m, nn.Linear)]
    return {"arch": name, "config": config, "tensors": len(sd), "parameters": sum(p.numel() for p in model.parameters()),
            "linears": len(all_linears), "block_linears": len(linears), "streams": streams,
            "groups": [{"id": g.id, "coupling": g.coupling, "members": [list(m) for m in g.members],
                        "exchangeable_depth": g.exchangeable_depth} for g in groups]}
