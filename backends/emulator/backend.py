"""The emulator backend: the executable specification of qwc's numerics (on the CPU, the reference; on CUDA too)."""
from __future__ import annotations

import torch
from torch import nn

from qwc.backend import Backend, Capabilities
from qwc.errors import ArtifactError, CapabilityError
from qwc.lowering import COPY_SHARED, QUANT_SUFFIXES, copy_key, decode_layer
from qwc.plan import QuantPlan
from qwc.plugins import registry

from .linear import EmulatedLinear, ModeCopies

FORMATS = ("fp32", "bf16", "nvfp4", "fp8_e4m3", "int4_g128", "int8")


def quantize_model(model: nn.Module, plan: QuantPlan, tensors: dict) -> nn.Module:
    """Replace every planned Linear of ``model`` by its EmulatedLinear (in place); returns the model."""
    for fqn, lp in plan.layers.items():
        try:
            old = model.get_submodule(fqn)
        except AttributeError:
            raise ArtifactError(f"plan layer {fqn} does not exist in the {plan.arch} model") from None
        if not isinstance(old, nn.Linear) or (old.in_features, old.out_features) != (lp.in_features, lp.out_features):
            raise ArtifactError(f"plan layer {fqn} ({lp.in_features}->{lp.out_features}) does not match the model's "
                                f"{type(old).__name__}")
        parent_name, _, child = fqn.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        dec = decode_layer(lp, tensors)
        new = ModeCopies(lp, plan, dec["copies"]) if lp.mode_copies else EmulatedLinear(lp, plan, dec)
        setattr(parent, child, new.to(old.weight.device))     # the model's device (the compile's may be a GPU)
    return model


def build_fp_shell(plan: QuantPlan, tensors: dict) -> nn.Module:
    """The arch's model with every non-quantized tensor loaded from the artifact (strictly)."""
    arch = registry().arch(plan.arch)
    model = arch.build(plan.config, device="cpu", seed=0)
    state = model.state_dict()
    for k in check_shell_tensors(plan, state, tensors):
        state[k].copy_(tensors[k])
    return model


def check_shell_tensors(plan: QuantPlan, state: dict, tensors: dict) -> set:
    """Check the artifact's tensors against the model's state dict (shapes only: a meta-device build will do) and the
    plan; returns the names of the model tensors to load from the artifact (every one outside the planned Linears)."""
    quantized = set(plan.layers)
    want = {k for k in state if k.rsplit(".", 1)[0] not in quantized}
    missing = sorted(want - set(tensors))
    if missing:
        raise ArtifactError(f"weights.safetensors lacks model tensors: {missing[:10]}")
    # a planned Linear's bias is optional in the layout, but not for a Linear that has one: never drop it silently
    no_bias = sorted(f for f in quantized if f"{f}.bias" in state and f"{f}.bias" not in tensors)
    if no_bias:
        raise ArtifactError(f"weights.safetensors lacks the bias of planned Linears: "
                            f"{', '.join(f + '.bias' for f in no_bias[:10])}")
    known = want | {f"{f}.{s}" for f, lp in plan.layers.items() for s in QUANT_SUFFIXES
                    if not lp.mode_copies or s in COPY_SHARED}
    known |= {copy_key(f, m, s) for f, lp in plan.layers.items() for m in lp.mode_copies for s in QUANT_SUFFIXES}
    extra = sorted(set(tensors) - known)
    if extra:
        raise ArtifactError(f"weights.safetensors holds tensors neither the plan nor the model has: {extra[:10]}")
    for k in want:
        if tuple(tensors[k].shape) != tuple(state[k].shape):
            raise ArtifactError(f"weights.safetensors: {k} has shape {tuple(tensors[k].shape)}, the model expects "
                                f"{tuple(state[k].shape)}")
    return want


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
