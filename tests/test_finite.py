"""qwc.finite.all_finite: the one-read finiteness check says what torch.isfinite(t).all() says."""
import torch

from qwc.finite import all_finite


def test_all_finite_matches_isfinite():
    for dt in (torch.float32, torch.float64, torch.bfloat16, torch.float16):
        x = torch.randn(50, 7).to(dt)
        assert all_finite(x)
        for bad in (float("nan"), float("inf"), -float("inf")):
            y = x.clone()
            y[13, 4] = bad
            assert not all_finite(y) and not all_finite(y.T), (dt, bad)
    assert all_finite(torch.empty(0, 3)) and all_finite(torch.arange(5)) and all_finite(torch.zeros(3, dtype=torch.bool))
    f8 = torch.tensor([1.0, 2.0]).to(torch.float8_e4m3fn)
    assert all_finite(f8)
    assert not all_finite(torch.tensor([1.0, float("nan")]).to(torch.float8_e4m3fn))
    assert all_finite(torch.randn(3, requires_grad=True))
