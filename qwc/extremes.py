"""Compile-time checks for values a number format cannot carry: blocks that flush to zero and rows that overflow.

Definitions, for a quantized [rows, K] tensor (a Linear's main weight part in the quantizer's coordinates, one row
per output channel; or a calibration input of a Linear, one row per token, after the layer's final input transform
and permutation, main part only):

* block: the values that share one scale along K: 16 for NVFP4, 128 for int4_g128, the whole row for the per-row
  formats (fp8_e4m3, int8, and bf16 / fp32, which have no scale). The outlier channels (BF16) are one block.
* flush: a block that holds a nonzero value and whose quantized (decoded) values are all exactly 0. NVFP4's block
  scales are clamped at 2**-6 of the second-level scale (per tensor for weights, per token for activations), so one
  dominating value (a weight row of 1e30 beside rows of ~0.1, a token channel 10^7 times its neighbours) zeroes every
  block below 1.45e-6 of it: the layer silently loses those values.
* overflow: a decoded value is not finite, or the fp32 sum of a row's |decoded values| is not finite, so that the row
  applied to any input whose entries all have |x| >= 1 overflows (a weight row of 3e38 with K = 128).

Weights are checked after lowering (PipelineError); calibration inputs are screened while the calibration statistics
are collected (tokens that flush under the plan of that moment are kept, at most KEEP_TOKENS per Linear) and re-checked
under the final plan after the last pass (CalibrationError), so that a token a later pass fixes (its dominating channel
moved to the BF16 outlier path) is not an error. Tokens that only a later pass makes flush are not seen: the check
covers the activations calibration saw, under the layouts of the plan at those times and at the end.
"""
from __future__ import annotations

import torch

from .errors import CalibrationError, PipelineError
from .formats import activation
from .lowering import PAD_BLOCK, decode_layer, padded
from .plan import QuantPlan

KEEP_TOKENS = 8          # screened calibration tokens kept per Linear for the final re-check
# cheap necessary conditions, checked on every calibration input before the exact (fake-quantizing) check: an NVFP4
# block flushes only if its largest |value| is below 0.25 * 2**-6 / 2688 = 1.45e-6 of its token's (a nonzero value
# under 2e-6 of the token's largest must exist); a bf16 row only if all of it is below the bf16 subnormal range; an
# overflow only if the row's |values| sum beyond 1e37. The other formats scale each row (int4_g128: each group) by its
# own largest value, which survives, so they flush no block.
NVFP4_PREFILTER = 2e-6
BF16_PREFILTER = 1e-37
OVERFLOW_PREFILTER = 1e37


