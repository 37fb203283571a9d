"""gptq: second-order weight rounding (GPTQ, Frantar et al. 2022) on the NVFP4, FP8 E4M3, INT4 group-128 and INT8
grids of qwc.

``gptq{damp=0.01,block=128,order=act|natural|column,max_damp=10,hessian_batch=0,clip=1.0,precision=auto}``

For every candidate Linear with ``w_format`` nvfp4 or fp8_e4m3, on the layer's TRANSFORMED weight
(``LayerWeights.weight`` = W R diag(s) P) and the Hessian Sigma_L = E[x^T x] of the transformed calibration inputs
(``state.calibrate(hessian_for=...)`` on the current rotation / smoothing, permuted like the weight columns, i.e.
``state.input_transform(fqn, permute=True)``). Only the main part, the first K - k columns, is quantized: the k
trailing outlier columns stay BF16 and are neither updated nor used to absorb error (their rows/columns of H are
dropped, as for inputs quantized separately).

Grids (bit-compatible with qwc.lowering; the pass writes ``LayerWeights.lowered``, so the artifact decodes to
exactly the dequantized weights GPTQ minimised against -- the pass checks this):

* NVFP4, two-level: the FP32 per-tensor scale is fixed up front from the whole main weight (amax / 2688, as RTN);
  each 16-column block's E4M3 scales (one per row) are computed when GPTQ reaches the block, from the block's
  error-updated weights at that moment (GPTQ's dynamic group handling), with the torchao scale math of
  qwc.formats.nvfp4 op for op. Later error updates of the block's own columns can push a value past 6 * scale:
  it saturates, as the format does. The last block of a main part with K - k % 16 != 0 is zero-padded (codes 0).
* FP8 E4M3: per-output-channel scales amax / 448 fixed from the original weight up front (static), RNE cast.
* INT4 group-128 (GPTQ's groupsize=128, Atom's weights): each 128-column group's per-row scale clip * absmax / 7 is
  taken when GPTQ reaches the group, from its error-updated weights (GPTQ's dynamic groups, as for NVFP4 blocks);
  codes round half-even and clamp to [-8, 7] (qwc.formats.intq). A main part with K - k % 128 != 0 has a partial
  last group (zero-padded codes when lowered).
* INT8: per-output-channel scales clip * absmax / 127 fixed from the original weight (static), codes in [-128, 127].

``clip`` (< 1: Atom's w_clip_ratio 0.85) scales the INT4 group absmax; INT8 layers use 1.0 (Atom's 8-bit paths are
not clipped) and so do the floating-point grids.

Column order (``order``), a processing order only -- the result is written back in the weight's column order before
packing, so block scales always cover the 16 contiguous stored columns:

* ``natural``: columns left to right.
* ``act`` (default): act-order by diag(H) descending. For NVFP4 (INT4 g128) the order is two-level so that each 16-
  (128-) column scale block is processed contiguously and its scale is taken when the block is reached: blocks by
  their total diag(H) descending, columns by diag(H) descending inside each block. FP8 and INT8 (static scales) use
  the plain column act-order.
* ``column``: the same two-level order with the saliency column scores C_L(j) = sum_i s_L(i, j) (paper eq.
  element-benefit, lo = nvfp4, hi = fp8_e4m3) instead of diag(H); FP8 layers use their column distortion
  1/2 sum_i G_ii Sigma_jj eps_ij^2. Needs the saliency pass earlier in the pipeline.

The algorithm is GPTQ's lazy-batch form: H is gathered once into processing order (one K x K copy, symmetrised in
place), H^-1 = U^T U by two Cholesky factorisations, then per batch of ``block`` columns (a multiple of 16, whole
scale blocks) each column is quantized and its error propagated to the batch's later columns (a rank-1 update), and
one matmul carries the batch's errors to every column after it. The weight is held transposed ([K, N]: a processed
column is a contiguous row). Damping adds damp * mean(diag H) * I; columns the calibration never excited (H_jj = 0)
get H_jj = 1 (they are then rounded to nearest, untouched by the updates). Ill-conditioned Hessians: when the
Cholesky factorisation of H or of H^-1 fails, or the result is not finite, damp is multiplied by 10 and the layer
redone, up to ``max_damp``; beyond that the pass raises a PipelineError naming the layer. damp and max_damp must be
finite, and max_damp / damp <= 1e12 (MAX_ESCALATIONS = 12 retries at most). NaN weights are never produced.

``precision``: the dtype of the Hessian copy, the Cholesky factors and the updated weights. ``auto`` (default) is
float64 on the CPU, which keeps every CPU result bit-identical to the per-column implementation this replaced, and
float32 on a GPU (full width: a 14336-wide Hessian is 0.8 GB in fp32, and fp64 is slow there). float32 on the same
Hessian moves a fraction of the codes across rounding boundaries: tests/test_device_consistency.py bounds it (at
least 95% of the packed bytes equal, the proxy loss within 1%); timings in docs/performance.md ("GPTQ").
``precision=float32`` also accumulates the calibration Hessians in fp32 (``hessian_dtype``: half the bytes of the
CPU's float64 ones); ``auto`` and ``float64`` keep the device's accumulation dtype.

How U (H^-1 = U^T U) is computed (``gptq_quantize(factor=...)``; the pass uses ``auto``, not an option of the pass, so
that pipelines and plans read as before). ``inverse``: the Cholesky factor L of H, H^-1 = cholesky_inverse(L),
then the upper Cholesky factorisation of H^-1 (4/3 K^3 flops). ``direct``: with J the order reversal, J H J = L' L'^T
gives H^-1 = (J L'^-1 J)^T (J L'^-1 J) and J L'^-1 J is upper triangular with a positive diagonal, so U = J L'^-1 J:
one Cholesky factorisation and one triangular inverse (by halves, with GEMMs: ``_tril_inverse_``), 2/3 K^3 flops, no
explicit H^-1 (as accurate or more: on a 4096-wide fp32 Hessian the relative error of U against the float64 reference
is 2.5e-7 direct, 2.9e-7 inverse). The same U up to float rounding, so the rounding of some codes can differ.
``auto`` (default): ``direct`` for float32 work on the CPU (U of a 7168-wide fp32 Hessian: 8.9 -> 5.3 s of one core
on the 2-core development machine, docs/performance.md), ``inverse`` elsewhere, which keeps the CPU's float64 results (the default compile) and the GPU's
float32 results bit-identical to before. The evidence records ``factor`` where it is ``direct``.

Device: the Hessian's (the calibration's, so a GPU compile runs GPTQ on the GPU); the lowered tensors are returned
to the weights' device. Memory: the full Hessians of ``hessian_batch`` Linears are collected per calibration pass (0:
all at once, one pass; each K^2 in the calibration's accumulation dtype) and dropped from the compile-state cache once
their layers are done; per layer at most three K x K work arrays at once (H, its Cholesky factor, H^-1).

Evidence per layer (``evidence["gptq"]``): damping used and the escalations, the order, the Hessian token count, and
the proxy loss tr(E H E^T) (the mean squared output error on the calibration inputs, E = W - Q) of round-to-nearest
("before") and of GPTQ ("after") and tr(W H W^T), all three from one pass of row chunks over the work copy of H, and
the precision; ``weight_method`` becomes "gptq". Run it last among the weight passes: a pass that
changes a layer's format or transforms afterwards would leave stale lowered tensors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from qwc.errors import FormatError, PipelineError
from qwc.formats import e2m1, fp8, nvfp4
from qwc.lowering import INT_GROUP, int_dequantize, int_scales, pack_int4, padded, unpack_int4
from qwc.pipeline import CompileState, Pass

from .allocate_bits import column_scores, quant_error_sq, rtn_dequant

GPTQ_FORMATS = ("nvfp4", "fp8_e4m3", "int4_g128", "int8")
GROUP = {"nvfp4": nvfp4.BLOCK, "int4_g128": INT_GROUP}   # grids with dynamic per-group scales
ORDERS = ("act", "natural", "column")
PRECISIONS = ("auto", "float64", "float32")
FACTORS = ("auto", "inverse", "direct")
TRIL_BASE = 256           # _tril_inverse_: blocks up to this size are inverted by one triangular solve
CANCELLATION = 0.05   # GPTQ's loss from its own errors when it is above this share of ||Err||^2 (else one more matmul)
NOT_QUANTIZED = ("fp32", "bf16")
MAX_ESCALATIONS = 12      # tenfold damping retries per layer at most (max_damp / damp <= 1e12)


class _Retry(Exception):
    pass


@dataclass
class GPTQResult:
    lowered: dict[str, torch.Tensor]   # qwc.lowering layout of the main part
    dequant: torch.Tensor              # [N, Km] fp32, the dequantized weight GPTQ produced (== decode(lowered))
    damp: float
    escalations: int
    dead_columns: int
    dtype: torch.dtype = torch.float64         # the work precision
    factor: str = "inverse"                    # how U was computed (see the module docstring)
    proxy: dict[str, float] | None = None  # losses=True: tr(E H E^T) of "rtn", "gptq" and tr(W H W^T) "weight"


def processing_order(scores: torch.Tensor, fmt: str, order: str) -> torch.Tensor:
    """The column processing permutation [Km] (see the module docstring)."""
    km = scores.numel()
    if order == "natural":
        return torch.arange(km)
    if fmt not in GROUP:
        return torch.sort(scores, descending=True, stable=True).indices
    gs = GROUP[fmt]
    nb = -(-km // gs)
    blocks = [torch.arange(b * gs, min(b * gs + gs, km)) for b in range(nb)]
    totals = torch.stack([scores[c].sum() for c in blocks])
    out = []
    for b in torch.sort(totals, descending=True, stable=True).indices.tolist():
        c = blocks[b]
        out.append(c[torch.sort(scores[c], descending=True, stable=True).indices])
    return torch.cat(out)


def _nvfp4_block_scale(cols: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """E4M3 scales [N] of one block from its current values cols [N, <=16] (fp32), as nvfp4._scale_and_data."""
    max_abs = cols.abs().amax(dim=1)
    s8 = torch.clamp((max_abs / nvfp4.E2M1_MAX) / pts, min=nvfp4.E4M3_TINY, max=nvfp4.E4M3_MAX)
    return s8.to(torch.float8_e4m3fn)


def _finite(t: torch.Tensor) -> bool:
    """Every element of t is finite: its min and max are (aminmax propagates NaN); one read of t, no bool copy (on a
    14336 x 14336 fp32 Hessian ~20x faster than isfinite(t).all())."""
    if t.numel() == 0:
        return True
    lo, hi = torch.aminmax(t)
    return math.isfinite(float(lo)) and math.isfinite(float(hi))


def _tril_inverse_(lo: torch.Tensor) -> torch.Tensor:
    """lo <- lo^-1 in place for a lower-triangular lo [K, K] (its strict upper part zero): by halves, inv([[A, 0],
    [B, C]]) = [[A^-1, 0], [-C^-1 B A^-1, C^-1]], two GEMMs per level (2/3 K^3 flops); blocks up to TRIL_BASE by one
    triangular solve."""
    k = lo.shape[0]
    if k <= TRIL_BASE:
        lo.copy_(torch.linalg.solve_triangular(lo, torch.eye(k, dtype=lo.dtype, device=lo.device), upper=False))
        return lo
    h = k // 2
    a, b, c = lo[:h, :h], lo[h:, :h], lo[h:, h:]
    _tril_inverse_(a)
    _tril_inverse_(c)
    b.copy_(c @ (b @ a)).neg_()
    return lo


def factor_choice(factor: str, dt: torch.dtype, device) -> str:
    """``inverse`` or ``direct`` for the option value ``factor`` (see the module docstring)."""
    if factor not in FACTORS:
        raise PipelineError(f"gptq: factor={factor!r} (known: {', '.join(FACTORS)})")
    if factor == "auto":
        return "direct" if dt == torch.float32 and torch.device(device).type == "cpu" else "inverse"
    return factor


def _gather(h: torch.Tensor, g: torch.Tensor, dt: torch.dtype, rows: int = 512) -> torch.Tensor:
    """h[g][:, g] in dtype dt, gathered in row chunks into one K x K (no h-dtype intermediate of the whole size)."""
    k = g.numel()
    out = torch.empty(k, k, dtype=dt, device=h.device)
    for r0 in range(0, k, rows):
        out[r0:r0 + rows] = h.index_select(0, g[r0:r0 + rows]).index_select(1, g)
    return out


def work_dtype(precision: str, device) -> torch.dtype:
    """The dtype of GPTQ's Hessian, Cholesky factors and updated weights (see the module docstring)."""
    if precision not in PRECISIONS:
        raise PipelineError(f"gptq: precision={precision!r} (known: {', '.join(PRECISIONS)})")
    if precision == "auto":
        return torch.float64 if torch.device(device).type == "cpu" else torch.float32
    return getattr(torch, precision)


