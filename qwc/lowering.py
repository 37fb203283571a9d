"""Lowering: the plan's weight decisions -> the packed tensors of weights.safetensors, and back.

This layout is the artifact contract every backend reads. Per quantized Linear ``fqn``:

  {fqn}.weight                 fp32 / bf16 weight          (w_format fp32 / bf16)
  {fqn}.weight_packed          uint8 [N, Kp/2]             (nvfp4: E2M1 codes, first element in the low nibble)
  {fqn}.weight_scale           float8_e4m3fn [N, Kp/16]    (nvfp4 block scales)  |  fp32 [N, 1] (fp8 per channel)
  {fqn}.weight_global_scale    fp32 []                     (nvfp4 per-tensor scale)
  {fqn}.weight_fp8             float8_e4m3fn [N, Km]       (fp8_e4m3)
  {fqn}.weight_outlier         bf16 [N, k]                 (the k trailing input channels on the BF16 path)
  {fqn}.bias, {fqn}.smooth (fp32 [K]), {fqn}.perm (int64 [K])

K is the Linear's input dim, k its outlier count, Km = K - k the main (quantized) part and Kp = Km rounded up to a
multiple of 16: the main part's last NVFP4 block is zero-padded (zeros contribute nothing to the product). Every
other model tensor (non-candidate Linears, norms, embeddings) is stored under its own state-dict key, unchanged.
"""
from __future__ import annotations

import torch

from .errors import ArtifactError, CapabilityError
from .formats import fp8, nvfp4
from .pipeline import CompileState, LayerWeights
from .plan import LayerPlan

QUANT_SUFFIXES = ("weight", "weight_packed", "weight_scale", "weight_global_scale", "weight_fp8", "weight_outlier",
                  "bias", "smooth", "perm")


def padded(k: int, block: int = 16) -> int:
    return -(-k // block) * block


def quantize_weight(w_main: torch.Tensor, fmt: str, fqn: str) -> dict[str, torch.Tensor]:
    """Round-to-nearest encoding of the main weight part [N, Km] in ``fmt``."""
    if fmt == "fp32":
        return {"weight": w_main.float().contiguous()}
    if fmt == "bf16":
        return {"weight": w_main.to(torch.bfloat16).contiguous()}
    if fmt == "nvfp4":
        km = w_main.shape[1]
        wp = torch.nn.functional.pad(w_main.float(), (0, padded(km) - km))
        q = nvfp4.quantize(wp, name=f"{fqn}.weight")
        return {"weight_packed": q.packed, "weight_scale": q.scales, "weight_global_scale": q.per_tensor_scale}
    if fmt == "fp8_e4m3":
        q = fp8.quantize(w_main.float(), axis=-1, name=f"{fqn}.weight")
        return {"weight_fp8": q.data, "weight_scale": q.scale.float()}
    raise CapabilityError(f"{fqn}: lowering of weight format {fmt!r} is not implemented")


def lower_layer(lp: LayerPlan, lw: LayerWeights) -> dict[str, torch.Tensor]:
    k = lp.outlier_channels
    w = lw.weight.float()
    km = w.shape[1] - k
    parts = dict(lw.lowered) if lw.lowered is not None else quantize_weight(w[:, :km], lp.w_format, lp.fqn)
    if k:
        parts["weight_outlier"] = w[:, km:].to(torch.bfloat16).contiguous()
    if lw.bias is not None:
        parts["bias"] = lw.bias.float().contiguous()
    if lp.smoothing:
        if lw.smooth is None:
            raise ArtifactError(f"{lp.fqn}: plan says smoothing but no smoothing vector was computed")
        parts["smooth"] = lw.smooth.float().contiguous()
    if lp.permuted:
        if lw.perm is None:
            raise ArtifactError(f"{lp.fqn}: plan says permuted but no permutation was computed")
        parts["perm"] = lw.perm.to(torch.int64).contiguous()
    return {f"{lp.fqn}.{name}": t for name, t in parts.items()}


def lower(state: CompileState) -> dict[str, torch.Tensor]:
    tensors: dict[str, torch.Tensor] = {}
    quantized = set(state.plan.layers)
    for key, t in state.model.state_dict().items():
        owner = key.rsplit(".", 1)[0]
        if owner not in quantized:
            tensors[key] = t.detach().contiguous().clone()
    for fqn, lp in state.plan.layers.items():
        tensors.update(lower_layer(lp, state.weights[fqn]))
    return tensors


def decode_layer(lp: LayerPlan, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | None]:
    """Dequantize one layer's stored tensors: {'main' [N, Kp] fp32, 'outlier' [N, k] fp32 or None, 'bias', 'smooth',
    'perm'}. A missing tensor is an ArtifactError naming it."""
    def get(name, required=True):
        key = f"{lp.fqn}.{name}"
        if key not in tensors:
            if required:
                raise ArtifactError(f"weights.safetensors lacks {key} (layer {lp.fqn}, w_format {lp.w_format})")
            return None
        return tensors[key]

    fmt = lp.w_format
    if fmt in ("fp32", "bf16"):
        main = get("weight").float()
    elif fmt == "nvfp4":
        main = nvfp4.dequantize(get("weight_packed"), get("weight_scale"), get("weight_global_scale"), name=lp.fqn)
    elif fmt == "fp8_e4m3":
        main = get("weight_fp8").float() * get("weight_scale").float()
    else:
        raise CapabilityError(f"{lp.fqn}: weight format {fmt!r} cannot be decoded")
    k = lp.outlier_channels
    out = get("weight_outlier", required=k > 0)
    expect_main = lp.in_features - k
    if main.shape[0] != lp.out_features or main.shape[1] not in (expect_main, padded(expect_main)):
        raise ArtifactError(f"{lp.fqn}: stored weight has shape {tuple(main.shape)}, plan says "
                            f"{lp.out_features}x{expect_main} (+{k} outliers)")
    return {"main": main, "outlier": None if out is None else out.float(), "bias": get("bias", False),
            "smooth": get("smooth", lp.smoothing), "perm": get("perm", lp.permuted)}
