"""Orthonormal Hadamard matrices and a fast transform for rotation-based quantization (QuaRot-style).

``hadamard(n)`` returns H / sqrt(n) where H is a +-1 matrix with H @ H.T = n I, built as

    H_n = kron(H_m, S_{2^k}),   n = m * 2^k,

with S the Sylvester matrix (S_1 = [1], S_{2p} = [[S, S], [S, -S]]) and H_m a "base" Hadamard matrix. For a given
n the SMALLEST base order m with n / m a power of two is used (so powers of two are pure Sylvester).

Base orders (all derived here, all verified H H^T = m I in exact integer arithmetic on construction):

* m = 1.
* Paley I:  m = q + 1 for a prime power q = 3 (mod 4), q + 1 <= MAX_BASE_ORDER.
  e.g. 12 (q=11), 20 (19), 28 (27 = 3^3, over GF(27)), 60 (59), 108 (107), 140 (139), 44, 68, 72, 84, ...
  With Q the Jacobsthal matrix Q[a, b] = chi(a - b) (chi = quadratic character of GF(q)):
  H = I + [[0, 1^T], [-1, Q]].
* Paley II: m = 2 (q + 1) for a prime power q = 1 (mod 4). e.g. 36 (q=17), 52 (q=25 = 5^2, over GF(25)), 148 (73).
  With the symmetric conference matrix C = [[0, 1^T], [1, Q]]: H = kron(C, [[1, 1], [1, -1]]) + kron(I, [[1, -1], [-1, -1]]).
* Goethals-Seidel: m = 4 v from four circulant +-1 matrices A, B, C, D of order v with A A^T + B B^T + C C^T + D D^T
  = 4v I (periodic autocorrelations summing to zero) placed in the Goethals-Seidel array. The sequences in
  ``_GS_SEQUENCES`` (v = 23 -> 92, v = 39 -> 156, v = 43 -> 172, v = 73 -> 292) were found with qwc's own search: +-1 sequences
  constant on the orbits of a multiplier subgroup of Z_v^*, matched by meet-in-the-middle on their autocorrelations.
  They are re-verified every time they are used.
* 40 = 20 * 2 etc. follow from the Sylvester factor.

The arithmetic over GF(p^k) (needed for 28 and 52) uses a primitive polynomial found by search, elements encoded
as base-p integers.

Unsupported n: HadamardError naming n and the supported forms, unless ``block_diagonal=True``: then the largest
supported b dividing n is used and the result is block-diagonal with n / b copies of hadamard(b) (still
orthonormal; it mixes only within consecutive chunks of b coordinates). n = 1 gives [[1]].

``apply_hadamard(x, n)`` computes x @ hadamard(n) over the last dim without materialising the matrix: fast
Walsh-Hadamard butterflies on the 2^k factor and a dense m x m product for the base factor (x viewed as
[..., m, 2^k], like QuaRot), then a 1/sqrt(n) scale. Matches x @ hadamard(n) up to float rounding.
"""

from __future__ import annotations

import functools
import math
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from qwc.errors import HadamardError

MAX_BASE_ORDER = 2048
_FULL_CACHE_MAX_N = 4096  # normalized matrices up to this size are cached (by n and dtype)

# Four +-1 sequences (first rows of circulant A, B, C, D) per v, with zero total periodic autocorrelation.
_GS_SEQUENCES: Dict[int, Tuple[str, str, str, str]] = {}


def _register_gs(v: int, rows: List[List[int]]) -> None:
    _GS_SEQUENCES[v] = tuple("".join("+" if e > 0 else "-" for e in r) for r in rows)  # type: ignore[assignment]


