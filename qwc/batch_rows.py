"""Sampling noise of a batch that is one slice of a larger one, drawn as the larger batch would draw it.

A closed-loop evaluation runs its episodes batched in lockstep and a policy draws its sampling noise per call for the
whole batch (``torch.randn(b, ...)`` from a seeded generator): episode i gets row i of that draw. When the episodes
are sharded (``qwc eval --episode-batch``, one executor task per batch), the shard holding rows [lo, hi) of a batch of
``total`` must get those rows of the full draw, or its episodes would see other noise than in the unsharded run.
A shard shorter than the fixed batch size is padded with copies of its last episode (``pad``), whose results are
dropped: on the development machine's CPU (MKL sgemm) a Linear's output rows are bit-identical between batches of 4
or more episodes of the tiny Fast-WAM, not between 1-3 and 64 (another kernel for small matrices).

Inside ``with rows(lo, hi, total):`` :func:`randn` draws ``total`` rows and returns rows [lo, hi), and the generator
advances exactly as the full draw advances it (so a later draw from it matches too); outside, it is ``torch.randn``.
The rest of a policy call is row-independent where the kernels are (per-row activation scales; CPU matmuls whose
result rows do not depend on the batch size -- tests/test_executor.py checks the sharded evaluation against the
unsharded one bit for bit).
"""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from typing import Optional

import torch

from .errors import QwcError

__all__ = ["rows", "randn", "current"]

_ROWS: ContextVar[Optional[tuple]] = ContextVar("qwc_batch_rows", default=None)


@contextmanager
def rows(lo: int, hi: int, total: int, pad: int = 0):
    """Policy calls in this block run rows [lo, hi) of a batch of ``total``, then ``pad`` copies of row hi - 1 (a
    shard padded to the fixed batch size, so that every shard's kernels see the same number of rows)."""
    if not (0 <= lo < hi <= total) or pad < 0:
        raise QwcError(f"batch rows [{lo}, {hi}) + {pad} of a batch of {total}: need 0 <= lo < hi <= total, pad >= 0")
    tok = _ROWS.set((int(lo), int(hi), int(total), int(pad)))
    try:
        yield
    finally:
        _ROWS.reset(tok)


def current() -> Optional[tuple]:
    return _ROWS.get()


def randn(b: int, *shape: int, generator: torch.Generator) -> torch.Tensor:
    """``torch.randn(b, *shape, generator=generator)``, or, inside :func:`rows`, rows [lo, hi) of the full batch's
    draw (``b`` must then be hi - lo)."""
    r = _ROWS.get()
    if r is None:
        return torch.randn(b, *shape, generator=generator)
    lo, hi, total, pad = r
    if b != hi - lo + pad:
        raise QwcError(f"a policy drew noise for a batch of {b} inside batch rows [{lo}, {hi}) + {pad} of {total}: "
                       f"the shard's batch must be its {hi - lo + pad} rows")
    full = torch.randn(total, *shape, generator=generator)
    x = full[lo:hi]
    return torch.cat([x, full[hi - 1:hi].expand(pad, *shape)]) if pad else x
