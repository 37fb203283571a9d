"""The emulator backend: the executable specification of qwc's numerics (on the CPU, the reference; on CUDA too)."""
from __future__ import annotations

import torch
from torch import nn

from qwc.backend import Backend, Capabilities
from qwc.errors import ArtifactError, CapabilityError
from qwc.lowering import copy_tensors, decode_layer
from qwc.plan import QuantPlan
from qwc.plugins import registry
from qwc.tensor_check import check_structure, check_tensors

from .linear import DecodedCache, EmulatedLinear, ModeCopies, PackedEmulatedLinear

FORMATS = ("fp32", "bf16", "nvfp4", "fp8_e4m3", "int4_g128", "int8")


def quantize_model(model: nn.Module, plan: QuantPlan, tensors: dict) -> nn.Module:
    """Replace every planned Linear of ``model`` by its EmulatedLinear (in place); returns the model."""
    return quantize_layers(model, plan, tensors, list(plan.layers))


def _planned_linear(model: nn.Module, plan: QuantPlan, lp) -> tuple[nn.Module, str, nn.Linear]:
    """(parent module, attribute name, the Linear) of plan layer ``lp`` in ``model``, checked against the plan."""
    fqn = lp.fqn
    try:
        old = model.get_submodule(fqn)
    except AttributeError:
        raise ArtifactError(f"plan layer {fqn} does not exist in the {plan.arch} model") from None
    if not isinstance(old, nn.Linear) or (old.in_features, old.out_features) != (lp.in_features, lp.out_features):
        raise ArtifactError(f"plan layer {fqn} ({lp.in_features}->{lp.out_features}) does not match the model's "
                            f"{type(old).__name__}")
    parent_name, _, child = fqn.rpartition(".")
    return (model.get_submodule(parent_name) if parent_name else model), child, old


def quantize_layers(model: nn.Module, plan: QuantPlan, tensors: dict, fqns, decode=decode_layer) -> nn.Module:
    """Replace the planned Linears ``fqns`` of ``model`` by their EmulatedLinears (in place); returns the model."""
    for fqn in fqns:
        lp = plan.layers[fqn]
        parent, child, old = _planned_linear(model, plan, lp)
        dec = decode(lp, tensors)
        new = ModeCopies(lp, plan, dec["copies"]) if lp.mode_copies else EmulatedLinear(lp, plan, dec)
        setattr(parent, child, new.to(old.weight.device))     # the model's device (the compile's may be a GPU)
    return model


def quantize_layers_packed(model: nn.Module, plan: QuantPlan, layers: dict, fqns, cache: DecodedCache,
                           prefill: bool = True) -> nn.Module:
    """``quantize_layers`` with PackedEmulatedLinears: each module holds its layer's stored tensors (``layers``: fqn
    -> that layer's lowered tensors, qwc.lowering.lower_layer; shared, not copied where they are on the model's
    device) and decodes them per forward unless ``cache`` keeps the decoded layer (``prefill``: each layer decoded,
    and so checked, here, kept where the budget allows; off where the forwards run on another device, e.g. with
    block offloading). The numerics are the EmulatedLinears'."""
    def build(lp, stored, key, dev):
        try:        # shapes only, nothing decoded
            dec = decode_layer(lp, {k: torch.empty(t.shape, dtype=t.dtype, device="meta") for k, t in stored.items()})
        except (NotImplementedError, RuntimeError):     # a layout whose decoding reads values (the w_hi mask's count)
            dec = decode_layer(lp, stored)
        mod = PackedEmulatedLinear(lp, plan, {k: t.to(dev) for k, t in stored.items()}, cache, key,
                                   dec["main"].shape[1])
        if prefill:     # decoded (and checked) now, kept where the cache's budget allows
            mod.tensors()
        return mod

    for fqn in fqns:
        lp = plan.layers[fqn]
        parent, child, old = _planned_linear(model, plan, lp)
        dev = old.weight.device
        if lp.mode_copies:
            subs = {m: copy_tensors(fqn, m, layers[fqn]) for m in lp.mode_copies}
            new = ModeCopies(lp, plan, subs, make=lambda m, lp1, sub: build(lp1, sub, (fqn, m), dev))
        else:
            new = build(lp, layers[fqn], (fqn, None), dev)
        setattr(parent, child, new)
    return model