_register_gs(39, [
    [1, -1, -1, -1, 1, -1, 1, 1, 1, -1, 1, 1, 1, 1, -1, 1, -1, 1, 1, -1, 1, 1, -1, 1, 1, 1, 1, -1, -1, -1, 1, -1, -1, 1, 1, -1, 1, 1, 1],
    [-1, 1, -1, -1, 1, -1, 1, -1, -1, -1, 1, -1, 1, 1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1, 1, 1, -1, -1, 1, 1, -1, -1, 1, -1, 1, 1, -1, 1],
    [1, -1, 1, 1, 1, 1, -1, -1, -1, 1, 1, -1, -1, -1, -1, -1, -1, 1, -1, 1, -1, 1, -1, 1, 1, 1, -1, 1, 1, -1, -1, 1, 1, 1, -1, -1, -1, -1, 1],
    [1, -1, 1, 1, 1, 1, -1, 1, 1, 1, 1, 1, -1, -1, -1, -1, -1, 1, -1, 1, 1, -1, -1, 1, -1, 1, -1, 1, 1, -1, -1, 1, 1, -1, 1, -1, -1, 1, 1],
])
_register_gs(43, [
    [-1, -1, -1, 1, -1, 1, 1, 1, -1, 1, 1, -1, 1, 1, 1, 1, -1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1, -1, 1, 1, 1, 1, -1, 1, 1, -1, 1, 1, 1, -1, 1, -1, -1],
    [1, -1, -1, -1, -1, -1, 1, 1, -1, 1, 1, -1, -1, 1, 1, 1, -1, 1, 1, -1, -1, -1, -1, 1, 1, 1, 1, -1, 1, 1, 1, 1, -1, -1, 1, -1, 1, -1, 1, -1, 1, -1, -1],
    [1, -1, -1, -1, -1, -1, 1, 1, -1, 1, 1, -1, -1, 1, 1, 1, -1, 1, 1, -1, -1, -1, -1, 1, 1, 1, 1, -1, 1, 1, 1, 1, -1, -1, 1, -1, 1, -1, 1, -1, 1, -1, -1],
    [1, 1, -1, -1, 1, -1, -1, 1, -1, 1, -1, 1, -1, 1, 1, 1, 1, 1, 1, -1, -1, 1, -1, -1, -1, 1, 1, -1, 1, 1, 1, -1, -1, -1, 1, 1, 1, -1, -1, -1, -1, 1, -1],
])
_register_gs(23, [
    [1, -1, -1, 1, -1, 1, -1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, -1, 1, -1, 1, -1, -1],
    [-1, 1, 1, -1, 1, 1, -1, -1, -1, 1, 1, 1, 1, 1, 1, -1, -1, -1, 1, 1, -1, 1, 1],
    [-1, -1, -1, 1, 1, 1, -1, -1, 1, 1, -1, -1, -1, -1, 1, 1, -1, -1, 1, 1, 1, -1, -1],
    [-1, 1, 1, -1, -1, 1, -1, 1, -1, 1, -1, -1, -1, -1, 1, -1, 1, -1, 1, -1, -1, 1, 1],
])
_register_gs(73, [
    [-1, -1, -1, -1, -1, -1, -1, -1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, 1, -1, -1, 1, 1, -1, -1, 1, 1, 1, -1, 1, 1, 1, -1, 1, 1, 1, 1, -1, -1, -1, -1, 1, 1, 1, 1, 1, -1, 1, -1, 1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1, 1, 1, 1, -1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, -1, -1, 1, -1, -1, 1, -1, -1, -1, -1, 1, 1, -1, -1, 1, -1, 1, -1, 1, -1, 1, 1, 1, 1, 1, -1, 1, -1, -1, 1, -1, -1, 1, 1, 1, -1, -1, 1, -1, -1, -1, 1, -1, 1, 1, 1, 1, 1, 1, 1, -1, -1, 1, 1, -1, -1, -1, -1, 1, 1, 1, -1, 1, -1, -1, 1, 1, 1, -1, 1, -1, -1],
    [1, 1, 1, -1, 1, 1, -1, 1, 1, -1, 1, -1, -1, -1, 1, -1, 1, 1, -1, -1, 1, -1, -1, -1, -1, 1, -1, 1, 1, -1, -1, -1, 1, 1, 1, 1, -1, 1, -1, 1, 1, -1, -1, -1, -1, 1, -1, -1, -1, 1, 1, -1, -1, 1, 1, 1, 1, -1, -1, 1, -1, 1, -1, 1, 1, -1, 1, 1, 1, -1, 1, -1, -1],
    [-1, -1, -1, -1, -1, 1, -1, 1, -1, 1, 1, 1, -1, -1, 1, 1, -1, -1, 1, -1, 1, 1, 1, -1, -1, 1, -1, 1, 1, -1, 1, -1, -1, -1, -1, 1, 1, -1, -1, 1, 1, 1, 1, -1, 1, -1, -1, 1, -1, 1, 1, -1, -1, -1, 1, -1, 1, 1, -1, -1, 1, 1, -1, -1, -1, 1, -1, 1, -1, 1, 1, 1, 1],
])