def find_bad(source: torch.Tensor, decoded: torch.Tensor, block: int | None) -> tuple | None:
    """('overflow', row, None) or ('flush', row, (c0, c1)) for the first bad row / block of ``source`` [R, K] and its
    ``decoded`` values [R, K' >= K] (blocks of ``block`` columns; None: the whole row), else None."""
    dec = decoded.float()[:, :source.shape[1]]
    fin = torch.isfinite(dec).all(dim=1) & torch.isfinite(dec.abs().sum(dim=1))
    if not bool(fin.all()):
        return "overflow", int((~fin).nonzero()[0, 0]), None
    r, k = source.shape
    b = block or max(k, 1)
    kp = padded(k, b)
    src = torch.nn.functional.pad(source.float(), (0, kp - k)).reshape(r, kp // b, b)
    dq = torch.nn.functional.pad(dec, (0, kp - k)).reshape(r, kp // b, b)
    flushed = (src != 0).any(dim=-1) & (dq == 0).all(dim=-1)
    if not bool(flushed.any()):
        return None
    row, blk = (int(v) for v in flushed.nonzero()[0])
    return "flush", row, (blk * b, min((blk + 1) * b, k))


def _describe(hit: tuple, source: torch.Tensor, unit: str, scope: str) -> str:
    kind, row, cols = hit
    rmax = float(source[row].abs().max())
    if kind == "overflow":
        return f"{unit} {row} (largest |value| {rmax:.3g}) overflows float32 when applied (its |values| sum to inf)"
    c0, c1 = cols
    bmax = float(source[row, c0:c1].abs().max())
    amax = float((source if scope == "tensor" else source[row]).abs().max())
    return (f"{unit} {row}, columns [{c0}, {c1}) (largest |value| {bmax:.3g}) quantize to all zeros: the {scope}'s "
            f"largest |value| {amax:.3g} leaves no scale for them")


def check_weights(plan: QuantPlan, weights: dict, tensors: dict[str, torch.Tensor], fqns=None) -> None:
    """Every planned Linear's (or those of ``fqns``) decoded weight (main part and outliers) against its
    compile-state weight."""
    for fqn in plan.layers if fqns is None else fqns:
        lp = plan.layers[fqn]
        lw = weights[fqn]
        dec = decode_layer(lp, tensors)
        km = lp.in_features - lp.outlier_channels
        scope = "tensor" if lp.w_format == "nvfp4" else "row"
        for mode, d in (dec["copies"].items() if lp.mode_copies else [(None, dec)]):
            src = (lw.copies[mode] if mode is not None else lw).weight.float()
            where = fqn + (f" (weight copy of mode {mode})" if mode else "")
            full = d["main"][:, :km] if d["outlier"] is None else torch.cat([d["main"][:, :km], d["outlier"]], 1)
            hit = find_bad(src, full, None)                      # overflow of a whole row
            if hit is None or hit[0] != "overflow":
                hit = find_bad(src[:, :km], d["main"], PAD_BLOCK.get(lp.w_format))
            if hit is None and d["outlier"] is not None:
                hit = find_bad(src[:, km:], d["outlier"], None)
                hit = hit and (hit[0], hit[1], (hit[2][0] + km, hit[2][1] + km) if hit[2] else None)
            if hit:
                raise PipelineError(f"{where}: weight format {lp.w_format}: {_describe(hit, src, 'row', scope)}")


def quantizer_input(state, fqn: str, x: torch.Tensor, mode: str) -> torch.Tensor:
    """The main part [T, Km] of calibration input ``x`` [T, K] as ``fqn``'s activation quantizer sees it under the
    state's plan now: rotated, smoothed, permuted (``mode``'s weight copy's permutation where the layer has copies)."""
    lp, lw = state.plan.layers[fqn], state.weights[fqn]
    t = state.input_transform(fqn, permute=False)
    x = t(x) if t is not None else x
    perm = lw.copies[mode].perm if lp.mode_copies and lw.copies and mode in lw.copies else lw.perm
    if lp.permuted and perm is not None:
        x = x.index_select(-1, perm)
    return x[:, :lp.in_features - lp.outlier_channels]


def activation_hits(state, fqn: str, x: torch.Tensor, mode: str) -> tuple | None:
    """(format, hit, quantizer input) of the first activation format of ``fqn`` under which a token of ``x`` flushes
    or overflows, else None."""
    lp = state.plan.layers[fqn]
    main = quantizer_input(state, fqn, x, mode)
    for fmt in dict.fromkeys(f for f in (lp.a_format, lp.a_format_protected) if f):
        block = PAD_BLOCK.get(fmt)
        km = main.shape[1]
        xp = torch.nn.functional.pad(main, (0, padded(km, block or 1) - km))
        xq = activation.fake_quant(xp, fmt, name=fqn, clip_ratio=lp.a_clip_ratio if fmt == "int4_g128" else 1.0)
        hit = find_bad(main, xq, block)
        if hit:
            return fmt, hit, main
    return None


class ActivationScreen:
    """Called by the Calibrator on every candidate Linear's raw input: keeps (at most KEEP_TOKENS per Linear) the
    tokens that flush or overflow under the plan of the moment, with where they were seen."""

    def __init__(self, state):
        self.state = state
        self.kept: dict[str, list[tuple[str, str, torch.Tensor]]] = {}

    def __call__(self, fqn: str, x: torch.Tensor, xt: torch.Tensor, mode: str, where: str) -> None:
        """``x``: the raw input [T, K]; ``xt``: the same after the current rotation / smoothing (no permutation)."""
        lp = self.state.plan.layers.get(fqn)
        kept = self.kept.setdefault(fqn, [])
        fmts = {lp.a_format, lp.a_format_protected} - {None, "fp32"} if lp is not None else set()
        if not fmts or len(kept) >= KEEP_TOKENS:
            return
        a = xt.abs()
        ra = a.amax(dim=1, keepdim=True)
        total = a.sum(dim=1)
        suspect = ~torch.isfinite(total) | (total > OVERFLOW_PREFILTER)
        if "nvfp4" in fmts:
            suspect |= ((a > 0) & (a < NVFP4_PREFILTER * ra)).any(dim=1)
        if "bf16" in fmts:
            suspect |= (ra[:, 0] > 0) & (ra[:, 0] < BF16_PREFILTER)
        rows = suspect.nonzero()[:, 0]
        if not len(rows):
            return
        xs = x[rows].to(self.state.weights[fqn].weight.device)     # where the plan's transforms live (the CPU)
        found = activation_hits(self.state, fqn, xs, mode)
        if found is None:
            return
        row = int(rows[found[1][1]])
        kept.append((mode, where, x[row:row + 1].detach().cpu().clone()))

    def recheck(self) -> None:
        """The kept tokens under the final plan: a CalibrationError naming the Linear, the format, the trajectory /
        mode / step and the block for the first that still flushes or overflows."""
        for fqn in sorted(self.kept):
            for mode, where, x in self.kept[fqn]:
                found = activation_hits(self.state, fqn, x.to(self.state.weights[fqn].weight.device), mode)
                if found:
                    fmt, hit, main = found
                    text = _describe(hit, main, "token", "token").replace("token 0", "the token", 1)
                    raise CalibrationError(f"{fqn}: activation format {fmt} on {where}: {text} (in the quantizer's "
                                           f"coordinates)")
