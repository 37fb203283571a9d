"""The `qwc` command line."""
from __future__ import annotations

import argparse
import json
import os
import sys
import traceback

from .errors import QwcError


def _cmd_compile(a) -> int:
    from .compiler import compile
    if "onnx" in a.emit:    # the export's folder is checked before the compile's work, not after it
        from pathlib import Path

        from .outdir import ALL_KINDS, ONNX_EXPORT, validate_output
        out = Path(a.out)
        validate_output(out.parent / f"{out.name}-onnx", ONNX_EXPORT, force=False, replace_without_force=True,
                        all_kinds=ALL_KINDS, inputs=[a.checkpoint, a.calib, out])
    art = compile(arch=a.arch, config=a.config, checkpoint=a.checkpoint, recipe=a.recipe, calib=a.calib,
                  backend=a.backend, out=a.out, seed=a.seed, force=a.force, progress=not a.quiet,
                  calib_size=a.calib_size, pipeline=a.pipeline, threads=a.threads, device=a.device, offload=a.offload,
                  block_inputs=a.block_inputs, sequential=not a.whole_model)
    d = art.plan.descriptors
    print(f"wrote {art.path}: {art.manifest['arch']}/{art.manifest['config']} recipe {art.manifest['recipe']} "
          f"({d['linears']} Linears, {d['avg_weight_bits_by_count']:.2f} avg weight bits, "
          f"{d['avg_activation_bits_by_count']:.2f} avg activation bits)")
    if "onnx" in a.emit:
        from .onnx import export_onnx
        paths = export_onnx(art.path)
        print(f"wrote {len(paths)} ONNX files to {paths[0].parent}")
    return 0


def _cmd_calib(a) -> int:
    from . import calib_cli
    if a.calib_cmd == "schema":
        s = calib_cli.schema(a.arch, a.config)
        print(json.dumps(s, indent=1) if a.json else calib_cli.schema_text(s))
    elif a.calib_cmd == "check":
        cs = calib_cli.check(a.path, a.arch, a.config)
        print(f"ok: {cs.folder}: {len(cs)} episodes in {len(cs.header['files'])} files, valid for "
              f"{cs.header['arch']}/{cs.header['config']}")
    else:
        cs = calib_cli.export(a.out, a.arch, a.config, benchmark=a.benchmark, torch_file=a.torch, n=a.n, seed=a.seed,
                              episodes_per_file=a.episodes_per_file)
        print(f"wrote {cs.folder}: {len(cs)} episodes in {len(cs.header['files'])} files "
              f"({cs.header['meta']['source']})")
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
    for kind in ("archs", "passes", "backends", "recipes", "benchmarks"):
        print(f"{kind}:")
        for e in data[kind]:
            print(f"  {e['name']:<24} {e['package']:<16} {e['module']}")
            if e.get("pipeline"):
                print(f"  {'':<24} pipeline: {e['pipeline']}")
            if "supports" in e:
                pairs = "; ".join(f"{a} ({', '.join(c)})" for a, c in e["supports"].items()) or "none"
                print(f"  {'':<24} tasks: {', '.join(e['tasks'])}; supports: {pairs}")
    if data["failures"]:
        print("failed to load:")
        for f in data["failures"]:
            print(f"  {f['package']} ({f['module']}): {f['error']}")
    return 0


def _cmd_archs(a) -> int:
    """Exit 1 where the declarations (candidate Linears, groups, value pathways) violate the plugin contract."""
    from .contract import check_structure
    from .inspect import arch_summary
    from .plugins import registry
    arch = registry().arch(a.name)
    arch.get_config(a.config)
    report = check_structure(arch, arch.build(a.config, device="meta"))
    if not report.ok:
        print(report.text())
        return 1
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


