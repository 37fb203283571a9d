"""The compile's forwards in fp32 without an fp32 copy of the model.

A checkpoint loaded in another dtype (the released bf16, memory-mapped) stays in it. ``fp32_forwards(model)`` makes
the model compute exactly as its fp32 copy would, one Linear at a time:

* every nn.Linear whose weight is not fp32 keeps it in its storage dtype (the checkpoint's memory-mapped tensor, the
  tensor the passes and the lowering start from) and casts it to fp32 for the duration of each call
  (``F.linear(x, weight.float(), bias)``): the fp32 copy of one Linear's weight is alive at a time, freed as the call
  returns;
* every other floating tensor (the Linears' biases, norms, convolutions, modulation tables, buffers: about 0.01 GiB
  for the full Fast-WAM or LingBot-VA) is cast to fp32 in place, as ``model.float()`` did.

Casting bf16 (or fp16) to fp32 is exact, so every forward, statistic and decision equals the one of the model cast
whole to fp32 (tests/test_compute_dtype.py compiles both ways and compares the artifacts byte for byte). A model whose
parameters are all fp32 already (the tiny configs) is left untouched: no hook, nothing cast.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .errors import QwcError

ON_CALL = "_qwc_fp32_on_call"      # set on the Linears that cast their weight per call


class _Fp32Call:
    """The forward of a Linear whose weight stays in its storage dtype: the product in fp32, as the fp32 model's."""

    def __init__(self, linear: nn.Linear):
        self.linear = linear

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        lin = self.linear
        return F.linear(x, lin.weight.float(), lin.bias)


def fp32_forwards(model: nn.Module) -> nn.Module:
    """Make ``model``'s forwards fp32 (see the module docstring), in place; returns it. The Linears' weights keep
    their storage dtype (``storage_linears`` lists them)."""
    if all(t.dtype == torch.float32 for t in model.parameters() if t.is_floating_point()):
        return model
    for m in model.modules():
        for name, p in list(m._parameters.items()):
            if p is None or not p.is_floating_point() or p.dtype == torch.float32:
                continue
            if isinstance(m, nn.Linear) and name == "weight":
                continue
            m._parameters[name] = nn.Parameter(p.detach().float(), requires_grad=p.requires_grad)
        for name, b in list(m._buffers.items()):
            if b is not None and b.is_floating_point() and b.dtype != torch.float32:
                m._buffers[name] = b.float()
        if isinstance(m, nn.Linear) and m.weight.dtype != torch.float32 and not getattr(m, ON_CALL, False):
            if type(m).forward is not nn.Linear.forward:
                raise QwcError(f"{type(m).__name__} (a Linear subclass with its own forward) holds a "
                               f"{m.weight.dtype} weight: qwc cannot run it in fp32 without casting the model")
            m.forward = _Fp32Call(m)
            setattr(m, ON_CALL, True)
    dtypes = {t.dtype for t in model.parameters() if t.is_floating_point()}
    first = next((t for t in model.parameters() if t.is_floating_point()), None)
    if first is not None and first.dtype != torch.float32:
        # plugins take the input dtype of the model's first parameter (qwc.arch.model_placement): it must be fp32
        raise QwcError(f"{type(model).__name__}: its first parameter is a {first.dtype} Linear weight, so its inputs "
                       f"would be built in {first.dtype} (parameter dtypes {sorted(map(str, dtypes))})")
    return model


def storage_linears(model: nn.Module) -> list[str]:
    """The Linears of ``model`` that keep their weight in a storage dtype other than fp32 (cast per call)."""
    return [n for n, m in model.named_modules() if getattr(m, ON_CALL, False)]
