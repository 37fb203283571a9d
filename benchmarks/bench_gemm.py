#!/usr/bin/env python
"""GEMM-only sweep at the WAM token counts (issue 24): cuBLAS BF16, torch._scaled_mm FP8 row-wise, qwc's NVFP4 W4A4
GEMM with the current heuristic (kernels.default_config: the portable kernel), and the v5 swap kernel
(GemmConfig.kernel = "swap", gemm_swap.py) over a small candidate list. One GPU, one run, about 150 s on an H100.

Shapes (T x N x K; N = output features, K = input features):
  video_98     Fast-WAM video block at 98 tokens: q/k/v/o 3072 x 3072, ffn.0 14336 x 3072, ffn.2 3072 x 14336
  action_32    Fast-WAM action block at 32 tokens (D 1024, attention 3072, FFN 4096): q/k/v 3072 x 1024,
               o 1024 x 3072, ffn.0 4096 x 1024, ffn.2 1024 x 4096
  lingbot_128  LingBot-VA block at 128 tokens: the video block's shapes
Every quantized weight has 32 BF16 outlier input channels (as bench_blocks.py's w4a4), so K = 3040 + 32 etc.

Timing: --layers copies of each GEMM (each with its own weight and input: not L2-resident across copies) captured in
one CUDA graph; the median over --reps replays divided by the copy count. Floor = max(bytes / measured copy
bandwidth, FLOPs / measured bf16 matmul peak) with bytes = packed weight (codes + e4m3 scales + outlier columns) +
packed NVFP4 activation (codes + scales + per-token scale + outliers) + the bf16 output (the FP8 / BF16 rows use their
own operand bytes; FP8's FLOP rate is the measured FP8 peak). "x bf16" = time / cuBLAS BF16's time at that shape.

Correctness: every qwc config's fp32 output on copy 0 against the emulator's math computed in fp32 on the device
(TF32 off): dequantized activation (fp16 grid x per-token scale, which the tests prove equal to qwc's fake_quant) @
dequantized weight (qwc.formats.nvfp4.dequantize) + BF16 outlier product; the relative Frobenius error is printed and a
config above 1e-5 (the tests' GEMM_RTOL) is marked BAD and never reported as the best.

  python benchmarks/bench_gemm.py --out DIR [--budget-s 150] [--layers 8] [--reps 20] [--shapes video_98,...]
  python benchmarks/bench_gemm.py --smoke --out DIR      # CPU: Triton interpreter, tiny shapes, every code path

Writes DIR/gemm.json (every timing, error and config) and DIR/gemm.md (the table, also printed).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
import zlib

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # graph_timing, beside this script
import graph_timing  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from qwc.backends.triton import kernels as K  # noqa: E402
from qwc.backends.triton.kernels import GemmConfig, QWeight, act_quant, qgemm  # noqa: E402
from qwc.formats import nvfp4  # noqa: E402

SHAPES = {
    "video_98": [("q", 98, 3072, 3072), ("ffn.0", 98, 14336, 3072), ("ffn.2", 98, 3072, 14336)],
    "action_32": [("q", 32, 3072, 1024), ("o", 32, 1024, 3072), ("ffn.0", 32, 4096, 1024),
                  ("ffn.2", 32, 1024, 4096)],
    "lingbot_128": [("q", 128, 3072, 3072), ("ffn.0", 128, 14336, 3072), ("ffn.2", 128, 3072, 14336)],
}
SMOKE_SHAPES = {"smoke": [("q", 5, 64, 96), ("ffn.2", 9, 128, 232)]}   # K 232: main 200 -> 208, a K tail
K_OUT = 32
GEMM_RTOL = 1e-5


def padded(k, b=16):
    return -(-k // b) * b


class Ctx:
    def __init__(self, smoke, dev, deadline):
        self.smoke, self.dev, self.deadline = smoke, dev, deadline

    def left(self):
        return self.deadline - time.time()


# ------------------------------------------------------------------------------------------------ timing

def graph_time(ctx, fns, reps):
    """Median time of one call, over reps replays of ONE CUDA graph holding every fn (each a different copy)."""
    return graph_timing.graph_time(fns, reps, len(fns), cpu=ctx.smoke)[0]


def ceilings(ctx):
    if ctx.smoke:
        return dict(copy_bw=3.0e12, bf16_flops=7.8e14, fp8_flops=1.4e15, measured=False)

    def ev(fn, reps=10):
        for _ in range(3):
            fn()
        ts = []
        for _ in range(reps):
            a, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            e.record()
            e.synchronize()
            ts.append(a.elapsed_time(e) * 1e-3)
        return statistics.median(ts)
    n = 1 << 30
    a = torch.empty(n, dtype=torch.uint8, device=ctx.dev).random_()
    b = torch.empty_like(a)
    bw = 2 * n / ev(lambda: b.copy_(a))
    del a, b
    x = torch.randn(8192, 8192, device=ctx.dev, dtype=torch.bfloat16)
    y = torch.randn(8192, 8192, device=ctx.dev, dtype=torch.bfloat16)
    bf = 2 * 8192 ** 3 / ev(lambda: x @ y)
    x8, y8 = x.to(torch.float8_e4m3fn), y.to(torch.float8_e4m3fn)
    one = torch.ones((), device=ctx.dev)
    f8 = 2 * 8192 ** 3 / ev(lambda: torch._scaled_mm(x8, y8.t(), scale_a=one, scale_b=one, out_dtype=torch.bfloat16))
    del x, y, x8, y8
    torch.cuda.empty_cache()
    return dict(copy_bw=bw, bf16_flops=bf, fp8_flops=f8, measured=True)


def floor(T, N, Kd, byts, rate, c):
    flops = 2.0 * T * N * Kd
    return max(byts / c["copy_bw"], flops / rate)


# ------------------------------------------------------------------------------------------------ operands

def rand_nvfp4_weight(dev, N, Kd, g):
    km = Kd - K_OUT
    kp = padded(km)
    packed = torch.randint(0, 256, (N, kp // 2), dtype=torch.uint8, device=dev, generator=g)
    scales = K.aligned_rows(torch.randint(0x30, 0x48, (N, kp // 16), dtype=torch.uint8, device=dev, generator=g))
    cs = torch.full((N,), 1e-2, device=dev)
    outl = (torch.randn(N, K_OUT, device=dev, generator=g) * 0.02).to(torch.bfloat16)
    return QWeight("nvfp4", N, km, kp, packed, scales, cs, outl, None)


def emulator_ref(q, w: QWeight):
    """The emulator's fp32 forward from the quantized operands: (grid * pts) @ dequant(W).T + x_o @ w_o.T."""
    a = q.grid.float() * q.rowscale[:, None]
    Wd = nvfp4.dequantize(w.data, w.scales.view(torch.float8_e4m3fn), w.colscale[0]).float()
    y = a @ Wd.T
    if w.outlier is not None:
        y = y + q.outliers.float() @ w.outlier.float().T
    return y