def _cmd_check(a) -> int:
    """Exit 0: the contract holds; 1: violations (each printed with its hook); 2: bad input or a crash of qwc."""
    from .contract import check_contract
    from .plugins import registry
    plugin = registry().arch(a.arch)
    config = a.config or getattr(plugin, "default_config", "tiny")
    plugin.get_config(config)
    try:
        model = plugin.build(config, seed=a.seed)
    except Exception as exc:   # nothing to check without a model: bad input, not a contract verdict
        print(f"qwc: error: arch {a.arch!r} cannot build config {config!r}: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 2
    try:
        report = check_contract(plugin, model)
    except Exception:   # the checker itself failed (hook errors are violations, not crashes)
        traceback.print_exc()
        print("qwc: error: qwc check crashed (a bug in qwc, please report it)", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps({"arch": report.arch, "config": report.config, "ok": report.ok, "checked": report.checked,
                          "not_checked": report.not_checked,
                          "violations": [{"hook": v.hook, "message": v.message} for v in report.violations]},
                         indent=1, sort_keys=True))
    else:
        print(report.text())
    return 0 if report.ok else 1


def _cmd_explain(a) -> int:
    from .explain import explain
    print(explain(a.dir, fqn=a.fqn, group=a.group, step=a.step))
    return 0


def _cmd_report(a) -> int:
    from .report import report
    for p in report(a.dir, a.out):
        print(p)
    return 0


def _cmd_bench(a) -> int:
    from pathlib import Path
    from .stepbench import format_table, run_bench
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    res = run_bench(a.dir, device=a.device, backend=a.backend, warmup=a.warmup, reps=a.reps, dtype=a.dtype,
                    methods=methods, graphs=not a.no_graphs, batch=a.batch)
    print(format_table(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, sort_keys=True))
        print(f"wrote {a.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qwc", description="Post-training quantization compiler for World Action Models")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compile", help="compile a WAM into an artifact directory")
    c.add_argument("--arch", default="fastwam")
    c.add_argument("--config", default=None)
    c.add_argument("--checkpoint", default=None)
    c.add_argument("--recipe", default=None,
                   help="recipe name (default: quantwams for an arch config with a closed-loop benchmark, e.g. "
                        "fastwam tiny; quantwams-synthetic for any other; the manifest records the choice)")
    c.add_argument("--pipeline", default=None, help="explicit pass pipeline, overriding the recipe's")
    c.add_argument("--calib", default=None,
                   help="calibration data: a calibration set folder (docs/calibration.md), a benchmark name (its "
                        "D_cal, --calib-size trajectories), or a .pt list of trajectories; default: the D_cal of the "
                        "benchmark that supports the arch config as its compile default (push2d for fastwam tiny), "
                        "else the arch's own synthetic set")
    c.add_argument("--calib-size", type=int, default=32)
    c.add_argument("--backend", default="emulator")
    c.add_argument("--device", default="auto", help="where the compile runs: auto (CUDA when present), cuda[:N], cpu; "
                   "the CPU keeps float64 statistics, a GPU runs bf16 forwards and fp32 statistics")
    c.add_argument("--offload", choices=["auto", "none", "blocks"], default="auto",
                   help="GPU compiles: 'blocks' keeps the model on the host (pinned) and onloads one block at a time "
                        "(at most 2 resident + 1 prefetched); auto: blocks on CUDA, none on the CPU (qwc/offload.py)")
    c.add_argument("--threads", type=int, default=None,
                   help="torch threads for the compile (default: idle physical cores, 1 to 4; see qwc/threads.py)")
    c.add_argument("--block-inputs", choices=["fp", "quantized"], default="fp",
                   help="block-sequential calibration: each block on the FP model's activations (default) or on "
                        "those of the earlier blocks quantized so far")
    c.add_argument("--whole-model", action="store_true",
                   help="calibrate every Linear at once instead of block by block (every Hessian alive together)")
    c.add_argument("--out", default="qwc-out")
    c.add_argument("--seed", type=int, default=42, help="protocol seed: draws D_cal, seeds random init and bootstraps")
    c.add_argument("--force", action="store_true", help="replace an existing output directory")
    c.add_argument("--quiet", action="store_true", help="no progress bars")
    c.add_argument("--emit", choices=["onnx"], action="append", default=[],
                   help="also export the artifact (onnx: one graph per mode next to DIR, in DIR-onnx)")
    c.set_defaults(fn=_cmd_compile)
    cb = sub.add_parser("calib", help="calibration sets on disk: an arch's schema, check a set, export one",
                        description="Calibration sets in qwc's on-disk format (docs/calibration.md).")
    cbs = cb.add_subparsers(dest="calib_cmd", required=True)
    cs = cbs.add_parser("schema", help="the fields, dtypes and shapes an arch config's calibration episodes hold")
    cs.add_argument("--arch", required=True)
    cs.add_argument("--config", default=None)
    cs.add_argument("--json", action="store_true")
    cc = cbs.add_parser("check", help="validate a calibration set against an arch config (what compile checks)")
    cc.add_argument("path")
    cc.add_argument("--arch", default=None, help="default: the arch its calibration.json names")
    cc.add_argument("--config", default=None, help="default: the config its calibration.json names")
    ce = cbs.add_parser("export", help="write a benchmark's D_cal (or a .pt list of trajectories) as a set")
    ce.add_argument("--benchmark", default=None, help="e.g. push2d: its D_cal from expert demonstrations")
    ce.add_argument("--torch", default=None, help="a .pt list of trajectory dicts (the older --calib format)")
    ce.add_argument("--arch", required=True)
    ce.add_argument("--config", default=None)
    ce.add_argument("--n", type=int, default=32, help="trajectories of the benchmark's D_cal")
    ce.add_argument("--seed", type=int, default=42, help="protocol seed of the D_cal")
    ce.add_argument("--episodes-per-file", type=int, default=1, help="1: a file per episode; more: shards")
    ce.add_argument("--out", required=True)
    cb.set_defaults(fn=_cmd_calib)
    i = sub.add_parser("inspect", help="summarise an artifact")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true")
    i.set_defaults(fn=_cmd_inspect)
    pl = sub.add_parser("plugins", help="list registered archs, passes, backends, recipes and benchmarks")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(fn=_cmd_plugins)
    ar = sub.add_parser("archs", help="describe an architecture config (built on the meta device)")
    ar.add_argument("name")
    ar.add_argument("--config", default="tiny")
    ar.add_argument("--json", action="store_true")
    ar.set_defaults(fn=_cmd_archs)
    ck = sub.add_parser("check", help="run every hook of an arch plugin's contract and report every violation",
                        description="Run every hook of the arch plugin contract on a seeded build of CONFIG and "
                                    "report every violation, each naming its hook. Exit status: 0 the contract "
                                    "holds, 1 violations, 2 bad input (unknown arch or config) or a crash.")
    ck.add_argument("--arch", required=True)
    ck.add_argument("--config", default=None, help="default: the arch's default config")
    ck.add_argument("--seed", type=int, default=0, help="seed of the random build")
    ck.add_argument("--json", action="store_true")
    ck.set_defaults(fn=_cmd_check)
    ex = sub.add_parser("explain", help="the decisions behind a Linear, group or step, with their evidence",
                        description="Explain, from plan.json, why a Linear (or a group, or a denoising step) got its "
                                    "precision: group and admissibility, outlier screen (N* vs N_cal), saliency "
                                    "rank, GPTQ vs RTN error, the step schedule's profile.")
    ex.add_argument("dir")
    ex.add_argument("fqn", nargs="?", default=None, help="a candidate Linear's fully qualified name")
    ex.add_argument("--group", default=None)
    ex.add_argument("--step", type=int, default=None)
    ex.set_defaults(fn=_cmd_explain)
    rp = sub.add_parser("report", help="plot the plan's evidence (pooling curves, IoU, schedule profiles)")
    rp.add_argument("dir")
    rp.add_argument("--out", default=None, help="output folder (default: DIR-report)")
    rp.set_defaults(fn=_cmd_report)
    b = sub.add_parser("bench", help="time one control step of an artifact's policy beside BF16 and FP8 row-wise")
    b.add_argument("dir", help="artifact directory")
    b.add_argument("--device", choices=["cuda", "cpu"], default=None, help="default: cuda when present, else cpu")
    b.add_argument("--backend", default=None, help="backend of the qwc model (default: triton on cuda, emulator "
                                                   "on cpu)")
    b.add_argument("--json", default=None, help="write the full results as JSON here")
    b.add_argument("--warmup", type=int, default=3, help="control steps run before timing (per path)")
    b.add_argument("--reps", type=int, default=20, help="timed control steps (the median is reported)")
    b.add_argument("--dtype", choices=["bf16", "fp32"], default=None,
                   help="the qwc model's non-quantized Linears / Convs (default: bf16 on cuda, fp32 on cpu)")
    b.add_argument("--methods", default="qwc,bf16,fp8_rowwise", help="comma-separated subset of "
                                                                       "qwc,bf16,fp8_rowwise")
    b.add_argument("--batch", type=int, default=1, help="policy batch (LingBot-VA doubles it under CFG)")
    b.add_argument("--no-graphs", action="store_true", help="eager only, no CUDA graphs")
    b.set_defaults(fn=_cmd_bench)
    from .evaluate import register_cli as register_eval
    from .onnx import register_cli as register_onnx
    register_eval(sub)
    register_onnx(sub)
    for name, sp in sub.choices.items():    # the commands that run an artifact with the installed arch code
        if name.startswith("eval") or name == "export-onnx":
            sp.add_argument("--strict", action="store_true",
                            help="refuse an artifact whose arch plugin (package, version or model source) changed "
                                 "since it was compiled (default: a warning naming what changed)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .provenance import strict_loading
    try:
        with strict_loading(getattr(args, "strict", False)):
            rc = args.fn(args)
        sys.stdout.flush()   # inside the try: a reader that closed the pipe (`qwc ... | head`) is handled below
        return rc
    except QwcError as exc:
        print(f"qwc: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader went away: send what is left to /dev/null so the interpreter's final flush does not raise again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141    # 128 + SIGPIPE, what a shell reports for a writer whose pipe closed
    except KeyboardInterrupt:
        print("qwc: interrupted", file=sys.stderr)
        return 130
    except (MemoryError, RuntimeError) as exc:   # torch.OutOfMemoryError is a RuntimeError
        from .memory import allocation_failure_message, is_allocation_failure
        if not is_allocation_failure(exc):
            raise
        print(f"qwc: error: {allocation_failure_message(exc, getattr(args, 'device', None) or 'cpu')}",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
