"""v5 W4A4 NVFP4 GEMM for Hopper (sm_90), a second kernel next to gemm_nvfp4._qgemm_kernel (which stays: every format
pair, both orientations). Selected by GemmConfig.kernel = "swap" (kernels.qgemm); NVFP4 weights x NVFP4 activations
read as the pre-decoded fp16 grid (A_FMT 3 of the portable kernel) only.

    y[t, n] = (sum_k G[t, k] Wd[n, k]) * rowscale[t] * colscale[n] + sum_j Xo[t, j] Wo[n, j] + bias[n]

Same exact numerics as the portable kernel (Wd = e2m1 * e4m3 block scale, exact in fp16; G the exact fp16 grid values;
fp32 accumulation; the fp32 scales, outliers and bias in the shared split-K epilogue, common.splitk_epilogue).

Structure (Marlin / Machete style, swap AB: the weight rows are the wgmma M dimension, the tokens its N = BT):
* the weight tile [BN, BK] is decoded in registers and used directly as the wgmma A operand (register A: no shared
  memory round trip of the decoded tile);
* the activation tile [BT, BK] is the B operand and goes global -> shared memory without touching registers: a TMA
  load through a host-built tensor descriptor (TMA=True; out-of-range tokens / K are zero-filled by the copy engine),
  or pointer loads that the software pipeliner turns into cp.async (TMA=False);
* the decode works on byte pairs: the packed byte tile [BN, BK/2] gives the low- and high-nibble values (inline PTX,
  cvt.rn.f16x2.e4m3x2, or the portable integer decode in the interpreter), each multiplied by its block scale on the
  [BN, BK/2] tile (the scale broadcast over 8 bytes), and only then joined into [BN, BK] (the SASS decode is the same
  as the portable kernel's: docs/kernel-notes.md, v5 GEMM);
* SWZ: the packed weight read from its swizzled copy (kernels.swizzle_packed), in which a thread's A-fragment bytes
  are contiguous: 16-byte shared-memory loads instead of one byte per load (compile-only SASS: 328 instructions per
  64 x 128 x 128 K step against 409 without it);
* BN up to 256 rows (2 warpgroups at 8 warps): every N tile re-reads the whole fp16 activation from L2, so the
  activation traffic is (N / BN) x T x K x 2 bytes (at 98 tokens, N = K = 3072: 28.9 MB with BN 64 against a
  5.3 MB weight), and wider tiles divide it; split-K (the shared deterministic epilogue) fills the SMs;
* the epilogue runs LEAN (common.splitk_epilogue): the outlier products accumulate onto the scaled accumulator and
  the split-K reducer reads its own partial back, so one [BN, BT] fp32 tile is live there (with the portable
  kernel's epilogue the 64 x 128 x 128 / 4-warp tile needs 255 registers + 24 bytes of spills, LEAN 234, none).
"""
from __future__ import annotations

import triton
import triton.language as tl

from .common import e2m1_bytes_to_f16_asm, e2m1_codes_to_f16, splitk_epilogue