# ------------------------------------------------------------------------------------------------ candidates

def swap_candidates(T, N, KQ, sms, smoke):
    """The v5 kernel's configs: weight-tile height BN 64 / 128 / 256 (wider tiles divide the fp16 activation's L2
    re-reads by N / BN), K step 64 / 128, pipeline depth, TMA or cp.async for the activation; split-K fills one wave
    (auto_split) unless it would leave < 2 K steps per split."""
    BT = max(16, triton_next_pow2(T))
    if smoke:
        return [GemmConfig(BN=64, BT=BT, BK=64, split_k=2, num_warps=4, num_stages=1, use_grid=True,
                           kernel="swap", tma=False),
                GemmConfig(BN=64, BT=BT, BK=32, split_k=1, num_warps=4, num_stages=1, use_grid=True,
                           kernel="swap", tma=True),
                GemmConfig(BN=64, BT=BT, BK=128, split_k=1, num_warps=4, num_stages=1, use_grid=True,
                           kernel="swap", tma=True, swz=True)]
    base = [  # (BN, BK, warps, stages, tma, swz): the swizzled weight copy first (16-byte shared loads of the codes)
        (128, 128, 8, 3, True, True), (64, 128, 4, 4, True, True), (64, 256, 4, 3, True, True),
        (256, 128, 8, 2, True, True), (128, 128, 8, 3, True, False), (64, 128, 4, 4, True, False),
        (128, 128, 8, 3, False, True), (256, 64, 8, 3, True, False), (128, 64, 4, 4, True, False),
    ]
    # the accumulator is BN x BT fp32: <= 64 registers per thread (compile-only: 128 spills at BT 128); every
    # thread's block-scale load >= 4 bytes (BN * BK / 16 bytes over the program's threads), the least a cp.async
    # moves (else it is awaited every K step)
    base = [b for b in base if b[0] * BT // (32 * b[2]) <= 64 and b[0] * b[1] // 16 >= 4 * 32 * b[2]]
    out = []
    for BN, BK, warps, stages, tma, swz in base:
        split = K.auto_split(N, T, KQ, BN, BT, BK, sms)
        c = GemmConfig(BN=BN, BT=BT, BK=BK, split_k=split, num_warps=warps, num_stages=stages, use_grid=True,
                       kernel="swap", tma=tma, swz=swz)
        if c.key() not in [o.key() for o in out]:
            out.append(c)
    return out


def triton_next_pow2(n):
    p = 1
    while p < n:
        p *= 2
    return p


# ------------------------------------------------------------------------------------------------ one shape

def run_shape(ctx, name, role, T, N, Kd, args, c, log):
    dev = ctx.dev
    g = torch.Generator(device=dev).manual_seed(zlib.crc32(f"{name}/{role}".encode()))
    L = 1 if ctx.smoke else args.layers
    res = dict(block=name, role=role, T=T, N=N, K=Kd, rows={})
    km = Kd - K_OUT
    kp = padded(km)
    # ---- torch baselines
    xs = [torch.randn(T, Kd, device=dev, generator=g).to(torch.bfloat16) for _ in range(L)]
    if not ctx.smoke:
        Ws = [(torch.randn(N, Kd, device=dev, generator=g) * 0.02).to(torch.bfloat16) for _ in range(L)]
        t = graph_time(ctx, [lambda x=x, W=W: F.linear(x, W) for x, W in zip(xs, Ws)], args.reps)
        res["rows"]["bf16"] = dict(t=t, floor=floor(T, N, Kd, N * Kd * 2 + T * Kd * 2 + T * N * 2, c["bf16_flops"], c))
        del Ws
        w8s = [(torch.randn(N, Kd, device=dev, generator=g) * 16).clamp(-448, 448).to(torch.float8_e4m3fn)
               for _ in range(L)]
        ws = torch.rand(1, N, device=dev, generator=g) * 1e-3 + 1e-3
        sa = torch.rand(T, 1, device=dev, generator=g) + 0.5
        x8s = [x.to(torch.float8_e4m3fn) for x in xs]
        t = graph_time(ctx, [lambda x8=x8, w8=w8: torch._scaled_mm(x8, w8.t(), scale_a=sa, scale_b=ws,
                                                                    out_dtype=torch.bfloat16)
                             for x8, w8 in zip(x8s, w8s)], args.reps)
        res["rows"]["fp8_scaled_mm"] = dict(t=t, floor=floor(T, N, Kd, N * Kd + 4 * N + T * Kd + 4 * T + T * N * 2,
                                                             c["fp8_flops"], c))
        del w8s, x8s
    # ---- qwc NVFP4 W4A4 operands (32 BF16 outlier channels, activations quantized once: the GEMM alone is timed)
    wq = [rand_nvfp4_weight(dev, N, Kd, g) for _ in range(L)]
    qs = [act_quant(x, "nvfp4", km=km, write_packed=True, write_grid=True) for x in xs]
    wbytes = wq[0].nbytes()
    abytes = T * (kp // 2 + kp // 16 + 4) + T * K_OUT * 2
    fl = floor(T, N, Kd, wbytes + abytes + T * N * 2, c["bf16_flops"], c)
    ref = emulator_ref(qs[0], wq[0])
    h = K.default_config(T, N, kp, "nvfp4", "nvfp4", dev)
    cands = [("heuristic", h)] + [(f"swap{i}", cc) for i, cc in
                                  enumerate(swap_candidates(T, N, kp, K.device_sms(dev), ctx.smoke))]
    cands = cands[:args.max_cands + 1]
    for label, cfg in cands:
        sw = cfg.BT < 64 if cfg.swap is None else cfg.swap
        key = (f"{label} {cfg.kernel} BN{cfg.BN} BT{cfg.BT} BK{cfg.BK} s{cfg.split_k} w{cfg.num_warps} "
               f"st{cfg.num_stages}" + (f" tma{int(bool(cfg.tma))} swz{int(cfg.swz)}" if cfg.kernel == "swap" else
                                        f" swap{int(sw)} grid{int(cfg.use_grid)}"))
        if ctx.left() < 0:
            res["rows"][key] = dict(skipped="budget")
            continue
        try:
            t0 = time.time()
            y = qgemm(qs[0], wq[0], out_dtype=torch.float32, config=cfg)
            err = float((y - ref).norm() / ref.norm())
            t = graph_time(ctx, [lambda q=q, w=w: qgemm(q, w, out_dtype=torch.bfloat16, config=cfg)
                                 for q, w in zip(qs, wq)], args.reps)
            res["rows"][key] = dict(t=t, floor=fl, rel_err=err, ok=err <= GEMM_RTOL, config=dataclasses.asdict(cfg),
                                    wall_s=time.time() - t0)
        except Exception as exc:   # a config that fails to compile / launch is recorded, not fatal
            res["rows"][key] = dict(failed=f"{type(exc).__name__}: {str(exc)[:300]}")
            if ctx.smoke:
                raise
    bf = res["rows"].get("bf16", {}).get("t")
    for k, v in res["rows"].items():
        if "t" in v:
            v["x_floor"] = v["t"] / v["floor"]
            v["x_bf16"] = (v["t"] / bf) if bf else None
    good = [(v["t"], k) for k, v in res["rows"].items() if v.get("ok")]
    res["best_qwc"] = min(good)[1] if good else None
    log_shape(res, log)
    del wq, qs, xs
    if not ctx.smoke:
        torch.cuda.empty_cache()
    return res


def fmt_row(k, v):
    if "t" not in v:
        return f"| {k} | {v.get('skipped') or v.get('failed')} | | | | |"
    err = f"{v['rel_err']:.1e}{'' if v.get('ok', True) else ' BAD'}" if "rel_err" in v else "-"
    xb = f"{v['x_bf16']:.2f}" if v.get("x_bf16") else "-"
    return f"| {k} | {v['t'] * 1e6:.2f} | {v['floor'] * 1e6:.2f} | {v['x_floor']:.2f} | {xb} | {err} |"


def log_shape(res, log):
    log(f"\n### {res['block']} {res['role']} (T {res['T']} x N {res['N']} x K {res['K']}); best qwc: {res['best_qwc']}")
    log("| method / config | us | floor us | x floor | x bf16 | rel err vs emulator |")
    log("|---|---|---|---|---|---|")
    for k, v in res["rows"].items():
        log(fmt_row(k, v))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--budget-s", type=float, default=150.0)
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--max-cands", type=int, default=5, help="swap-kernel candidates per shape (after the heuristic)")
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--smoke", action="store_true", help="tiny shapes (CPU interpreter without CUDA)")
    args = ap.parse_args(argv)
    cuda = torch.cuda.is_available() and not K.INTERPRET
    smoke = args.smoke or not cuda
    if not smoke and not cuda:
        raise SystemExit("bench_gemm: no CUDA device (use --smoke for the CPU interpreter run)")
    t_start = time.time()
    ctx = Ctx(smoke, torch.device("cuda" if cuda else "cpu"), t_start + args.budget_s)
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = False
    lines = []

    def log(s):
        print(s, flush=True)
        lines.append(s)
    if smoke:
        shapes = SMOKE_SHAPES
    else:
        bad = [s for s in args.shapes.split(",") if s not in SHAPES]
        if bad:
            raise SystemExit(f"bench_gemm: unknown shape set(s) {bad}; known: {list(SHAPES)}")
        shapes = {s: SHAPES[s] for s in args.shapes.split(",")}
    c = ceilings(ctx)
    dev_name = torch.cuda.get_device_name() if cuda else "cpu (Triton interpreter, timings meaningless)"
    import triton
    log(f"# bench_gemm on {dev_name}; torch {torch.__version__}, Triton {triton.__version__}; copy "
        f"{c['copy_bw'] / 1e12:.2f} TB/s, bf16 {c['bf16_flops'] / 1e12:.0f} TFLOP/s, fp8 {c['fp8_flops'] / 1e12:.0f}"
        f" TFLOP/s ({'measured' if c['measured'] else 'nominal'}); layers {args.layers}, reps {args.reps}")
    results = []
    for name, specs in shapes.items():
        for role, T, N, Kd in specs:
            if ctx.left() < 0:
                log(f"\n### {name} {role}: skipped (budget {args.budget_s:.0f} s spent)")
                results.append(dict(block=name, role=role, T=T, N=N, K=Kd, skipped="budget"))
                continue
            results.append(run_shape(ctx, name, role, T, N, Kd, args, c, log))
    log("\n## Summary (us; x floor / x bf16 of the fastest in-bound swap config)")
    log("| shape | bf16 | fp8 _scaled_mm | heuristic (portable) | best swap | x floor | x bf16 | best swap config |")
    log("|---|---|---|---|---|---|---|---|")
    for r in results:
        rows = r.get("rows", {})

        def us(k):
            v = rows.get(k, {})
            return f"{v['t'] * 1e6:.2f}" if "t" in v else "-"
        heur = next((k for k in rows if k.startswith("heuristic")), None)
        sw = [(v["t"], k) for k, v in rows.items() if k.startswith("swap") and v.get("ok")]
        best = min(sw)[1] if sw else None
        bv = rows.get(best, {})
        cells = [f"{r['block']} {r['role']} ({r['T']}x{r['N']}x{r['K']})", us("bf16"), us("fp8_scaled_mm"),
                 us(heur) if heur else "-", us(best) if best else "-",
                 f"{bv['x_floor']:.2f}" if best else "-",
                 f"{bv['x_bf16']:.2f}" if best and bv.get("x_bf16") else "-",
                 best.split(" ", 1)[1] if best else "-"]
        log("| " + " | ".join(cells) + " |")
    bad = [(r["block"], r["role"], k) for r in results for k, v in r.get("rows", {}).items()
           if "rel_err" in v and not v["ok"]]
    log(f"\ntotal {time.time() - t_start:.1f} s; configs above the {GEMM_RTOL:.0e} error bound: {bad or 'none'}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "gemm.json"), "w") as f:
        json.dump(dict(device=dev_name, ceilings=c, args=vars(args), results=results), f, indent=1)
    with open(os.path.join(args.out, "gemm.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    if bad:
        raise SystemExit(f"bench_gemm: configs beyond the error bound: {bad}")
    return results


if __name__ == "__main__":
    main()
