"""The FP8 W8A8 row-wise baseline of ``qwc bench``: what a user gets from stock PyTorch without qwc.

Each candidate Linear becomes a ``ScaledMMLinear``: E4M3 weights with one fp32 scale per output channel (amax / 448,
from the FP weight), activations quantized per token at run time (amax / 448, saturating) in eager torch, and the GEMM
by ``torch._scaled_mm`` with row-wise scales and BF16 output (the recipe of torchao's float8 row-wise inference path).
Needs a CUDA device of compute capability 8.9 or newer (FP8 tensor cores).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from .errors import CapabilityError

E4M3_MAX = 448.0


def unsupported_reason(device) -> Optional[str]:
    """None where ``torch._scaled_mm`` row-wise runs on ``device``, else why not."""
    dev = torch.device(device)
    if dev.type != "cuda" or not torch.cuda.is_available():
        return "n/a (needs CUDA sm_89+)"
    major, minor = torch.cuda.get_device_capability(dev)
    if (major, minor) < (8, 9):
        return f"n/a (needs CUDA sm_89+, this device is sm_{major}{minor})"
    if not hasattr(torch, "_scaled_mm"):
        return f"n/a (torch {torch.__version__} has no torch._scaled_mm)"
    return None


class ScaledMMLinear(nn.Module):
    """A Linear as FP8 W8A8 row-wise through ``torch._scaled_mm`` (see the module docstring)."""

    def __init__(self, linear: nn.Linear, fqn: str = ""):
        super().__init__()
        n, k = linear.out_features, linear.in_features
        if n % 16 or k % 16:
            raise CapabilityError(f"fp8 row-wise baseline: {fqn or 'a Linear'} is {k}->{n}; torch._scaled_mm needs "
                                  f"both dimensions divisible by 16")
        self.fqn, self.in_features, self.out_features = fqn, k, n
        w = linear.weight.detach().float()
        scale = (w.abs().amax(dim=1, keepdim=True) / E4M3_MAX).clamp_min(1e-12)
        self.register_buffer("weight_fp8", (w / scale).clamp(-E4M3_MAX, E4M3_MAX).to(torch.float8_e4m3fn))
        self.register_buffer("weight_scale", scale.reshape(1, n).contiguous())
        self.register_buffer("bias", None if linear.bias is None else linear.bias.detach().to(torch.bfloat16))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features)
        amax = x2.abs().amax(dim=-1, keepdim=True).float()
        s = (amax / E4M3_MAX).clamp_min(1e-12)
        xq = (x2.float() / s).clamp(-E4M3_MAX, E4M3_MAX).to(torch.float8_e4m3fn)
        y = torch._scaled_mm(xq, self.weight_fp8.t(), scale_a=s, scale_b=self.weight_scale, out_dtype=torch.bfloat16)
        if self.bias is not None:
            y = y + self.bias
        return y.reshape(*lead, self.out_features)


def fp8_rowwise_model(model: nn.Module, fqns) -> nn.Module:
    """Replace the Linears named by ``fqns`` in ``model`` (in place) by ScaledMMLinear; returns the model."""
    for fqn in fqns:
        old = model.get_submodule(fqn)
        if not isinstance(old, nn.Linear):
            raise CapabilityError(f"fp8 row-wise baseline: {fqn} is a {type(old).__name__}, not an nn.Linear")
        parent_name, _, child = fqn.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, ScaledMMLinear(old, fqn))
    return model
