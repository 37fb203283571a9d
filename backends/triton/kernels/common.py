"""Shared @triton.jit helpers: exact scalar encodings (bit-identical to qwc.formats), NVFP4 / FP8 tile decoding, and the
split-K epilogue (deterministic serial reduction, BF16 outlier product, bias).

Every conversion whose rounding matters is written out in integer / fp32 arithmetic instead of a dtype cast, because
the Triton CPU interpreter's casts are not IEEE: fp32 -> float8e4nv neither saturates nor carries a mantissa overflow
into the exponent (1.9995 -> 1.0), and fp32 -> bf16 truncates. The helpers below are exact on both the interpreter and
the GPU, so one code path is tested everywhere. Widening casts (e4m3 -> fp16/fp32, fp16 -> fp32) are exact in both.
"""
from __future__ import annotations

import triton
import triton.language as tl

# -------------------------------------------------------------------------------------------- exact encodings


@triton.jit
def e4m3_round(x):
    """fp32 x with |x| <= 448 -> (value, bits): RNE onto the float8_e4m3fn grid, subnormals (spacing 2**-9) included,
    sign (and -0) kept. value is the exact fp32 of the e4m3 number; bits is its uint8 encoding (torch's cast)."""
    a = tl.abs(x)
    p = (a.to(tl.int32, bitcast=True) & 0x7F800000).to(tl.float32, bitcast=True)
    m = tl.maximum(p * 0.125, 0.001953125) * 8388608.0
    r = (a + m) - m
    rb = r.to(tl.int32, bitcast=True)
    code = tl.where(r >= 0.015625, (rb >> 20) - 960, (r * 512.0).to(tl.int32))
    neg = (x.to(tl.int32, bitcast=True) >> 31) != 0
    bits = (code | tl.where(neg, 0x80, 0)).to(tl.uint8)
    value = tl.where(neg, -r, r)
    return value, bits


@triton.jit
def e2m1_round(d):
    """fp32 d with |d| <= 6 -> (signed grid value fp32, 4-bit code uint8): RNE, ties to even, the sign bit of d
    (so -0 -> code 8), exactly qwc.formats.e2m1.encode / round_to_grid (same magic-number rounding)."""
    a = tl.abs(d)
    p = (a.to(tl.int32, bitcast=True) & 0x7F800000).to(tl.float32, bitcast=True)
    m = tl.maximum(p * 0.5, 0.5) * 8388608.0
    r = (a + m) - m
    mag = tl.where(r < 2.0, r * 2.0, tl.where(r < 5.0, r + 2.0, 7.0)).to(tl.int32)
    neg = (d.to(tl.int32, bitcast=True) >> 31) != 0
    code = (mag | tl.where(neg, 8, 0)).to(tl.uint8)
    value = tl.where(neg, -r, r)
    return value, code


@triton.jit
def f32_to_bf16_rne(x):
    """fp32 -> bf16, round to nearest even (torch's cast) for finite x; the interpreter's own cast truncates."""
    b = x.to(tl.uint32, bitcast=True)
    r = b + 0x7FFF + ((b >> 16) & 1)
    return (r >> 16).to(tl.uint16).to(tl.bfloat16, bitcast=True)


# -------------------------------------------------------------------------------------------- tile decoding


@triton.jit
def unpack_nibbles(p, R: tl.constexpr, C: tl.constexpr):
    """packed uint8 [R, C//2] -> codes uint8 [R, C]; element 2i is the LOW nibble of byte i."""
    lo = p & 0xF
    hi = p >> 4
    return tl.reshape(tl.join(lo, hi), (R, C))


@triton.jit
def e2m1_codes_to_f16(c):
    """4-bit codes -> fp16 of (e2m1 value * 2**-6), exact: the code's 3 magnitude bits placed at the e4m3 exponent-low /
    mantissa-high positions give exactly e2m1 * 2**-6 (code 1 = 0.5 becomes the e4m3 subnormal 2**-7)."""
    b = (((c & 8) << 4) | ((c & 7) << 2)).to(tl.uint8)
    return b.to(tl.float8e4nv, bitcast=True).to(tl.float16)


_E2M1X8_ASM = tl.constexpr("""
{
.reg .b32 t0, t1, el, eh;
.reg .b16 l0, l1, h0, h1;
shl.b32 t0, $4, 4;
and.b32 t0, t0, 0x80808080;
shl.b32 t1, $4, 2;
and.b32 t1, t1, 0x1C1C1C1C;
or.b32 el, t0, t1;
shr.b32 t1, $4, 2;
and.b32 t1, t1, 0x1C1C1C1C;
and.b32 t0, $4, 0x80808080;
or.b32 eh, t0, t1;
mov.b32 {l0, l1}, el;
mov.b32 {h0, h1}, eh;
cvt.rn.f16x2.e4m3x2 $0, l0;
cvt.rn.f16x2.e4m3x2 $1, l1;
cvt.rn.f16x2.e4m3x2 $2, h0;
cvt.rn.f16x2.e4m3x2 $3, h1;
}
""")


