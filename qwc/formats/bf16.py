"""BF16: round-to-nearest-even to bfloat16 (torch's cast), fake-quant back to fp32."""

from __future__ import annotations

from typing import Optional

import torch

from qwc.errors import FormatError
from qwc.finite import all_finite


def check_finite(x: torch.Tensor, name: Optional[str] = None, what: str = "bf16") -> None:
    """FormatError naming the shape (and tensor name) if x holds NaN or Inf."""
    if not isinstance(x, torch.Tensor):
        raise FormatError(f"{what}: expected a torch.Tensor{f' for {name!r}' if name else ''}, got {type(x).__name__}")
    if x.is_floating_point() and not all_finite(x):
        raise FormatError(f"{what}: NaN or Inf in input of shape {tuple(x.shape)}{f' (tensor {name!r})' if name else ''}")


def quantize(x: torch.Tensor, name: Optional[str] = None) -> torch.Tensor:
    """x -> bfloat16 tensor (RNE)."""
    check_finite(x, name, "bf16.quantize")
    return x.to(torch.bfloat16)


def quantize_dequantize(x: torch.Tensor, name: Optional[str] = None) -> torch.Tensor:
    """x.to(bfloat16).to(float32). (Finite inputs beyond the bf16 range would round to Inf; they cannot occur
    for fp32 inputs below 3.39e38.)"""
    check_finite(x, name, "bf16.quantize_dequantize")
    return x.to(torch.bfloat16).to(torch.float32)
