"""Activation quantizer alone (issue 24): the v4 row kernel vs the v5 split kernel (act_quant.py), per Linear.

At the real shapes (tokens 32 / 98 / 128 / 294 x K 1024 / 3072 / 4096 / 14336), with a random permutation, a
smoothing vector and K_OUT BF16 outlier columns as the w4a4 plans have them, NVFP4 (packed codes + scales, or the
fp16 grid where the GEMM's default config reads it) and FP8 per token. Every variant's bytes are checked against
qwc's emulator quantizer (qwc.formats, the reference of tests/test_triton_kernels.py) BEFORE it is timed; a variant
whose bytes differ is reported as such and not timed. Times: one CUDA graph of L calls (distinct inputs), median over
the replays, per call. Variants:
  row             act_quant(kernel="row"): one program per token row (v4, the current default)
  split           act_quant(kernel="split"): grid (T, NC) column chunks, split_tiles' default chunk
  split2          kernel="split2": the row amax from a first launch (_row_amax_kernel), then the split kernel
                  without its per-program amax pass (two launches)
  split_ch<C>     the split kernel with column chunk C (neighbours of the default)
  split_w<W>      the split kernel's default chunk with W warps
  row_w<W>        the row kernel with W warps (its default: row_warps, ~16 elements per thread)
  row_noperm      diagnostic: the row kernel without the permutation (coalesced reads; its own reference): the
                  difference to "row" is the price of the element-wise gather x[perm[j]]

  python benchmarks/bench_act.py --out OUT_DIR [--budget-s 90] [--reps 50] [--layers 20]
  python benchmarks/bench_act.py --smoke --out DIR      # CPU, TRITON_INTERPRET=1, tiny shapes, bytes only
Writes OUT_DIR/bench_act.json and OUT_DIR/bench_act.md; exit 1 if any checked variant's bytes differ.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # graph_timing, beside this script
import graph_timing  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from qwc.backends.triton import kernels as K  # noqa: E402
from qwc.backends.triton.kernels import act_quant  # noqa: E402
from qwc.backends.triton.kernels.act_quant import (main_source_mask, measured_default, permuted_smooth,  # noqa: E402
                                                   row_warps, split_tiles)
from qwc.formats import activation, e2m1, fp8 as fp8fmt, nvfp4  # noqa: E402
from qwc.lowering import padded  # noqa: E402

SMOKE_SHAPES = [(5, 200, 8), (3, 96, 0), (4, 1024, 16)]
# the order is the order of importance (a tight budget times the first ones): video 98 q/k/v/o/ffn.0, ffn.2, ...
GPU_SHAPES = [(98, 3072), (98, 14336), (32, 1024), (32, 4096), (32, 3072), (128, 3072), (128, 14336), (294, 3072),
              (294, 14336), (98, 1024), (98, 4096), (128, 1024), (128, 4096), (294, 1024), (294, 4096),
              (32, 14336)]
K_OUT = 32
BUDGET_SLACK_S = 10.0      # a shape started before --budget-s may run its variants this much longer, no more


def ref_quant(x, fmt, km, smooth, perm):
    """qwc's emulator: x / smooth -> [:, perm] -> main / outliers -> per-token NVFP4 / FP8 (CPU, fp32)."""
    xt = x.detach().cpu().float()
    if smooth is not None:
        xt = xt / smooth.cpu()
    if perm is not None:
        xt = xt.index_select(-1, perm.cpu().long())
    out = {"outliers": xt[:, km:].to(torch.bfloat16).view(torch.int16) if xt.shape[1] > km else None}
    if fmt == "nvfp4":
        main = F.pad(xt[:, :km], (0, padded(km) - km))
        pts = activation.nvfp4_row_scales(main)
        s8, data = nvfp4._scale_and_data(main, pts)
        codes = e2m1.encode(data.reshape(main.shape))
        T, KP = main.shape
        out.update(data=e2m1.pack(codes), scales=s8.view(torch.uint8), rowscale=pts.reshape(-1),
                   grid=(e2m1.decode(codes).reshape(T, KP // 16, 16) * s8.float().unsqueeze(-1)).reshape(T, KP))
    else:
        r8 = fp8fmt.quantize(xt[:, :km], axis=-1)
        out.update(data=r8.data.view(torch.uint8), rowscale=r8.scale.reshape(-1))
    return out


def check(q, ref):
    """Names of the fields whose bytes differ from the emulator's ([] = identical)."""
    bad = []
    for f in ("data", "scales", "rowscale", "grid", "outliers"):
        a, r = getattr(q, f, None), ref.get(f)
        if a is None or r is None:
            if f == "outliers" and (a is None) != (r is None):
                bad.append(f)
            continue
        a = a.cpu()
        if f == "outliers":
            a = a.view(torch.int16)
        elif f == "grid":
            a = a.float()
        if a.shape != r.shape or not torch.equal(a, r):
            bad.append(f)
    return bad


def graph_time(fns, reps):
    """Median seconds per call of fns (one CUDA graph of all of them, replayed reps times)."""
    return graph_timing.graph_time(fns, reps, len(fns), cpu=not torch.cuda.is_available())[0]


def variants(T, Kd, KP):
    """(name, act_quant kwargs, uses the permutation)."""
    ch, nc, _, _ = split_tiles(T, Kd, KP)
    out = [("default", dict(), True), ("row", dict(kernel="row"), True), ("split", dict(kernel="split"), True)]
    if nc > 1:
        out.append(("split2", dict(kernel="split2"), True))
    for c in (ch // 2, ch * 2):
        if 256 <= c <= triton_next_pow2(max(Kd, KP)) and c != ch:
            out.append((f"split_ch{c}", dict(kernel="split", chunk=c), True))
    _, _, nw_s, _ = split_tiles(T, Kd, KP)
    for w in (nw_s // 2, nw_s * 2):
        if 4 <= w <= 16:
            out.append((f"split_w{w}", dict(kernel="split", num_warps=w), True))
    kb = triton_next_pow2(max(Kd, KP, 16))
    nw = row_warps(kb)
    for w in (nw // 2, nw * 2):
        if 4 <= w <= 16:
            out.append((f"row_w{w}", dict(kernel="row", num_warps=w), True))
    out.append(("row_noperm", dict(kernel="row"), False))
    return out


def triton_next_pow2(n):
    return 1 << (n - 1).bit_length()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="directory for bench_act.json / bench_act.md (created)")
    ap.add_argument("--budget-s", type=float, default=90.0, help="stop starting new shapes after this many seconds")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--layers", type=int, default=20, help="calls per CUDA graph (distinct inputs)")
    ap.add_argument("--smoke", action="store_true", help="CPU interpreter, tiny shapes, bytes only")
    args = ap.parse_args(argv)
    if args.smoke:
        if not K.INTERPRET:
            raise SystemExit("bench_act --smoke needs TRITON_INTERPRET=1 (set automatically when no CUDA device)")
        dev, shapes, layers, reps = torch.device("cpu"), SMOKE_SHAPES, 1, 1
    else:
        if not torch.cuda.is_available() or K.INTERPRET:
            raise SystemExit("bench_act: needs a CUDA GPU with TRITON_INTERPRET unset (or --smoke)")
        dev, layers, reps = torch.device("cuda"), args.layers, args.reps
        shapes = [(T, Kd, K_OUT) for T, Kd in GPU_SHAPES]
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    g = torch.Generator(device=dev).manual_seed(0)
    rows, failures, skipped = [], [], []
    device_name = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu (interpreter)"
    for T, Kd, k in shapes:
        if time.time() - t0 > args.budget_s:
            skipped.append((T, Kd))
            continue
        km = Kd - k
        xs = [(torch.randn(T, Kd, device=dev, generator=g) * torch.exp(torch.randn(Kd, device=dev, generator=g)))
              .to(torch.bfloat16) for _ in range(layers)]
        smooth = torch.rand(Kd, device=dev, generator=g) + 0.5
        perm = torch.randperm(Kd, device=dev, generator=g).to(torch.int32)
        sp, mm = permuted_smooth(smooth, perm), main_source_mask(perm, km)
        for fmt in ("nvfp4", "fp8_e4m3"):
            grid = False
            if fmt == "nvfp4" and dev.type == "cuda":
                grid = bool(K.default_config(T, 3072, padded(km), "nvfp4", "nvfp4", dev).use_grid)
            elif fmt == "nvfp4":
                grid = True
            refs = {True: ref_quant(xs[0], fmt, km, smooth, perm), False: None}
            for name, kw, use_perm in variants(T, Kd, padded(km) if fmt == "nvfp4" else km):
                if time.time() - t0 > args.budget_s + BUDGET_SLACK_S:
                    skipped.append((T, Kd, fmt, name))
                    continue
                p, s_, m_ = (perm, sp, mm) if use_perm else (None, None, None)

                def call(x, kw=kw, p=p, s_=s_, m_=m_):
                    return act_quant(x, fmt, km=km, smooth=smooth, perm=p, write_packed=not grid or dev.type == "cpu",
                                     write_grid=grid, main_mask=m_, smooth_perm=s_, **kw)
                rec = dict(T=T, K=Kd, k_out=k, fmt=fmt, grid=grid, variant=name)
                if name == "default" and dev.type == "cuda":    # what TritonLinear runs: act_quant.measured_default
                    kname, kw_w = measured_default(T, triton_next_pow2(max(Kd, padded(km) if fmt == "nvfp4" else km, 16)))
                    rec["variant"] = f"default ({kname}" + (f", {kw_w} warps)" if kw_w else ")")
                if name.startswith("split"):
                    ch, nc, nw, ab = split_tiles(T, Kd, padded(km) if fmt == "nvfp4" else km, kw.get("chunk"))
                    rec.update(chunk=ch, programs=T * nc, num_warps=kw.get("num_warps") or nw,
                               launches=2 if (name == "split2" and nc > 1) else 1)
                else:
                    rec.update(programs=T, launches=1, num_warps=kw.get("num_warps") or row_warps(
                        triton_next_pow2(max(Kd, padded(km), 16))))
                try:
                    q = call(xs[0])
                    if refs[use_perm] is None:
                        refs[use_perm] = ref_quant(xs[0], fmt, km, smooth, None)
                    bad = check(q, refs[use_perm])
                    rec["bytes_equal"] = not bad
                    if bad:
                        rec["differs"] = bad
                        failures.append(rec)
                    else:
                        rec["us"] = graph_time([lambda x=x: call(x) for x in xs], reps) * 1e6
                except Exception as exc:      # a variant that fails to compile / launch is reported, not fatal
                    rec["error"] = f"{type(exc).__name__}: {str(exc)[:300]}"
                    failures.append(rec)
                rows.append(rec)
                print(json.dumps(rec), flush=True)
    res = dict(device=device_name, torch=torch.__version__, triton=__import__("triton").__version__,
               smoke=args.smoke, layers=layers, reps=reps, k_out=K_OUT if not args.smoke else None,
               elapsed_s=time.time() - t0, skipped_shapes=skipped, rows=rows, failures=len(failures))
    with open(os.path.join(args.out, "bench_act.json"), "w") as f:
        json.dump(res, f, indent=1)
    md = [f"# bench_act on {device_name} (torch {res['torch']}, Triton {res['triton']}); median us per call, "
          f"CUDA graph of {layers} calls" if not args.smoke else "# bench_act --smoke (interpreter: no timings)", "",
          "| T | K | fmt | grid | variant | chunk | programs | warps | launches | bytes = emulator | us |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        us = f"{r['us']:.2f}" if "us" in r and not args.smoke else ("-" if "us" in r else r.get("error", "")[:60])
        md.append(f"| {r['T']} | {r['K']} | {r['fmt']} | {r['grid']} | {r['variant']} | {r.get('chunk', '')} | "
                  f"{r['programs']} | {r.get('num_warps', '')} | {r['launches']} | {r.get('bytes_equal', '')} | {us} |")
    if skipped:
        md.append(f"\nnot run (budget {args.budget_s} s): {skipped}")
    with open(os.path.join(args.out, "bench_act.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    print("\n".join(md))
    if failures:
        print(f"bench_act: {len(failures)} variant(s) failed or differ from the emulator", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