# ----------------------------------------------------------------------------- number theory / finite fields

def _prime_power(q: int) -> Optional[Tuple[int, int]]:
    """(p, k) with q = p^k, or None."""
    if q < 2:
        return None
    p = 2
    while p * p <= q and q % p:
        p += 1
    if q % p:
        p = q
    k = 0
    while q % p == 0:
        q //= p
        k += 1
    return (p, k) if q == 1 else None


class _GF:
    """GF(p^k); elements are the integers 0..q-1 read as base-p digit vectors (coefficients of 1, x, x^2, ...)."""

    def __init__(self, p: int, k: int):
        self.p, self.k, self.q = p, k, p ** k
        self.digits = np.array([[(e // p ** i) % p for i in range(k)] for e in range(self.q)], dtype=np.int64)
        self.weights = p ** np.arange(k, dtype=np.int64)
        self.log = self._primitive_log()

    def _primitive_log(self) -> np.ndarray:
        p, k, q = self.p, self.k, self.q
        # search monic f = x^k + c_{k-1} x^{k-1} + ... + c_0 with x of multiplicative order q - 1 modulo f
        for cand in range(q):
            c = [(cand // p ** i) % p for i in range(k)]
            if c[0] == 0:
                continue
            cur = [0] * k
            cur[0] = 1  # x^0
            log = np.full(q, -1, dtype=np.int64)
            ok = True
            for i in range(q - 1):
                e = sum(d * p ** j for j, d in enumerate(cur))
                if log[e] != -1:
                    ok = False
                    break
                log[e] = i
                # multiply by x: shift up, reduce x^k = -(c_0 + ... + c_{k-1} x^{k-1})
                top = cur[-1]
                cur = [0] + cur[:-1]
                cur = [(cur[j] - top * c[j]) % p for j in range(k)]
            if ok and cur == [1] + [0] * (k - 1):
                return log
        raise HadamardError(f"internal: no primitive polynomial found for GF({p}^{k})")  # pragma: no cover

    def chi_table(self) -> np.ndarray:
        """Quadratic character of every element: 0 for 0, +1 for nonzero squares, -1 otherwise."""
        chi = np.where(self.log % 2 == 0, 1, -1).astype(np.int64)
        chi[0] = 0
        return chi

    def jacobsthal(self) -> np.ndarray:
        """Q[a, b] = chi(a - b), a, b over all q elements."""
        diff = (self.digits[:, None, :] - self.digits[None, :, :]) % self.p
        return self.chi_table()[diff @ self.weights]


# ----------------------------------------------------------------------------- base constructions (integer +-1)

def _paley1(q: int) -> np.ndarray:
    p, k = _prime_power(q)  # type: ignore[misc]
    Q = _GF(p, k).jacobsthal()
    S = np.zeros((q + 1, q + 1), dtype=np.int64)
    S[0, 1:] = 1
    S[1:, 0] = -1
    S[1:, 1:] = Q
    return S + np.eye(q + 1, dtype=np.int64)


def _paley2(q: int) -> np.ndarray:
    p, k = _prime_power(q)  # type: ignore[misc]
    Q = _GF(p, k).jacobsthal()
    C = np.zeros((q + 1, q + 1), dtype=np.int64)
    C[0, 1:] = 1
    C[1:, 0] = 1
    C[1:, 1:] = Q
    return np.kron(C, np.array([[1, 1], [1, -1]])) + np.kron(np.eye(q + 1, dtype=np.int64), np.array([[1, -1], [-1, -1]]))


def _circulant(row: np.ndarray) -> np.ndarray:
    v = len(row)
    idx = (np.arange(v)[None, :] - np.arange(v)[:, None]) % v
    return row[idx]


def _goethals_seidel(v: int) -> np.ndarray:
    rows = [np.array([1 if ch == "+" else -1 for ch in s], dtype=np.int64) for s in _GS_SEQUENCES[v]]
    A, B, C, D = (_circulant(r) for r in rows)
    R = np.eye(v, dtype=np.int64)[::-1]
    return np.block([
        [A, B @ R, C @ R, D @ R],
        [-B @ R, A, D.T @ R, -C.T @ R],
        [-C @ R, -D.T @ R, A, B.T @ R],
        [-D @ R, C.T @ R, -B.T @ R, A],
    ])


def _base_kind(m: int) -> Optional[Tuple[str, int]]:
    if m == 1:
        return ("one", 1)
    if m > MAX_BASE_ORDER or m % 4 or (m & (m - 1)) == 0:  # powers of two are pure Sylvester (m = 1)
        return None
    pk = _prime_power(m - 1)
    if pk and (m - 1) % 4 == 3:
        return ("paley1", m - 1)
    if m % 2 == 0:
        q = m // 2 - 1
        if _prime_power(q) and q % 4 == 1:
            return ("paley2", q)
    if m // 4 in _GS_SEQUENCES:
        return ("gs", m // 4)
    return None


@functools.lru_cache(maxsize=None)
def _base_matrix(m: int) -> np.ndarray:
    """Integer +-1 base Hadamard matrix of order m, verified exactly."""
    kind = _base_kind(m)
    if kind is None:
        raise HadamardError(f"internal: {m} is not a base Hadamard order")  # pragma: no cover
    name, arg = kind
    if name == "one":
        H = np.ones((1, 1), dtype=np.int64)
    elif name == "paley1":
        H = _paley1(arg)
    elif name == "paley2":
        H = _paley2(arg)
    else:
        H = _goethals_seidel(arg)
    if H.shape != (m, m) or not np.array_equal(np.abs(H), np.ones_like(H)) or not np.array_equal(H @ H.T, m * np.eye(m, dtype=np.int64)):
        raise HadamardError(f"internal: construction {name}({arg}) of order {m} failed verification")  # pragma: no cover
    H.setflags(write=False)
    return H


def _decompose(n: int) -> Optional[Tuple[int, int]]:
    """(m, p) with n = m * p, p a power of two, m the smallest base order that works; None if none."""
    if not isinstance(n, int) or n < 1:
        return None
    p = n & -n  # largest power of two dividing n
    odd = n // p
    m = odd
    while True:
        if _base_kind(m) is not None:
            return m, n // m
        if m * 2 > n:
            return None
        m *= 2


def is_supported(n: int) -> bool:
    return _decompose(n) is not None


def base_orders(limit: int = MAX_BASE_ORDER) -> List[int]:
    """All base orders m <= limit (n is supported iff n = m * 2^k for one of them)."""
    return [m for m in range(1, limit + 1) if _base_kind(m) is not None]


def supported_sizes_note() -> str:
    gs = ", ".join(str(4 * v) for v in sorted(_GS_SEQUENCES))
    small = ", ".join(str(m) for m in base_orders(256))
    return (
        "Supported Hadamard sizes: n = m * 2^k with m a base order <= "
        f"{MAX_BASE_ORDER}: 1, Paley I orders q+1 (q a prime power = 3 mod 4), Paley II orders 2(q+1) (q a prime "
        f"power = 1 mod 4), Goethals-Seidel orders {gs}. Base orders up to 256: {small}. "
        "E.g. 1024, 3072 (=12*2^8), 4096, 5120 (=20*2^8), 13824 (=108*2^7), 14336 (=28*2^9). "
        "For other n pass block_diagonal=True (n/b copies of the largest supported b dividing n)."
    )


def _unsupported(n, what: str) -> HadamardError:
    return HadamardError(f"{what}: no Hadamard construction for size n={n!r}. {supported_sizes_note()}")


def largest_supported_divisor(n: int) -> int:
    """The largest supported b dividing n (1 always qualifies)."""
    for b in sorted((d for d in _divisors(n)), reverse=True):
        if is_supported(b):
            return b
    return 1  # pragma: no cover


def _divisors(n: int) -> List[int]:
    out = []
    for d in range(1, math.isqrt(n) + 1):
        if n % d == 0:
            out.append(d)
            out.append(n // d)
    return out


def _sylvester_torch(p: int, dtype: torch.dtype) -> torch.Tensor:
    """Sylvester matrix S_p (S_{2h} = [[S_h, S_h], [S_h, -S_h]]), built directly in dtype."""
    S = torch.ones((1, 1), dtype=dtype)
    while S.shape[0] < p:
        S = torch.cat((torch.cat((S, S), dim=1), torch.cat((S, -S), dim=1)), dim=0)
    return S


def _sylvester(p: int) -> np.ndarray:
    H = np.ones((1, 1), dtype=np.int64)
    while H.shape[0] < p:
        H = np.block([[H, H], [H, -H]])
    return H


def hadamard_int(n: int) -> np.ndarray:
    """The +-1 integer matrix kron(H_m, Sylvester_{2^k}) (int64 numpy, read-only for the cached base)."""
    d = _decompose(n)
    if d is None:
        raise _unsupported(n, "hadamard_int")
    m, p = d
    return np.kron(_base_matrix(m), _sylvester(p))


@functools.lru_cache(maxsize=16)
def _hadamard_cached(n: int, dtype: torch.dtype) -> torch.Tensor:
    return _hadamard_build(n, dtype)


def _hadamard_build(n: int, dtype: torch.dtype) -> torch.Tensor:
    m, p = _decompose(n)  # type: ignore[misc]
    # +-1 entries are exact in every float dtype; the scale is rounded once to dtype
    base = torch.from_numpy(_base_matrix(m).copy()).to(dtype)
    syl = _sylvester_torch(p, dtype)
    H = torch.kron(base, syl)
    return H.mul_(1.0 / math.sqrt(n))


def hadamard(n: int, dtype: torch.dtype = torch.float64, block_diagonal: bool = False) -> torch.Tensor:
    """Orthonormal Hadamard matrix [n, n] on the CPU (H @ H.T = I). See the module docstring for supported n.

    block_diagonal=True: for unsupported n, block-diagonal with n/b copies of hadamard(b), b the largest supported
    divisor of n. Returns a fresh tensor (safe to modify).
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise HadamardError(f"hadamard: size must be a positive int, got n={n!r}")
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise HadamardError(f"hadamard: dtype must be a floating dtype, got {dtype!r} (n={n})")
    if _decompose(n) is None:
        if not block_diagonal:
            raise _unsupported(n, "hadamard")
        b = largest_supported_divisor(n)
        return torch.block_diag(*([hadamard(b, dtype)] * (n // b)))
    if n <= _FULL_CACHE_MAX_N:
        return _hadamard_cached(n, dtype).clone()
    return _hadamard_build(n, dtype)


@functools.lru_cache(maxsize=None)
def _base_normalized_cpu(m: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(_base_matrix(m).astype(np.float64)).to(dtype)


FWHT_CHUNK = 1 << 17   # elements of one row chunk of _fwht_ (1 MiB in fp64): its butterfly stages stay in cache


def _fwht_(x: torch.Tensor) -> torch.Tensor:
    """Unnormalized Sylvester-ordered Walsh-Hadamard transform over the last dim (a power of two): x @ S_p.

    Stage h maps each pair (a, b) of h-blocks to (a + b, a - b). The stages run chunk by chunk of rows (FWHT_CHUNK
    elements) between two scratch buffers, each sum and difference written straight into its half (no stack copy):
    the same additions in the same order as stacking whole-tensor stages, so the same bits, in a fraction of the
    memory traffic (a quarter of the CPU time of the rotate pass's fp64 weights). Under autograd: the whole-tensor
    stages."""
    p = x.shape[-1]
    if p == 1:
        return x
    lead = x.shape[:-1]
    if x.requires_grad and torch.is_grad_enabled():   # out= has no autograd: whole-tensor stages
        h = 1
        while h < p:
            y = x.reshape(*lead, p // (2 * h), 2, h)
            a, b = y[..., 0, :], y[..., 1, :]
            x = torch.stack((a + b, a - b), dim=-2).reshape(*lead, p)
            h *= 2
        return x
    flat = x.reshape(-1, p)
    rows = flat.shape[0]
    out = torch.empty((rows, p), dtype=x.dtype, device=x.device)
    chunk = max(1, min(rows, FWHT_CHUNK // p))
    bufs = (torch.empty((chunk, p), dtype=x.dtype, device=x.device),
            torch.empty((chunk, p), dtype=x.dtype, device=x.device))
    for r0 in range(0, rows, chunk):
        c = min(chunk, rows - r0)
        cur, nxt, h = flat[r0:r0 + c], 0, 1
        while h < p:
            dst = out[r0:r0 + c] if h * 2 == p else bufs[nxt][:c]   # the last stage writes the output rows
            y = cur.reshape(c, p // (2 * h), 2, h)
            o = dst.view(c, p // (2 * h), 2, h)
            torch.add(y[:, :, 0], y[:, :, 1], out=o[:, :, 0])
            torch.sub(y[:, :, 0], y[:, :, 1], out=o[:, :, 1])
            cur, nxt, h = dst, 1 - nxt, h * 2
    return out.reshape(*lead, p)


def apply_hadamard(x: torch.Tensor, n: Optional[int] = None, block_diagonal: bool = False,
                   inverse: bool = False) -> torch.Tensor:
    """x @ hadamard(n) over the last dim, fast (x @ hadamard(n).T, the inverse rotation, with inverse=True). n defaults to x.shape[-1]; if n is smaller and divides the last dim,
    the transform is applied to each consecutive chunk of n (i.e. x @ block_diag(H_n, ..., H_n)).
    With block_diagonal=True an unsupported n uses the block-diagonal matrix of ``hadamard(n, block_diagonal=True)``.
    fp16/bf16 inputs are computed in fp32 and cast back; fp32/fp64 are computed in their own precision.
    """
    if not isinstance(x, torch.Tensor) or not x.is_floating_point() or x.dim() == 0:
        raise HadamardError(f"apply_hadamard: expected a floating tensor with >= 1 dim, got "
                            f"{getattr(x, 'dtype', type(x).__name__)} shape {tuple(getattr(x, 'shape', ()))}")
    K = x.shape[-1]
    if n is None:
        n = K
    if not isinstance(n, int) or n < 1 or K % n != 0:
        raise HadamardError(f"apply_hadamard: size n={n!r} does not divide the last dim of shape {tuple(x.shape)}")
    d = _decompose(n)
    if d is None:
        if not block_diagonal:
            raise _unsupported(n, "apply_hadamard")
        return apply_hadamard(x, largest_supported_divisor(n), inverse=inverse)
    m, p = d
    out_dtype = x.dtype
    cdtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
    y = x.to(cdtype).reshape(*x.shape[:-1], K // n, m, p)
    if p > 1:
        y = _fwht_(y)
    if m > 1:
        A = _base_normalized_cpu(m, cdtype).to(y.device)
        # (x @ kron(A, S))[k*p + l] = sum_i A[i, k] (X S)[i, l]; S is symmetric, so kron(A, S).T = kron(A.T, S)
        y = torch.matmul(A if inverse else A.t(), y)
    y = y * (1.0 / math.sqrt(n))
    return y.reshape(x.shape).to(out_dtype)


DENSE_MAX_N = 8192


@functools.lru_cache(maxsize=64)
def _rotation_matrix_cached(n: int, block_diagonal: bool, device: str = "cpu") -> torch.Tensor:
    return hadamard(n, torch.float64, block_diagonal=block_diagonal).to(torch.float32).to(device)


def rotate(x: torch.Tensor, n: int, block_diagonal: bool = False) -> torch.Tensor:
    """x @ H_n in fp32 for run-time activations: one dense GEMM with the cached matrix up to DENSE_MAX_N (the
    emulator's and the compiler's online rotation), the fast transform above that. Both equal x @ hadamard(n) to
    float32 rounding."""
    if n <= DENSE_MAX_N:
        return x.float() @ _rotation_matrix_cached(n, bool(block_diagonal), str(x.device))
    return apply_hadamard(x.float(), n, block_diagonal=block_diagonal)
