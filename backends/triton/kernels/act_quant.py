"""Fused per-token activation quantizer: (online Hadamard) -> / smoothing -> permutation -> main / outlier split ->
NVFP4 (packed codes + e4m3 block scales + per-token fp32 scale) or FP8 E4M3 per token or BF16, plus the BF16 outlier
columns. Two kernels compute the same bytes: the row kernel (the default, v4: one program per token row holding the
whole row, x read once through the permutation (a global gather) and the smoothing pre-permuted once per layer,
``permuted_smooth``, so its read is coalesced) and the 2-D kernel (token rows x column
chunks; rows wider than MAX_ROW, or an explicit chunk). The online Hadamard, when planned, is a separate
one-program-per-row kernel before either. No host synchronisation (CUDA-graph capturable).

Bit-identity with qwc (``backends/emulator/linear.py`` + ``qwc.formats.activation``):

* smoothing, permutation, split, zero padding of the main part to a multiple of 16, and every quantizer step are
  bit-identical: IEEE divisions (``tl.math.div_rn``), the formats' own magic-number roundings, exact e4m3 / bf16
  encoders (``common.py``), the same operation order as ``activation.nvfp4_rows`` / ``fp8.quantize`` / ``bf16``.
* online Hadamard (``qwc.hadamard.apply_hadamard``): the power-of-two factor is an in-register fast Walsh-Hadamard
  transform with the emulator's butterfly order (h = 1, 2, 4, ...; (a + b, a - b)) in fp32, so for n = 2**k the rotated
  input is bitwise the emulator's. The base factor m > 1 (n = m * 2**k: 12 for 3072, 28 for 14336, 20 for 5120) is a
  dense fp32 m x m product (tl.dot, input_precision="ieee"): exact products of +-1 entries, but its fp32 summation
  order differs from torch's CPU matmul, so there the rotated values agree to ~1 ulp and a code can flip where a value
  sits on a rounding boundary (the tests measure it: well under 0.1% of codes). The quantizer itself stays exact: the
  kernel's ``debug`` output of its transformed input quantizes, with qwc's reference, to exactly its codes.
* Inputs are not checked for NaN/Inf (that would need a host sync); the emulator raises a FormatError there.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import torch
import triton
import triton.language as tl

from .common import e2m1_round, e4m3_round, f32_to_bf16_rne

FMT_CODES = {"nvfp4": 0, "fp8_e4m3": 1, "bf16": 2}
_INTERP = os.environ.get("TRITON_INTERPRET", "0") == "1"
PTS_MIN = 2.0 ** -120


@triton.jit
def _fwht_rows(v, R: tl.constexpr, P: tl.constexpr, LOGP: tl.constexpr):
    """Unnormalised Sylvester Walsh-Hadamard transform along the last axis of v [R, P] with exactly the additions of
    qwc.hadamard._fwht_ (index bit 0 first, then bit 1, ...; (a + b, a - b) with a the element whose bit is clear), in a
    constant-geometry form: every stage combines the pair (2i, 2i + 1) and writes it to (i, i + P/2), i.e. the
    processed bit rotates to the top, so after LOGP stages the order is natural again and every stage has one shape."""
    for s in tl.static_range(LOGP):
        a, b = tl.split(tl.reshape(v, (R, P // 2, 2)))
        z = tl.permute(tl.join(a + b, a - b), (0, 2, 1))
        v = tl.reshape(z, (R, P))
    return v


@triton.jit
def _xt(base_ptr, row_off, rmask, smooth_ptr, perm_ptr, j, jmask, APPLY_SMOOTH: tl.constexpr, HAS_PERM: tl.constexpr):
    """Transformed (quantizer-input) values [ROWS, CHUNK] at columns j: src = perm[j]; x[row, src] (/ smooth[src])."""
    if HAS_PERM:
        src = tl.load(perm_ptr + j, mask=jmask, other=0)
    else:
        src = j
    m = rmask[:, None] & jmask[None, :]
    v = tl.load(base_ptr + row_off[:, None] + src[None, :], mask=m, other=0.0).to(tl.float32)
    if APPLY_SMOOTH:
        s = tl.load(smooth_ptr + src, mask=jmask, other=1.0)
        v = tl.math.div_rn(v, s[None, :])
    return v


@triton.jit
def _rotate_rows_kernel(x_ptr, stride_x, out_ptr, hbt_ptr, smooth_ptr, K, inv_sqrt_n,
                        HM: tl.constexpr, M_PAD: tl.constexpr, P: tl.constexpr, LOGP: tl.constexpr,
                        HAS_SMOOTH: tl.constexpr):
    """Online Hadamard (x @ H_n) and smoothing of one token row into an fp32 row of out [T, K] (the quantizer's
    input; one program per row: the whole m x p tile is held in registers)."""
    row = tl.program_id(0).to(tl.int64)
    i = tl.arange(0, M_PAD)[:, None]
    jj = tl.arange(0, P)[None, :]
    idx = i * P + jj
    hmask = (i < HM) & (jj < P)
    hv = tl.load(x_ptr + row * stride_x + idx, mask=hmask, other=0.0).to(tl.float32)
    hv = _fwht_rows(hv, M_PAD, P, LOGP)
    if HM > 1:
        ii = tl.arange(0, M_PAD)
        hbt = tl.load(hbt_ptr + ii[:, None] * M_PAD + ii[None, :])
        hv = tl.dot(hbt, hv, input_precision="ieee")
    hv = hv * inv_sqrt_n
    if HAS_SMOOTH:
        s = tl.load(smooth_ptr + idx, mask=hmask, other=1.0)
        hv = tl.math.div_rn(hv, s)
    tl.store(out_ptr + row * K + idx, hv, mask=hmask)


@triton.jit
def _act_quant_kernel(
    x_ptr, stride_x, smooth_ptr, perm_ptr, mm_ptr,
    q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, xo_ptr, stride_xo, dbg_ptr,
    T, K, KM, KP,
    FMT: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_PERM: tl.constexpr, HAS_OUT: tl.constexpr,
    WRITE_PACKED: tl.constexpr, WRITE_GRID: tl.constexpr, DEBUG: tl.constexpr,
    AMAX_BLOCK: tl.constexpr, N_AMAX: tl.constexpr, CHUNK: tl.constexpr, ROWS: tl.constexpr,
):
    """2-D grid: program (r, c) quantizes columns [c * CHUNK, (c + 1) * CHUNK) of rows [r * ROWS, (r + 1) * ROWS).
    Per-token formats need the row's amax over the whole main part first: each program computes it itself from the
    row (N_AMAX unrolled, independent, coalesced loads), a redundant read served by L1/L2 that keeps the kernel a
    single launch with T x (KP / CHUNK) independent programs. The programs of the extra last column (c = number of
    main chunks) write the BF16 outlier columns [KM, K)."""
    rows = tl.program_id(0).to(tl.int64) * ROWS + tl.arange(0, ROWS)
    rmask = rows < T
    pid_c = tl.program_id(1)
    row_off = rows * stride_x
    n_main = tl.cdiv(KP, CHUNK)

    if pid_c < n_main:
        c0 = pid_c * CHUNK
        j = c0 + tl.arange(0, CHUNK)
        if FMT == 2:
            v = _xt(x_ptr, row_off, rmask, smooth_ptr, perm_ptr, j, j < KM, HAS_SMOOTH, HAS_PERM)
            if DEBUG:
                tl.store(dbg_ptr + rows[:, None] * KP + j[None, :], v, mask=rmask[:, None] & (j[None, :] < KM))
            tl.store(q_ptr + rows[:, None] * stride_q + j[None, :], f32_to_bf16_rne(v),
                     mask=rmask[:, None] & (j[None, :] < KM))
        else:
            # ---- the row's amax over the main part (every program of the row computes the same value), read in
            # SOURCE column order (coalesced, no gather): main_mask[src] says whether column src feeds the main part;
            # the same divisions give the same values, and a max does not depend on the order
            amax = tl.zeros((ROWS, AMAX_BLOCK), dtype=tl.float32)
            for ai in tl.static_range(N_AMAX):
                src = ai * AMAX_BLOCK + tl.arange(0, AMAX_BLOCK)
                if HAS_PERM:
                    inm = tl.load(mm_ptr + src, mask=src < K, other=0) != 0
                else:
                    inm = src < KM
                va = _xt(x_ptr, row_off, rmask, smooth_ptr, perm_ptr, src, inm, HAS_SMOOTH, False)
                amax = tl.maximum(amax, tl.abs(va))
            amax_r = tl.max(amax, axis=1)                                               # [ROWS]
            v = _xt(x_ptr, row_off, rmask, smooth_ptr, perm_ptr, j, j < KM, HAS_SMOOTH, HAS_PERM)
            if DEBUG:
                tl.store(dbg_ptr + rows[:, None] * KP + j[None, :], v, mask=rmask[:, None] & (j[None, :] < KP))
            _quant_store(v, rows, rmask, j, KM, KP, q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr,
                         pid_c, amax_r, FMT, WRITE_PACKED, WRITE_GRID, ROWS, CHUNK)
    elif HAS_OUT:
        # ---- the BF16 outlier channels [KM, K)
        for c0 in range(KM, K, CHUNK):
            j = c0 + tl.arange(0, CHUNK)
            v = _xt(x_ptr, row_off, rmask, smooth_ptr, perm_ptr, j, j < K, HAS_SMOOTH, HAS_PERM)
            tl.store(xo_ptr + rows[:, None] * stride_xo + (j[None, :] - KM), f32_to_bf16_rne(v),
                     mask=rmask[:, None] & (j[None, :] < K))


@triton.jit
def _quant_store(v, rows, rmask, j, KM, KP, q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, pid_c,
                 amax_r, FMT: tl.constexpr, WRITE_PACKED: tl.constexpr, WRITE_GRID: tl.constexpr, ROWS: tl.constexpr,
                 CHUNK: tl.constexpr):
    """Quantize the transformed values v [ROWS, CHUNK] at columns j (zero at j >= KM) with the rows' amax over the
    whole main part, and store codes / scales / grid values / the per-token scale (program column 0 only): exactly
    activation.nvfp4_rows (FMT 0) / fp8.quantize per token (FMT 1); FMT 2 stores bf16(v)."""
    if FMT == 2:
        tl.store(q_ptr + rows[:, None] * stride_q + j[None, :], f32_to_bf16_rne(v),
                 mask=rmask[:, None] & (j[None, :] < KM))
    elif FMT == 0:
        pts = tl.maximum(tl.math.div_rn(amax_r, 2688.0), 7.52316384526264e-37)   # 2**-120 = nvfp4.PTS_MIN
        pts = tl.where(amax_r == 0.0, 1.0, pts)
        inv_pts = tl.math.div_rn(tl.full((ROWS,), 1.0, tl.float32), pts)
        if pid_c == 0:
            tl.store(rs_ptr + rows, pts, mask=rmask)
        blk = tl.reshape(v, (ROWS, CHUNK // 16, 16))
        bamax = tl.max(tl.abs(blk), axis=2)                                      # [ROWS, CHUNK/16]
        sc = tl.math.div_rn(tl.math.div_rn(bamax, 6.0), pts[:, None])
        sc = tl.minimum(tl.maximum(sc, 0.015625), 448.0)
        s8v, s8b = e4m3_round(sc)
        recip = tl.math.div_rn(inv_pts[:, None] + tl.zeros_like(s8v), s8v)
        d = blk * recip[:, :, None]
        d = tl.minimum(tl.maximum(d, -6.0), 6.0)
        val, code = e2m1_round(d)
        c0 = pid_c * CHUNK
        if WRITE_PACKED:
            lo, hi = tl.split(tl.reshape(code, (ROWS, CHUNK // 2, 2)))
            packed = (lo | (hi << 4)).to(tl.uint8)
            jp = c0 // 2 + tl.arange(0, CHUNK // 2)
            tl.store(q_ptr + rows[:, None] * stride_q + jp[None, :], packed,
                     mask=rmask[:, None] & (jp[None, :] < KP // 2))
            js = c0 // 16 + tl.arange(0, CHUNK // 16)
            tl.store(sc_ptr + rows[:, None] * stride_sc + js[None, :], s8b,
                     mask=rmask[:, None] & (js[None, :] < KP // 16))
        if WRITE_GRID:
            g = tl.reshape(val * s8v[:, :, None], (ROWS, CHUNK)).to(tl.float16)   # exact: <= 6 significant bits
            tl.store(g_ptr + rows[:, None] * stride_g + j[None, :], g, mask=rmask[:, None] & (j[None, :] < KP))
    else:
        scale = tl.math.div_rn(amax_r, 448.0)
        scale = tl.where(scale == 0.0, 1.0, scale)
        if pid_c == 0:
            tl.store(rs_ptr + rows, scale, mask=rmask)
        d = tl.minimum(tl.maximum(tl.math.div_rn(v, scale[:, None]), -448.0), 448.0)
        _, bits = e4m3_round(d)
        tl.store(q_ptr + rows[:, None] * stride_q + j[None, :], bits, mask=rmask[:, None] & (j[None, :] < KM))


@triton.jit
def _transformed_main(x_ptr, stride_x, perm_ptr, sp_ptr, xo_ptr, stride_xo, dbg_ptr, rows, rmask, j, jmask, KM, KP,
                      HAS_PERM: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_OUT: tl.constexpr, DEBUG: tl.constexpr):
    """Transformed columns j of the rows (the row and split kernels): x[perm[j]] divided by the pre-permuted smoothing
    smooth[perm[j]], the outlier columns (j >= KM) stored as BF16, the main part returned zero-padded past KM."""
    if HAS_PERM:
        src = tl.load(perm_ptr + j, mask=jmask, other=0)
    else:
        src = j
    m = rmask[:, None] & jmask[None, :]
    xt = tl.load(x_ptr + rows[:, None] * stride_x + src[None, :], mask=m, other=0.0).to(tl.float32)
    if HAS_SMOOTH:
        sm = tl.load(sp_ptr + j, mask=jmask, other=1.0)
        xt = tl.math.div_rn(xt, sm[None, :])
    if HAS_OUT:
        tl.store(xo_ptr + rows[:, None] * stride_xo + (j[None, :] - KM), f32_to_bf16_rne(xt),
                 mask=m & (j[None, :] >= KM))
    v = tl.where(j[None, :] < KM, xt, 0.0)
    if DEBUG:
        tl.store(dbg_ptr + rows[:, None] * KP + j[None, :], v, mask=rmask[:, None] & (j[None, :] < KP))
    return v


@triton.jit
def _act_row_kernel(
    x_ptr, stride_x, smooth_ptr, perm_ptr,
    q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, xo_ptr, stride_xo, dbg_ptr,
    T, K, KM, KP,
    FMT: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_PERM: tl.constexpr, HAS_OUT: tl.constexpr,
    WRITE_PACKED: tl.constexpr, WRITE_GRID: tl.constexpr, DEBUG: tl.constexpr, KB: tl.constexpr,
    ROWS: tl.constexpr,
):
    """One pass per token row (v4): program r holds rows [r * ROWS, (r + 1) * ROWS) WHOLE in registers, in the
    transformed (permuted) order: xt[j] = x[perm[j]] / smooth_perm[j], where smooth_perm = smooth[perm] is made once
    per layer (the same divisor values, so the same quotients), read coalesced; x is read once through the
    permutation (the row's lines stay in L1). The amax of the main part is a reduction over the values held (the main
    part is exactly the columns perm[:KM]: the same maximum as the 2-D kernel's source-order pass). Then the same
    quantizer (_quant_store). No second read of the row, no amax pass, no gather of the smoothing vector.
    (tl.gather would move the permutation into registers, but Triton lowers a row-wide gather to a warp-local shuffle
    network replicated over the warps: 154 registers and 1029 shuffles at 1024 columns, compile-only sm_90a.)"""
    rows = tl.program_id(0).to(tl.int64) * ROWS + tl.arange(0, ROWS)
    rmask = rows < T
    j = tl.arange(0, KB)
    jmask = j < K
    v = _transformed_main(x_ptr, stride_x, perm_ptr, smooth_ptr, xo_ptr, stride_xo, dbg_ptr, rows, rmask, j, jmask,
                          KM, KP, HAS_PERM, HAS_SMOOTH, HAS_OUT, DEBUG)
    amax_r = tl.max(tl.abs(v), axis=1)
    _quant_store(v, rows, rmask, j, KM, KP, q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, 0,
                 amax_r, FMT, WRITE_PACKED, WRITE_GRID, ROWS, KB)


@triton.jit
def _row_amax(x_ptr, stride_x, smooth_ptr, mm_ptr, rows, rmask, K, KM, HAS_SMOOTH: tl.constexpr,
              HAS_PERM: tl.constexpr, AMAX_BLOCK: tl.constexpr, N_AMAX: tl.constexpr):
    """[1]: max over the main SOURCE columns (main_mask, or < KM without a permutation) of |x[src] / smooth[src]| of
    row `rows`, read in source order (coalesced): the same divisions of the same operands as the quantizer's
    transformed values, so the same maximum (a max does not depend on the order)."""
    amax = tl.zeros((1, AMAX_BLOCK), dtype=tl.float32)
    xrow = x_ptr + rows[:, None] * stride_x
    for ai in tl.static_range(N_AMAX):
        s_ = ai * AMAX_BLOCK + tl.arange(0, AMAX_BLOCK)
        if HAS_PERM:
            inm = tl.load(mm_ptr + s_, mask=s_ < K, other=0) != 0
        else:
            inm = s_ < KM
        va = tl.load(xrow + s_[None, :], mask=rmask[:, None] & inm[None, :], other=0.0).to(tl.float32)
        if HAS_SMOOTH:
            sa = tl.load(smooth_ptr + s_, mask=inm, other=1.0)
            va = tl.math.div_rn(va, sa[None, :])
        amax = tl.maximum(amax, tl.abs(va))
    return tl.max(amax, axis=1)


@triton.jit
def _row_amax_kernel(x_ptr, stride_x, smooth_ptr, mm_ptr, amax_ptr, T, K, KM, HAS_SMOOTH: tl.constexpr,
                     HAS_PERM: tl.constexpr, AMAX_BLOCK: tl.constexpr, N_AMAX: tl.constexpr):
    """kernel="split2", launch 1 of 2: amax[r] of every row (one program per row, coalesced source-order reads)."""
    rows = tl.program_id(0).to(tl.int64) + tl.arange(0, 1)
    rmask = rows < T
    a = _row_amax(x_ptr, stride_x, smooth_ptr, mm_ptr, rows, rmask, K, KM, HAS_SMOOTH, HAS_PERM, AMAX_BLOCK, N_AMAX)
    tl.store(amax_ptr + rows, a, mask=rmask)


@triton.jit
def _act_split_kernel(
    x_ptr, stride_x, smooth_ptr, sp_ptr, perm_ptr, mm_ptr, amax_ptr,
    q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, xo_ptr, stride_xo, dbg_ptr,
    T, K, KM, KP,
    FMT: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_PERM: tl.constexpr, HAS_OUT: tl.constexpr,
    WRITE_PACKED: tl.constexpr, WRITE_GRID: tl.constexpr, DEBUG: tl.constexpr, CH: tl.constexpr,
    NC: tl.constexpr, AMAX_BLOCK: tl.constexpr, N_AMAX: tl.constexpr, AMAX_IN: tl.constexpr = False,
):
    """v5: one token row split over NC column-chunk programs, grid (T, NC). Program (r, c) owns the TRANSFORMED
    columns [c * CH, (c + 1) * CH) of row r over the whole width K (main AND outlier columns: the chunk that holds
    column KM - 1 also writes the outliers next to it, so no extra program column and no loop): perm chunk
    (coalesced) -> x[perm] gathered (only CH elements) / smooth[perm] (pre-permuted, coalesced) -> quantized by
    _quant_store (the row kernel's quantizer, the same operations in the same order). The row's amax over the main
    part: with NC == 1 the reduction of the values held (as the row kernel); with NC > 1 every program computes it
    from the row read in SOURCE order (coalesced 16-byte loads, independent of the gather, so both are in flight
    together): max over the main source columns (main_mask) of |x[src] / smooth[src]|, the same divisions of the
    same operands, hence the same maximum. The row amax costs NC x K extra element operations per row, the price
    of using NC x more SMs / warps (the row kernel ran one 8-warp program per SM at 98 tokens). AMAX_IN
    (kernel="split2"): the row amax is read from amax_ptr, written by _row_amax_kernel launched just before (two
    launches, no redundant pass)."""
    row = tl.program_id(0).to(tl.int64)
    pid_c = tl.program_id(1)
    rows = row + tl.arange(0, 1)
    rmask = rows < T
    j = pid_c * CH + tl.arange(0, CH)
    jmask = j < K
    v = _transformed_main(x_ptr, stride_x, perm_ptr, sp_ptr, xo_ptr, stride_xo, dbg_ptr, rows, rmask, j, jmask,
                          KM, KP, HAS_PERM, HAS_SMOOTH, HAS_OUT, DEBUG)
    if FMT != 2:
        if NC == 1:
            amax_r = tl.max(tl.abs(v), axis=1)
        else:
            if AMAX_IN:
                amax_r = tl.load(amax_ptr + rows, mask=rmask, other=0.0)      # _row_amax_kernel's result
            else:
                amax_r = _row_amax(x_ptr, stride_x, smooth_ptr, mm_ptr, rows, rmask, K, KM, HAS_SMOOTH, HAS_PERM,
                                   AMAX_BLOCK, N_AMAX)
    else:
        amax_r = tl.zeros((1,), dtype=tl.float32)
    if pid_c * CH < KP:
        _quant_store(v, rows, rmask, j, KM, KP, q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, pid_c,
                     amax_r, FMT, WRITE_PACKED, WRITE_GRID, 1, CH)


# ------------------------------------------------------------------------------------------------ host side


@dataclass
class Rotation:
    """Device-side data of the online Hadamard x @ H_n, n = m * p (qwc.hadamard's decomposition)."""
    n: int
    m: int
    p: int
    m_pad: int
    hbt: torch.Tensor          # fp32 [m_pad, m_pad]: the +-1 base matrix TRANSPOSED (out[k] = sum_i A[i, k] y[i]), zero-padded
    inv_sqrt_n: float

    @staticmethod
    def build(n: int, device) -> "Rotation":
        import math

        import numpy as np

        from qwc import hadamard
        d = hadamard._decompose(n)
        if d is None:
            from qwc.errors import CapabilityError
            raise CapabilityError(f"no Hadamard construction for n={n}")
        m, p = d
        m_pad = 1 if m == 1 else max(16, triton.next_power_of_2(m))
        hbt = torch.zeros(m_pad, m_pad, dtype=torch.float32)
        hbt[:m, :m] = torch.from_numpy(hadamard._base_matrix(m).astype(np.float64)).t().float()
        return Rotation(n, m, p, m_pad, hbt.to(device), float(np.float32(1.0 / math.sqrt(n))))


MAX_ROT_TILE = 1 << 15   # m_pad * p elements held in registers by one program


@dataclass
class QAct:
    """One quantized activation matrix (the GEMM's A operand) and its BF16 outlier columns."""
    fmt: str                      # nvfp4 | fp8_e4m3 | bf16
    T: int
    KM: int                       # main (quantized) width
    KP: int                       # padded width (nvfp4: multiple of 16; otherwise KM)
    data: Optional[torch.Tensor]  # nvfp4 packed uint8 [T, KP/2] | fp8 e4m3 bits uint8 [T, KM] | bf16 [T, KM]
    scales: Optional[torch.Tensor]  # nvfp4 block scales, e4m3 bits uint8 [T, KP/16]
    rowscale: Optional[torch.Tensor]  # fp32 [T]: nvfp4 per-token second-level scale / fp8 per-token scale
    grid: Optional[torch.Tensor]  # nvfp4 only, optional: fp16 [T, KP] = e2m1 * block scale (exact)
    outliers: Optional[torch.Tensor]  # bf16 [T, k]
    debug: Optional[torch.Tensor] = None  # fp32 [T, KP]: the transformed quantizer input (tests)


def act_quant(x2: torch.Tensor, fmt: str, *, km: int, smooth: Optional[torch.Tensor] = None,
              perm: Optional[torch.Tensor] = None, rotation: Optional[Rotation] = None,
              write_packed: bool = True, write_grid: bool = False, debug: bool = False,
              chunk: Optional[int] = None, num_warps: Optional[int] = None,
              rows: Optional[int] = None, main_mask: Optional[torch.Tensor] = None,
              smooth_perm: Optional[torch.Tensor] = None, kernel: Optional[str] = None) -> QAct:
    """Quantize x2 [T, K] (fp32 / bf16 / fp16, rows contiguous) per token. ``km`` = K - k (outliers: the trailing k
    transformed channels). perm: int32 [K] (src index of each transformed channel); smooth: fp32 [K] (rotated coords).
    main_mask: uint8 [K], main_source_mask(perm, km) (a caller with a fixed perm computes it once; else it is made
    here, with two small device ops). smooth_perm: fp32 [K], permuted_smooth(smooth, perm), the row kernel's divisor in
    transformed order (likewise made here when not given). kernel: "row" (v4), "split" (v5, _act_split_kernel; chunk
    then sets its column chunk) or None = DEFAULT_KERNEL; an explicit chunk without kernel="split" runs the 2-D
    kernel."""
    assert x2.dim() == 2 and x2.stride(1) == 1
    T, K = x2.shape
    fc = FMT_CODES[fmt]
    KM = km
    KP = -(-KM // 16) * 16 if fmt == "nvfp4" else KM
    dev = x2.device
    k_out = K - KM
    u8 = torch.uint8
    if fmt == "nvfp4":
        data = torch.empty(T, KP // 2, dtype=u8, device=dev) if write_packed else None
        # block scales in 16-byte-aligned rows (kernels.aligned_rows: the GEMM's scale loads are then async copies)
        scales = torch.empty(T, -(-KP // 256) * 16, dtype=u8, device=dev)[:, :KP // 16] if write_packed else None
        grid = torch.empty(T, KP, dtype=torch.float16, device=dev) if write_grid else None
        rowscale = torch.empty(T, dtype=torch.float32, device=dev)
    elif fmt == "fp8_e4m3":
        data, scales, grid = torch.empty(T, KM, dtype=u8, device=dev), None, None
        rowscale = torch.empty(T, dtype=torch.float32, device=dev)
    else:
        data, scales, grid, rowscale = torch.empty(T, KM, dtype=torch.bfloat16, device=dev), None, None, None
    outl = torch.empty(T, k_out, dtype=torch.bfloat16, device=dev) if k_out else None
    dbg = torch.empty(T, KP, dtype=torch.float32, device=dev) if debug else None
    rot = rotation is not None
    scratch = torch.empty(T, K, dtype=torch.float32, device=dev) if rot else None
    if rot:
        assert rotation.n == K
        M_PAD, P, HM = rotation.m_pad, rotation.p, rotation.m
    else:
        M_PAD, P, HM = 1, 1, 1
    if T == 0:
        return QAct(fmt, T, KM, KP, data, scales, rowscale, grid, outl, dbg)
    if rot:
        _rotate_rows_kernel[(T,)](x2, x2.stride(0), scratch, rotation.hbt, smooth if smooth is not None else scratch,
                                  K, rotation.inv_sqrt_n, HM=HM, M_PAD=M_PAD, P=P, LOGP=max(P.bit_length() - 1, 0),
                                  HAS_SMOOTH=smooth is not None, num_warps=8 if M_PAD * P >= 4096 else 4)
        src, smooth = scratch, None           # the quantizer reads the rotated, smoothed rows
    else:
        src = x2
    if rows is None:
        rows = 1 if not _INTERP else 16       # the interpreter pays per program: batch rows there
    KB = triton.next_power_of_2(max(K, KP, 16))
    if kernel is None and num_warps is None and chunk is None and not _INTERP:
        kernel, num_warps = measured_default(T, KB)
    kernel = kernel or DEFAULT_KERNEL
    if kernel not in ("row", "split", "split2"):
        raise ValueError(f"act_quant: unknown kernel {kernel!r} (row | split | split2)")
    if kernel in ("split", "split2") and (chunk is None or chunk <= MAX_ROW):
        ch, nc, nw, ab = split_tiles(T, K, KP, chunk)
        dummy = rowscale if rowscale is not None else data
        if perm is not None and smooth is not None and smooth_perm is None:
            smooth_perm = permuted_smooth(smooth, perm)
        if perm is not None and main_mask is None and nc > 1:
            main_mask = main_source_mask(perm, KM)
        sp = None if smooth is None else (smooth if perm is None else smooth_perm)
        amax_in = kernel == "split2" and nc > 1 and fc != 2
        amax = torch.empty(T, dtype=torch.float32, device=dev) if amax_in else None
        if amax_in:
            _row_amax_kernel[(T,)](src, src.stride(0), smooth if smooth is not None else dummy,
                                   main_mask if main_mask is not None else dummy, amax, T, K, KM,
                                   HAS_SMOOTH=smooth is not None, HAS_PERM=perm is not None, AMAX_BLOCK=ab,
                                   N_AMAX=triton.cdiv(K, ab), num_warps=4 if K <= 4096 else 8)
        _act_split_kernel[(T, nc)](
            src, src.stride(0), smooth if smooth is not None else dummy, sp if sp is not None else dummy,
            perm if perm is not None else dummy, main_mask if main_mask is not None else dummy,
            amax if amax is not None else dummy,
            data if data is not None else dummy, data.stride(0) if data is not None else 0,
            scales if scales is not None else dummy, scales.stride(0) if scales is not None else 0,
            grid if grid is not None else dummy, grid.stride(0) if grid is not None else 0,
            rowscale if rowscale is not None else dummy,
            outl if outl is not None else dummy, outl.stride(0) if outl is not None else 0,
            dbg if dbg is not None else dummy,
            T, K, KM, KP,
            FMT=fc, HAS_SMOOTH=smooth is not None, HAS_PERM=perm is not None, HAS_OUT=k_out > 0,
            WRITE_PACKED=write_packed, WRITE_GRID=write_grid, DEBUG=debug, CH=ch, NC=nc, AMAX_BLOCK=ab,
            N_AMAX=triton.cdiv(K, ab), AMAX_IN=amax_in, num_warps=num_warps or nw)
        return QAct(fmt, T, KM, KP, data, scales, rowscale, grid, outl, dbg)
    if chunk is None and KB <= MAX_ROW:
        # v4: one program per row, the whole row in registers, one read (see _act_row_kernel)
        dummy = rowscale if rowscale is not None else data
        if smooth is not None and perm is not None and smooth_perm is None:
            smooth_perm = permuted_smooth(smooth, perm)
        sp = None if smooth is None else (smooth if perm is None else smooth_perm)   # None: applied by the rotation
        _act_row_kernel[(triton.cdiv(T, rows),)](
            src, src.stride(0), sp if sp is not None else dummy, perm if perm is not None else dummy,
            data if data is not None else dummy, data.stride(0) if data is not None else 0,
            scales if scales is not None else dummy, scales.stride(0) if scales is not None else 0,
            grid if grid is not None else dummy, grid.stride(0) if grid is not None else 0,
            rowscale if rowscale is not None else dummy,
            outl if outl is not None else dummy, outl.stride(0) if outl is not None else 0,
            dbg if dbg is not None else dummy,
            T, K, KM, KP,
            FMT=fc, HAS_SMOOTH=smooth is not None, HAS_PERM=perm is not None, HAS_OUT=k_out > 0,
            WRITE_PACKED=write_packed, WRITE_GRID=write_grid, DEBUG=debug, KB=KB, ROWS=rows,
            num_warps=num_warps or row_warps(KB * rows))
        return QAct(fmt, T, KM, KP, data, scales, rowscale, grid, outl, dbg)
    if perm is not None and main_mask is None:
        main_mask = main_source_mask(perm, KM)
    chunk, amax_block, num_warps = _act_tiles(T, K, KP, rows, chunk, num_warps)
    n_main = triton.cdiv(KP, chunk)
    dummy = rowscale if rowscale is not None else data
    _act_quant_kernel[(triton.cdiv(T, rows), n_main + (1 if k_out else 0))](
        src, src.stride(0), smooth if smooth is not None else dummy, perm if perm is not None else dummy,
        main_mask if main_mask is not None else dummy,
        data if data is not None else dummy, data.stride(0) if data is not None else 0,
        scales if scales is not None else dummy, scales.stride(0) if scales is not None else 0,
        grid if grid is not None else dummy, grid.stride(0) if grid is not None else 0,
        rowscale if rowscale is not None else dummy,
        outl if outl is not None else dummy, outl.stride(0) if outl is not None else 0,
        dbg if dbg is not None else dummy,
        T, K, KM, KP,
        FMT=fc, HAS_SMOOTH=smooth is not None, HAS_PERM=perm is not None, HAS_OUT=k_out > 0,
        WRITE_PACKED=write_packed, WRITE_GRID=write_grid, DEBUG=debug, AMAX_BLOCK=amax_block,
        N_AMAX=triton.cdiv(K, amax_block), CHUNK=chunk,
        ROWS=rows, num_warps=num_warps,
    )
    return QAct(fmt, T, KM, KP, data, scales, rowscale, grid, outl, dbg)


def permuted_smooth(smooth: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """fp32 [K]: smooth[perm] (the row kernel reads its divisors in the transformed order, coalesced)."""
    return smooth.float().index_select(0, perm.long()).contiguous()


def main_source_mask(perm: torch.Tensor, km: int) -> torch.Tensor:
    """uint8 [K]: 1 at the source columns perm[:km] (those that feed the quantized main part), 0 at the outliers'."""
    m = torch.zeros(perm.shape[0], dtype=torch.uint8, device=perm.device)
    m[perm[:km].long()] = 1
    return m


MAX_ROW = 16384            # the row kernel holds this many (padded) columns of one row in registers


def row_warps(elems: int) -> int:
    """Warps of a row-kernel program: ~16 elements of each row tensor per thread, 4..16 warps."""
    return max(4, min(16, elems // 512))


DEFAULT_KERNEL = "row"     # what the interpreter and an explicit chunk / width run


def measured_default(T: int, KB: int) -> tuple[str, Optional[int]]:
    """(kernel, warps) on a GPU: the per-shape winners of benchmarks/bench_act.py on an H100 (run s13-r2,
    docs/kernel-notes.md "v5 measured"; NVFP4 us, the default before -> this): up to 1024 columns the row kernel at 8
    warps (32 x 1024 3.84 -> 3.45, 98 x 1024 3.96 -> 3.53); up to 4096 columns 16 warps, as the split kernel for up to
    64 tokens (32 x 3072 8.40 -> 5.59) and the row kernel above (98 x 3072 8.57 -> 7.01, 128 x 3072 8.71 -> 7.14,
    294 x 3072 17.60 -> 14.58); wider rows the row kernel's own width (16 warps; no variant was faster)."""
    if KB <= 1024:
        return "row", 8
    if KB <= 4096:
        return ("split" if T <= 64 else "row"), 16
    return "row", None
SPLIT_TARGET = 264         # the split kernel aims at >= 2 programs per SM of an H100 (132 SMs) ...
SPLIT_MAX_NC = 4           # ... with at most this many chunks per row (each re-reads the row for the amax)
SPLIT_MIN_CH = 256


def split_tiles(T: int, K: int, KP: int, chunk: Optional[int] = None):
    """(CH, NC, num_warps, AMAX_BLOCK) of _act_split_kernel: NC = ceil(SPLIT_TARGET / T) chunks per row (1 .. 
    SPLIT_MAX_NC), CH the power of two that covers the row's K (and KP) columns in NC chunks (an explicit chunk
    overrides it), ~4 elements of the chunk per thread (4 .. 16 warps); the amax pass loads AMAX_BLOCK columns at
    a time."""
    W = max(K, KP)
    if chunk is None:
        want = max(1, min(SPLIT_MAX_NC, -(-SPLIT_TARGET // max(T, 1))))
        chunk = max(SPLIT_MIN_CH, triton.next_power_of_2(-(-W // want)))
        chunk = min(chunk, triton.next_power_of_2(max(W, 16)))
    if chunk < 16 or chunk & (chunk - 1):
        raise ValueError(f"act_quant: split chunk {chunk} must be a power of two >= 16")
    nc = -(-W // chunk)
    nw = max(4, min(16, chunk // 128))
    ab = min(triton.next_power_of_2(max(K, 16)), 2048 if not _INTERP else 512)
    while ab > 256 and K % ab and K > ab:     # no padded amax loads where a smaller power of two divides K (3072)
        ab //= 2
    return chunk, nc, nw, ab


TARGET_PROGRAMS = 132      # one program per SM of an H100 at least: more chunks per row would re-read the row more
MAX_CHUNK = 8192
MAX_AMAX_BLOCK = 2048


def _act_tiles(T: int, K: int, KP: int, rows: int, chunk: Optional[int], num_warps: Optional[int]):
    """(chunk, amax_block, num_warps): the column chunk of one program, chosen so that T x (KP / chunk) programs
    cover the GPU's SMs (few tokens: several chunks per row; many tokens: one chunk per row; every chunk re-reads its
    row for the amax, so no more chunks than that), a power of two >= 16; the amax load width."""
    if chunk is None:
        want = max(1, min(-(-TARGET_PROGRAMS // max(T // rows, 1)), KP // 512))
        chunk = min(MAX_CHUNK, max(16, triton.next_power_of_2(-(-KP // want))))
        if _INTERP:
            chunk = min(chunk, 512)
    amax_block = min(triton.next_power_of_2(max(K, 16)), MAX_AMAX_BLOCK)
    if num_warps is None:
        num_warps = 8 if chunk * rows >= 4096 else 4
    return chunk, amax_block, num_warps