def hessian_dtype(precision: str, model) -> torch.dtype | None:
    """The dtype the calibration accumulates GPTQ's Hessians in: fp32 for ``precision=float32`` (half the memory of
    float64 on the CPU, where the work copy is fp32 anyway); None otherwise (the device's default: float64 on the
    CPU, fp32 on a GPU, as before)."""
    return torch.float32 if precision == "float32" else None


def _symmetrize_(h: torch.Tensor, tile: int = 1024) -> None:
    """h <- (h + h^T) / 2 in place, tile by tile (bit-identical to 0.5 * (h + h.T), without a second K x K)."""
    k = h.shape[0]
    for i in range(0, k, tile):
        a = h[i:i + tile, i:i + tile]
        a.copy_(0.5 * (a + a.T))
        for j in range(i + tile, k, tile):
            s = 0.5 * (h[i:i + tile, j:j + tile] + h[j:j + tile, i:i + tile].T)
            h[i:i + tile, j:j + tile] = s
            h[j:j + tile, i:i + tile] = s.T


def gptq_quantize(w: torch.Tensor, h: torch.Tensor, fmt: str, damp: float = 0.01, block: int = 128,
                  order: str = "act", scores: torch.Tensor | None = None, max_damp: float = 10.0,
                  name: str = "?", clip: float = 1.0, precision: str = "auto",
                  columns: torch.Tensor | None = None, losses: bool = False, factor: str = "auto") -> GPTQResult:
    """GPTQ of a main weight part w [N, Km] against the Hessian h in ``fmt`` (nvfp4, fp8_e4m3, int4_g128 or int8);
    ``clip`` scales the int4_g128 group absmax. h is [Km, Km], or larger with ``columns`` [Km] the indices of w's
    columns in it (an outlier permutation: h is gathered once, never copied whole). The work runs on h's device in
    ``work_dtype(precision)``. ``losses``: also the proxy losses of RTN, GPTQ and the weight (``GPTQResult.proxy``)."""
    if fmt not in GPTQ_FORMATS:
        raise PipelineError(f"gptq: {name} has w_format {fmt!r}; GPTQ supports {', '.join(GPTQ_FORMATS)}")
    n, km = w.shape
    dev = h.device
    dt = work_dtype(precision, dev)
    how = factor_choice(factor, dt, dev)
    if columns is not None:
        columns = columns.to(dev)
        if columns.shape != (km,) or h.dim() != 2 or h.shape[0] != h.shape[1] or h.shape[0] < km:
            raise PipelineError(f"gptq: {name}: Hessian {tuple(h.shape)} with {tuple(columns.shape)} column indices "
                                f"does not match the main weight {tuple(w.shape)}")
    elif h.shape != (km, km):
        raise PipelineError(f"gptq: {name}: Hessian {tuple(h.shape)} does not match the main weight {tuple(w.shape)}")
    w = w.to(dev)
    if not _finite(w):
        raise PipelineError(f"gptq: {name}: non-finite weight or Hessian")
    diag = (h.diagonal() if columns is None else h.diagonal()[columns]).to(dt)   # == diag of (h + h^T) / 2
    dead = diag <= 0
    key = diag.clone()
    key[dead] = 1.0
    if order == "column":
        if scores is None:
            raise PipelineError(f"gptq: {name}: order=column needs column scores")
        perm = processing_order(scores.double().cpu(), fmt, order)
    else:
        perm = processing_order(key.cpu(), fmt, order)
    mean_diag = float(key.mean())
    pd = perm.to(dev)
    g = pd if columns is None else columns[pd]
    hp = _gather(h, g, dt)                         # the one K x K work copy, in processing order
    del g
    if not _finite(hp):
        raise PipelineError(f"gptq: {name}: non-finite weight or Hessian")
    _symmetrize_(hp)
    dead_p = dead[pd]
    hp[dead_p, :] = 0
    hp[:, dead_p] = 0
    hp.diagonal()[dead_p] = 1.0
    base = hp.diagonal().clone()
    d = damp
    cl = clip if fmt == "int4_g128" else 1.0
    for escalations in range(MAX_ESCALATIONS + 1):   # bounded: damp grows tenfold per retry, never past max_damp
        hp.diagonal().copy_(base + d * mean_diag)
        try:
            deq, lowered, err_sq = _run(w, hp, fmt, block, perm, pd, name, cl, dt, how)
            break
        except _Retry as exc:
            reason = str(exc)
        if d * 10 > max_damp * (1 + 1e-9) or not math.isfinite(d * 10):
            raise PipelineError(f"gptq: {name}: the Hessian stays ill-conditioned up to damp={d:g} (max_damp="
                                f"{max_damp:g}): {reason}; raise max_damp or check the calibration inputs")
        d *= 10
    else:
        raise PipelineError(f"gptq: {name}: the Hessian stays ill-conditioned after {MAX_ESCALATIONS} damping "
                            f"escalations (damp={d:g}): {reason}; check the calibration inputs")
    proxy = None
    if losses:
        # GPTQ's own loss comes free: with H_d = H + damping = U^-1 U^-T, E = Err U, so tr(E H_d E^T) = ||Err||^2
        # (Err: the scaled errors of the column loop), and tr(E H E^T) = ||Err||^2 - the damping's share
        e2 = torch.zeros(km, dtype=torch.float64, device=dev)          # ||E_j||^2 per column, in row chunks
        rows = max(1, (1 << 22) // km)
        for r0 in range(0, n, rows):
            e2 += (deq[r0:r0 + rows].to(dt) - w[r0:r0 + rows].to(dt)).pow(2).sum(0)
        own = err_sq - (d * mean_diag) * float(e2.sum()) - float(((1.0 - diag[dead].double()) * e2[dead]).sum())
        base[dead_p] = diag[pd][dead_p]             # the calibration Hessian itself: undamped, dead columns as given
        hp.diagonal().copy_(base)
        rtn = rtn_dequant(w.float(), fmt, name, clip=cl)
        if own > CANCELLATION * err_sq:             # well above the damping: the identity is accurate
            r, weight = _proxy_losses(hp, pd, w, (rtn,), dt)
            proxy = {"rtn": r, "gptq": own, "weight": weight}
        else:                                       # the damping dominates: the difference would cancel, so apply H
            proxy = dict(zip(("rtn", "gptq", "weight"), _proxy_losses(hp, pd, w, (rtn, deq), dt)))
    return GPTQResult(lowered, deq, d, escalations, int(dead.sum()), dt, how, proxy)


def _proxy_losses(hp, pd, w, quantized, dt, max_elements: int = 1 << 22) -> list[float]:
    """tr(E H E^T) for E = q - w of each q in ``quantized``, then tr(W H W^T), with hp = H in the processing order
    pd: one pass of row chunks through one matmul each, so H is applied once for all of them."""
    n, k = w.shape
    m = len(quantized) + 1
    rows = max(1, max_elements // (m * k))
    out = [0.0] * m
    for r0 in range(0, n, rows):
        wc = w[r0:r0 + rows].index_select(1, pd).to(dt)
        e = torch.cat([q[r0:r0 + rows].index_select(1, pd).to(dt) - wc for q in quantized] + [wc])
        prod = (e @ hp) * e
        for i, part in enumerate(prod.split(wc.shape[0])):
            out[i] += float(part.sum(dtype=torch.float64))
    return out


def _upper_factor(hp: torch.Tensor, how: str) -> torch.Tensor:
    """U, upper triangular with H^-1 = U^T U (hp = H, damped, in processing order); raises _Retry when it fails."""
    if how == "direct":
        lr, info = torch.linalg.cholesky_ex(hp.flip(0, 1))       # J H J = L' L'^T
        if int(info) != 0:
            raise _Retry(f"Cholesky of H failed at column {hp.shape[0] - int(info)}")
        u = _tril_inverse_(lr).flip(0, 1)                        # U = J L'^-1 J
        del lr
        if not _finite(u):
            raise _Retry("the inverse of the Cholesky factor of H is not finite")
        return u
    lchol, info = torch.linalg.cholesky_ex(hp)
    if int(info) != 0:
        raise _Retry(f"Cholesky of H failed at column {int(info)}")
    hinv = torch.cholesky_inverse(lchol)
    del lchol
    u, info = torch.linalg.cholesky_ex(hinv, upper=True)
    del hinv
    if int(info) != 0 or not _finite(u):
        raise _Retry("Cholesky of H^-1 failed")
    return u


def _run(w, hp, fmt, block, perm, pd, name, clip, dt, how="inverse"):
    n, km = w.shape
    dev = hp.device
    u = _upper_factor(hp, how)
    wf = w.float()
    W = wf.index_select(1, pd).T.to(dt).contiguous()   # [Km, N]: processed column p is the contiguous row p
    Q = torch.empty(km, n, dtype=torch.float32, device=dev)
    plist = perm.tolist()
    if fmt in GROUP:
        gs = GROUP[fmt]
        nblk = padded(km, gs) // gs
        if fmt == "nvfp4":
            pts = nvfp4.default_per_tensor_scale(wf)
            codes = torch.empty(km, n, dtype=torch.uint8, device=dev)
            scales = torch.zeros(n, nblk, dtype=torch.float8_e4m3fn, device=dev)
        else:
            codes = torch.empty(km, n, dtype=torch.int8, device=dev)
            scales = torch.zeros(n, nblk, dtype=torch.float32, device=dev)
        blk_of = [c // gs for c in plist]                   # the scale block of each processed column
        starts = [0] + [i for i in range(1, km) if blk_of[i] != blk_of[i - 1]]
        ends = starts[1:] + [km]
        bounds, cur = [], None                              # lazy batches: whole scale blocks, <= block columns
        for s, e in zip(starts, ends):
            if cur is None or e - cur[0] > block:
                if cur is not None:
                    bounds.append(cur)
                cur = [s, e]
            else:
                cur[1] = e
        bounds.append(cur)
        group_end = dict(zip(starts, ends))
    elif fmt == "int8":
        scale = int_scales(wf, 8, None, clip)[:, 0]       # [N], static per output channel
        data = torch.empty(km, n, dtype=torch.int8, device=dev)
        bounds = [[i, min(i + block, km)] for i in range(0, km, block)]
    else:
        scale = fp8.compute_scale(wf, axis=-1)[:, 0]     # [N], static per output channel
        data = torch.empty(km, n, dtype=torch.float8_e4m3fn, device=dev)
        bounds = [[i, min(i + block, km)] for i in range(0, km, block)]
    recip = hscale = gscale = None
    err_sq = torch.zeros((), dtype=torch.float64, device=dev)
    for i1, i2 in bounds:
        W1 = W[i1:i2]                                       # a view: the block's rows, updated in place
        if not _finite(W1):
            raise _Retry(f"non-finite updated weights in the columns {plist[i1:i2][:4]}...")
        E1 = torch.empty_like(W1)
        G1 = torch.empty(i2 - i1, n, dtype=torch.float32, device=dev) if fmt == "nvfp4" else None
        U1 = u[i1:i2, i1:i2]
        for i in range(i2 - i1):
            p = i1 + i
            col = W1[i].float()
            if fmt == "nvfp4":
                if p in group_end:
                    s8 = _nvfp4_block_scale(W1[i:group_end[p] - i1].T.float(), pts)
                    scales[:, blk_of[p]] = s8
                    sf = s8.to(torch.float32)
                    recip, hscale = (1.0 / pts) / sf, pts * sf
                gq = e2m1.round_to_grid(torch.clamp(col * recip, -nvfp4.E2M1_MAX, nvfp4.E2M1_MAX))
                G1[i] = gq
                q = gq * hscale
            elif fmt == "int4_g128":
                if p in group_end:
                    gscale = int_scales(W1[i:group_end[p] - i1].T, 4, group_end[p] - p, clip)[:, 0]
                    scales[:, blk_of[p]] = gscale
                c = torch.clamp(torch.round(col / gscale), -8, 7)
                codes[p] = c.to(torch.int8)
                q = c * gscale
            elif fmt == "int8":
                c = torch.clamp(torch.round(col / scale), -128, 127)
                data[p] = c.to(torch.int8)
                q = c * scale
            else:
                c = torch.clamp(col / scale, -fp8.E4M3_MAX, fp8.E4M3_MAX).to(torch.float8_e4m3fn)
                data[p] = c
                q = c.to(torch.float32) * scale
            Q[p] = q
            err = (W1[i] - q.to(dt)) / U1[i, i]
            W1[i + 1:].addr_(U1[i, i + 1:], err, alpha=-1)     # rank-1 update of the block's later columns
            E1[i] = err
        err_sq += E1.pow(2).sum(dtype=torch.float64)
        if fmt == "nvfp4":
            try:
                codes[i1:i2] = e2m1.encode(G1, name=name)    # the grid values' codes (NaN/Inf: a FormatError)
            except FormatError as exc:
                raise _Retry(str(exc)) from None
        if i2 < km:
            W[i2:].addmm_(u[i1:i2, i2:].T, E1, alpha=-1)     # the lazy update of all later columns
    if not _finite(Q):
        raise _Retry("non-finite quantized weights")
    inv = torch.argsort(pd)

    def back(t):    # processing rows -> the weight's [N, Km] columns (float8 moves as its bytes)
        b = t.view(torch.uint8) if t.dtype == torch.float8_e4m3fn else t
        b = b.index_select(0, inv).T.contiguous()
        return b.view(t.dtype)
    Q = back(Q)
    if fmt == "nvfp4":
        codes = torch.nn.functional.pad(back(codes), (0, padded(km) - km))
        lowered = {"weight_packed": e2m1.pack(codes), "weight_scale": scales, "weight_global_scale": pts}
    elif fmt == "int4_g128":
        codes = torch.nn.functional.pad(back(codes), (0, padded(km, INT_GROUP) - km))
        lowered = {"weight_int4": pack_int4(codes), "weight_scale": scales}
    elif fmt == "int8":
        lowered = {"weight_int8": back(data), "weight_scale": scale[:, None]}
    else:
        lowered = {"weight_fp8": back(data), "weight_scale": scale[:, None].float()}
    return Q, lowered, float(err_sq)


def _main_columns(lp, perm, km: int) -> torch.Tensor | None:
    """The indices of the main part's columns in the layer's calibration Hessian (None: its leading km x km)."""
    if lp.permuted:
        return perm[:km]
    return None if km == lp.in_features else torch.arange(km)


def decode_main(lowered: dict[str, torch.Tensor], fmt: str, km: int) -> torch.Tensor:
    """The dequantized main part [N, Km] of ``lowered`` as qwc.lowering.decode_layer computes it."""
    if fmt == "nvfp4":
        return nvfp4.dequantize(lowered["weight_packed"], lowered["weight_scale"],
                                lowered["weight_global_scale"])[:, :km]
    if fmt == "int4_g128":
        return int_dequantize(unpack_int4(lowered["weight_int4"]), lowered["weight_scale"])[:, :km]
    if fmt == "int8":
        return int_dequantize(lowered["weight_int8"], lowered["weight_scale"])
    return lowered["weight_fp8"].float() * lowered["weight_scale"].float()


def proxy_loss(err: torch.Tensor, h: torch.Tensor) -> float:
    """tr(E H E^T): the mean over calibration tokens of ||x E^T||^2."""
    e = err.double()
    return float(((e @ h.double()) * e).sum())


@dataclass(frozen=True)
class GPTQ(Pass):
    name = "gptq"
    requires = ("formats",)
    provides = ("weights",)
    scope = "block"
    damp: float = 0.01
    block: int = 128
    order: str = "act"
    max_damp: float = 10.0
    hessian_batch: int = 0
    clip: float = 1.0
    precision: str = "auto"

    def __post_init__(self):
        if not 0.0 < self.clip <= 1.0:
            raise PipelineError(f"gptq: clip={self.clip} must be in (0, 1] (the int4_g128 scale's absmax ratio)")
        if self.hessian_batch < 0:
            raise PipelineError(f"gptq: hessian_batch={self.hessian_batch} must be >= 0 (0: all layers at once)")
        if not (math.isfinite(self.damp) and math.isfinite(self.max_damp)) or not self.damp > 0 \
                or not self.max_damp >= self.damp:
            raise PipelineError(f"gptq: need finite 0 < damp <= max_damp, got damp={self.damp}, "
                                f"max_damp={self.max_damp}")
        if self.max_damp > self.damp * 10 ** MAX_ESCALATIONS:
            raise PipelineError(f"gptq: max_damp={self.max_damp:g} is more than {MAX_ESCALATIONS} tenfold escalations "
                                f"above damp={self.damp:g}; the retries are bounded at {MAX_ESCALATIONS}")
        if self.block < 16 or self.block % 16:
            raise PipelineError(f"gptq: block={self.block} must be a positive multiple of 16 (whole NVFP4 scale "
                                f"blocks per lazy batch)")
        if self.precision not in PRECISIONS:
            raise PipelineError(f"gptq: precision={self.precision!r} (known: {', '.join(PRECISIONS)})")
        if self.order not in ORDERS:
            raise PipelineError(f"gptq: order={self.order!r} (known: {', '.join(ORDERS)})")

    def targets(self, state: CompileState) -> list[str]:
        """The active unit's Linears to round (the checks cover every Linear of the plan)."""
        out = []
        for fqn, lp in state.plan.layers.items():
            if lp.w_format in NOT_QUANTIZED:
                continue
            if lp.w_format not in GPTQ_FORMATS:
                raise PipelineError(f"gptq: {fqn} has w_format {lp.w_format!r}; GPTQ supports "
                                    f"{', '.join(GPTQ_FORMATS)}")
            if lp.w_hi_format is not None:
                raise PipelineError(f"gptq: {fqn} mixes {lp.w_format} and {lp.w_hi_format} weights at "
                                    f"{lp.w_hi_unit} level; GPTQ quantizes one format per Linear (the granularity "
                                    f"ablation recipes ablate-gran-* use round-to-nearest)")
            out.append(fqn)
        if not out:
            raise PipelineError(f"gptq: no Linear has a quantized weight format ({' / '.join(GPTQ_FORMATS)})")
        if self.clip != 1.0 and not any(state.plan.layers[f].w_format == "int4_g128" for f in out):
            raise PipelineError(f"gptq: clip={self.clip} applies to int4_g128 weights, and no Linear has them")
        active = set(state.layer_names())
        return [f for f in out if f in active]

    def run(self, state: CompileState) -> None:
        fqns = self.targets(state)
        sal = None
        if self.order == "column":
            from .saliency import get
            sal = get(state)
        chunk = self.hessian_batch or max(len(fqns), 1)
        for c0 in range(0, len(fqns), chunk):
            part = fqns[c0:c0 + chunk]
            stats = state.calibrate(hessian_for=part, hessian_dtype=hessian_dtype(self.precision, state.model))
            for fqn in state.bar(part, desc=f"gptq {c0 + len(part)}/{len(fqns)}"):
                self._layer(state, fqn, stats, sal)
            for key in [k for k, v in state.cache.items() if v is stats]:   # the Hessians are not needed again
                del state.cache[key]

    def _layer(self, state: CompileState, fqn: str, stats, sal) -> None:
        lp, lw = state.plan.layers[fqn], state.weights[fqn]
        if lw.copies:
            return self._copies(state, fqn, stats, sal)
        km = lp.in_features - lp.outlier_channels
        w = lw.weight.float()[:, :km]
        scores = None
        if sal is not None:
            g, s = sal.factors(fqn)
            if lp.w_format in ("nvfp4", "int4_g128"):
                hi = "fp8_e4m3" if lp.w_format == "nvfp4" else "int8"
                delta = quant_error_sq(state, fqn, lp.w_format) - quant_error_sq(state, fqn, hi)
            else:
                delta = quant_error_sq(state, fqn, lp.w_format)
            scores = column_scores(g, s, delta)
        res = gptq_quantize(w, stats.hessian[fqn], lp.w_format, self.damp, self.block, self.order, scores,
                            self.max_damp, fqn, self.clip, self.precision, _main_columns(lp, lw.perm, km), True)
        dec = decode_main(res.lowered, lp.w_format, km)
        if not torch.equal(dec, res.dequant):
            raise PipelineError(f"gptq: {fqn}: the lowered tensors do not decode to GPTQ's weights")
        clip = self.clip if lp.w_format == "int4_g128" else 1.0
        before, after = res.proxy["rtn"], res.proxy["gptq"]
        lw.lowered = {k: v.to(lw.weight.device) for k, v in res.lowered.items()}
        lp.weight_method = "gptq"
        lp.evidence["gptq"] = {
            "format": lp.w_format, "damp": res.damp, "damp_requested": self.damp,
            "damp_escalations": res.escalations, "order": self.order, "block": self.block,
            "hessian_tokens": int(stats.hessian_tokens[fqn]), "dead_columns": res.dead_columns,
            "proxy_loss_rtn": before, "proxy_loss_gptq": after,
            "proxy_ratio": after / before if before > 0 else (0.0 if after == 0 else float("inf")),
            "proxy_loss_weight": res.proxy["weight"], "precision": str(res.dtype).removeprefix("torch."),
        }
        if lp.w_format == "int4_g128":
            lp.evidence["gptq"]["clip"] = clip
        if res.factor != "inverse":
            lp.evidence["gptq"]["factor"] = res.factor
        if not all(map(lambda v: not isinstance(v, float) or v == v and abs(v) != float("inf"),
                       lp.evidence["gptq"].values())):
            raise PipelineError(f"gptq: {fqn}: non-finite evidence {lp.evidence['gptq']}")

    def _copies(self, state: CompileState, fqn: str, stats, sal) -> None:
        """Per-mode weight copies (LayerPlan.mode_copies): each copy is GPTQ-quantized against the Hessian of its
        own mode's inputs, permuted by its own outlier mask."""
        lp, lw = state.plan.layers[fqn], state.weights[fqn]
        if sal is not None:
            raise PipelineError(f"gptq: order=column scores the columns of one weight; {fqn} has per-mode copies "
                                f"({', '.join(lp.mode_copies)}): use order=act or natural")
        km = lp.in_features - lp.outlier_channels
        clip = self.clip if lp.w_format == "int4_g128" else 1.0
        ev = {}
        for mode in lp.mode_copies:
            cw = lw.copies[mode]
            key = (fqn, mode)
            if key not in stats.hessian_by_mode:
                raise PipelineError(f"gptq: no calibration Hessian for {fqn} in mode {mode!r} (its copy's inputs)")
            w = cw.weight.float()[:, :km]
            res = gptq_quantize(w, stats.hessian_by_mode[key], lp.w_format, self.damp, self.block, self.order, None,
                                self.max_damp, f"{fqn}[{mode}]", self.clip, self.precision, cw.perm[:km], True)
            if not torch.equal(decode_main(res.lowered, lp.w_format, km), res.dequant):
                raise PipelineError(f"gptq: {fqn}[{mode}]: the lowered tensors do not decode to GPTQ's weights")
            before, after = res.proxy["rtn"], res.proxy["gptq"]
            cw.lowered = {k: v.to(cw.weight.device) for k, v in res.lowered.items()}
            ev[mode] = {"damp": res.damp, "damp_escalations": res.escalations, "dead_columns": res.dead_columns,
                        "hessian_tokens": int(stats.hessian_tokens_by_mode[key]), "proxy_loss_rtn": before,
                        "proxy_loss_gptq": after,
                        "proxy_ratio": after / before if before > 0 else (0.0 if after == 0 else float("inf"))}
        primary = lp.evidence["outliers"]["primary_copy"]
        lw.lowered = lw.copies[primary].lowered
        lp.weight_method = "gptq"
        lp.evidence["gptq"] = {"format": lp.w_format, "damp_requested": self.damp, "order": self.order,
                               "block": self.block, "copies": ev, **({"clip": clip} if lp.w_format == "int4_g128"
                                                                     else {})}
        bad = [m for m, e in ev.items() if not all(not isinstance(v, float) or math.isfinite(v) for v in e.values())]
        if bad:
            raise PipelineError(f"gptq: {fqn}: non-finite evidence for the copies of modes {bad}")

    def verify(self, state: CompileState) -> None:
        for fqn, lp in state.plan.layers.items():
            if lp.w_format in GPTQ_FORMATS:
                lw = state.weights[fqn]
                if lp.weight_method != "gptq" or lw.lowered is None:
                    raise PipelineError(f"gptq: {fqn} ({lp.w_format}) was not quantized by GPTQ")
                if lp.evidence.get("gptq", {}).get("format") != lp.w_format:
                    raise PipelineError(f"gptq: {fqn}: lowered for {lp.evidence['gptq'].get('format')}, plan says "
                                        f"{lp.w_format}")