@triton.jit
def e2m1_bytes_to_f16_asm(p):
    """GPU (sm_89+) fast path of unpack_nibbles + e2m1_codes_to_f16: packed bytes -> (low-nibble values, high-nibble
    values) as fp16 * 2**-6, 4 bytes per 32-bit register: the nibbles become e4m3 bytes with word-wide shifts / masks
    (5 logic ops per 8 elements) and cvt.rn.f16x2.e4m3x2 converts two at a time. Exact, same values as the portable
    path (the GPU tests compare both)."""
    return tl.inline_asm_elementwise(_E2M1X8_ASM, "=r,=r,=r,=r,r", [p], dtype=(tl.float16, tl.float16),
                                     is_pure=True, pack=4)


@triton.jit
def nvfp4_tile(p, s, R: tl.constexpr, C: tl.constexpr, OUT_BF16: tl.constexpr, FAST: tl.constexpr = False):
    """Decode one NVFP4 tile WITHOUT its fp32 second-level scale: packed [R, C//2] uint8 and e4m3 block-scale bits
    [R, C//16] uint8 -> [R, C] fp16 (or bf16) holding e2m1 * block_scale EXACTLY (<= 6 significant bits, magnitude in
    [2**-10, 2688]: representable in both fp16 and bf16). FAST: the inline-PTX nibble decoder (GPU only)."""
    if FAST:
        lo, hi = e2m1_bytes_to_f16_asm(p)
        v = tl.reshape(tl.join(lo, hi), (R, C))                                        # e2m1 * 2**-6
    else:
        v = e2m1_codes_to_f16(unpack_nibbles(p, R, C))                                 # e2m1 * 2**-6
    sf = (s.to(tl.float8e4nv, bitcast=True).to(tl.float32) * 64.0).to(tl.float16)     # block scale * 2**6 (exact)
    v = tl.reshape(v, (R, C // 16, 16)) * tl.reshape(sf, (R, C // 16, 1))
    v = tl.reshape(v, (R, C))
    if OUT_BF16:
        v = v.to(tl.float32).to(tl.bfloat16)   # exact values: no rounding happens
    return v


@triton.jit
def fp8_tile(b, OUT_BF16: tl.constexpr):
    """e4m3 bits (uint8) -> fp16 / bf16, exact."""
    f = b.to(tl.float8e4nv, bitcast=True)
    if OUT_BF16:
        return f.to(tl.float32).to(tl.bfloat16)
    return f.to(tl.float16)


@triton.jit
def mma16(w, a_t, acc, DOT_F32: tl.constexpr):
    """acc + w @ a_t for fp16/bf16 operands. DOT_F32 (the CPU interpreter, whose bf16 tl.dot multiplies raw bits):
    upcast to fp32 first, which computes the same exact products."""
    if DOT_F32:
        return tl.dot(w.to(tl.float32), a_t.to(tl.float32), acc, input_precision="ieee")
    return tl.dot(w, a_t, acc)


# -------------------------------------------------------------------------------------------- epilogue


@triton.jit
def _finish(acc, offs_n, offs_t, N, T, y_ptr, stride_yt, colscale_ptr, rowscale_ptr,
            xo_ptr, stride_xot, wo_ptr, stride_won, KOUT, bias_ptr,
            HAS_ROWSCALE: tl.constexpr, HAS_OUT: tl.constexpr, HAS_BIAS: tl.constexpr,
            KO_BLOCK: tl.constexpr, OUT_KIND: tl.constexpr, DOT_F32: tl.constexpr, LEAN: tl.constexpr = False):
    """acc [BN, BT] fp32 (transposed: weight rows x tokens) -> y[t, n] = acc * colscale[n] * rowscale[t]
    + (bf16 outliers x_o[t, :] . w_o[n, :]) + bias[n], stored in the output dtype (OUT_KIND 0 fp32, 1 bf16, 2 fp16).
    LEAN: the outlier products accumulate straight onto the scaled accumulator (one [BN, BT] fp32 tile live instead of
    two: the register peak of the whole kernel); the same exact products, only the fp32 summation order differs."""
    n_mask = offs_n < N
    t_mask = offs_t < T
    cs = tl.load(colscale_ptr + offs_n, mask=n_mask, other=0.0)
    if HAS_ROWSCALE:
        rs = tl.load(rowscale_ptr + offs_t, mask=t_mask, other=0.0)
        acc = acc * (cs[:, None] * rs[None, :])
    else:
        acc = acc * cs[:, None]
    if HAS_OUT and LEAN:
        for k0 in range(0, KOUT, KO_BLOCK):
            ok = k0 + tl.arange(0, KO_BLOCK)
            wo = tl.load(wo_ptr + offs_n[:, None] * stride_won + ok[None, :],
                         mask=n_mask[:, None] & (ok[None, :] < KOUT), other=0.0)
            xo = tl.load(xo_ptr + offs_t[:, None] * stride_xot + ok[None, :],
                         mask=t_mask[:, None] & (ok[None, :] < KOUT), other=0.0)
            acc = mma16(wo, tl.trans(xo), acc, DOT_F32)
    elif HAS_OUT:
        out = tl.zeros_like(acc)
        for k0 in range(0, KOUT, KO_BLOCK):
            ok = k0 + tl.arange(0, KO_BLOCK)
            wo = tl.load(wo_ptr + offs_n[:, None] * stride_won + ok[None, :],
                         mask=n_mask[:, None] & (ok[None, :] < KOUT), other=0.0)
            xo = tl.load(xo_ptr + offs_t[:, None] * stride_xot + ok[None, :],
                         mask=t_mask[:, None] & (ok[None, :] < KOUT), other=0.0)
            out = mma16(wo, tl.trans(xo), out, DOT_F32)
        acc = acc + out
    if HAS_BIAS:
        b = tl.load(bias_ptr + offs_n, mask=n_mask, other=0.0)
        acc = acc + b[:, None]
    ptrs = y_ptr + offs_t[None, :] * stride_yt + offs_n[:, None]
    mask = n_mask[:, None] & t_mask[None, :]
    if OUT_KIND == 1:
        tl.store(ptrs, f32_to_bf16_rne(acc), mask=mask)
    elif OUT_KIND == 2:
        tl.store(ptrs, acc.to(tl.float16), mask=mask)
    else:
        tl.store(ptrs, acc, mask=mask)


@triton.jit
def splitk_epilogue(acc, pid_n, pid_t, pid_k, num_t_tiles, offs_n, offs_t, N, T,
                    y_ptr, stride_yt, colscale_ptr, rowscale_ptr, xo_ptr, stride_xot, wo_ptr, stride_won, KOUT,
                    bias_ptr, ws_ptr, cnt_ptr,
                    HAS_ROWSCALE: tl.constexpr, HAS_OUT: tl.constexpr, HAS_BIAS: tl.constexpr,
                    KO_BLOCK: tl.constexpr, OUT_KIND: tl.constexpr, SPLIT_K: tl.constexpr,
                    DOT_F32: tl.constexpr, LEAN: tl.constexpr = False):
    """SPLIT_K == 1: finish directly. Otherwise every split stores its fp32 partial into ws[split, t, n]; the LAST
    split to arrive at the tile's counter (acq_rel atomic after a CTA barrier) sums the partials in the fixed order
    0..SPLIT_K-1 (deterministic: bitwise the same result whichever split arrives last), finishes, and resets the counter
    to 0 so the next launch / CUDA-graph replay starts clean. No host synchronisation.
    LEAN (the swap kernel): the reducer reads its own partial back too (the value it stored: bitwise the same sum in the
    same order) so that its accumulator is dead after the store, and _finish runs LEAN: one [BN, BT] fp32 tile live."""
    if SPLIT_K == 1:
        _finish(acc, offs_n, offs_t, N, T, y_ptr, stride_yt, colscale_ptr, rowscale_ptr,
                xo_ptr, stride_xot, wo_ptr, stride_won, KOUT, bias_ptr,
                HAS_ROWSCALE, HAS_OUT, HAS_BIAS, KO_BLOCK, OUT_KIND, DOT_F32, LEAN)
    else:
        mask = (offs_n[:, None] < N) & (offs_t[None, :] < T)
        wptrs = ws_ptr + offs_t[None, :] * N + offs_n[:, None]
        tl.store(wptrs + pid_k * T * N, acc, mask=mask)
        tl.debug_barrier()
        tile = pid_n * num_t_tiles + pid_t
        old = tl.atomic_add(cnt_ptr + tile, 1, sem="acq_rel", scope="gpu")
        if old == SPLIT_K - 1:
            # the partials in the fixed order 0..SPLIT_K-1; this program's own one from its registers (the same
            # value it stored), so the reduction reads SPLIT_K - 1 partials, not SPLIT_K
            tot = tl.zeros_like(acc)
            for s in tl.static_range(SPLIT_K):
                if pid_k == s and not LEAN:
                    tot += acc
                else:
                    tot += tl.load(wptrs + s * T * N, mask=mask, other=0.0, cache_modifier=".cg")
            _finish(tot, offs_n, offs_t, N, T, y_ptr, stride_yt, colscale_ptr, rowscale_ptr,
                    xo_ptr, stride_xot, wo_ptr, stride_won, KOUT, bias_ptr,
                    HAS_ROWSCALE, HAS_OUT, HAS_BIAS, KO_BLOCK, OUT_KIND, DOT_F32, LEAN)
            tl.atomic_xchg(cnt_ptr + tile, 0, sem="relaxed", scope="gpu")
