"""Fused per-token activation quantizer: (online Hadamard) -> / smoothing -> permutation -> main / outlier split ->
NVFP4 (packed codes + e4m3 block scales + per-token fp32 scale) or FP8 E4M3 per token or BF16, plus the BF16 outlier
columns. One program per token row (ROWS rows in the interpreter); no host synchronisation (CUDA-graph capturable).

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
def _act_quant_kernel(
    x_ptr, stride_x, scratch_ptr, hbt_ptr, smooth_ptr, perm_ptr,
    q_ptr, stride_q, sc_ptr, stride_sc, g_ptr, stride_g, rs_ptr, xo_ptr, stride_xo, dbg_ptr,
    T, K, KM, KP, inv_sqrt_n,
    FMT: tl.constexpr, ROT: tl.constexpr, HM: tl.constexpr, M_PAD: tl.constexpr, P: tl.constexpr,
    LOGP: tl.constexpr, HAS_SMOOTH: tl.constexpr, HAS_PERM: tl.constexpr, HAS_OUT: tl.constexpr,
    WRITE_PACKED: tl.constexpr, WRITE_GRID: tl.constexpr, DEBUG: tl.constexpr, CHUNK: tl.constexpr,
    ROWS: tl.constexpr,
):
    rows = tl.program_id(0).to(tl.int64) * ROWS + tl.arange(0, ROWS)
    rmask = rows < T

    # ---- stage A (ROWS == 1): online Hadamard (x @ H_n) and smoothing into an fp32 scratch row -------------------
    if ROT:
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
        tl.store(scratch_ptr + row * K + idx, hv, mask=hmask)
        tl.debug_barrier()
        base = scratch_ptr
        row_off = rows * K
    else:
        base = x_ptr
        row_off = rows * stride_x
    APPLY_SMOOTH: tl.constexpr = HAS_SMOOTH and not ROT

    # ---- pass 1: per-token amax of the main part ----------------------------------------------------------------
    amax = tl.zeros((ROWS, CHUNK), dtype=tl.float32)
    for c0 in range(0, KM, CHUNK):
        j = c0 + tl.arange(0, CHUNK)
        v = _xt(base, row_off, rmask, smooth_ptr, perm_ptr, j, j < KM, APPLY_SMOOTH, HAS_PERM)
        amax = tl.maximum(amax, tl.abs(v))
    amax_r = tl.max(amax, axis=1)                                                   # [ROWS]

    # ---- pass 2: quantize -------------------------------------------------------------------------------------------
    if FMT == 0:
        pts = tl.maximum(tl.math.div_rn(amax_r, 2688.0), 7.52316384526264e-37)   # 2**-120 = nvfp4.PTS_MIN
        pts = tl.where(amax_r == 0.0, 1.0, pts)
        inv_pts = tl.math.div_rn(tl.full((ROWS,), 1.0, tl.float32), pts)
        tl.store(rs_ptr + rows, pts, mask=rmask)
        for c0 in range(0, KP, CHUNK):
            j = c0 + tl.arange(0, CHUNK)
            v = _xt(base, row_off, rmask, smooth_ptr, perm_ptr, j, j < KM, APPLY_SMOOTH, HAS_PERM)
            if DEBUG:
                tl.store(dbg_ptr + rows[:, None] * KP + j[None, :], v, mask=rmask[:, None] & (j[None, :] < KP))
            blk = tl.reshape(v, (ROWS, CHUNK // 16, 16))
            bamax = tl.max(tl.abs(blk), axis=2)                                      # [ROWS, CHUNK/16]
            sc = tl.math.div_rn(tl.math.div_rn(bamax, 6.0), pts[:, None])
            sc = tl.minimum(tl.maximum(sc, 0.015625), 448.0)
            s8v, s8b = e4m3_round(sc)
            recip = tl.math.div_rn(inv_pts[:, None] + tl.zeros_like(s8v), s8v)
            d = blk * recip[:, :, None]
            d = tl.minimum(tl.maximum(d, -6.0), 6.0)
            val, code = e2m1_round(d)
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
    elif FMT == 1:
        scale = tl.math.div_rn(amax_r, 448.0)
        scale = tl.where(scale == 0.0, 1.0, scale)
        tl.store(rs_ptr + rows, scale, mask=rmask)
        for c0 in range(0, KM, CHUNK):
            j = c0 + tl.arange(0, CHUNK)
            v = _xt(base, row_off, rmask, smooth_ptr, perm_ptr, j, j < KM, APPLY_SMOOTH, HAS_PERM)
            if DEBUG:
                tl.store(dbg_ptr + rows[:, None] * KP + j[None, :], v, mask=rmask[:, None] & (j[None, :] < KM))
            d = tl.minimum(tl.maximum(tl.math.div_rn(v, scale[:, None]), -448.0), 448.0)
            _, bits = e4m3_round(d)
            tl.store(q_ptr + rows[:, None] * stride_q + j[None, :], bits, mask=rmask[:, None] & (j[None, :] < KM))
    else:
        for c0 in range(0, KM, CHUNK):
            j = c0 + tl.arange(0, CHUNK)
            v = _xt(base, row_off, rmask, smooth_ptr, perm_ptr, j, j < KM, APPLY_SMOOTH, HAS_PERM)
            if DEBUG:
                tl.store(dbg_ptr + rows[:, None] * KP + j[None, :], v, mask=rmask[:, None] & (j[None, :] < KM))
            tl.store(q_ptr + rows[:, None] * stride_q + j[None, :], f32_to_bf16_rne(v),
                     mask=rmask[:, None] & (j[None, :] < KM))

    # ---- the BF16 outlier channels [KM, K) ----------------------------------------------------------------------
    if HAS_OUT:
        for c0 in range(KM, K, CHUNK):
            j = c0 + tl.arange(0, CHUNK)
            v = _xt(base, row_off, rmask, smooth_ptr, perm_ptr, j, j < K, APPLY_SMOOTH, HAS_PERM)
            tl.store(xo_ptr + rows[:, None] * stride_xo + (j[None, :] - KM), f32_to_bf16_rne(v),
                     mask=rmask[:, None] & (j[None, :] < K))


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
              rows: Optional[int] = None) -> QAct:
    """Quantize x2 [T, K] (fp32 / bf16 / fp16, rows contiguous) per token. ``km`` = K - k (outliers: the trailing k
    transformed channels). perm: int32 [K] (src index of each transformed channel); smooth: fp32 [K] (rotated coords)."""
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
        scales = torch.empty(T, KP // 16, dtype=u8, device=dev) if write_packed else None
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
    if chunk is None:
        chunk = 512 if KM >= 2048 else (256 if KM >= 256 else 64)
    if rows is None:
        rows = 1 if (rot or not _INTERP) else 16       # the interpreter pays per program: batch rows there
    assert rows == 1 or not rot
    if num_warps is None:
        num_warps = 8 if (K >= 4096 or (rot and M_PAD * P >= 4096)) else 4
    if T == 0:
        return QAct(fmt, T, KM, KP, data, scales, rowscale, grid, outl, dbg)
    dummy = rowscale if rowscale is not None else data
    _act_quant_kernel[(triton.cdiv(T, rows),)](
        x2, x2.stride(0), scratch if rot else dummy, rotation.hbt if rot else dummy,
        smooth if smooth is not None else dummy, perm if perm is not None else dummy,
        data if data is not None else dummy, data.stride(0) if data is not None else 0,
        scales if scales is not None else dummy, scales.stride(0) if scales is not None else 0,
        grid if grid is not None else dummy, grid.stride(0) if grid is not None else 0,
        rowscale if rowscale is not None else dummy,
        outl if outl is not None else dummy, outl.stride(0) if outl is not None else 0,
        dbg if dbg is not None else dummy,
        T, K, KM, KP, rotation.inv_sqrt_n if rot else 1.0,
        FMT=fc, ROT=rot, HM=HM, M_PAD=M_PAD, P=P, LOGP=max(P.bit_length() - 1, 0),
        HAS_SMOOTH=smooth is not None, HAS_PERM=perm is not None, HAS_OUT=k_out > 0,
        WRITE_PACKED=write_packed, WRITE_GRID=write_grid, DEBUG=debug, CHUNK=chunk, ROWS=rows, num_warps=num_warps,
    )
    return QAct(fmt, T, KM, KP, data, scales, rowscale, grid, outl, dbg)
