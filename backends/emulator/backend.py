"""The CPU emulator backend: the executable specification of qwc's numerics."""
from __future__ import annotations

from torch import nn

from qwc.backend import Backend, Capabilities
from qwc.errors import ArtifactError
from qwc.lowering import decode_layer
from qwc.plan import QuantPlan
from qwc.plugins import registry
from qwc.tensor_check import check_structure, check_tensors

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
        setattr(parent, child, new)
    return model


def build_fp_shell(plan: QuantPlan, tensors: dict) -> nn.Module:
    """The arch's model with every non-quantized tensor loaded from the artifact (strictly). Every stored tensor is
    validated against the plan and a meta-device build first (qwc.tensor_check), so nothing large is allocated for
    a plan or weights file that does not fit."""
    arch = registry().arch(plan.arch)
    shape_only = arch.build(plan.config, device="meta", seed=0)
    check_structure(plan, arch, shape_only)
    check_tensors(plan, tensors, shape_only)
    model = arch.build(plan.config, device="cpu", seed=0)
    state = model.state_dict()
    quantized = set(plan.layers)
    for k, t in state.items():
        if k.rsplit(".", 1)[0] not in quantized:
            t.copy_(tensors[k])
    return model


class EmulatorBackend(Backend):
    name = "emulator"
    capabilities = Capabilities(w_formats=FORMATS, a_formats=FORMATS, devices=("cpu",), low_rank=True,
                                activation_clipping=True, mode_copies=True,
                                notes="fp32 matmuls on dequantized operands; defines the numerics")

    def load(self, artifact):
        self.check(artifact.plan)
        tensors = artifact.tensors()
        model = build_fp_shell(artifact.plan, tensors)
        return quantize_model(model, artifact.plan, tensors).eval()
