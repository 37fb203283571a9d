"""Run-time activation quantizers (the numerics the emulator defines and every kernel must reproduce).

Activations are quantized per token (per row of the [tokens, K] input): FP8 E4M3 with one scale per token, and NVFP4
with its two-level scale where the FP32 second-level scale is also per token (amax_row / (448 * 6)), so that
episodes batched together in a closed-loop evaluation never change each other's numerics.
"""
from __future__ import annotations

import torch

from ..errors import FormatError
from . import bf16, e2m1, fp8, intq, nvfp4


def nvfp4_row_scales(x2: torch.Tensor) -> torch.Tensor:
    """Per-row second-level scale [T, 1]: amax/(448*6); 1.0 for an all-zero row; at least nvfp4.PTS_MIN."""
    return _row_scales_from_amax(x2.abs().amax(dim=-1, keepdim=True))


def _row_scales_from_amax(amax: torch.Tensor) -> torch.Tensor:
    pts = (amax / (nvfp4.E4M3_MAX * nvfp4.E2M1_MAX)).clamp_min(nvfp4.PTS_MIN)
    return torch.where(amax == 0, torch.full_like(pts, nvfp4.ZERO_TENSOR_PTS), pts)


def _block_amax(xf: torch.Tensor) -> torch.Tensor:
    """nvfp4.block_amax(xf) (a max is exact in any order; NaN propagates through both), as one 16-wide max pool: about
    twice as fast on the CPU as the amax over a trailing dim of 16. Under autograd (and for no rows) the amax itself."""
    if xf.requires_grad or xf.numel() == 0:
        return nvfp4.block_amax(xf)
    k = xf.shape[-1]
    pooled = torch.max_pool1d(xf.abs().reshape(1, xf.numel() // k, k), nvfp4.BLOCK, nvfp4.BLOCK)
    return pooled.reshape(*xf.shape[:-1], k // nvfp4.BLOCK)


def nvfp4_rows(x2: torch.Tensor, name: str | None = None) -> torch.Tensor:
    """Fake-quant of x2 [T, K] to NVFP4 with per-row second-level scales; equals, row by row,
    nvfp4.quantize(row, per_tensor_scale=nvfp4_row_scales(row)).dequantize()."""
    xf = nvfp4._prepare(x2, name, "activation", check_finite=False)
    # the emulator's hot path: one absmax pass serves the block scales, the row scales and the NaN / Inf check (both
    # propagate through amax), instead of a separate isfinite pass over the whole input
    max_abs = _block_amax(xf)
    amax = max_abs.amax(dim=-1, keepdim=True)
    if not bool(torch.isfinite(amax).all()):
        raise nvfp4.non_finite("activation", x2, name)
    pts = _row_scales_from_amax(amax)
    if xf.requires_grad:    # the composition the fast path below inlines (no in-place steps under autograd)
        s8, data = nvfp4._scale_and_data(xf, pts, max_abs)
        return (e2m1.round_to_grid(data) * (pts * s8.to(torch.float32)).unsqueeze(-1)).reshape(xf.shape)
    # nvfp4._scale_and_data and e2m1.round_to_grid inlined, op for op, minus what cannot change a bit here: the E4M3
    # scales are widened once, the grid's saturation is skipped (the data is clamped to +-6 already), 0.5 * 2**23 is
    # folded into one power-of-two factor (exact), and the elementwise steps run in place on the fresh data tensor
    blocks = xf.reshape(*xf.shape[:-1], xf.shape[-1] // nvfp4.BLOCK, nvfp4.BLOCK)
    s8f = torch.clamp(max_abs / nvfp4.E2M1_MAX / pts, min=nvfp4.E4M3_TINY,
                      max=nvfp4.E4M3_MAX).to(torch.float8_e4m3fn).to(torch.float32)
    data = (blocks * ((1.0 / pts) / s8f).unsqueeze(-1)).clamp_(-nvfp4.E2M1_MAX, nvfp4.E2M1_MAX)
    mag = data.abs()
    m = torch.clamp_min((mag.view(torch.int32) & 0x7F800000).view(torch.float32) * 4194304.0, 4194304.0)
    vals = torch.copysign(mag.add_(m).sub_(m), data, out=data)
    return vals.mul_((pts * s8f).unsqueeze(-1)).reshape(xf.shape)


def fake_quant(x2: torch.Tensor, fmt: str, name: str | None = None, clip_ratio: float = 1.0) -> torch.Tensor:
    """Quantize-dequantize activations x2 [T, K] (fp32) in ``fmt``; fp32 out. ``clip_ratio`` (< 1 only for
    int4_g128, Atom's activation clipping) scales the per-group absmax before the scale is taken."""
    if clip_ratio != 1.0 and fmt != "int4_g128":
        raise FormatError(f"activation clip ratio {clip_ratio} applies to int4_g128 only, not {fmt!r}"
                          f"{f' ({name})' if name else ''}")
    if fmt == "fp32":
        return x2
    if fmt == "bf16":
        return bf16.quantize_dequantize(x2, name=name)
    if fmt == "nvfp4":
        return nvfp4_rows(x2, name)
    if fmt == "fp8_e4m3":
        return fp8.quantize_dequantize(x2, axis=-1, name=name)
    if fmt == "int8":
        return intq.quantize_dequantize(x2, bits=8, group_size=None, axis=-1, name=name)
    if fmt == "int4_g128":
        return intq.quantize_dequantize(x2, bits=4, group_size=128, axis=-1, clip_ratio=clip_ratio, name=name)
    raise FormatError(f"unknown activation format {fmt!r} for {name or 'tensor'}")
