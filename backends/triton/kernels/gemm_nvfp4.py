"""Portable W4A4 NVFP4 GEMM (sm_80+, including Hopper sm_90, and the Triton CPU interpreter), with the BF16 outlier
columns and the bias accumulated in the same kernel (Atom's mixed-precision primitive).

    y[t, n] = (sum_k A[t, k] W[n, k]) * rowscale[t] * colscale[n] + sum_j Xo[t, j] Wo[n, j] + bias[n]

Hopper has no FP4 tensor cores, so both operands are decoded in-kernel to 16-bit and fed to tl.dot with fp32
accumulation, EXACTLY: an E2M1 element times its E4M3 block scale has at most 2 + 4 = 6 significant bits and a magnitude
in [2**-10, 2688], so ``code * block_scale`` is exact in fp16 (and bf16), every product of two such values is exact in
fp32, and only the fp32 accumulation rounds, as in the emulator's fp32 matmul. The fp32 second-level scales (the
per-token activation scale and the weight's per-tensor scale) are applied once per output in the epilogue.

Decoding an E2M1 nibble costs a few integer ops: the 3 magnitude bits shifted into an e4m3 byte are exactly
e2m1 * 2**-6, which the hardware converts to fp16 (cvt.rn.f16x2.e4m3x2); the block scale (times 2**6) multiplies in fp16.

Operand formats (constexpr): W_FMT 0 = NVFP4 (packed [N, Kp/2] + e4m3 scales [N, Kp/16]), 1 = FP8 e4m3 bits [N, Km],
2 = BF16 [N, Km]; A_FMT 0 = NVFP4 packed (+ scales), 1 = FP8 e4m3 bits, 2 = BF16, 3 = NVFP4 pre-decoded fp16 grid
values [T, Kp] (written by the activation kernel: the same exact values, decoded once instead of once per N tile).
The MMA runs in fp16 unless an operand is BF16 (then bf16). The tile is computed transposed (weight rows x tokens:
"swap AB", so the small token count is the MMA's N dimension). Split-K partial sums are reduced deterministically
(common.splitk_epilogue).
"""
from __future__ import annotations

import triton
import triton.language as tl

from .common import fp8_tile, mma16, nvfp4_tile, splitk_epilogue


