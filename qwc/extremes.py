"""Compile-time checks for values a number format cannot carry: rows that flush to zero and rows that overflow.

Definitions (per output row r of a Linear's main weight part, in the quantizer's coordinates, and per token row of
an activation seen in calibration):

* flush: the row holds a nonzero value but every one of its quantized (decoded) values is exactly 0. With NVFP4's one
  per-tensor scale a single dominating row (say 1e30 beside rows of 1) pushes every other block scale to the clamp
  2**-6, and those rows decode to exactly 0: the layer silently loses them.
* overflow: a decoded value is not finite, or the fp32 sum of the row's |decoded values| is not finite, so that the
  row applied to any input whose entries all have |x| >= 1 overflows (a layer of 3e38 with K = 128).

Either is a CalibrationError / PipelineError at compile time naming the Linear, the row and the format, instead of an
artifact that runs with silently zeroed rows or cannot run at all.
"""
from __future__ import annotations

import torch

from .errors import CalibrationError, PipelineError
from .lowering import decode_layer
from .plan import QuantPlan


def bad_rows(source: torch.Tensor, decoded: torch.Tensor) -> tuple[str, int] | None:
    """('flush' | 'overflow', first row) of a [rows, K] source and its decoded [rows, K'] values, or None."""
    dec = decoded.float()
    fin = torch.isfinite(dec).all(dim=1) & torch.isfinite(dec.abs().sum(dim=1))
    if not bool(fin.all()):
        return "overflow", int((~fin).nonzero()[0, 0])
    flushed = (source != 0).any(dim=1) & (dec == 0).all(dim=1)
    if bool(flushed.any()):
        return "flush", int(flushed.nonzero()[0, 0])
    return None


def _describe(kind: str, row: int, source: torch.Tensor) -> str:
    amax, rmax = float(source.abs().max()), float(source[row].abs().max())
    if kind == "flush":
        return (f"row {row} (largest |value| {rmax:.3g}) quantizes to all zeros: the tensor's largest |value| "
                f"{amax:.3g} leaves no scale for it")
    return f"row {row} (largest |value| {rmax:.3g}) overflows float32 when applied (its |values| sum to inf)"


def check_weights(plan: QuantPlan, weights: dict, tensors: dict[str, torch.Tensor]) -> None:
    """Every planned Linear's decoded main weight against its compile-state weight (see the module docstring)."""
    for fqn, lp in plan.layers.items():
        lw = weights[fqn]
        dec = decode_layer(lp, tensors)
        parts = dec["copies"].items() if lp.mode_copies else [(None, dec)]
        for mode, d in parts:
            src = (lw.copies[mode] if mode is not None else lw).weight.float()
            km = lp.in_features - lp.outlier_channels
            full = d["main"][:, :km]
            if d["outlier"] is not None:
                full = torch.cat([full, d["outlier"]], dim=1)
            hit = bad_rows(src, full)
            if hit:
                where = f"{fqn}" + (f" (weight copy of mode {mode})" if mode else "")
                raise PipelineError(f"{where}: weight format {lp.w_format}: {_describe(hit[0], hit[1], src)}")


def check_activation(fqn: str, fmt: str, x: torch.Tensor, xq: torch.Tensor, where: str) -> None:
    """One calibration input of ``fqn`` [tokens, K] and its fake-quantized value in activation format ``fmt``."""
    hit = bad_rows(x, xq)
    if hit:
        raise CalibrationError(f"{fqn}: activation format {fmt} on {where}: token "
                               + _describe(hit[0], hit[1], x).removeprefix("row "))
