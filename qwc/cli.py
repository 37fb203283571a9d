"""The `qwc` command line."""
from __future__ import annotations

import argparse
import json
import sys

from .errors import QwcError


def _cmd_compile(a) -> int:
    from .compiler import compile
    art = compile(arch=a.arch, config=a.config, checkpoint=a.checkpoint, recipe=a.recipe, calib=a.calib,
                  backend=a.backend, out=a.out, seed=a.seed, force=a.force, progress=not a.quiet,
                  calib_size=a.calib_size, pipeline=a.pipeline, device=a.device)
    d = art.plan.descriptors
    print(f"wrote {art.path}: {art.manifest['arch']}/{art.manifest['config']} recipe {art.manifest['recipe']} "
          f"({d['linears']} Linears, {d['avg_weight_bits_by_count']:.2f} avg weight bits, "
          f"{d['avg_activation_bits_by_count']:.2f} avg activation bits)")
    if "onnx" in a.emit:
        from .onnx import export_onnx
        paths = export_onnx(art.path)
        print(f"wrote {len(paths)} ONNX files to {paths[0].parent}")
    return 0


def _cmd_inspect(a) -> int:
    from .artifact import read_artifact
    from .inspect import inspect_json, inspect_text
    art = read_artifact(a.dir)
    if a.json:
        print(json.dumps(inspect_json(art), indent=1, sort_keys=True))
    else:
        print(inspect_text(art))
    return 0


def _cmd_plugins(a) -> int:
    from .plugins import registry
    reg = registry()
    data = reg.as_json()
    if a.json:
        print(json.dumps(data, indent=1, sort_keys=True))
        return 0
    for kind in ("archs", "passs", "backends", "recipes"):
        label = "passes" if kind == "passs" else kind
        print(f"{label}:")
        for e in data[kind]:
            print(f"  {e['name']:<24} {e['package']:<16} {e['module']}")
    if data["failures"]:
        print("failed to load:")
        for f in data["failures"]:
            print(f"  {f['package']} ({f['module']}): {f['error']}")
    return 0


def _cmd_archs(a) -> int:
    from .inspect import arch_summary
    info = arch_summary(a.name, a.config)
    if a.json:
        print(json.dumps(info, indent=1, sort_keys=True))
    else:
        for k in ("arch", "config", "tensors", "parameters", "linears", "block_linears"):
            print(f"{k:>14}: {info[k]}")
        for s, v in info["streams"].items():
            print(f"{'stream ' + s:>14}: {v['parameters']} params, {v['candidate_linears']} candidate Linears, "
                  f"{v['steps']} steps")
        print(f"{'groups':>14}: {len(info['groups'])}")
    return 0


def _cmd_report(a) -> int:
    from .report import report
    for p in report(a.dir, a.out):
        print(p)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qwc", description="Post-training quantization compiler for World Action Models")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compile", help="compile a WAM into an artifact directory")
    c.add_argument("--arch", default="fastwam")
    c.add_argument("--config", default=None)
    c.add_argument("--checkpoint", default=None)
    c.add_argument("--recipe", default=None, help="recipe name (default: the best registered: quantwams, else rtn-w4a4)")
    c.add_argument("--pipeline", default=None, help="explicit pass pipeline, overriding the recipe's")
    c.add_argument("--calib", default=None, help="calibration set (.pt list of trajectories); default: the arch's")
    c.add_argument("--calib-size", type=int, default=32)
    c.add_argument("--backend", default="emulator")
    c.add_argument("--device", default="auto", help="where the compile runs: auto (CUDA when present), cuda[:N], cpu; "
                   "the CPU keeps float64 statistics, a GPU runs bf16 forwards and fp32 statistics")
    c.add_argument("--out", default="qwc-out")
    c.add_argument("--seed", type=int, default=42, help="protocol seed: draws D_cal, seeds random init and bootstraps")
    c.add_argument("--force", action="store_true", help="replace an existing output directory")
    c.add_argument("--quiet", action="store_true", help="no progress bars")
    c.add_argument("--emit", choices=["onnx"], action="append", default=[],
                   help="also export the artifact (onnx: one graph per mode next to DIR, in DIR-onnx)")
    c.set_defaults(fn=_cmd_compile)
    i = sub.add_parser("inspect", help="summarise an artifact")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true")
    i.set_defaults(fn=_cmd_inspect)
    pl = sub.add_parser("plugins", help="list registered archs, passes, backends and recipes")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(fn=_cmd_plugins)
    ar = sub.add_parser("archs", help="describe an architecture config (built on the meta device)")
    ar.add_argument("name")
    ar.add_argument("--config", default="tiny")
    ar.add_argument("--json", action="store_true")
    ar.set_defaults(fn=_cmd_archs)
    rp = sub.add_parser("report", help="plot the plan's evidence (pooling curves, IoU, schedule profiles)")
    rp.add_argument("dir")
    rp.add_argument("--out", default=None, help="output folder (default: DIR-report)")
    rp.set_defaults(fn=_cmd_report)
    from .evaluate import register_cli as register_eval
    from .onnx import register_cli as register_onnx
    register_eval(sub)
    register_onnx(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except QwcError as exc:
        print(f"qwc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qwc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
