"""NVFP4: E2M1 elements, one UE4M3 (float8_e4m3fn) scale per block of 16 along the LAST dim (the reduction dim K),
and one fp32 per-tensor scale. This module is the bit-exact specification every qwc backend must reproduce.

Math (identical, op for op, to ``torchao.prototype.mx_formats.nvfp4_tensor.nvfp4_quantize(x, 16, per_tensor_scale)``
in torchao 0.18, two-level branch; the test-suite checks codes, scales and packed bytes bit for bit)::

    x            = x.float()                                    # fp32, viewed as [..., K/16, 16]
    block_amax   = amax(|x|) over each block of 16              # fp32
    block_scale  = block_amax / 6.0                             # fp32 division
    s            = clamp(block_scale / per_tensor_scale, min=2**-6, max=448).to(float8_e4m3fn)
                   # min = torch.finfo(float8_e4m3fn).tiny (smallest NORMAL e4m3): e4m3 subnormal block
                   # scales are never produced; max = 448 (saturating). The cast is RNE.
    recip        = (1.0 / per_tensor_scale) / s.float()         # per block, fp32
    data         = clamp(x * recip, -6, 6)                      # fp32
    codes        = E2M1 RNE of data (sign kept: -0 -> code 8)   # see qwc.formats.e2m1
    packed       = two codes per byte, FIRST element in the LOW nibble

    dequantize   = decode(codes) * (per_tensor_scale * s.float())   # same order as torchao NVFP4Tensor.dequantize

Default per-tensor scale (``default_per_tensor_scale``): ``amax(|x|).float() / 2688.0`` (2688 = 448 * 6, torchao's
``per_tensor_amax_to_scale``), with two documented qwc conventions where torchao would produce NaN/Inf:

* all-zero tensor (amax == 0): per_tensor_scale = 1.0. Block scales are then 2**-6 (e4m3 byte 0x08), codes 0,
  and the dequantized tensor is exactly zero (+0 / -0 as the input's sign).
* tiny tensors: the scale is clamped below at PTS_MIN = 2**-120, so that ``(1/pts)/s`` (s >= 2**-6) stays finite.
  (torchao overflows to Inf for amax < ~1e-35.) Above that range the default equals torchao's exactly.

An explicit ``per_tensor_scale`` must be a finite scalar >= PTS_MIN (else FormatError). NaN/Inf input, a 0-dim
input, or K % 16 != 0 is a FormatError naming the shape (and the tensor name when given).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import torch

from qwc.errors import FormatError
from qwc.formats import e2m1
from qwc.finite import all_finite

BLOCK = 16
E4M3_MAX = 448.0
E4M3_TINY = float(torch.finfo(torch.float8_e4m3fn).tiny)  # 2**-6, smallest normal e4m3
E2M1_MAX = 6.0
PTS_MIN = 2.0 ** -120
ZERO_TENSOR_PTS = 1.0

ScaleLike = Union[None, float, torch.Tensor]


def _nm(name: Optional[str]) -> str:
    return f" (tensor {name!r})" if name else ""


def _prepare(x: torch.Tensor, name: Optional[str], what: str, check_finite: bool = True) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise FormatError(f"nvfp4.{what}: expected a torch.Tensor{_nm(name)}, got {type(x).__name__}")
    if not x.is_floating_point() or x.dtype in (torch.float8_e4m3fn, torch.float8_e5m2):
        raise FormatError(f"nvfp4.{what}: expected fp32/bf16/fp16 input{_nm(name)}, got dtype {x.dtype} shape {tuple(x.shape)}")
    if x.dim() == 0:
        raise FormatError(f"nvfp4.{what}: 0-dim tensor{_nm(name)} has no reduction dim; NVFP4 needs shape [..., K] with K % 16 == 0")
    if x.shape[-1] == 0:
        raise FormatError(f"nvfp4.{what}: empty reduction dim K=0 in shape {tuple(x.shape)}{_nm(name)}")
    if x.shape[-1] % BLOCK != 0:
        raise FormatError(
            f"nvfp4.{what}: last dim K={x.shape[-1]} of shape {tuple(x.shape)}{_nm(name)} is not divisible by the block size 16"
        )
    xf = x.float().contiguous()
    if check_finite and not all_finite(xf):
        raise non_finite(what, x, name)
    return xf


def non_finite(what: str, x: torch.Tensor, name: Optional[str]) -> FormatError:
    return FormatError(f"nvfp4.{what}: NaN or Inf in input of shape {tuple(x.shape)}{_nm(name)}")


def default_per_tensor_scale(x: torch.Tensor) -> torch.Tensor:
    """amax(|x|)/(448*6) as an fp32 0-dim tensor (1.0 for an all-zero tensor, clamped below at PTS_MIN)."""
    if x.numel() == 0:  # no rows: nothing to scale
        return torch.tensor(ZERO_TENSOR_PTS, dtype=torch.float32, device=x.device)
    amax = x.detach().abs().amax().to(torch.float32)
    if float(amax) == 0.0:
        return torch.tensor(ZERO_TENSOR_PTS, dtype=torch.float32, device=x.device)
    pts = amax / (E4M3_MAX * E2M1_MAX)
    if float(pts) < PTS_MIN:
        pts = torch.tensor(PTS_MIN, dtype=torch.float32, device=x.device)
    return pts


def _resolve_pts(x: torch.Tensor, per_tensor_scale: ScaleLike, name: Optional[str]) -> torch.Tensor:
    if per_tensor_scale is None:
        return default_per_tensor_scale(x)
    pts = torch.as_tensor(per_tensor_scale, dtype=torch.float32, device=x.device)
    if pts.numel() != 1:
        raise FormatError(f"nvfp4: per_tensor_scale must be a scalar{_nm(name)}, got shape {tuple(pts.shape)}")
    pts = pts.reshape(())
    v = float(pts)
    if not (v == v and abs(v) != float("inf") and v >= PTS_MIN):
        raise FormatError(
            f"nvfp4: per_tensor_scale must be finite and >= 2**-120{_nm(name)} (input shape {tuple(x.shape)}), got {v!r}"
        )
    return pts


def block_amax(xf: torch.Tensor) -> torch.Tensor:
    """Per-block absmax [..., K/16] (NaN and Inf propagate into it)."""
    return torch.amax(torch.abs(xf.reshape(*xf.shape[:-1], xf.shape[-1] // BLOCK, BLOCK)), dim=-1)


def _scale_and_data(xf: torch.Tensor, pts: torch.Tensor, max_abs: Optional[torch.Tensor] = None):
    """Shared core: returns (block scales as float8_e4m3fn [..., K/16], clamped scaled data fp32 [..., K/16, 16]).
    ``max_abs``: the blocks' absmax when the caller already has it (``block_amax(xf)``)."""
    blocks = xf.reshape(*xf.shape[:-1], xf.shape[-1] // BLOCK, BLOCK)
    if max_abs is None:
        max_abs = block_amax(xf)
    block_scale = max_abs / E2M1_MAX
    scaled = block_scale / pts
    s8 = torch.clamp(scaled, min=E4M3_TINY, max=E4M3_MAX).to(torch.float8_e4m3fn)
    recip = (1.0 / pts) / s8.to(torch.float32)
    data = blocks * recip.unsqueeze(-1)
    data = torch.clamp(data, -E2M1_MAX, E2M1_MAX)
    return s8, data


@dataclass
class NVFP4Tensor:
    """An NVFP4-quantized tensor of logical shape ``shape`` = [..., K].

    packed:           uint8 [..., K/2]   (first element of each pair in the low nibble)
    scales:           float8_e4m3fn [..., K/16]
    per_tensor_scale: fp32 0-dim tensor
    """

    packed: torch.Tensor
    scales: torch.Tensor
    per_tensor_scale: torch.Tensor
    shape: torch.Size
    name: Optional[str] = None

    def codes(self) -> torch.Tensor:
        """The unpacked E2M1 codes, uint8 [..., K]."""
        return e2m1.unpack(self.packed)

    def dequantize(self) -> torch.Tensor:
        """fp32 tensor of ``shape``."""
        return dequantize(self.packed, self.scales, self.per_tensor_scale, name=self.name)

    def to(self, device) -> "NVFP4Tensor":
        return NVFP4Tensor(self.packed.to(device), self.scales.to(device), self.per_tensor_scale.to(device), self.shape, self.name)


def quantize(x: torch.Tensor, per_tensor_scale: ScaleLike = None, name: Optional[str] = None) -> NVFP4Tensor:
    """Quantize x [..., K] (K % 16 == 0; blocks along the last dim) to NVFP4. See the module docstring for the math."""
    xf = _prepare(x, name, "quantize")
    pts = _resolve_pts(xf, per_tensor_scale, name)
    s8, data = _scale_and_data(xf, pts)
    codes = e2m1.encode(data.reshape(xf.shape))
    return NVFP4Tensor(e2m1.pack(codes), s8, pts, xf.shape, name)


def dequantize(packed: torch.Tensor, scales: torch.Tensor, per_tensor_scale: ScaleLike, name: Optional[str] = None) -> torch.Tensor:
    """packed uint8 [..., K/2], scales float8_e4m3fn [..., K/16], per_tensor_scale scalar -> fp32 [..., K]."""
    if not isinstance(packed, torch.Tensor) or packed.dtype != torch.uint8 or packed.dim() == 0:
        raise FormatError(f"nvfp4.dequantize: packed must be a uint8 tensor [..., K/2]{_nm(name)}, got "
                          f"{getattr(packed, 'dtype', type(packed).__name__)} {tuple(getattr(packed, 'shape', ()))}")
    if not isinstance(scales, torch.Tensor) or scales.dtype != torch.float8_e4m3fn:
        raise FormatError(f"nvfp4.dequantize: scales must be float8_e4m3fn{_nm(name)}, got "
                          f"{getattr(scales, 'dtype', type(scales).__name__)}")
    if scales.shape[:-1] != packed.shape[:-1] or packed.shape[-1] != 8 * scales.shape[-1]:
        raise FormatError(
            f"nvfp4.dequantize: packed shape {tuple(packed.shape)} and scales shape {tuple(scales.shape)}{_nm(name)} "
            f"do not match (need packed [..., K/2] and scales [..., K/16])"
        )
    pts = torch.as_tensor(per_tensor_scale, dtype=torch.float32, device=packed.device)
    if pts.numel() != 1:
        raise FormatError(f"nvfp4.dequantize: per_tensor_scale must be a scalar{_nm(name)}, got shape {tuple(pts.shape)}")
    pts = pts.reshape(())
    vals = e2m1.decode(e2m1.unpack(packed))
    K = vals.shape[-1]
    vals = vals.reshape(*vals.shape[:-1], K // BLOCK, BLOCK)
    hp_scale = pts * scales.to(torch.float32)
    return (vals * hp_scale.unsqueeze(-1)).reshape(*packed.shape[:-1], K)


def quantize_dequantize(x: torch.Tensor, per_tensor_scale: ScaleLike = None, name: Optional[str] = None) -> torch.Tensor:
    """Fake-quant (fp32 out): bit-identical to ``quantize(x, per_tensor_scale).dequantize()``, without packing."""
    xf = _prepare(x, name, "quantize_dequantize")
    pts = _resolve_pts(xf, per_tensor_scale, name)
    s8, data = _scale_and_data(xf, pts)
    vals = e2m1.round_to_grid(data)
    hp_scale = pts * s8.to(torch.float32)
    return (vals * hp_scale.unsqueeze(-1)).reshape(xf.shape)
