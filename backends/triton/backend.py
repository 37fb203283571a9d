"""The Triton GPU backend: loads an artifact onto a CUDA device with packed weights and runs every planned Linear
through the Triton kernels (kernels/), with the emulator's numerics (bit-identical activation quantizers, GEMMs within
fp32 accumulation rounding of the emulator's fp32 result; tests/test_triton_*.py).

Without CUDA the same kernels run on the CPU in Triton's interpreter (TRITON_INTERPRET=1; set automatically when no
CUDA device exists) - slow, meant for tests.
"""
from __future__ import annotations

import contextlib

from torch import nn

from qwc.backend import Backend, Capabilities
from qwc.errors import ArtifactError, CapabilityError
from qwc.lowering import QUANT_SUFFIXES
from qwc.plan import QuantPlan

from . import kernels
from .linear import TritonLinear, rotation_supported, supported_pair

W_FORMATS = ("nvfp4", "fp8_e4m3", "bf16", "fp32")
A_FORMATS = ("nvfp4", "fp8_e4m3", "bf16", "fp32")


def _device(device):
    import torch
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CapabilityError("backend 'triton': CUDA device requested but torch sees no CUDA device")
        if kernels.INTERPRET:
            raise CapabilityError("backend 'triton': TRITON_INTERPRET=1 runs the kernels on the CPU; load with "
                                  "device='cpu' or unset TRITON_INTERPRET")
    elif device.type == "cpu":
        if not kernels.INTERPRET:
            raise CapabilityError("backend 'triton' needs a CUDA device (or TRITON_INTERPRET=1 to run its kernels "
                                  "on the CPU in Triton's interpreter)")
    else:
        raise CapabilityError(f"backend 'triton' cannot run on device {device}")
    return device


def quantize_model(model: nn.Module, plan: QuantPlan, tensors: dict, device) -> nn.Module:
    """Replace every planned Linear by a TritonLinear holding the layer's stored (packed) tensors on ``device``."""
    for fqn, lp in plan.layers.items():
        try:
            old = model.get_submodule(fqn)
        except AttributeError:
            raise ArtifactError(f"plan layer {fqn} does not exist in the {plan.arch} model") from None
        if not isinstance(old, nn.Linear) or (old.in_features, old.out_features) != (lp.in_features, lp.out_features):
            raise ArtifactError(f"plan layer {fqn} ({lp.in_features}->{lp.out_features}) does not match the model's "
                                f"{type(old).__name__}")
        parts = {s: tensors[f"{fqn}.{s}"] for s in QUANT_SUFFIXES if f"{fqn}.{s}" in tensors}
        need = {"nvfp4": ("weight_packed", "weight_scale", "weight_global_scale"),
                "fp8_e4m3": ("weight_fp8", "weight_scale"), "bf16": ("weight",), "fp32": ("weight",)}[lp.w_format]
        for s in need + (("smooth",) if lp.smoothing else ()) + (("perm",) if lp.permuted else ()):
            if s not in parts:
                raise ArtifactError(f"weights.safetensors lacks {fqn}.{s} (layer {fqn}, w_format {lp.w_format})")
        parent_name, _, child = fqn.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, TritonLinear(lp, plan, parts, device))
    return model


class TritonBackend(Backend):
    name = "triton"
    capabilities = Capabilities(
        w_formats=W_FORMATS, a_formats=A_FORMATS, devices=("cuda", "cpu (TRITON_INTERPRET=1)"),
        notes="W4A4 NVFP4 (portable in-kernel decode + fp16 MMA on sm_80/sm_90; tl.dot_scaled on sm_100/120, "
              "untested), W8A8 FP8 (fp8 MMA, sm_89+), mixed nvfp4/fp8/bf16 weight x activation pairs, BF16 outliers "
              "in the GEMM; fp32 activations only with fp32/bf16 weights (torch path)")

    def check(self, plan: QuantPlan) -> None:
        super().check(plan)
        for fqn, lp in plan.layers.items():
            if lp.w_hi_format is not None:
                raise CapabilityError(f"backend 'triton' cannot run {fqn}: {lp.w_hi_unit}-level mixed weight "
                                      f"precision ({lp.w_format} + {lp.w_hi_format}, the granularity ablation) has no "
                                      f"kernel; load it with backend='emulator'")
            for a in filter(None, (lp.a_format, lp.a_format_protected)):
                if not supported_pair(lp.w_format, a):
                    raise CapabilityError(f"backend 'triton' cannot run {fqn}: weight format {lp.w_format!r} with "
                                          f"activation format {a!r} (kernels: weights nvfp4/fp8_e4m3/bf16 x "
                                          f"activations nvfp4/fp8_e4m3/bf16; fp32 activations need fp32/bf16 weights)")
            if lp.rotation == "hadamard":
                why = rotation_supported(lp.in_features)
                if why:
                    raise CapabilityError(f"backend 'triton' cannot run {fqn}: {why}")

    def load(self, artifact, device=None):
        dev = _device(device)
        self.check(artifact.plan)
        return build_model(artifact.plan, artifact.tensors(), dev).eval()


@contextlib.contextmanager
def meta_parameters():
    """Build modules with every parameter on the meta device and every buffer real: a parameter's storage is dropped
    as it is registered, before its initialiser runs (an uninitialised torch.empty touches no memory)."""
    register = nn.Module.register_parameter

    def on_meta(module, name, param):
        if param is not None and param.device.type != "meta":
            param = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)
        register(module, name, param)

    nn.Module.register_parameter = on_meta
    try:
        yield
    finally:
        nn.Module.register_parameter = register


def build_model(plan: QuantPlan, tensors: dict, device) -> nn.Module:
    """The quantized model on ``device`` holding only what the artifact stores: the arch's model is built with meta
    parameters, every planned Linear becomes a TritonLinear (packed codes, scales, outlier columns, bias), every other
    tensor is loaded from the artifact. No FP weight of a quantized Linear is ever allocated."""
    from qwc.backends.emulator.backend import check_shell_tensors
    from qwc.plugins import registry
    arch = registry().arch(plan.arch)
    with meta_parameters():
        model = arch.build(plan.config, device="cpu", seed=0)
    names = check_shell_tensors(plan, model, tensors)
    model = quantize_model(model, plan, tensors, device)
    for name in sorted(names):
        owner, _, leaf = name.rpartition(".")
        mod = model.get_submodule(owner) if owner else model
        old = mod._parameters.get(leaf)
        if old is not None:
            mod._parameters[leaf] = nn.Parameter(tensors[name].to(device, old.dtype), requires_grad=False)
        else:
            mod._buffers[leaf] = tensors[name].to(device, mod._buffers[leaf].dtype)
    left = [n for n, t in list(model.named_parameters()) + list(model.named_buffers()) if t.device.type == "meta"]
    if left:
        raise ArtifactError(f"backend 'triton': the {plan.arch} model has tensors neither the artifact nor the build "
                            f"provides: {left[:10]}")
    model = model.to(device)       # the non-persistent buffers (rope tables, masks) the build made on the CPU
    for p in model.parameters():
        p.requires_grad_(False)
    return model
