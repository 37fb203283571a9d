"""The emulated model of a compile's plan for a pass that runs it (the schedule: q0 and its trial schedules), held as
the planned Linears' stored tensors, not as decoded fp32 weights.

``Emulation(state)`` lowers each planned Linear once (qwc.lowering.lower_layer: packed NVFP4 / INT codes, scales,
BF16 outlier columns, vectors; about 4.5 bits per weight) and ``model(protect)`` builds an emulated model from them:
a structural copy of the FP model (every other tensor shared) whose planned Linears are PackedEmulatedLinears of
those tensors, each decoding its layer for a forward where the shared DecodedCache (``cache_bytes`` per device) does
not hold it. Every model of one Emulation shares the stored tensors and the cache (a trial schedule changes
activation formats only), so holding q0 and a trial model costs the stored tensors once, plus the cache, plus one
layer decoded at a time: about 0.56 + 4 x (cached fraction) bytes per weight instead of 4 per weight and model. The
numerics are the EmulatedLinear's (the same decoding of the same bytes), so every score and decision is unchanged.
"""
from __future__ import annotations

import copy

import torch

from .lowering import lower_layer

# decoded layers kept per device for the emulated models of one Emulation (qwc.memory counts it): a compile whose
# candidates decode to less keeps every layer decoded, as before; a larger one decodes the rest per forward
DEFAULT_DECODED_CACHE_BYTES = 2 * 1024 ** 3


class Emulation:
    def __init__(self, state, cache_bytes: int | None = None):
        from qwc.backends.emulator.linear import DecodedCache
        self.state = state
        self.layers = {f: lower_layer(lp, state.weights[f]) for f, lp in state.plan.layers.items()}
        self.cache = DecodedCache(DEFAULT_DECODED_CACHE_BYTES if cache_bytes is None else cache_bytes)

    def model(self, protect=None):
        """The emulator's model of the plan and weights as lowered; ``protect`` = (stream, steps, format, fqns)
        applies a trial schedule on a copy of the plan (the state's own plan is untouched)."""
        from qwc.backends.emulator.backend import quantize_layers_packed
        state, plan = self.state, self.state.plan
        if protect is not None:
            stream, steps, fmt, fqns = protect
            plan = copy.deepcopy(plan)
            plan.schedules[stream].protected_steps = list(steps)
            plan.schedules[stream].protected_format = fmt
            for f in fqns:
                plan.layers[f].a_format_protected = fmt
        # with block offloading the stored tensors are host masters, onloaded per block: decoded on the device there
        model = quantize_layers_packed(structural_copy(state.model), plan, self.layers, list(plan.layers),
                                       self.cache, prefill=state.offload is None).eval()
        if state.offload is not None:
            state.offload.attach(model)
        return model


def structural_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of the module tree that shares every parameter and buffer tensor with ``model``: swapping a Linear
    of the copy (setattr on its parent) leaves ``model`` untouched, and no weight is copied."""
    memo: dict[int, torch.nn.Module] = {}

    def cp(m):
        if id(m) in memo:
            return memo[id(m)]
        new = copy.copy(m)
        new.__dict__ = {k: (copy.copy(v) if isinstance(v, dict) else v) for k, v in m.__dict__.items()}
        memo[id(m)] = new
        for name, child in m._modules.items():
            new._modules[name] = None if child is None else cp(child)
        return new
    return cp(model)
