"""NVFP4 / E2M1: bit-exactness against torchao (a required test dependency: plain import) and properties."""


import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
import numpy as np

import torchao.prototype.mx_formats.nvfp4_tensor as tao_nv
from torchao.prototype.custom_fp_utils import _f32_to_floatx_unpacked
from torchao.prototype.mx_formats.kernels import f4_unpacked_to_f32, pack_uint4

from qwc.errors import FormatError
from qwc.formats import e2m1, nvfp4

GRID = [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0]


def tao_quant(x, pts):
    """torchao reference: (scales e4m3, packed uint8, dequantized fp32)."""
    s, packed = tao_nv.nvfp4_quantize(x.contiguous(), 16, pts)
    t = tao_nv.NVFP4Tensor.to_nvfp4(x.reshape(-1, x.shape[-1]).contiguous(), 16, per_tensor_scale=pts)
    return s, packed, t.dequantize(torch.float32).reshape(x.shape)


def assert_matches_torchao(x, pts=None):
    q = nvfp4.quantize(x, per_tensor_scale=pts)
    ref_pts = q.per_tensor_scale if pts is None else torch.as_tensor(pts, dtype=torch.float32)
    s, packed, dq = tao_quant(x, ref_pts)
    assert q.scales.dtype == torch.float8_e4m3fn
    assert q.scales.shape == (*x.shape[:-1], x.shape[-1] // 16)
    assert q.packed.shape == (*x.shape[:-1], x.shape[-1] // 2)
    assert torch.equal(q.scales.view(torch.uint8), s.view(torch.uint8).reshape(q.scales.shape))
    assert torch.equal(q.packed, packed.reshape(q.packed.shape))
    mine = q.dequantize()
    # bitwise (including the sign of zero)
    assert torch.equal(mine.view(torch.int32), dq.reshape(mine.shape).view(torch.int32))
    fq = nvfp4.quantize_dequantize(x, per_tensor_scale=pts)
    assert torch.equal(fq.view(torch.int32), mine.view(torch.int32))
    return q


# ----------------------------------------------------------------------------- E2M1 element level

def _all_interesting_fp32():
    vals = []
    for g in GRID + [0.25, 0.75, 1.25, 1.75, 2.5, 3.5, 5.0, 6.5, 7.0, 100.0, 1e-45, 1e-38, 1e-7]:
        t = torch.tensor(g, dtype=torch.float32)
        vals += [t, torch.nextafter(t, torch.tensor(-1.0)), torch.nextafter(t, torch.tensor(100.0))]
    v = torch.stack(vals).clamp(min=0)
    rnd = torch.rand(4000) * 7
    v = torch.cat([v, rnd])
    return torch.cat([v, -v, torch.tensor([-0.0, 0.0])])


def test_e2m1_encode_matches_torchao_on_ties_and_neighbours():
    v = _all_interesting_fp32().clamp(-6, 6)
    mine = e2m1.encode(v)
    ref = _f32_to_floatx_unpacked(v.contiguous(), 2, 1)
    assert torch.equal(mine, ref)
    assert torch.equal(e2m1.decode(mine).view(torch.int32), f4_unpacked_to_f32(ref).view(torch.int32))


def test_e2m1_round_to_grid_equals_decode_encode():
    v = _all_interesting_fp32()
    a = e2m1.round_to_grid(v)
    b = e2m1.decode(e2m1.encode(v))
    assert torch.equal(a.view(torch.int32), b.view(torch.int32))


def test_e2m1_exact_ties_rne():
    ties = torch.tensor([0.25, 0.75, 1.25, 1.75, 2.5, 3.5, 5.0])
    expect = torch.tensor([0.0, 1.0, 1.0, 2.0, 2.0, 4.0, 4.0])
    assert torch.equal(e2m1.decode(e2m1.encode(ties)), expect)
    assert torch.equal(e2m1.decode(e2m1.encode(-ties)), -expect)
    # saturation and codes
    assert e2m1.encode(torch.tensor([1e30])).item() == 7
    assert e2m1.encode(torch.tensor([-1e30])).item() == 15
    assert e2m1.encode(torch.tensor([-0.0])).item() == 8
    assert torch.equal(e2m1.decode(torch.arange(8, dtype=torch.uint8)), torch.tensor(GRID))


def test_e2m1_pack_low_nibble_first_matches_torchao():
    codes = torch.randint(0, 16, (5, 6, 32), dtype=torch.uint8)
    p = e2m1.pack(codes)
    assert torch.equal(p, pack_uint4(codes))
    assert p[0, 0, 0].item() == (codes[0, 0, 0].item() | (codes[0, 0, 1].item() << 4))
    assert torch.equal(e2m1.unpack(p), codes)
    with pytest.raises(FormatError, match=r"\(3,\)"):
        e2m1.pack(torch.zeros(3, dtype=torch.uint8))


def test_e2m1_nan_is_error():
    with pytest.raises(FormatError, match="NaN"):
        e2m1.encode(torch.tensor([1.0, float("nan")]), name="w")


# ----------------------------------------------------------------------------- NVFP4 vs torchao

@pytest.mark.parametrize("shape", [(4, 16), (8, 64), (3, 5, 32), (2, 3, 4, 48)])
@pytest.mark.parametrize("seed", [0, 1])
def test_random_matches_torchao(shape, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, generator=g) * torch.exp(torch.randn(shape, generator=g) * 2)
    assert_matches_torchao(x)


def test_bf16_input_matches_torchao():
    x = (torch.randn(16, 64) * 10).to(torch.bfloat16)
    q = assert_matches_torchao(x)
    assert q.dequantize().dtype == torch.float32


def test_explicit_per_tensor_scale_matches_torchao():
    x = torch.randn(8, 64) * 3
    for pts in [1.0, 0.001, 0.37, 5.0]:
        assert_matches_torchao(x, torch.tensor(pts))


def test_exact_ties_between_grid_points():
    # pts = 1 and block amax 6 -> block scale exactly 1, so the scaled values are the inputs themselves.
    ties = [0.25, 0.75, 1.25, 1.75, 2.5, 3.5, 5.0, 6.0]
    row = torch.tensor(ties + [-t for t in ties])
    x = torch.stack([row, row * 2, row * 0.5, row * 2 ** -4])  # block scales 1, 2, 0.5, 2**-4: still exact ties
    q = assert_matches_torchao(x, torch.tensor(1.0))
    dq = q.dequantize()
    expect = torch.tensor([0.0, 1.0, 1.0, 2.0, 2.0, 4.0, 4.0, 6.0])
    expect = torch.cat([expect, -expect])
    for i, f in enumerate([1, 2, 0.5, 2 ** -4]):
        assert torch.equal(dq[i], expect * f)


def test_all_zero_blocks_and_tensor():
    x = torch.randn(4, 64)
    x[1] = 0
    x[2, 16:32] = 0
    x[3, :16] = -0.0
    assert_matches_torchao(x)
    z = torch.zeros(4, 32)
    q = nvfp4.quantize(z)
    # convention: all-zero tensor -> per_tensor_scale 1.0, block scales 2**-6 (byte 0x08), codes 0, dq exactly 0
    assert q.per_tensor_scale.item() == 1.0
    assert (q.scales.view(torch.uint8) == 0x08).all()
    assert (q.packed == 0).all()
    assert torch.equal(q.dequantize(), z)
    assert_matches_torchao(z, torch.tensor(1.0))
    nz = -torch.zeros(2, 16)
    assert (nvfp4.quantize(nz).packed == 0x88).all()
    assert torch.equal(nvfp4.quantize_dequantize(nz).view(torch.int32), nz.view(torch.int32))


def test_negative_zero_and_sign():
    x = torch.tensor([[-0.0, 0.0, -1e-20, 1e-20] + [1.0] * 12])
    q = assert_matches_torchao(x)
    codes = q.codes()[0, :4].tolist()
    assert codes == [8, 0, 8, 0]


@pytest.mark.parametrize("mag", [1e30, 1e-30, 5e37, 1e-20])
def test_huge_and_tiny_magnitudes(mag):
    x = torch.randn(4, 64).clamp(-6, 6) * mag
    q = assert_matches_torchao(x)
    rel = (q.dequantize() - x).abs().max() / x.abs().max()
    assert rel < 0.2


def test_subnormal_and_mixed_magnitude_blocks():
    x = torch.randn(6, 32)
    x[0, :8] = 1e-40  # fp32 subnormals next to normals in one block
    x[1] = torch.tensor([1e-42, -3e-41] * 16)
    x[2, 0] = 1e20  # a huge outlier in a block of ordinary values
    x[3, 5] = -1e-30
    x[4, 17] = 1e15
    assert_matches_torchao(x)
    # a whole-tensor of subnormals: pts clamps at 2**-120 (documented), finite results
    sub = torch.full((2, 16), 1e-40)
    q = nvfp4.quantize(sub)
    assert q.per_tensor_scale.item() == 2.0 ** -120
    assert torch.isfinite(q.dequantize()).all()
    assert torch.equal(q.dequantize(), nvfp4.quantize_dequantize(sub))


def test_block_scale_clamps_to_e4m3_tiny_and_448():
    # blocks far below the tensor amax -> block scale clamps at 2**-6 (never subnormal e4m3)
    x = torch.ones(1, 48)
    x[0, :16] = 1e6
    x[0, 16:32] = 1e-6
    q = assert_matches_torchao(x)
    s = q.scales.float()[0]
    assert s[0].item() == 448.0
    assert s[1].item() == 2.0 ** -6


def test_default_pts_matches_torchao_helper():
    x = torch.randn(4, 32) * 7
    assert torch.equal(nvfp4.default_per_tensor_scale(x), tao_nv.per_tensor_amax_to_scale(x.abs().amax()))


def test_dequantize_function_and_noncontiguous():
    x = torch.randn(64, 32).t()  # non-contiguous [32, 64]
    q = nvfp4.quantize(x, name="w")
    assert q.shape == (32, 64)
    assert torch.equal(nvfp4.dequantize(q.packed, q.scales, q.per_tensor_scale), q.dequantize())
    assert_matches_torchao(x.contiguous())


# ----------------------------------------------------------------------------- errors

def test_errors():
    with pytest.raises(FormatError, match=r"\(4, 24\).*'layer.w'|'layer.w'.*\(4, 24\)"):
        nvfp4.quantize(torch.randn(4, 24), name="layer.w")
    with pytest.raises(FormatError, match="K=24"):
        nvfp4.quantize_dequantize(torch.randn(4, 24))
    x = torch.randn(2, 16)
    x[1, 3] = float("nan")
    with pytest.raises(FormatError, match=r"NaN or Inf.*\(2, 16\).*'a'"):
        nvfp4.quantize(x, name="a")
    x[1, 3] = float("inf")
    with pytest.raises(FormatError, match="NaN or Inf"):
        nvfp4.quantize_dequantize(x)
    with pytest.raises(FormatError, match="0-dim"):
        nvfp4.quantize(torch.tensor(1.0))
    with pytest.raises(FormatError, match="per_tensor_scale"):
        nvfp4.quantize(torch.randn(2, 16), per_tensor_scale=0.0)
    with pytest.raises(FormatError, match="per_tensor_scale"):
        nvfp4.quantize(torch.randn(2, 16), per_tensor_scale=float("inf"))
    with pytest.raises(FormatError, match="dtype"):
        nvfp4.quantize(torch.ones(2, 16, dtype=torch.int32))
    q = nvfp4.quantize(torch.randn(2, 32))
    with pytest.raises(FormatError, match="do not match"):
        nvfp4.dequantize(q.packed[:, :8], q.scales, q.per_tensor_scale)


# ----------------------------------------------------------------------------- properties

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False, width=32)
arrays = hnp.arrays(np.float32, st.tuples(st.integers(1, 4), st.sampled_from([16, 32, 64])), elements=finite)


def _half_step(v):
    a = v.abs()
    return torch.where(a < 2, 0.25, torch.where(a < 4, 0.5, 1.0))


@given(arrays)
def test_prop_matches_torchao(a):
    assert_matches_torchao(torch.from_numpy(a))


@given(arrays)
def test_prop_round_trip_error_bound(a):
    x = torch.from_numpy(a)
    q = nvfp4.quantize(x)
    dq = q.dequantize()
    hp = (q.per_tensor_scale * q.scales.float()).repeat_interleave(16, dim=-1)
    v = x / hp  # element position on the grid of its block
    inside = v.abs() <= 6
    bound = _half_step(v) * hp * (1 + 1e-5) + 1e-30
    assert ((dq - x).abs() <= bound)[inside].all()
    # saturated elements land on +-6 * block scale
    assert torch.equal(dq[~inside], (torch.sign(x) * 6 * hp)[~inside])


@given(arrays)
def test_prop_monotone_within_block(a):
    x = torch.from_numpy(a)
    dq = nvfp4.quantize_dequantize(x)
    xb = x.reshape(-1, 16)
    db = dq.reshape(-1, 16)
    order = torch.argsort(xb, dim=-1, stable=True)
    sorted_dq = torch.gather(db, -1, order)
    assert (sorted_dq[:, 1:] >= sorted_dq[:, :-1]).all()


@given(arrays)
def test_prop_sign_symmetry(a):
    x = torch.from_numpy(a)
    q1, q2 = nvfp4.quantize(x), nvfp4.quantize(-x)
    assert torch.equal(q1.scales.view(torch.uint8), q2.scales.view(torch.uint8))
    assert torch.equal(q1.codes() ^ 8, q2.codes())
    assert torch.equal(nvfp4.quantize_dequantize(-x), -nvfp4.quantize_dequantize(x))


@given(arrays, st.integers(-20, 20))
def test_prop_power_of_two_scale_equivariance(a, k):
    x = torch.from_numpy(a)
    if x.abs().max() < 1e-3:
        return
    f = 2.0 ** k
    assert torch.equal(nvfp4.quantize_dequantize(x * f), nvfp4.quantize_dequantize(x) * f)


@given(arrays)
def test_prop_saturation_explicit_scale(a):
    x = torch.from_numpy(a)
    # a per-tensor scale 4x too small: block scales saturate at 448, elements at +-6
    pts = nvfp4.default_per_tensor_scale(x) / 4
    if pts.item() < nvfp4.PTS_MIN:
        return
    q = assert_matches_torchao(x, pts)
    assert (q.scales.float() <= 448).all()
    top = 6.0 * (pts * torch.tensor(448.0))  # fp32, the order dequantize uses
    dq = q.dequantize()
    assert (dq.abs() <= top).all()
    if x.abs().max() > 0:
        assert dq.abs().max() == top  # the tensor's amax element saturates


def test_fake_quant_speed_reasonable():
    import time

    x = torch.randn(2048, 2048)
    nvfp4.quantize_dequantize(x)
    t = time.perf_counter()
    nvfp4.quantize_dequantize(x)
    assert time.perf_counter() - t < 2.0


@given(hnp.arrays(np.float32, st.integers(1, 64),
                  elements=st.floats(allow_nan=False, allow_infinity=False, width=32, allow_subnormal=True)))
def test_prop_e2m1_encode_matches_torchao(a):
    x = torch.from_numpy(a)
    assert torch.equal(e2m1.encode(x), _f32_to_floatx_unpacked(x.contiguous(), 2, 1))
    assert torch.equal(e2m1.round_to_grid(x).view(torch.int32), e2m1.decode(e2m1.encode(x)).view(torch.int32))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_activation_rows_refuse_non_finite_naming_the_tensor(bad):
    """The per-token activation path checks finiteness through its row absmax (no separate pass): one bad element
    anywhere, even in a row whose other blocks are zero, fails with the tensor's name."""
    from qwc.formats import activation
    x = torch.zeros(3, 48)
    x[0] = torch.randn(48)
    x[2, 37] = bad
    with pytest.raises(FormatError, match=r"NaN or Inf.*'blocks\.0\.attn\.q'"):
        activation.fake_quant(x, "nvfp4", name="blocks.0.attn.q")
    x[2, 37] = 1.0
    y = activation.fake_quant(x, "nvfp4", name="blocks.0.attn.q")
    for i in range(3):    # each row as its own tensor with its row scale (the documented equivalence)
        ref = nvfp4.quantize(x[i], per_tensor_scale=activation.nvfp4_row_scales(x[i:i + 1])[0, 0]).dequantize()
        assert torch.equal(y[i].view(torch.int32), ref.view(torch.int32))


def test_activation_rows_fast_path_equals_the_composition_bit_for_bit():
    """nvfp4_rows' inlined path (max-pool block absmax, in-place grid rounding) against the plain composition it
    inlines (taken for inputs that require grad): zero rows, subnormal, huge, mixed-magnitude, bf16, batched, strided."""
    from qwc.formats import activation
    g = torch.Generator().manual_seed(3)
    cases = [torch.randn(37, 64, generator=g), torch.randn(5, 7, 48, generator=g) * 1e30,
             torch.randn(9, 32, generator=g) * 1e-42, torch.randn(11, 64, generator=g).to(torch.bfloat16),
             torch.randn(6, 128, generator=g)[:, ::2], torch.zeros(0, 32)]
    mixed = torch.randn(8, 160, generator=g) * torch.logspace(-30, 30, 160)
    mixed[::3] = 0
    mixed[1, :16] = 0
    cases.append(mixed * (torch.rand(8, 160, generator=g) < 0.5))
    for x in cases:
        fast = activation.nvfp4_rows(x)
        ref = activation.nvfp4_rows(x.float().clone().requires_grad_(True)).detach()
        assert fast.shape == x.shape and torch.equal(fast.view(torch.int32), ref.view(torch.int32))