@triton.jit
def _load_w_tile(w_ptr, stride_wn, wsc_ptr, stride_wsn, offs_n, n_mask, k0, KW,
                 W_FMT: tl.constexpr, BN: tl.constexpr, BK: tl.constexpr, EVEN_K: tl.constexpr,
                 MMA_BF16: tl.constexpr, FAST: tl.constexpr):
    if W_FMT == 0:
        pk = k0 // 2 + tl.arange(0, BK // 2)
        sk = k0 // 16 + tl.arange(0, BK // 16)
        if EVEN_K:
            p = tl.load(w_ptr + offs_n[:, None] * stride_wn + pk[None, :], mask=n_mask[:, None], other=0)
            s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :], mask=n_mask[:, None], other=0)
        else:
            p = tl.load(w_ptr + offs_n[:, None] * stride_wn + pk[None, :],
                        mask=n_mask[:, None] & (pk[None, :] < KW // 2), other=0)
            s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :],
                        mask=n_mask[:, None] & (sk[None, :] < KW // 16), other=0)
        w = nvfp4_tile(p, s, BN, BK, MMA_BF16, FAST)
    else:
        kk = k0 + tl.arange(0, BK)
        if EVEN_K:
            m = n_mask[:, None]
        else:
            m = n_mask[:, None] & (kk[None, :] < KW)
        raw = tl.load(w_ptr + offs_n[:, None] * stride_wn + kk[None, :], mask=m, other=0)
        if W_FMT == 1:
            w = fp8_tile(raw, MMA_BF16)
        else:
            w = raw
    return w


@triton.jit
def _load_a_tile(a_ptr, stride_at, asc_ptr, stride_ast, offs_t, t_mask, k0, KA,
                 A_FMT: tl.constexpr, BT: tl.constexpr, BK: tl.constexpr, EVEN_K: tl.constexpr,
                 MMA_BF16: tl.constexpr, FAST: tl.constexpr):
    if A_FMT == 0:
        pk = k0 // 2 + tl.arange(0, BK // 2)
        sk = k0 // 16 + tl.arange(0, BK // 16)
        if EVEN_K:
            p = tl.load(a_ptr + offs_t[:, None] * stride_at + pk[None, :], mask=t_mask[:, None], other=0)
            s = tl.load(asc_ptr + offs_t[:, None] * stride_ast + sk[None, :], mask=t_mask[:, None], other=0)
        else:
            p = tl.load(a_ptr + offs_t[:, None] * stride_at + pk[None, :],
                        mask=t_mask[:, None] & (pk[None, :] < KA // 2), other=0)
            s = tl.load(asc_ptr + offs_t[:, None] * stride_ast + sk[None, :],
                        mask=t_mask[:, None] & (sk[None, :] < KA // 16), other=0)
        a = nvfp4_tile(p, s, BT, BK, MMA_BF16, FAST)
    else:
        kk = k0 + tl.arange(0, BK)
        if EVEN_K:
            m = t_mask[:, None]
        else:
            m = t_mask[:, None] & (kk[None, :] < KA)
        raw = tl.load(a_ptr + offs_t[:, None] * stride_at + kk[None, :], mask=m, other=0)
        if A_FMT == 1:
            a = fp8_tile(raw, MMA_BF16)
        elif A_FMT == 3:
            if MMA_BF16:
                a = raw.to(tl.float32).to(tl.bfloat16)
            else:
                a = raw
        else:
            a = raw
    return a


@triton.jit
def _mma_step(w, a, acc, SWAP: tl.constexpr, DOT_F32: tl.constexpr):
    if SWAP:
        return mma16(w, tl.trans(a), acc, DOT_F32)      # weight rows = MMA M, tokens = MMA N
    else:
        return mma16(a, tl.trans(w), acc, DOT_F32)      # tokens = MMA M; the decoded weight is the smem operand


@triton.jit
def _qgemm_kernel(
    w_ptr, stride_wn, wsc_ptr, stride_wsn, colscale_ptr,
    a_ptr, stride_at, asc_ptr, stride_ast, rowscale_ptr,
    xo_ptr, stride_xot, wo_ptr, stride_won, bias_ptr,
    y_ptr, stride_yt, ws_ptr, cnt_ptr,
    T, N, KW, KA, KQ, KOUT, k_per_split,
    W_FMT: tl.constexpr, A_FMT: tl.constexpr, MMA_BF16: tl.constexpr,
    HAS_ROWSCALE: tl.constexpr, HAS_OUT: tl.constexpr, HAS_BIAS: tl.constexpr, OUT_KIND: tl.constexpr,
    SPLIT_K: tl.constexpr, EVEN_K: tl.constexpr,
    BN: tl.constexpr, BT: tl.constexpr, BK: tl.constexpr, KO_BLOCK: tl.constexpr, DOT_F32: tl.constexpr,
    FAST: tl.constexpr = False, SWAP: tl.constexpr = True,
):
    pid_n = tl.program_id(0)
    pid_t = tl.program_id(1)
    pid_k = tl.program_id(2)
    num_t_tiles = tl.cdiv(T, BT)
    offs_n = pid_n * BN + tl.arange(0, BN)
    offs_t = pid_t * BT + tl.arange(0, BT)
    n_mask = offs_n < N
    t_mask = offs_t < T
    k_start = (pid_k * (k_per_split // BK)) * BK      # (written so that the compiler knows: a multiple of BK)
    k_end = tl.minimum(k_start + k_per_split, KQ)
    if SWAP:
        acc = tl.zeros((BN, BT), dtype=tl.float32)
    else:
        acc = tl.zeros((BT, BN), dtype=tl.float32)
    # full K tiles of both operands without a K mask (vectorised loads the pipeliner turns into async copies), then
    # at most one masked tail tile (the padded / outlier-trimmed end of K, in the last split only)
    if EVEN_K:
        k_full = k_end
    else:
        k_full = tl.maximum(tl.minimum(k_end, (tl.minimum(KW, KA) // BK) * BK), k_start)
    for k0 in range(k_start, k_full, BK):
        w = _load_w_tile(w_ptr, stride_wn, wsc_ptr, stride_wsn, offs_n, n_mask, k0, KW, W_FMT, BN, BK, True,
                         MMA_BF16, FAST)
        a = _load_a_tile(a_ptr, stride_at, asc_ptr, stride_ast, offs_t, t_mask, k0, KA, A_FMT, BT, BK, True,
                         MMA_BF16, FAST)
        acc = _mma_step(w, a, acc, SWAP, DOT_F32)
    if not EVEN_K:
        for k0 in range(k_full, k_end, BK):
            w = _load_w_tile(w_ptr, stride_wn, wsc_ptr, stride_wsn, offs_n, n_mask, k0, KW, W_FMT, BN, BK, False,
                             MMA_BF16, FAST)
            a = _load_a_tile(a_ptr, stride_at, asc_ptr, stride_ast, offs_t, t_mask, k0, KA, A_FMT, BT, BK, False,
                             MMA_BF16, FAST)
            acc = _mma_step(w, a, acc, SWAP, DOT_F32)
    if not SWAP:
        acc = tl.trans(acc)
    splitk_epilogue(acc, pid_n, pid_t, pid_k, num_t_tiles, offs_n, offs_t, N, T,
                    y_ptr, stride_yt, colscale_ptr, rowscale_ptr, xo_ptr, stride_xot, wo_ptr, stride_won, KOUT,
                    bias_ptr, ws_ptr, cnt_ptr, HAS_ROWSCALE, HAS_OUT, HAS_BIAS, KO_BLOCK, OUT_KIND, SPLIT_K, DOT_F32)
