"""Hadamard constructions (exact integer verification) and the fast transform."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from qwc import hadamard as hd
from qwc.errors import HadamardError

REQUIRED_BASES = [12, 20, 28, 36, 40, 52, 60, 108, 140, 156, 172]


def exact_gram_is_nI(H: np.ndarray) -> bool:
    """Entries +-1 and H @ H.T == n I, in exact int64 arithmetic."""
    n = H.shape[0]
    return bool(np.array_equal(np.abs(H), np.ones_like(H))) and bool(np.array_equal(H @ H.T, n * np.eye(n, dtype=np.int64)))


@pytest.mark.parametrize("m", REQUIRED_BASES + [92, 148, 292, 44, 68, 72, 76, 84, 100])
def test_base_orders_exact(m):
    H = hd.hadamard_int(m)
    assert H.shape == (m, m) and H.dtype == np.int64
    assert exact_gram_is_nI(H)
    Hf = hd.hadamard(m)
    assert Hf.dtype == torch.float64
    assert torch.allclose(Hf * math.sqrt(m), torch.from_numpy(H).double(), atol=1e-12, rtol=0)


def test_constructions_used():
    assert hd._base_kind(28) == ("paley1", 27)  # over GF(27)
    assert hd._base_kind(52) == ("paley2", 25)  # over GF(25)
    assert hd._base_kind(36) == ("paley2", 17)
    assert hd._base_kind(156) == ("gs", 39)
    assert hd._base_kind(172) == ("gs", 43)
    assert hd._decompose(40) == (20, 2)
    assert hd._decompose(14336) == (28, 512)
    assert hd._decompose(3072) == (12, 256)
    assert hd._decompose(4096) == (1, 4096)


def test_gf_arithmetic_fields():
    for p, k in [(3, 3), (5, 2), (2, 3), (7, 1)]:
        F = hd._GF(p, k)
        q = p ** k
        # log is a bijection from nonzero elements onto 0..q-2
        assert sorted(F.log[1:].tolist()) == list(range(q - 1))
        chi = F.chi_table()
        assert (chi[1:] == 1).sum() == (q - 1) // 2 if p != 2 else True


@pytest.mark.parametrize("n", [1, 2, 4, 8, 16, 24, 48, 96, 256, 384, 640, 1024, 1536, 3072])
def test_full_matrix_exact(n):
    H = hd.hadamard_int(n)
    # float64 products of +-1 matrices are exact integers for these sizes
    Hf = torch.from_numpy(H).double()
    assert torch.equal(Hf @ Hf.T, n * torch.eye(n, dtype=torch.float64))
    Hn = hd.hadamard(n)
    assert torch.allclose(Hn @ Hn.T, torch.eye(n, dtype=torch.float64), atol=1e-12)


def test_4096_orthonormal():
    H = hd.hadamard(4096, dtype=torch.float32)
    assert torch.equal(H.abs(), torch.full_like(H, 1 / 64))
    assert torch.allclose(H[:64] @ H.T, torch.eye(4096)[:64], atol=1e-5)


def test_14336_rows_and_apply():
    n = 14336
    H = hd.hadamard(n, dtype=torch.float32)
    assert H.shape == (n, n)
    rows = torch.tensor([0, 1, 511, 512, 7000, n - 1])
    # structure: kron(H28, S512), exact entries +-1/sqrt(n)
    H28 = torch.from_numpy(hd.hadamard_int(28)).float()
    S = hd._sylvester_torch(512, torch.float32)
    expect = (H28[rows // 512][:, :, None] * S[rows % 512][:, None, :]).reshape(len(rows), n) * (1 / math.sqrt(n))
    assert torch.equal(H[rows], expect)
    e = torch.zeros(len(rows), n)
    e[torch.arange(len(rows)), rows] = 1.0
    assert torch.allclose(H[rows] @ H.T, e, atol=1e-5)
    x = torch.randn(3, n)
    assert torch.allclose(hd.apply_hadamard(x), x @ H, atol=1e-4)
    assert torch.allclose(hd.apply_hadamard(e), H[rows], atol=1e-7)


@pytest.mark.parametrize("n", [1, 2, 12, 20, 28, 36, 40, 52, 60, 108, 140, 156, 172, 64, 96, 160, 224, 1024, 3072])
def test_apply_matches_dense(n):
    x = torch.randn(5, n, dtype=torch.float64)
    H = hd.hadamard(n)
    assert torch.allclose(hd.apply_hadamard(x, n), x @ H, atol=1e-12)
    assert torch.allclose(hd.apply_hadamard(x, n, inverse=True), x @ H.T, atol=1e-12)
    x32 = x.float()
    assert torch.allclose(hd.apply_hadamard(x32), x32 @ H.float(), atol=1e-5)


def test_apply_batched_chunked_bf16():
    x = torch.randn(2, 3, 4 * 12 * 8)
    y = hd.apply_hadamard(x, 96)  # 4 chunks of 96
    H = hd.hadamard(96, dtype=torch.float32)
    assert torch.allclose(y, x @ torch.block_diag(*[H] * 4), atol=1e-5)
    xb = x.to(torch.bfloat16)
    yb = hd.apply_hadamard(xb, 96)
    assert yb.dtype == torch.bfloat16
    assert torch.allclose(yb.float(), xb.float() @ torch.block_diag(*[H] * 4), atol=3e-2)


@given(st.sampled_from([12, 20, 28, 40, 52, 156, 172, 256, 768]), st.integers(1, 4))
def test_prop_apply_inverse_round_trip(n, rows):
    x = torch.randn(rows, n, dtype=torch.float64)
    y = hd.apply_hadamard(x)
    assert torch.allclose(hd.apply_hadamard(y, inverse=True), x, atol=1e-12)
    assert torch.allclose(y.norm(dim=-1), x.norm(dim=-1), rtol=1e-12)


def test_unsupported_errors_and_block_diagonal():
    for n in [3, 14, 6, 22]:
        with pytest.raises(HadamardError, match=rf"n={n}\b.*Supported"):
            hd.hadamard(n)
        with pytest.raises(HadamardError, match=rf"n={n}\b"):
            hd.apply_hadamard(torch.randn(2, n))
    with pytest.raises(HadamardError, match="n=0"):
        hd.hadamard(0)
    with pytest.raises(HadamardError, match=r"\(2, 10\)"):
        hd.apply_hadamard(torch.randn(2, 10), 4)
    # block-diagonal fallback: 116 = 4 * 29 (29, 58, 116 are not base orders) -> 29 copies of H_4;
    # 324 = 4 * 81 -> largest supported divisor 108 (3 copies of H_108)
    for n, bexp in [(116, 4), (324, 108)]:
        assert not hd.is_supported(n)
        assert hd.largest_supported_divisor(n) == bexp
    n = 324
    b = hd.largest_supported_divisor(n)
    H = hd.hadamard(n, block_diagonal=True)
    assert torch.allclose(H @ H.T, torch.eye(n, dtype=torch.float64), atol=1e-12)
    assert torch.equal(H[:b, :b], hd.hadamard(b))
    assert torch.equal(H[:b, b:2 * b], torch.zeros(b, b, dtype=torch.float64))
    x = torch.randn(3, n, dtype=torch.float64)
    assert torch.allclose(hd.apply_hadamard(x, block_diagonal=True), x @ H, atol=1e-12)
    assert "block_diagonal" in hd.supported_sizes_note()


def test_cache_returns_fresh_tensor():
    a = hd.hadamard(64)
    a.zero_()
    assert hd.hadamard(64).abs().sum() > 0


def test_dtype():
    assert hd.hadamard(12, dtype=torch.float32).dtype == torch.float32
    with pytest.raises(HadamardError):
        hd.hadamard(12, dtype=torch.int32)


def test_fwht_chunked_stages_are_bitwise_the_stacked_stages():
    """_fwht_ runs its butterfly stages chunk by chunk of rows into scratch buffers: the same sums and differences in
    the same order as whole-tensor stages stacked pairwise, so the same bits (fp32 and fp64, chunk boundaries inside
    the rows, a non-contiguous input), and under autograd it still has a gradient."""
    from qwc import hadamard as hmod

    def stacked(x):
        p, lead, h = x.shape[-1], x.shape[:-1], 1
        while h < p:
            y = x.reshape(*lead, p // (2 * h), 2, h)
            a, b = y[..., 0, :], y[..., 1, :]
            x = torch.stack((a + b, a - b), dim=-2).reshape(*lead, p)
            h *= 2
        return x

    g = torch.Generator().manual_seed(0)
    for shape in [(3, 1, 12, 256), (7, 2, 28, 512), (300, 64), (2, 3, 16384), (16,), (5, 2)]:
        for dt in (torch.float64, torch.float32):
            x = (torch.randn(*shape, generator=g) * 3).to(dt)
            assert torch.equal(hmod._fwht_(x), stacked(x)), (shape, dt)
    x = torch.randn(64, 33, dtype=torch.float64, generator=g)[:, :32]
    assert torch.equal(hmod._fwht_(x), stacked(x))
    x = torch.randn(4, 64, dtype=torch.float64, generator=g, requires_grad=True)
    y = hmod._fwht_(x)
    y.sum().backward()
    assert torch.equal(y.detach(), stacked(x.detach())) and x.grad is not None
