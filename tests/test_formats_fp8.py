"""FP8 E4M3 (float8_e4m3fn, saturating) quantization: exactness against torch's cast, conventions, properties."""

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from qwc.errors import FormatError
from qwc.formats import fp8


def ref(x, dim):
    amax = x.abs().amax(dim=dim, keepdim=True)
    scale = amax / 448.0
    scale[scale == 0] = 1.0
    return (x / scale).clamp(-448.0, 448.0).to(torch.float8_e4m3fn), scale


@pytest.mark.parametrize("shape,axis", [((7, 64), -1), ((7, 64), 0), ((2, 3, 32), -1), ((5, 16), None), ((3, 4, 8), (0, 2))])
def test_matches_torch_cast(shape, axis):
    x = torch.randn(shape) * torch.exp(torch.randn(shape) * 3)
    q = fp8.quantize(x, axis=axis)
    dims = tuple(range(x.dim())) if axis is None else axis
    d, s = ref(x, dims)
    assert q.data.dtype == torch.float8_e4m3fn
    assert torch.equal(q.scale, s)
    assert torch.equal(q.data.view(torch.uint8), d.view(torch.uint8))
    dq = q.dequantize()
    assert torch.equal(dq, d.float() * s)
    assert torch.equal(fp8.quantize_dequantize(x, axis=axis), dq)


def test_scale_shapes_per_token_and_per_channel():
    x = torch.randn(10, 32)
    assert fp8.quantize(x, axis=-1).scale.shape == (10, 1)  # per token / per output channel (row)
    assert fp8.quantize(x, axis=0).scale.shape == (1, 32)
    assert fp8.quantize(x, axis=None).scale.shape == (1, 1)
    w = torch.randn(3, 4, 16)
    assert fp8.quantize(w).scale.shape == (3, 4, 1)


def test_row_amax_maps_to_448_exactly():
    x = torch.randn(6, 40)
    q = fp8.quantize(x)
    top = q.data.float().abs().amax(dim=-1)
    assert (top == 448.0).all()


def test_zero_rows_scale_one():
    x = torch.randn(4, 16)
    x[2] = 0
    q = fp8.quantize(x)
    assert q.scale[2, 0].item() == 1.0
    assert (q.data[2].float() == 0).all()
    z = torch.zeros(3, 8)
    assert torch.equal(fp8.quantize_dequantize(z), z)
    assert torch.equal(fp8.quantize(z, axis=None).scale, torch.ones(1, 1))


def test_saturation_with_explicit_scale():
    x = torch.tensor([[1000.0, -1000.0, 447.0, 449.0, 1e30, -1e30, 0.0, 500.0]])
    q = fp8.quantize(x, scale=torch.tensor(1.0))
    assert q.data.float().tolist() == [[448.0, -448.0, 448.0, 448.0, 448.0, -448.0, 0.0, 448.0]]
    q2 = fp8.quantize(x, scale=torch.tensor([[2.0]]))
    assert q2.data.float()[0, :2].tolist() == [448.0, -448.0]
    assert q2.dequantize()[0, 0].item() == 896.0


def test_huge_tiny_subnormal():
    x = torch.tensor([[1e30, 1.0, -1e-30, 0.0], [1e-40, -2e-41, 3e-42, 0.0], [1e-44, 0.0, 0.0, 0.0]])
    q = fp8.quantize(x)
    d, s = ref(x, -1)
    assert torch.equal(q.data.view(torch.uint8), d.view(torch.uint8))
    assert torch.isfinite(q.dequantize()).all()


def test_bf16_input():
    x = torch.randn(4, 32).to(torch.bfloat16)
    d, s = ref(x.float(), -1)
    assert torch.equal(fp8.quantize(x).data.view(torch.uint8), d.view(torch.uint8))


def test_errors():
    x = torch.randn(3, 16)
    x[1, 2] = float("nan")
    with pytest.raises(FormatError, match=r"NaN or Inf.*\(3, 16\).*'act'"):
        fp8.quantize(x, name="act")
    x[1, 2] = float("-inf")
    with pytest.raises(FormatError, match="NaN or Inf"):
        fp8.quantize_dequantize(x)
    with pytest.raises(FormatError, match="axis"):
        fp8.quantize(torch.randn(3, 4), axis=2)
    with pytest.raises(FormatError, match="scale"):
        fp8.quantize(torch.randn(3, 4), scale=torch.tensor(0.0))
    with pytest.raises(FormatError, match="dtype"):
        fp8.quantize(torch.ones(3, dtype=torch.int64))


finite = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False, allow_infinity=False, width=32)
arrays = hnp.arrays(np.float32, st.tuples(st.integers(1, 5), st.integers(1, 40)), elements=finite)


@given(arrays)
def test_prop_matches_reference(a):
    x = torch.from_numpy(a)
    d, s = ref(x, -1)
    q = fp8.quantize(x)
    assert torch.equal(q.data.view(torch.uint8), d.view(torch.uint8))


@given(arrays)
def test_prop_error_bound(a):
    x = torch.from_numpy(a)
    q = fp8.quantize(x)
    err = (q.dequantize() - x).abs()
    # half an ULP: relative 2**-4 in the normal range, absolute 2**-10 * scale in the subnormal range (< 2**-6)
    bound = torch.maximum(x.abs() * 2.0 ** -4, q.scale * 2.0 ** -10) * (1 + 1e-6)
    assert (err <= bound).all()


@given(arrays)
def test_prop_monotone_and_sign_symmetric(a):
    x = torch.from_numpy(a)
    dq = fp8.quantize_dequantize(x)
    order = torch.argsort(x, dim=-1, stable=True)
    s = torch.gather(dq, -1, order)
    assert (s[:, 1:] >= s[:, :-1]).all()
    assert torch.equal(fp8.quantize_dequantize(-x), -dq)


@given(arrays, st.floats(0.01, 100))
def test_prop_saturation(a, sc):
    x = torch.from_numpy(a)
    q = fp8.quantize(x, scale=torch.tensor(sc))
    over = x.abs() > 448 * sc * (1 + 2 ** -4)
    assert (q.data.float().abs() <= 448).all()
    assert (q.data.float()[over].abs() == 448).all()
