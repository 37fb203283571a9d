"""W8A8 FP8 E4M3 GEMM on the FP8 tensor cores (sm_89+; the Triton interpreter emulates it), per-token activation
scales x per-output-channel weight scales, with the BF16 outlier columns and the bias in the same kernel:

    y[t, n] = (sum_k a8[t, k] w8[n, k]) * a_scale[t] * w_scale[n] + sum_j Xo[t, j] Wo[n, j] + bias[n]

e4m3 x e4m3 products are exact in fp32. Hopper's FP8 MMA accumulates in reduced precision internally, so the dot is
asked to promote to fp32 every ``max_num_imprecise_acc`` = 32 products along K (one wgmma k-step): fp32 accumulation,
as the emulator's fp32 matmul. GPUs without FP8 MMA use the portable kernel (gemm_nvfp4._qgemm_kernel with W_FMT = A_FMT
= 1: exact e4m3 -> fp16 decode).
"""
from __future__ import annotations

import triton
import triton.language as tl

from .common import splitk_epilogue


@triton.jit
def _fp8_step(w_ptr, stride_wn, a_ptr, stride_at, offs_n, n_mask, offs_t, t_mask, k0, K, acc, BK: tl.constexpr,
              EVEN_K: tl.constexpr, IMPRECISE: tl.constexpr):
    kk = k0 + tl.arange(0, BK)
    if EVEN_K:
        wm = n_mask[:, None]
        am = t_mask[:, None]
    else:
        wm = n_mask[:, None] & (kk[None, :] < K)
        am = t_mask[:, None] & (kk[None, :] < K)
    w = tl.load(w_ptr + offs_n[:, None] * stride_wn + kk[None, :], mask=wm, other=0)
    a = tl.load(a_ptr + offs_t[:, None] * stride_at + kk[None, :], mask=am, other=0)
    w = w.to(tl.float8e4nv, bitcast=True)
    a = a.to(tl.float8e4nv, bitcast=True)
    return tl.dot(w, tl.trans(a), acc, max_num_imprecise_acc=IMPRECISE)


@triton.jit
def _fp8_gemm_kernel(
    w_ptr, stride_wn, colscale_ptr, a_ptr, stride_at, rowscale_ptr,
    xo_ptr, stride_xot, wo_ptr, stride_won, bias_ptr,
    y_ptr, stride_yt, ws_ptr, cnt_ptr,
    T, N, K, KOUT, k_per_split,
    HAS_OUT: tl.constexpr, HAS_BIAS: tl.constexpr, OUT_KIND: tl.constexpr,
    SPLIT_K: tl.constexpr, EVEN_K: tl.constexpr,
    BN: tl.constexpr, BT: tl.constexpr, BK: tl.constexpr, KO_BLOCK: tl.constexpr, DOT_F32: tl.constexpr, IMPRECISE: tl.constexpr,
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
    k_end = tl.minimum(k_start + k_per_split, K)
    acc = tl.zeros((BN, BT), dtype=tl.float32)
    # full K tiles without a K mask (vectorised, pipelined), then at most one masked tail tile
    if EVEN_K:
        k_full = k_end
    else:
        k_full = tl.maximum(tl.minimum(k_end, (K // BK) * BK), k_start)
    for k0 in range(k_start, k_full, BK):
        acc = _fp8_step(w_ptr, stride_wn, a_ptr, stride_at, offs_n, n_mask, offs_t, t_mask, k0, K, acc, BK, True,
                        IMPRECISE)
    if not EVEN_K:
        for k0 in range(k_full, k_end, BK):
            acc = _fp8_step(w_ptr, stride_wn, a_ptr, stride_at, offs_n, n_mask, offs_t, t_mask, k0, K, acc, BK,
                            False, IMPRECISE)
    splitk_epilogue(acc, pid_n, pid_t, pid_k, num_t_tiles, offs_n, offs_t, N, T,
                    y_ptr, stride_yt, colscale_ptr, rowscale_ptr, xo_ptr, stride_xot, wo_ptr, stride_won, KOUT,
                    bias_ptr, ws_ptr, cnt_ptr, True, HAS_OUT, HAS_BIAS, KO_BLOCK, OUT_KIND, SPLIT_K, DOT_F32)
