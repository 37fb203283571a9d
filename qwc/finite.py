"""all_finite(t): whether every element of a floating tensor is finite, in one read of t.

``torch.isfinite(t).all()`` writes a bool copy of t and reduces it (on this project's 2-core CPU ~0.4 s for a
14336 x 14336 fp32 tensor); the min and max of t are finite exactly when every element is (aminmax propagates NaN,
and an infinity is the min or the max), ~20x faster. Same answer for every input; the dtypes aminmax does not take
(float8, complex) use isfinite.
"""
from __future__ import annotations

import torch

_AMINMAX = (torch.float32, torch.float64, torch.bfloat16, torch.float16)


def all_finite(t: torch.Tensor) -> bool:
    if not t.is_floating_point() and not t.is_complex():
        return True
    if t.numel() == 0:
        return True
    if t.dtype not in _AMINMAX:
        return bool(torch.isfinite(t if t.is_complex() else t.float()).all())
    lo, hi = torch.aminmax(t.detach())
    return bool(torch.isfinite(lo) & torch.isfinite(hi))
