#!/usr/bin/env python
"""Block-level benchmark of qwc's Triton backend kernels on one GPU: correctness first, then timings, in one run.

Per block, the six Linears of one transformer block (q, k, v, o, ffn.0, ffn.2) with random weights of the real shapes
(no attention, norms or activations between them; every Linear gets its own random bf16 input; no bias):

  fastwam_video_98 / _294   Fast-WAM video block at prefill: D 3072, attention 3072, FFN 14336, 98 (294) tokens
  fastwam_action_32         Fast-WAM action block: D 1024, attention width 3072, FFN 4096, 32 action tokens
  lingbot_va_128            LingBot-VA block: D 3072, attention 3072, FFN 14336, 128 tokens

Methods:
  bf16            F.linear, bf16 weights
  fp8_rowwise     per-token dynamic FP8 quantization in eager torch + torch._scaled_mm row-wise (torchao's float8 path
                  without torch.compile, so its quantization is ~5 small kernels per Linear)
  fp8_mm_only     torch._scaled_mm row-wise on pre-quantized activations (the GEMM alone)
  w4a4            qwc NVFP4 W4A4: fused activation quantizer (smoothing + permutation + 32 BF16 outlier channels) +
                  the portable NVFP4 GEMM with the outlier product in-kernel (what TritonLinear runs)
  w4a4_plain      the same without smoothing / permutation / outliers
  w4a4_rot        w4a4 plus the online Hadamard rotation in the activation kernel
  w8a8            qwc FP8 W8A8 (same transforms and outliers as w4a4)
  *_qkv           variants where q, k, v share ONE quantizer input (one plan group: one activation kernel) and one
                  GEMM over the concatenated weights (bf16_qkv: one F.linear); the Fast-WAM plan does not group q/k/v
                  today, so these are reported separately

Timing: a stack of --layers copies of the block, each with its own weights (not L2-resident), captured in ONE CUDA
graph per method; the median over --reps replays, divided by the layer count = time per block. Per GEMM: the same over
a graph of --layers copies of that GEMM alone, next to its roofline floor max(bytes / measured copy bandwidth,
FLOPs / measured matmul peak). Memory: weights of one block + its inputs + the transient peak of one eager block run
(torch.cuda.max_memory_allocated); qwc's split-K workspace (one per device, sized for this block) in a second table.

Usage:  python benchmarks/bench_blocks.py [--out DIR] [--layers 30] [--reps 30] [--blocks a,b] [--budget-s 420]
Writes DIR/bench.json and DIR/bench.md (and prints the markdown last).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
import traceback

import torch
import torch.nn.functional as F

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)   # a checkout runs as is (qwc/__init__.py finds qwc.backends at the repository root)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # graph_timing, beside this script
import graph_timing  # noqa: E402

from qwc.backends.triton import kernels as K  # noqa: E402
from qwc.backends.triton.kernels import GemmConfig, QWeight, Rotation, act_quant, qgemm  # noqa: E402
from qwc.backends.triton.kernels.act_quant import main_source_mask, permuted_smooth  # noqa: E402
from qwc.formats import activation, bf16 as bf16fmt, e2m1, fp8 as fp8fmt, nvfp4  # noqa: E402
from qwc import hadamard  # noqa: E402

BLOCKS = {
    "fastwam_video_98": dict(T=98, D=3072, A=3072, F=14336),
    "fastwam_video_294": dict(T=294, D=3072, A=3072, F=14336),
    "fastwam_action_32": dict(T=32, D=1024, A=3072, F=4096),
    "lingbot_va_128": dict(T=128, D=3072, A=3072, F=14336),
}
K_OUT = 32
MAX_CANDS = 8
SMOKE = not torch.cuda.is_available()     # CPU: a tiny interpreter run of every code path (no timings worth reading)
DEV = torch.device("cpu" if SMOKE else "cuda")
if SMOKE:
    BLOCKS = {"smoke_video": dict(T=5, D=64, A=64, F=128), "smoke_action": dict(T=3, D=64, A=128, F=64)}
    K_OUT = 16
T0 = time.time()
LOG = []


def log(*a):
    s = " ".join(str(x) for x in a)
    print(s, flush=True)
    LOG.append(s)


def roles(b):
    D, A, Fd = b["D"], b["A"], b["F"]
    return [("q", A, D), ("k", A, D), ("v", A, D), ("o", D, A), ("ffn.0", Fd, D), ("ffn.2", D, Fd)]


def padded(k, b=16):
    return -(-k // b) * b


# ------------------------------------------------------------------------------------------------ ceilings

def ev_time(fn, reps=10, warm=3):
    if SMOKE:
        t = time.perf_counter(); fn(); return time.perf_counter() - t
    for _ in range(warm):
        fn()
    ts = []
    for _ in range(reps):
        s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        s.record()
        fn()
        e.record()
        e.synchronize()
        ts.append(s.elapsed_time(e) * 1e-3)
    return statistics.median(ts)


def ceilings():
    if SMOKE:
        return dict(copy_bw=3e12, bf16_flops=7e14, fp8_flops=1.3e15)
    n = 1 << 30
    a = torch.empty(n, dtype=torch.uint8, device=DEV).random_()
    b = torch.empty_like(a)
    t = ev_time(lambda: b.copy_(a))
    bw = 2 * n / t
    del a, b
    x = torch.randn(8192, 8192, device=DEV, dtype=torch.bfloat16)
    y = torch.randn(8192, 8192, device=DEV, dtype=torch.bfloat16)
    t = ev_time(lambda: x @ y)
    bf = 2 * 8192 ** 3 / t
    try:
        x8 = x.to(torch.float8_e4m3fn)
        y8 = y.to(torch.float8_e4m3fn)
        one = torch.ones((), device=DEV)
        t = ev_time(lambda: torch._scaled_mm(x8, y8.t(), scale_a=one, scale_b=one, out_dtype=torch.bfloat16))
        f8 = 2 * 8192 ** 3 / t
        del x8, y8
    except Exception as exc:  # keep going: the fp8 floors then use 2x the bf16 rate
        log(f"fp8 peak measurement failed ({type(exc).__name__}: {exc}); using 2 x bf16")
        f8 = 2 * bf
    del x, y
    torch.cuda.empty_cache()
    return dict(copy_bw=bw, bf16_flops=bf, fp8_flops=f8)


# ------------------------------------------------------------------------------------------------ layer state

def rand_nvfp4_weight(N, Kd, k_out, g):
    km = Kd - k_out
    kp = padded(km)
    packed = torch.randint(0, 256, (N, kp // 2), dtype=torch.uint8, device=DEV, generator=g)
    scales = K.aligned_rows(torch.randint(0x30, 0x48, (N, kp // 16), dtype=torch.uint8, device=DEV, generator=g))
    cs = torch.full((N,), 1e-2, device=DEV)
    outl = (torch.randn(N, k_out, device=DEV, generator=g) * 0.02).to(torch.bfloat16) if k_out else None
    return QWeight("nvfp4", N, km, kp, packed, scales, cs, outl, None)


def rand_fp8_weight(N, Kd, k_out, g):
    km = Kd - k_out
    w8 = (torch.randn(N, km, device=DEV, generator=g) * 16).clamp(-448, 448).to(torch.float8_e4m3fn)
    cs = torch.rand(N, device=DEV, generator=g) * 1e-3 + 1e-3
    outl = (torch.randn(N, k_out, device=DEV, generator=g) * 0.02).to(torch.bfloat16) if k_out else None
    return QWeight("fp8_e4m3", N, km, km, w8.view(torch.uint8), None, cs, outl, None)


class QLayer:
    """One quantized Linear: weight + transforms + its (static) input; call() runs activation kernel + GEMM."""

    def __init__(self, w: QWeight, Kd, fmt, x, smooth=None, perm=None, rot=None):
        self.w, self.Kd, self.fmt, self.x = w, Kd, fmt, x
        self.smooth, self.perm, self.rot = smooth, perm, rot
        self.cfg = None
        self.q = None
        self.mm = None if perm is None else main_source_mask(perm, w.KM)   # made once, as TritonLinear does
        self.sp = None if perm is None or smooth is None else permuted_smooth(smooth, perm)

    def quant(self):
        grid = self.fmt == "nvfp4" and self.cfg.use_grid
        self.q = act_quant(self.x, self.fmt, km=self.w.KM, smooth=self.smooth, perm=self.perm, rotation=self.rot,
                           write_packed=not grid, write_grid=grid, main_mask=self.mm, smooth_perm=self.sp)
        return self.q

    def gemm(self, q=None):
        return qgemm(q or self.q, self.w, out_dtype=torch.bfloat16, config=self.cfg)

    def __call__(self):
        return self.gemm(self.quant())


def kq(w: QWeight, fmt):
    return w.KP if (w.fmt == "nvfp4" or fmt == "nvfp4") else w.KM


def build_q_layers(b, L, method, g):
    """[[callable per linear] per layer], plus a list of QLayers per role (for tuning)."""
    T = b["T"]
    rs = roles(b)
    fmt = "fp8_e4m3" if method.startswith("w8a8") else "nvfp4"
    plain = method.startswith("w4a4_plain")
    rot = method.startswith("w4a4_rot")
    qkv = method.endswith("_qkv")
    k_out = 0 if plain else K_OUT
    layers = []
    by_role = {}
    for _ in range(L):
        calls = []
        specs = rs
        if qkv:
            specs = [("qkv", rs[0][1] * 3, rs[0][2])] + rs[3:]
        for role, N, Kd in specs:
            w = (rand_nvfp4_weight if fmt == "nvfp4" else rand_fp8_weight)(N, Kd, k_out, g)
            x = torch.randn(T, Kd, device=DEV, generator=g).to(torch.bfloat16)
            sm = None if plain else torch.rand(Kd, device=DEV, generator=g) + 0.5
            pm = None if plain else torch.randperm(Kd, device=DEV, generator=g).to(torch.int32)
            R = Rotation.build(Kd, DEV) if rot else None
            ql = QLayer(w, Kd, fmt, x, sm, pm, R)
            ql.cfg = K.default_config(T, N, kq(w, fmt), w.fmt, fmt, DEV)
            calls.append(ql)
            by_role.setdefault(role, []).append(ql)
        layers.append(calls)
    return layers, by_role


def build_torch_layers(b, L, method, g):
    T = b["T"]
    rs = roles(b)
    if method == "bf16_qkv":
        rs = [("qkv", rs[0][1] * 3, rs[0][2])] + rs[3:]
    layers, by_role = [], {}
    for _ in range(L):
        calls = []
        for role, N, Kd in rs:
            x = torch.randn(T, Kd, device=DEV, generator=g).to(torch.bfloat16)
            if method.startswith("bf16"):
                W = (torch.randn(N, Kd, device=DEV, generator=g) * 0.02).to(torch.bfloat16)
                f = (lambda x=x, W=W: F.linear(x, W))
                f.nbytes = W.numel() * 2
            else:
                w8 = (torch.randn(N, Kd, device=DEV, generator=g) * 16).clamp(-448, 448).to(torch.float8_e4m3fn)
                ws = (torch.rand(1, N, device=DEV, generator=g) * 1e-3 + 1e-3)
                if method == "fp8_rowwise":
                    def f(x=x, w8=w8, ws=ws):
                        amax = x.abs().amax(dim=-1, keepdim=True).float()
                        s = (amax / 448.0).clamp(min=1e-12)
                        xq = (x.float() / s).clamp(-448, 448).to(torch.float8_e4m3fn)
                        return torch._scaled_mm(xq, w8.t(), scale_a=s, scale_b=ws, out_dtype=torch.bfloat16)
                else:
                    xq = x.to(torch.float8_e4m3fn)
                    sa = torch.rand(T, 1, device=DEV, generator=g) + 0.5

                    def f(xq=xq, w8=w8, ws=ws, sa=sa):
                        return torch._scaled_mm(xq, w8.t(), scale_a=sa, scale_b=ws, out_dtype=torch.bfloat16)
                f.nbytes = w8.numel() + ws.numel() * 4
            f.shape = (T, N, Kd)
            calls.append(f)
            by_role.setdefault(role, []).append(f)
        layers.append(calls)
    return layers, by_role


# ------------------------------------------------------------------------------------------------ timing

def graph_time(fns, reps, per=1):
    """Capture fns (zero-arg callables) in one CUDA graph; (median, sd) of the replay time / per."""
    return graph_timing.graph_time(fns, reps, per, cpu=SMOKE)


def candidates(T, N, KQ, w_fmt, a_fmt):
    """The heuristic's config first, then neighbours: weight-tile height (BN 64 / 128 / 256), K step, pipeline depth,
    split-K (re-fitted to one wave for each tile shape, and half of it), activation operand as packed codes or fp16
    grid values, MMA orientation."""
    h = K.default_config(T, N, KQ, w_fmt, a_fmt, DEV)
    out = [h]
    fp8n = w_fmt == a_fmt == "fp8_e4m3"
    sms = K.device_sms(DEV)

    def add(**kw):
        d = dict(BN=h.BN, BT=h.BT, BK=h.BK, split_k=h.split_k, num_warps=h.num_warps, num_stages=h.num_stages,
                 use_grid=h.use_grid, swap=h.swap, fast=h.fast)
        d.update(kw)
        if "split_k" not in kw:
            d["split_k"] = K.auto_split(N, T, KQ, d["BN"], d["BT"], d["BK"], sms)
        c = GemmConfig(**d)
        if c.key() not in [o.key() for o in out]:
            out.append(c)
    if not fp8n and T <= 128 and a_fmt == "nvfp4" and w_fmt == "nvfp4":
        # the v5 swap kernel (gemm_swap.py; benchmarks/bench_gemm.py sweeps more of it): TMA activation tile, weight
        # rows = MMA M, 128-row tiles at 8 warps and 64-row tiles at 4
        BTs = max(16, 1 << (T - 1).bit_length())
        # with the swizzled codes (what a CUDA TritonLinear keeps; default_config's choice on a GPU)
        add(kernel="swap", tma=None, swap=True, use_grid=True, BT=BTs, BN=64, BK=128, num_warps=4, num_stages=4,
            swz=True)
        add(kernel="swap", tma=True, swap=True, use_grid=True, BT=BTs, BN=128, BK=128, num_warps=8, num_stages=3)
        add(kernel="swap", tma=True, swap=True, use_grid=True, BT=BTs, BN=64, BK=128, num_warps=4, num_stages=4)
    if not fp8n:
        # packed NVFP4 activations (0.5625 bytes / element) instead of the fp16 grid (2): the grid is 4x the weight
        # tile's bytes per K step of a 128-row tile (run r2: no candidate list reached this variant)
        add(use_grid=not h.use_grid)
    if T <= 128:
        add(swap=True, BN=64, BK=128, num_warps=8, num_stages=4)
        add(swap=True, BN=64, BK=256, num_warps=4, num_stages=3)
        add(swap=False, BT=min(128, max(64, h.BT)), BN=128, BK=128, num_warps=8, num_stages=3)
        add(BT=min(64, h.BT), swap=True, BN=128, BK=128, num_warps=4, num_stages=4)
        add(BT=min(64, h.BT), swap=True, BN=64, BK=128, num_warps=4, num_stages=4)
        if not fp8n:
            add(use_grid=not h.use_grid)
        add(split_k=max(1, h.split_k // 2))
        add(swap=True, BN=128, BK=128, num_warps=8, num_stages=3)
        add(swap=False, BT=min(128, max(64, h.BT)), BN=128, BK=64, num_warps=8, num_stages=3)
        add(num_stages=max(2, h.num_stages - 1))
    else:
        add(BT=128, swap=True, BN=64, BK=128, num_warps=8, num_stages=4)
        add(BT=64, swap=True, BN=64, BK=128, num_warps=4, num_stages=4)
        add(swap=False, BT=128, BN=128, BK=128, num_warps=8, num_stages=3)
        add(num_stages=3)
        if not fp8n:
            add(use_grid=not h.use_grid)
        add(split_k=max(1, h.split_k * 2))
        add(BT=32, swap=True, BN=128, BK=128, num_warps=4, num_stages=4)
    return out[:MAX_CANDS]


def tune_role(qls, reps, deadline):
    """Pick the fastest config for one GEMM shape (over the L copies); returns (best cfg, best time, table).
    Every candidate's fp32 output on layer 0 must match the portable-decoder heuristic config (rel. err <= twice the
    bound vs the emulator), otherwise it is rejected, so a broken variant can never be the one that is timed."""
    import dataclasses
    q0 = qls[0]
    T, N = q0.x.shape[0], q0.w.N
    cands = candidates(T, N, kq(q0.w, q0.fmt), q0.w.fmt, q0.fmt)
    safe = dataclasses.replace(cands[0], fast=False)
    qs = act_quant(q0.x, q0.fmt, km=q0.w.KM, smooth=q0.smooth, perm=q0.perm, rotation=q0.rot, write_packed=True,
                   write_grid=q0.fmt == "nvfp4")
    y_ref = qgemm(qs, q0.w, out_dtype=torch.float32, config=safe)
    table = []
    best = None
    for c in cands:
        if time.time() > deadline and best is not None:
            break
        try:
            y = qgemm(qs, q0.w, out_dtype=torch.float32, config=c)
            err = float((y - y_ref).norm() / y_ref.norm())
            if not (err <= 2 * gemm_rtol(q0.fmt)):
                table.append((c.key(), f"REJECTED: rel err {err:.2e} vs the portable decoder"))
                continue
            for ql in qls:
                ql.cfg = c
                ql.quant()
            t, sd = graph_time([ql.gemm for ql in qls], reps, per=len(qls))
            table.append((c.key(), t))
            if best is None or t < best[1]:
                best = (c, t)
        except Exception as exc:  # a config that fails to compile / launch is skipped, not fatal
            table.append((c.key(), f"failed: {type(exc).__name__}: {str(exc)[:160]}"))
    if best is None:
        best = (safe, float("nan"))
    for ql in qls:
        ql.cfg = best[0]
        if best[0].swz and ql.w.swz is not None and not ql.w.swizzled:
            # what a CUDA TritonLinear keeps: the swizzled codes INSTEAD of the stored ones (one copy, measured so)
            ql.w.data, ql.w.swizzled = ql.w.swz, True
        ql.quant()
    return best[0], best[1], table


# ------------------------------------------------------------------------------------------------ correctness

def ref_act(x, smooth, perm, rot):
    x2 = x.detach().cpu().float()
    if rot is not None:
        x2 = hadamard.apply_hadamard(x2, x2.shape[1])
    if smooth is not None:
        x2 = x2 / smooth.cpu()
    if perm is not None:
        x2 = x2.index_select(-1, perm.cpu().long())
    return x2


def gemm_rtol(fmt):
    """fp32 relative error bound vs the emulator (tests/test_triton_kernels.py derives both): exact products, so only
    the fp32 accumulation order differs (1e-5), except W8A8 on the FP8 tensor cores, whose 32-deep k-steps accumulate
    with ~13-14 significant bits before the fp32 promotion (2**-12)."""
    return 2.0 ** -12 if (fmt == "fp8_e4m3" and not SMOKE and torch.cuda.get_device_capability() >= (8, 9)) else 1e-5


def check_layer(ql: QLayer):
    """Bit-identity of the quantizer (bytes) and the GEMM's relative error vs the emulator's fp32 math."""
    xt = ref_act(ql.x, ql.smooth, ql.perm, ql.rot)
    km = ql.w.KM
    q = act_quant(ql.x, ql.fmt, km=km, smooth=ql.smooth, perm=ql.perm, rotation=ql.rot, write_packed=True,
                  write_grid=ql.fmt == "nvfp4", debug=True)
    # n = 2**k Hadamard (and no rotation): the transformed input is bitwise the emulator's. With a base factor m > 1
    # it agrees to ~1 ulp, and the quantizer is checked on the kernel's own transformed input.
    exact_in = ql.rot is None or (ql.Kd & (ql.Kd - 1)) == 0
    main_src = xt[:, :km] if exact_in else q.debug.cpu()[:, :km]
    res = {"input_bitwise": bool(torch.equal(q.debug.cpu()[:, :km], xt[:, :km])),
           "input_maxrel": float(((q.debug.cpu()[:, :km] - xt[:, :km]).abs().max() / xt[:, :km].abs().max()))}
    if ql.fmt == "nvfp4":
        main = F.pad(main_src, (0, padded(km) - km))
        pts = activation.nvfp4_row_scales(main)
        s8, data = nvfp4._scale_and_data(main, pts)
        codes = e2m1.encode(data.reshape(main.shape))
        res["codes_bitwise"] = bool(torch.equal(q.data.cpu(), e2m1.pack(codes)))
        res["scales_bitwise"] = bool(torch.equal(q.scales.cpu(), s8.view(torch.uint8)))
        res["pts_bitwise"] = bool(torch.equal(q.rowscale.cpu(), pts.reshape(-1)))
        a_deq = activation.fake_quant(main, "nvfp4")
        from qwc.backends.triton.kernels import unswizzle_packed
        packed = unswizzle_packed(ql.w.data, ql.w.KP // 2) if ql.w.swizzled else ql.w.data   # the stored layout
        W = nvfp4.dequantize(packed, ql.w.scales.view(torch.float8_e4m3fn), ql.w.colscale[0]).float()
    else:
        r8 = fp8fmt.quantize(main_src, axis=-1)
        res["codes_bitwise"] = bool(torch.equal(q.data.cpu(), r8.data.view(torch.uint8)))
        res["pts_bitwise"] = bool(torch.equal(q.rowscale.cpu(), r8.scale.reshape(-1)))
        a_deq = r8.dequantize()
        W = ql.w.data.view(torch.float8_e4m3fn).float() * ql.w.colscale[:, None]
    src = xt
    ref = a_deq.to(DEV) @ W.T
    if ql.w.outlier is not None:
        ref = ref + bf16fmt.quantize_dequantize(src[:, km:]).to(DEV) @ ql.w.outlier.float().T
    for dt in (torch.float32, torch.bfloat16):
        y = torch.full((q.T, ql.w.N), float("nan"), dtype=dt, device=DEV)
        qgemm(q, ql.w, out_dtype=dt, config=ql.cfg, out=y)
        res[f"finite_{str(dt)[6:]}"] = bool(torch.isfinite(y).all())
        res[f"relerr_{str(dt)[6:]}"] = float((y.float() - ref).norm() / ref.norm())
    res["ok"] = (res["codes_bitwise"] and res["pts_bitwise"] and res.get("scales_bitwise", True)
                 and (res["input_bitwise"] or not exact_in) and res["finite_float32"] and res["finite_bfloat16"]
                 and res["relerr_float32"] < gemm_rtol(ql.fmt) and res["relerr_bfloat16"] < 4e-3)
    return res


# ------------------------------------------------------------------------------------------------ memory

def block_memory(calls, weight_bytes):
    if SMOKE:
        return weight_bytes
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    m0 = torch.cuda.memory_allocated()
    outs = [c() for c in calls]
    torch.cuda.synchronize()
    transient = torch.cuda.max_memory_allocated() - m0
    del outs
    return weight_bytes + transient


def q_bytes(ql: QLayer):
    w = ql.w
    b = w.nbytes() + ql.x.numel() * ql.x.element_size()
    for t in (ql.smooth, ql.perm):
        if t is not None:
            b += t.numel() * t.element_size()
    if ql.rot is not None:
        b += ql.rot.hbt.numel() * 4
    return b


# ------------------------------------------------------------------------------------------------ main

def gemm_floor(T, N, Kd, wbytes, abytes, obytes, flops_rate, bw):
    flops = 2.0 * T * N * Kd
    byts = wbytes + abytes + obytes
    return max(byts / bw, flops / flops_rate), byts / bw, flops / flops_rate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "bench-out"))
    ap.add_argument("--layers", type=int, default=30)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--blocks", default=",".join(BLOCKS))
    ap.add_argument("--methods", default="bf16,bf16_qkv,fp8_rowwise,fp8_mm_only,w4a4,w4a4_qkv,w4a4_plain,w8a8,w4a4_rot")
    ap.add_argument("--budget-s", type=float, default=420.0)
    ap.add_argument("--tune", type=int, default=1)
    ap.add_argument("--max-cands", type=int, default=8, help="tile configs tried per GEMM shape")
    args = ap.parse_args()
    global MAX_CANDS
    MAX_CANDS = args.max_cands
    os.makedirs(args.out, exist_ok=True)
    deadline = T0 + args.budget_s
    import triton
    if SMOKE:
        env = dict(device="cpu (Triton interpreter smoke run)", sm="0.0", sms=0)
    else:
        props = torch.cuda.get_device_properties(DEV)
        env = dict(device=props.name, sm=f"{props.major}.{props.minor}", sms=props.multi_processor_count)
    env.update(torch=torch.__version__, triton=triton.__version__, layers=args.layers, reps=args.reps)
    log("env", json.dumps(env))
    res = dict(env=env, ceilings=ceilings(), blocks={})
    c = res["ceilings"]
    log("ceilings: copy %.2f TB/s, bf16 %.0f TFLOP/s, fp8 %.0f TFLOP/s" % (c["copy_bw"] / 1e12, c["bf16_flops"] / 1e12,
                                                                          c["fp8_flops"] / 1e12))
    g = torch.Generator(device=DEV).manual_seed(0)
    methods = args.methods.split(",")

    def save():
        with open(os.path.join(args.out, "bench.json"), "w") as f:
            json.dump(res, f, indent=1, default=str)
        with open(os.path.join(args.out, "bench.md"), "w") as f:
            f.write(markdown(res))
        with open(os.path.join(args.out, "bench.log"), "w") as f:
            f.write("\n".join(LOG) + "\n")

    first = [m for m in methods if m in ("bf16", "fp8_rowwise", "w4a4", "w8a8", "fp8_mm_only")]
    jobs = [(bn, m) for m in first for bn in args.blocks.split(",")]       # the headline numbers first
    jobs += [(bn, m) for bn in args.blocks.split(",") for m in methods if m not in first]
    for bname, m in jobs:
        b = BLOCKS[bname]
        br = res["blocks"].setdefault(bname, dict(shape=b, methods={}, gemms={}, checks={}, tuning={}))
        if True:
            if time.time() > deadline:
                log(f"[{bname}] {m}: skipped (time budget)")
                br["methods"][m] = "skipped (time budget)"
                continue
            try:
                t_start = time.time()
                if m.startswith(("bf16", "fp8_")):
                    layers, by_role = build_torch_layers(b, args.layers, m, g)
                    wbytes = sum(f.nbytes for f in layers[0])
                    if m in ("bf16", "fp8_mm_only"):
                        for role, fs in by_role.items():
                            T, N, Kd = fs[0].shape
                            t, _ = graph_time(fs, args.reps, per=len(fs))
                            if m == "bf16":
                                fl = gemm_floor(T, N, Kd, N * Kd * 2, T * Kd * 2, T * N * 2, c["bf16_flops"], c["copy_bw"])
                            else:
                                fl = gemm_floor(T, N, Kd, N * Kd + 4 * N, T * Kd + 4 * T, T * N * 2, c["fp8_flops"],
                                                c["copy_bw"])
                            br["gemms"].setdefault(m, {})[role] = dict(t=t, floor=fl[0], mem_floor=fl[1],
                                                                       flop_floor=fl[2], shape=(T, N, Kd))
                else:
                    layers, by_role = build_q_layers(b, args.layers, m, g)
                    wbytes = sum(q_bytes(ql) for ql in layers[0])
                    if args.tune and m in ("w4a4", "w8a8", "w4a4_qkv"):
                        for role, qls in by_role.items():
                            best, t, table = tune_role(qls, max(10, args.reps // 2), deadline)
                            br["tuning"].setdefault(m, {})[role] = table
                            log(f"[{bname}] {m} {role}: best {best.key()} {t * 1e6:.1f} us; tried "
                                + "; ".join(f"{k}:{v * 1e6:.1f}" if isinstance(v, float) else f"{k}:{v}"
                                            for k, v in table))
                    # correctness of exactly the configs being timed (layer 0)
                    chk = {role: check_layer(qls[0]) for role, qls in by_role.items()}
                    br["checks"][m] = chk
                    bad = {r: v for r, v in chk.items() if not v["ok"]}
                    log(f"[{bname}] {m} checks: " + ("all ok" if not bad else f"FAILED {bad}") + "; relerr fp32 max "
                        + "%.1e" % max(v["relerr_float32"] for v in chk.values()))
                    for role, qls in by_role.items():
                        q0 = qls[0]
                        T, N, Kd = q0.x.shape[0], q0.w.N, q0.Kd
                        ta, _ = graph_time([ql.quant for ql in qls], args.reps, per=len(qls))
                        tg, _ = graph_time([ql.gemm for ql in qls], args.reps, per=len(qls))
                        km, kp = q0.w.KM, q0.w.KP
                        if q0.fmt == "nvfp4":
                            ab = T * kp * 2 if q0.cfg.use_grid else T * (kp // 2 + kp // 16 + 4)
                            rate = c["bf16_flops"]
                        else:
                            ab = T * km + 4 * T
                            rate = c["fp8_flops"]
                        ab += T * (Kd - km) * 2
                        fl = gemm_floor(T, N, Kd, q0.w.nbytes(), ab, T * N * 2, rate, c["copy_bw"])
                        br["gemms"].setdefault(m, {})[role] = dict(t=tg, t_act=ta, floor=fl[0], mem_floor=fl[1],
                                                                   flop_floor=fl[2], shape=(T, N, Kd),
                                                                   cfg=q0.cfg.key())
                fns = [f for calls in layers for f in calls]
                # the split-K workspace is one buffer per device, grown to the largest GEMM run so far in this
                # process (earlier blocks, tuning candidates): start it afresh so that it holds what THIS block's
                # timed configs need (it was counted at an earlier, larger block's size before: the action block's
                # w4a4 memory read 112% of BF16)
                K._SCRATCH.clear()
                torch.cuda.empty_cache() if not SMOKE else None
                t, sd = graph_time(fns, args.reps, per=len(layers))
                mem = block_memory(layers[0], wbytes)
                ws_bytes = 0
                if not m.startswith(("bf16", "fp8_")):
                    for ws in K._SCRATCH.values():      # split-K workspace + tile counters (one per device)
                        ws_bytes += ws.ws.numel() * 4 + ws.cnt.numel() * 4
                br["methods"][m] = dict(t_block=t, sd=sd, mem=mem + ws_bytes, mem_block=mem, ws_bytes=ws_bytes,
                                        weight_bytes=wbytes, build_and_tune_s=time.time() - t_start)
                log(f"[{bname}] {m}: {t * 1e6:.1f} us/block (sd {sd * 1e6:.1f}), peak w+a memory "
                    f"{mem / 2**20:.1f} MiB + split-K workspace {ws_bytes / 2**20:.1f} MiB "
                    f"({time.time() - t_start:.0f} s)")
                del layers, by_role, fns
                torch.cuda.empty_cache()
            except Exception as exc:
                br["methods"][m] = f"failed: {type(exc).__name__}: {exc}"
                log(f"[{bname}] {m} FAILED: {type(exc).__name__}: {exc}")
                log(traceback.format_exc()[-2000:])
                torch.cuda.empty_cache()
            save()
    save()
    print(markdown(res))


def markdown(res):
    e, c = res["env"], res["ceilings"]
    out = [f"Device: {e['device']} (sm_{e['sm'].replace('.', '')}, {e['sms']} SMs), torch {e['torch']}, "
           f"Triton {e['triton']}; {e['layers']}-layer stacks in one CUDA graph, median of {e['reps']} replays.",
           f"Measured ceilings: copy {c['copy_bw'] / 1e12:.2f} TB/s (read + write), bf16 matmul "
           f"{c['bf16_flops'] / 1e12:.0f} TFLOP/s, fp8 matmul {c['fp8_flops'] / 1e12:.0f} TFLOP/s (8192^3).", ""]
    names = ["bf16", "bf16_qkv", "fp8_rowwise", "fp8_mm_only", "w4a4", "w4a4_qkv", "w4a4_plain", "w8a8", "w4a4_rot"]

    def table(cell, missing):
        """The block x method table: cell(result, bf16's result or None) where a method ran, missing(value) else."""
        rows = ["| block | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
        for bn, br in res["blocks"].items():
            base = br["methods"].get("bf16")
            base = base if isinstance(base, dict) else None
            vals = [br["methods"].get(n) for n in names]
            rows.append("| " + " | ".join([bn] + [cell(v, base) if isinstance(v, dict) else missing(v)
                                                  for v in vals]) + " |")
        return rows

    def speed(v, base):
        return f"{v['t_block'] * 1e6:.1f} us" + (f" ({base['t_block'] / v['t_block']:.2f}x)" if base else "")
    out += table(speed, lambda v: "-" if v is None else str(v)[:40])
    for key, title in (("mem_block", "Peak weight + activation memory of one block (MiB; % of BF16's)"),
                       ("mem", "The same plus qwc's split-K workspace (one buffer per device, shared by every layer "
                               "of a model; here sized for this block alone)")):
        def memory(v, base, key=key):
            mv = v.get(key, v["mem"])
            return f"{mv / 2**20:.1f}" + (f" ({100 * mv / base['mem']:.1f}%)" if base else "")
        out += ["", title + ":", ""] + table(memory, lambda v: "-")
    out += ["", "Per GEMM (median us over the stack; floor = max(bytes / copy BW, FLOPs / peak); act = our activation "
            "kernel):", "", "| block | method | GEMM (T x N x K) | time | floor | time/floor | act kernel | config |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for bn, br in res["blocks"].items():
        for m, roles_ in br["gemms"].items():
            for r, v in roles_.items():
                T, N, Kd = v["shape"]
                out.append(f"| {bn} | {m} | {r} ({T}x{N}x{Kd}) | {v['t'] * 1e6:.1f} | {v['floor'] * 1e6:.1f} "
                           f"({'mem' if v['mem_floor'] >= v['flop_floor'] else 'flop'}) | {v['t'] / v['floor']:.2f} | "
                           f"{v['t_act'] * 1e6:.1f} |" if "t_act" in v else
                           f"| {bn} | {m} | {r} ({T}x{N}x{Kd}) | {v['t'] * 1e6:.1f} | {v['floor'] * 1e6:.1f} "
                           f"({'mem' if v['mem_floor'] >= v['flop_floor'] else 'flop'}) | {v['t'] / v['floor']:.2f} | - |")
                if "cfg" in v:
                    out[-1] += f" {v['cfg']} |"
                else:
                    out[-1] += " - |"
    out += ["", "Correctness (layer 0 of each timed stack, the timed configs): quantizer bytes vs qwc, GEMM relative "
            "error vs the emulator's fp32 result:", ""]
    for bn, br in res["blocks"].items():
        for m, chk in br["checks"].items():
            ok = all(v["ok"] for v in chk.values())
            worst = max(v["relerr_float32"] for v in chk.values())
            worstb = max(v["relerr_bfloat16"] for v in chk.values())
            out.append(f"- {bn} {m}: {'PASS' if ok else 'FAIL'} (codes/scales bitwise: "
                       f"{all(v['codes_bitwise'] and v.get('scales_bitwise', True) and v['pts_bitwise'] for v in chk.values())}; "
                       f"max rel err fp32 out {worst:.1e}, bf16 out {worstb:.1e})")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