def meta_model(plan: QuantPlan, tensors: dict) -> nn.Module | None:
    """The emulated model of ``plan`` on the meta device, for tracing its modes without materialising weights: the
    arch built on meta (the artifact's tensors checked against it as for a load), each planned Linear an emulated
    module of meta tensors shaped as its decoded ones (decoded one layer at a time). None when the arch cannot be
    built on the meta device."""
    arch = registry().arch(plan.arch)
    try:
        model = arch.build(plan.config, device="meta", seed=0)
    except (NotImplementedError, RuntimeError):
        return None
    check_shell_tensors(plan, model, tensors)

    def meta(x):
        if isinstance(x, torch.Tensor):
            return torch.empty(x.shape, dtype=x.dtype, device="meta")
        return {k: meta(v) for k, v in x.items()} if isinstance(x, dict) else x

    spec = getattr(tensors, "spec", None)       # a qwc.spool.TensorSpool: (dtype, shape) without reading the tensor
    shells = {}
    for k in tensors:
        dtype, shape = spec(k) if spec else (tensors[k].dtype, tuple(tensors[k].shape))
        shells[k] = torch.empty(shape, dtype=dtype, device="meta")

    def decode(lp, t):
        # decoded on the meta device (shapes only, nothing read or computed); a layout whose decoding reads values
        # (the w_hi mask's count check) is decoded for real, one layer at a time
        try:
            return decode_layer(lp, shells)
        except (NotImplementedError, RuntimeError):
            return meta(decode_layer(lp, t))
    return quantize_layers(model, plan, tensors, list(plan.layers), decode=decode)


def build_fp_shell(plan: QuantPlan, tensors: dict) -> nn.Module:
    """The arch's model with every non-quantized tensor loaded from the artifact (strictly). Every stored tensor is
    validated against the plan and a meta-device build first (qwc.tensor_check), so nothing large is allocated for
    a plan or weights file that does not fit."""
    arch = registry().arch(plan.arch)
    names = check_shell_tensors(plan, arch.build(plan.config, device="meta", seed=0), tensors)
    model = arch.build(plan.config, device="cpu", seed=0)
    state = model.state_dict()
    for k in names:
        state[k].copy_(tensors[k])
    return model


def check_shell_tensors(plan: QuantPlan, model: nn.Module, tensors: dict) -> set:
    """Validate the artifact's tensors against the plan and ``model`` (shapes only: a meta-device build, or one with
    meta parameters, will do; qwc.tensor_check); returns the names of the model tensors to load from the artifact
    (every one outside the planned Linears)."""
    check_structure(plan, registry().arch(plan.arch), model)
    check_tensors(plan, tensors, model)
    quantized = set(plan.layers)
    return {k for k in model.state_dict() if k.rsplit(".", 1)[0] not in quantized}


class EmulatorBackend(Backend):
    name = "emulator"
    capabilities = Capabilities(w_formats=FORMATS, a_formats=FORMATS, devices=("cpu", "cuda"), low_rank=True,
                                activation_clipping=True, mode_copies=True,
                                notes="fp32 matmuls on dequantized operands; defines the numerics (on CUDA too: "
                                      "the reference for GPU results, same ops up to fp32 accumulation order)")

    def load(self, artifact, device=None):
        """The artifact as an fp32 model on ``device`` (default cpu; "cuda" to check GPU backends on the GPU)."""
        dev = emulator_device(device)
        self.check(artifact.plan)
        tensors = artifact.tensors()
        model = build_fp_shell(artifact.plan, tensors)
        return quantize_model(model, artifact.plan, tensors).to(dev).eval()


def emulator_device(device) -> torch.device:
    dev = torch.device("cpu" if device is None else device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CapabilityError(f"backend 'emulator': device {dev} requested but torch sees no CUDA device")
    if dev.type not in ("cpu", "cuda"):
        raise CapabilityError(f"backend 'emulator' runs on cpu or cuda, not {dev}")
    return dev
