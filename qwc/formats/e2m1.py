"""FP4 E2M1: the element format of NVFP4 (bit-exact specification shared by every qwc backend).

Code layout (4 bits): bit 3 = sign, bits 2..1 = exponent (bias 1), bit 0 = mantissa.
Magnitudes by the low 3 bits: 0 -> 0, 1 -> 0.5, 2 -> 1, 3 -> 1.5, 4 -> 2, 5 -> 3, 6 -> 4, 7 -> 6.
There is no Inf/NaN; code 8 is -0.

Encoding (``encode``): round to nearest, ties to even (even = mantissa bit 0 clear), saturating to +-6.
The sign bit is the fp32 sign bit, so -0.0 and negative values that round to zero encode as 8 (-0), exactly like
torchao's ``f32_to_f4_unpacked``.

Packing (``pack``): two codes per uint8 along the last dim, the FIRST element in the LOW nibble
(c10 ``Float4_e2m1fn_x2``, torchao ``pack_uint4``, ModelOpt, ONNX, Triton ``dot_scaled``).
"""

from __future__ import annotations

import torch

from qwc.errors import FormatError
from qwc.finite import all_finite

E2M1_MAX = 6.0

# magnitude of each 3-bit code
_GRID = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)

# Decision thresholds between consecutive grid points and whether a tie goes up (True) or down (False).
# A tie rounds to the neighbour with even code (mantissa bit 0 clear). (Documentation / reference: the
# implementation below uses exact magic-number rounding, which is equivalent; the tests check both against torchao.)
_THRESHOLDS = (
    (0.25, False),  # 0 | 0.5 -> tie to 0 (code 0)
    (0.75, True),   # 0.5 | 1 -> tie to 1 (code 2)
    (1.25, False),  # 1 | 1.5 -> tie to 1 (code 2)
    (1.75, True),   # 1.5 | 2 -> tie to 2 (code 4)
    (2.5, False),   # 2 | 3 -> tie to 2 (code 4)
    (3.5, True),    # 3 | 4 -> tie to 4 (code 6)
    (5.0, False),   # 4 | 6 -> tie to 4 (code 6)
)

_LUT_CACHE: dict = {}
_CODE_CACHE: dict = {}


def _code_lut(device: torch.device) -> torch.Tensor:
    """2*magnitude (0,1,2,3,4,6,8,12) -> 3-bit code."""
    key = str(device)
    t = _CODE_CACHE.get(key)
    if t is None:
        t = torch.zeros(13, dtype=torch.uint8)
        for c, g in enumerate(_GRID):
            t[int(g * 2)] = c
        t = t.to(device)
        _CODE_CACHE[key] = t
    return t


def _lut(device: torch.device) -> torch.Tensor:
    """4-bit code -> fp32 value (code 8 -> -0.0)."""
    key = str(device)
    t = _LUT_CACHE.get(key)
    if t is None:
        vals = list(_GRID) + [-v for v in _GRID]
        t = torch.tensor(vals, dtype=torch.float32, device=device)
        _LUT_CACHE[key] = t
    return t


def _check_float(x: torch.Tensor, name: str | None, what: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise FormatError(f"{what}: expected a torch.Tensor{_nm(name)}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise FormatError(f"{what}: expected a floating-point tensor{_nm(name)}, got dtype {x.dtype} shape {tuple(x.shape)}")


def _nm(name: str | None) -> str:
    return f" for tensor {name!r}" if name else ""


def encode(x: torch.Tensor, name: str | None = None) -> torch.Tensor:
    """fp32 -> E2M1 codes (uint8 in 0..15, one code per element, same shape). RNE, saturate to +-6.

    Inputs are converted to fp32 first. NaN/Inf is a FormatError.
    """
    _check_float(x, name, "e2m1.encode")
    x = x.float()
    if not all_finite(x):
        raise FormatError(f"e2m1.encode: NaN or Inf in input{_nm(name)} of shape {tuple(x.shape)}")
    r = _round_magnitude(x.abs())
    code = _code_lut(x.device)[(r * 2.0).to(torch.int64)]
    code |= torch.signbit(x).to(torch.uint8) << 3
    return code


def decode(codes: torch.Tensor) -> torch.Tensor:
    """E2M1 codes (uint8, low 4 bits used) -> fp32 values (code 8 decodes to -0.0)."""
    if codes.dtype != torch.uint8:
        raise FormatError(f"e2m1.decode: expected uint8 codes, got dtype {codes.dtype} shape {tuple(codes.shape)}")
    return _lut(codes.device)[(codes & 0xF).long()]


def round_to_grid(v: torch.Tensor) -> torch.Tensor:
    """Fake-quant on the E2M1 grid: identical to decode(encode(v)) for finite fp32 v (including the sign of zero),
    but cheaper (no integer codes). Input must already be fp32; no NaN check here (hot path)."""
    return torch.copysign(_round_magnitude(v.abs()), v)


def _round_magnitude(a: torch.Tensor) -> torch.Tensor:
    """RNE of non-negative fp32 a onto {0,0.5,1,1.5,2,3,4,6}, saturating at 6.

    Magic-number rounding: with step = the grid spacing at a (0.5 below 2, then 1, then 2), (a + step*2**23) - step*2**23
    is a rounded to a multiple of step, ties to even, exactly, in fp32. step is read off a's exponent bits:
    step = max(2**floor(log2 a) / 2, 0.5) (fp32 subnormals/zero give 2**e = 0 -> step 0.5).
    """
    a = a.clamp(max=E2M1_MAX)
    p = (a.view(torch.int32) & 0x7F800000).view(torch.float32)
    m = torch.clamp_min(p * 0.5, 0.5) * 8388608.0
    return (a + m) - m


def pack(codes: torch.Tensor, name: str | None = None) -> torch.Tensor:
    """Pack codes [..., K] (uint8, 0..15) into bytes [..., K/2]: element 2i in the low nibble, 2i+1 in the high."""
    if codes.dtype != torch.uint8:
        raise FormatError(f"e2m1.pack: expected uint8 codes{_nm(name)}, got dtype {codes.dtype} shape {tuple(codes.shape)}")
    if codes.dim() == 0 or codes.shape[-1] % 2 != 0:
        raise FormatError(f"e2m1.pack: last dim must be even{_nm(name)}, got shape {tuple(codes.shape)}")
    c = codes & 0xF
    return (c[..., 0::2] | (c[..., 1::2] << 4)).contiguous()


def unpack(packed: torch.Tensor) -> torch.Tensor:
    """Inverse of pack: bytes [..., K/2] -> codes [..., K]."""
    if packed.dtype != torch.uint8:
        raise FormatError(f"e2m1.unpack: expected uint8, got dtype {packed.dtype} shape {tuple(packed.shape)}")
    if packed.dim() == 0:
        raise FormatError("e2m1.unpack: expected at least 1 dim, got a 0-dim tensor")
    lo = packed & 0xF
    hi = packed >> 4
    return torch.stack((lo, hi), dim=-1).reshape(*packed.shape[:-1], packed.shape[-1] * 2)