@triton.jit
def _decode_pairs(p, s, BN: tl.constexpr, BK: tl.constexpr, FAST: tl.constexpr):
    """packed [BN, BK/2] uint8 + e4m3 scale bits [BN, BK/16] -> [BN, BK] fp16 = e2m1 * block scale, exact."""
    if FAST:
        lo, hi = e2m1_bytes_to_f16_asm(p)                                   # e2m1 * 2**-6 each
    else:
        lo = e2m1_codes_to_f16(p & 0xF)
        hi = e2m1_codes_to_f16(p >> 4)
    sf = (s.to(tl.float8e4nv, bitcast=True).to(tl.float32) * 64.0).to(tl.float16)   # block scale * 2**6, exact
    sfb = tl.reshape(tl.broadcast_to(tl.reshape(sf, (BN, BK // 16, 1)), (BN, BK // 16, 8)), (BN, BK // 2))
    return tl.reshape(tl.join(lo * sfb, hi * sfb), (BN, BK))


@triton.jit
def _swap_step(w_ptr, stride_wn, wsc_ptr, stride_wsn, offs_n, n_mask, k0, KW,
               a_desc, a_ptr, stride_at, offs_t, t_mask, t0, KA, acc,
               BN: tl.constexpr, BT: tl.constexpr, BK: tl.constexpr, MASK_K: tl.constexpr, TMA: tl.constexpr,
               FAST: tl.constexpr, DOT_F32: tl.constexpr, SWZ: tl.constexpr):
    pk = k0 // 2 + tl.arange(0, BK // 2)
    sk = k0 // 16 + tl.arange(0, BK // 16)
    if SWZ:
        # swizzled weight copy (kernels.swizzle_packed): within every 64-byte group of a row, physical byte 16q + j
        # holds logical byte 4j + q, so that a thread's bytes of the wgmma A fragment are contiguous; the padded copy
        # is zero past K, so only the rows are masked
        p = tl.load(w_ptr + offs_n[:, None] * stride_wn + pk[None, :], mask=n_mask[:, None], other=0)
        p = tl.reshape(tl.permute(tl.reshape(p, (BN, BK // 128, 4, 16)), (0, 1, 3, 2)), (BN, BK // 2))
        if MASK_K:
            s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :],
                        mask=n_mask[:, None] & (sk[None, :] < KW // 16), other=0)
        else:
            s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :], mask=n_mask[:, None], other=0)
    elif MASK_K:
        p = tl.load(w_ptr + offs_n[:, None] * stride_wn + pk[None, :],
                    mask=n_mask[:, None] & (pk[None, :] < KW // 2), other=0)
        s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :],
                    mask=n_mask[:, None] & (sk[None, :] < KW // 16), other=0)
    else:
        p = tl.load(w_ptr + offs_n[:, None] * stride_wn + pk[None, :], mask=n_mask[:, None], other=0)
        s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :], mask=n_mask[:, None], other=0)
    if TMA:
        a = a_desc.load([t0, k0])                                           # [BT, BK] fp16, OOB zero-filled
    else:
        kk = k0 + tl.arange(0, BK)
        if MASK_K:
            am = t_mask[:, None] & (kk[None, :] < KA)
        else:
            am = t_mask[:, None]
        a = tl.load(a_ptr + offs_t[:, None] * stride_at + kk[None, :], mask=am, other=0.0)
    w = _decode_pairs(p, s, BN, BK, FAST)
    if DOT_F32:
        return tl.dot(w.to(tl.float32), tl.trans(a).to(tl.float32), acc, input_precision="ieee")
    return tl.dot(w, tl.trans(a), acc)


@triton.jit
def _qgemm_swap_kernel(
    w_ptr, stride_wn, wsc_ptr, stride_wsn, colscale_ptr,
    a_desc, a_ptr, stride_at, rowscale_ptr,
    xo_ptr, stride_xot, wo_ptr, stride_won, bias_ptr,
    y_ptr, stride_yt, ws_ptr, cnt_ptr,
    T, N, KW, KA, KQ, KOUT, k_per_split,
    HAS_OUT: tl.constexpr, HAS_BIAS: tl.constexpr, OUT_KIND: tl.constexpr,
    SPLIT_K: tl.constexpr, EVEN_K: tl.constexpr,
    BN: tl.constexpr, BT: tl.constexpr, BK: tl.constexpr, KO_BLOCK: tl.constexpr, DOT_F32: tl.constexpr,
    FAST: tl.constexpr, TMA: tl.constexpr, SWZ: tl.constexpr = False,
):
    pid_n = tl.program_id(0)
    pid_t = tl.program_id(1)
    pid_k = tl.program_id(2)
    num_t_tiles = tl.cdiv(T, BT)
    offs_n = pid_n * BN + tl.arange(0, BN)
    t0 = pid_t * BT
    offs_t = t0 + tl.arange(0, BT)
    n_mask = offs_n < N
    t_mask = offs_t < T
    k_start = (pid_k * (k_per_split // BK)) * BK      # a multiple of BK the compiler can see
    k_end = tl.minimum(k_start + k_per_split, KQ)
    acc = tl.zeros((BN, BT), dtype=tl.float32)
    if EVEN_K:
        k_full = k_end
    else:
        k_full = tl.maximum(tl.minimum(k_end, (tl.minimum(KW, KA) // BK) * BK), k_start)
    for k0 in range(k_start, k_full, BK):
        acc = _swap_step(w_ptr, stride_wn, wsc_ptr, stride_wsn, offs_n, n_mask, k0, KW,
                         a_desc, a_ptr, stride_at, offs_t, t_mask, t0, KA, acc, BN, BT, BK, False, TMA, FAST, DOT_F32,
                         SWZ)
    if not EVEN_K:
        for k0 in range(k_full, k_end, BK):
            acc = _swap_step(w_ptr, stride_wn, wsc_ptr, stride_wsn, offs_n, n_mask, k0, KW,
                             a_desc, a_ptr, stride_at, offs_t, t_mask, t0, KA, acc, BN, BT, BK, True, TMA, FAST,
                             DOT_F32, SWZ)
    splitk_epilogue(acc, pid_n, pid_t, pid_k, num_t_tiles, offs_n, offs_t, N, T,
                    y_ptr, stride_yt, colscale_ptr, rowscale_ptr, xo_ptr, stride_xot, wo_ptr, stride_won, KOUT,
                    bias_ptr, ws_ptr, cnt_ptr, True, HAS_OUT, HAS_BIAS, KO_BLOCK, OUT_KIND, SPLIT_K, DOT_F32, True)
