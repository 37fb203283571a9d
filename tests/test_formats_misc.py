"""Format registry, BF16 and symmetric INT fake-quant."""

import pytest
import torch

from qwc.errors import FormatError
from qwc.formats import FORMATS, bf16, get_format, intq


def test_registry():
    expect = {"nvfp4": (4, 16), "fp8_e4m3": (8, None), "bf16": (16, None), "fp32": (32, None),
              "int4_g128": (4, None), "int8": (8, None)}
    assert set(FORMATS) == set(expect)
    for n, (bits, block) in expect.items():
        f = get_format(n)
        assert (f.name, f.bits, f.block) == (n, bits, block)


def test_unknown_format_lists_known():
    with pytest.raises(FormatError, match=r"'nvfp5'.*bf16.*nvfp4"):
        get_format("nvfp5")


def test_bf16():
    x = torch.randn(5, 7)
    assert torch.equal(bf16.quantize_dequantize(x), x.to(torch.bfloat16).float())
    assert bf16.quantize(x).dtype == torch.bfloat16
    x[0, 0] = float("inf")
    with pytest.raises(FormatError, match=r"\(5, 7\).*'h'"):
        bf16.quantize_dequantize(x, name="h")


def test_int4_group128():
    x = torch.randn(3, 256)
    y = intq.quantize_dequantize(x, 4, group_size=128)
    g = x.reshape(3, 2, 128)
    scale = g.abs().amax(-1, keepdim=True) / 7
    ref = (torch.round(g / scale).clamp(-8, 7) * scale).reshape(3, 256)
    assert torch.equal(y, ref)
    assert torch.equal(intq.int4_g128(x), y)
    # at most 16 distinct levels per group
    assert all(len(torch.unique(y.reshape(3, 2, 128)[i, j])) <= 16 for i in range(3) for j in range(2))
    with pytest.raises(FormatError, match=r"K=200.*\(3, 200\).*128"):
        intq.quantize_dequantize(torch.randn(3, 200), 4, group_size=128)


def test_int8_per_channel_and_clip():
    x = torch.randn(4, 33)
    y = intq.quantize_dequantize(x, 8)
    scale = x.abs().amax(-1, keepdim=True) / 127
    assert torch.equal(y, torch.round(x / scale).clamp(-128, 127) * scale)
    assert torch.equal(intq.int8_per_channel(x, axis=0), intq.quantize_dequantize(x, 8, axis=0))
    yc = intq.quantize_dequantize(x, 8, clip_ratio=0.9)
    assert (yc.abs().amax(-1) <= x.abs().amax(-1) * 0.9 * 128 / 127 + 1e-6).all()
    z = torch.zeros(2, 128)
    assert torch.equal(intq.quantize_dequantize(z, 4, group_size=128), z)
    with pytest.raises(FormatError, match="NaN"):
        intq.quantize_dequantize(torch.tensor([float("nan")]), 8)
    with pytest.raises(FormatError, match="clip_ratio"):
        intq.quantize_dequantize(x, 8, clip_ratio=0)
