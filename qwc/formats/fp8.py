"""FP8 E4M3 (torch.float8_e4m3fn), saturating, with an fp32 scale per slice. Bit-exact specification.

Semantics of ``axis``: it names the dim(s) REDUCED when computing the amax, i.e. one scale per slice along the
remaining dims (the scale keeps the reduced dims with size 1, so it broadcasts against x):

* activations x [tokens, K] per token:        quantize(x, axis=-1)  -> scale [tokens, 1]
* weights W [N, K] per output channel (row):   quantize(W, axis=-1)  -> scale [N, 1]
* per-tensor:                                  quantize(x, axis=None) -> scale of shape [1]*x.dim()

Math (fp32)::

    amax  = amax(|x|, dim=axis, keepdim=True)
    scale = amax / 448.0            ; where scale == 0 (all-zero slice, or amax so tiny that amax/448 underflows)
                                    ; scale = 1.0 -- the slice then quantizes to exact zeros
    data  = clamp(x / scale, -448, 448).to(float8_e4m3fn)     # torch's RNE cast of the clamped value
    dequantize = data.float() * scale

Values beyond 448*scale (only possible with an explicit ``scale``) saturate to +-448. NaN/Inf input is a FormatError.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import torch

from qwc.errors import FormatError
from qwc.finite import all_finite

E4M3_MAX = 448.0
ZERO_SLICE_SCALE = 1.0

Axis = Union[None, int, Sequence[int]]


def _nm(name: Optional[str]) -> str:
    return f" (tensor {name!r})" if name else ""


def _prepare(x: torch.Tensor, name: Optional[str], what: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise FormatError(f"fp8.{what}: expected a torch.Tensor{_nm(name)}, got {type(x).__name__}")
    if not x.is_floating_point() or x.dtype in (torch.float8_e4m3fn, torch.float8_e5m2):
        raise FormatError(f"fp8.{what}: expected fp32/bf16/fp16 input{_nm(name)}, got dtype {x.dtype} shape {tuple(x.shape)}")
    xf = x.float()
    if not all_finite(xf):
        raise FormatError(f"fp8.{what}: NaN or Inf in input of shape {tuple(x.shape)}{_nm(name)}")
    return xf


def _dims(x: torch.Tensor, axis: Axis, name: Optional[str]):
    if axis is None:
        return tuple(range(x.dim()))
    axes = (axis,) if isinstance(axis, int) else tuple(axis)
    out = []
    for a in axes:
        if not isinstance(a, int) or not -max(x.dim(), 1) <= a < max(x.dim(), 1) or x.dim() == 0:
            raise FormatError(f"fp8: axis {axis!r} out of range for shape {tuple(x.shape)}{_nm(name)}")
        out.append(a % x.dim())
    return tuple(sorted(set(out)))


def compute_scale(x: torch.Tensor, axis: Axis = -1, name: Optional[str] = None) -> torch.Tensor:
    """The fp32 scale amax/448 (1.0 where that is 0), keepdim over the reduced ``axis``."""
    xf = _prepare(x, name, "compute_scale")
    return _scale(xf, axis, name)


def _scale(xf: torch.Tensor, axis: Axis, name: Optional[str]) -> torch.Tensor:
    dims = _dims(xf, axis, name)
    if any(xf.shape[d] == 0 for d in dims):
        raise FormatError(f"fp8: empty reduction dim (axis {axis!r}) in shape {tuple(xf.shape)}{_nm(name)}")
    if xf.dim() == 0:
        amax = xf.abs()
    else:
        amax = torch.amax(xf.abs(), dim=dims, keepdim=True)
    scale = amax / E4M3_MAX
    return torch.where(scale == 0, torch.ones_like(scale) * ZERO_SLICE_SCALE, scale)


def _cast(xf: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return torch.clamp(xf / scale, -E4M3_MAX, E4M3_MAX).to(torch.float8_e4m3fn)


@dataclass
class FP8Tensor:
    data: torch.Tensor   # float8_e4m3fn, same shape as the input
    scale: torch.Tensor  # fp32, broadcastable to data
    name: Optional[str] = None

    @property
    def shape(self) -> torch.Size:
        return self.data.shape

    def dequantize(self) -> torch.Tensor:
        return self.data.to(torch.float32) * self.scale


def _resolve_scale(xf, axis, scale, name):
    if scale is None:
        return _scale(xf, axis, name)
    s = torch.as_tensor(scale, dtype=torch.float32, device=xf.device)
    if not bool(torch.isfinite(s).all()) or bool((s <= 0).any()):
        raise FormatError(f"fp8: explicit scale must be finite and > 0{_nm(name)} (input shape {tuple(xf.shape)})")
    try:
        torch.broadcast_shapes(s.shape, xf.shape)
    except RuntimeError:
        raise FormatError(f"fp8: scale shape {tuple(s.shape)} does not broadcast to input shape {tuple(xf.shape)}{_nm(name)}") from None
    return s


def quantize(x: torch.Tensor, axis: Axis = -1, name: Optional[str] = None, scale: Optional[torch.Tensor] = None) -> FP8Tensor:
    """Quantize to float8_e4m3fn with amax over ``axis`` (see module docstring). ``scale`` overrides the computed
    scale (static / calibrated scaling); values beyond 448*scale then saturate."""
    xf = _prepare(x, name, "quantize")
    s = _resolve_scale(xf, axis, scale, name)
    return FP8Tensor(_cast(xf, s), s, name)


def quantize_dequantize(x: torch.Tensor, axis: Axis = -1, name: Optional[str] = None,
                        scale: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Fake-quant (fp32): identical to ``quantize(x, axis).dequantize()``."""
    xf = _prepare(x, name, "quantize_dequantize")
    s = _resolve_scale(xf, axis, scale, name)
    return _cast(xf, s).to(torch.float32) * s
