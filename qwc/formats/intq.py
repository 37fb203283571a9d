"""Symmetric integer fake-quant (INT4 group-128 for Atom-style recipes, INT8 per-channel / per-token for SmoothQuant).

``quantize_dequantize(x, bits, group_size=None, axis=-1, clip_ratio=1.0)``:

* ``group_size=None``: one scale per slice, amax reduced over ``axis`` (axis=-1: per token for activations
  [tokens, K], per output channel for weights [N, K]; axis=None: per tensor).
* ``group_size=g``: groups of g consecutive elements along the LAST dim (K % g != 0 is a FormatError);
  ``axis`` must then be -1 (or the last dim index).

Math (fp32): qmax = 2**(bits-1) - 1; scale = clip_ratio * amax / qmax (scale 1.0 where that is 0, i.e. an all-zero
slice/group, which then stays exactly zero); q = clamp(round_half_even(x / scale), -qmax - 1, qmax); out = q * scale.
"""

from __future__ import annotations

from typing import Optional

import torch

from qwc.errors import FormatError
from qwc.finite import all_finite


def _nm(name: Optional[str]) -> str:
    return f" (tensor {name!r})" if name else ""


def _scale_q(x: torch.Tensor, bits: int, clip_ratio: float, dims) -> torch.Tensor:
    if any(x.shape[d] == 0 for d in dims):
        raise FormatError(f"intq: empty reduction dim in shape {tuple(x.shape)}")
    qmax = 2 ** (bits - 1) - 1
    amax = torch.amax(x.abs(), dim=dims, keepdim=True) if x.dim() else x.abs()
    scale = amax * float(clip_ratio) / qmax
    scale = torch.where(scale == 0, torch.ones_like(scale), scale)
    q = torch.clamp(torch.round(x / scale), -qmax - 1, qmax)
    f32_max = torch.finfo(torch.float32).max   # qmax * (amax / qmax) can round past float32's max: saturate there
    return torch.clamp(q * scale, -f32_max, f32_max)


def quantize_dequantize(x: torch.Tensor, bits: int, group_size: Optional[int] = None, axis: Optional[int] = -1,
                        clip_ratio: float = 1.0, name: Optional[str] = None) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise FormatError(f"intq: expected a floating-point tensor{_nm(name)}, got {getattr(x, 'dtype', type(x).__name__)}")
    if not isinstance(bits, int) or not 2 <= bits <= 16:
        raise FormatError(f"intq: bits must be an int in [2, 16]{_nm(name)}, got {bits!r}")
    if not (0.0 < float(clip_ratio) <= 1.0):
        raise FormatError(f"intq: clip_ratio must be in (0, 1]{_nm(name)}, got {clip_ratio!r}")
    xf = x.float()
    if not all_finite(xf):
        raise FormatError(f"intq: NaN or Inf in input of shape {tuple(x.shape)}{_nm(name)}")
    if group_size is not None:
        if xf.dim() == 0:
            raise FormatError(f"intq: 0-dim tensor{_nm(name)} cannot be grouped")
        if axis is not None and axis not in (-1, xf.dim() - 1):
            raise FormatError(f"intq: grouping is along the last dim; got axis={axis} for shape {tuple(x.shape)}{_nm(name)}")
        if not isinstance(group_size, int) or group_size <= 0 or xf.shape[-1] % group_size != 0:
            raise FormatError(
                f"intq: last dim K={xf.shape[-1]} of shape {tuple(x.shape)}{_nm(name)} is not divisible by group_size {group_size}"
            )
        g = xf.reshape(*xf.shape[:-1], xf.shape[-1] // group_size, group_size)
        return _scale_q(g, bits, clip_ratio, (-1,)).reshape(xf.shape)
    if axis is None or xf.dim() == 0:
        dims = tuple(range(xf.dim()))
    else:
        if not -xf.dim() <= axis < xf.dim():
            raise FormatError(f"intq: axis {axis} out of range for shape {tuple(x.shape)}{_nm(name)}")
        dims = (axis % xf.dim(),)
    return _scale_q(xf, bits, clip_ratio, dims)


def int4_g128(x: torch.Tensor, clip_ratio: float = 1.0, name: Optional[str] = None) -> torch.Tensor:
    return quantize_dequantize(x, 4, group_size=128, clip_ratio=clip_ratio, name=name)


def int8_per_channel(x: torch.Tensor, axis: int = -1, clip_ratio: float = 1.0, name: Optional[str] = None) -> torch.Tensor:
    return quantize_dequantize(x, 8, group_size=None, axis=axis, clip_ratio=clip_ratio, name=name)
