"""Load-time validation of an artifact's tensors against its plan and its arch, before any model is built for real.

Runs on a meta-device build of the arch (shapes and dtypes only, no memory), so that a plan naming another config
(e.g. ``config: full``) is refused before six billion parameters are allocated. Every check names the tensor or the
Linear: the exact set of stored names (nothing missing, nothing unexpected), each tensor's shape and dtype (a bias of
the wrong shape would broadcast, an int64 weight would be cast), finite values, scales and smoothing divisors finite
and positive, a ``perm`` that is a true permutation of [0, K), plan layers that are the arch's candidate Linears (same
stream, modes and features), schedules of the arch's streams, and a bypass list that is exactly the model's other
Linears. The layout itself is documented in qwc.lowering.
"""
from __future__ import annotations

import torch
from torch import nn

from .errors import ArtifactError
from .lowering import INT_GROUP, copy_key, padded
from .plan import LayerPlan, QuantPlan

F32, BF16, U8, E4M3 = torch.float32, torch.bfloat16, torch.uint8, torch.float8_e4m3fn
SCALE_SUFFIXES = ("weight_scale", "weight_global_scale", "hi_weight_scale", "hi_weight_global_scale")


def main_layout(fmt: str, n: int, km: int, prefix: str = "") -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """suffix -> (shape, dtype) of a main weight part [n, km] stored in ``fmt`` (qwc.lowering.quantize_weight)."""
    kp, kg = padded(km, 16), padded(km, INT_GROUP)
    layout = {
        "fp32": {"weight": ((n, km), F32)},
        "bf16": {"weight": ((n, km), BF16)},
        "nvfp4": {"weight_packed": ((n, kp // 2), U8), "weight_scale": ((n, kp // 16), E4M3),
                  "weight_global_scale": ((), F32)},
        "fp8_e4m3": {"weight_fp8": ((n, km), E4M3), "weight_scale": ((n, 1), F32)},
        "int8": {"weight_int8": ((n, km), torch.int8), "weight_scale": ((n, 1), F32)},
        "int4_g128": {"weight_int4": ((n, kg // 2), U8), "weight_scale": ((n, kg // INT_GROUP), F32)},
    }.get(fmt)
    if layout is None:
        raise ArtifactError(f"weight format {fmt!r} has no stored layout")
    return {prefix + s: v for s, v in layout.items()}


def layer_layout(lp: LayerPlan, has_bias: bool) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Stored key -> (shape, dtype) of every tensor of one planned Linear: the exact set, nothing optional."""
    n, K, k = lp.out_features, lp.in_features, lp.outlier_channels
    km = K - k
    one: dict = dict(main_layout(lp.w_format, n, km))
    if lp.w_hi_format is not None:
        one.update(main_layout(lp.w_hi_format, n, km, "hi_"))
        one["weight_hi_mask"] = ((n, km) if lp.w_hi_unit == "element" else (km,), U8)
    if k:
        one["weight_outlier"] = ((n, k), BF16)
    if lp.permuted:
        one["perm"] = ((K,), torch.int64)
    if lp.low_rank:
        one["lora_up"] = ((n, lp.low_rank), BF16)
        one["lora_down"] = ((lp.low_rank, K), BF16)
    shared = {}
    if has_bias:
        shared["bias"] = ((n,), F32)
    if lp.smoothing:
        shared["smooth"] = ((K,), F32)
    if lp.mode_copies:
        out = {copy_key(lp.fqn, m, s): v for m in lp.mode_copies for s, v in one.items()}
    else:
        out = {f"{lp.fqn}.{s}": v for s, v in one.items()}
    out.update({f"{lp.fqn}.{s}": v for s, v in shared.items()})
    return out


def check_structure(plan: QuantPlan, arch, model: nn.Module) -> None:
    """The plan's layers, schedules and bypass list against the arch's declarations on ``model`` (meta is fine)."""
    specs = {s.fqn: s for s in arch.candidate_linears(model)}
    mode_names = {m.name for m in arch.modes(model)}
    streams = arch.streams(model)
    for fqn, lp in plan.layers.items():
        spec = specs.get(fqn)
        if spec is None:
            raise ArtifactError(f"plan layer {fqn} is not a candidate Linear of {plan.arch}/{plan.config}")
        bad = sorted(set(lp.modes) - mode_names)
        if bad:
            raise ArtifactError(f"plan layer {fqn}: modes {bad} are not modes of {plan.arch} "
                                f"(declared: {', '.join(sorted(mode_names))})")
        if lp.stream != spec.stream or sorted(lp.modes) != sorted(spec.modes):
            raise ArtifactError(f"plan layer {fqn}: stream {lp.stream!r} / modes {lp.modes} differ from the arch's "
                                f"declaration (stream {spec.stream!r}, modes {list(spec.modes)})")
        if (lp.in_features, lp.out_features) != (spec.in_features, spec.out_features):
            raise ArtifactError(f"plan layer {fqn} ({lp.in_features}->{lp.out_features}) does not match the "
                                f"model's Linear ({spec.in_features}->{spec.out_features})")
    for name, s in plan.schedules.items():
        if name not in streams:
            raise ArtifactError(f"plan schedule {name!r} is not a stream of {plan.arch} (declared: "
                                f"{', '.join(sorted(streams))})")
        if s.steps != streams[name]:
            raise ArtifactError(f"plan schedule {name!r} has {s.steps} steps, the {plan.arch}/{plan.config} "
                                f"sampler runs {streams[name]}")
    linears = {n for n, m in model.named_modules() if isinstance(m, nn.Linear)}
    unknown = sorted(set(plan.bypass) - linears)
    if unknown:
        raise ArtifactError(f"plan bypass list names Linears the {plan.arch}/{plan.config} model does not have: "
                            f"{unknown[:5]}")
    unplanned = sorted(linears - set(plan.layers) - set(plan.bypass))
    if unplanned:
        raise ArtifactError(f"Linears neither planned nor in the bypass list (they would run unchecked): "
                            f"{unplanned[:5]}")


def check_tensors(plan: QuantPlan, tensors: dict[str, torch.Tensor], model: nn.Module) -> None:
    """Names, shapes, dtypes and values of every stored tensor against the plan and ``model``'s state dict (a meta
    build is enough: only shapes and dtypes are read from it)."""
    state = model.state_dict()
    quantized = set(plan.layers)
    expected = {k: (tuple(t.shape), t.dtype) for k, t in state.items() if k.rsplit(".", 1)[0] not in quantized}
    owner = {}
    for fqn, lp in plan.layers.items():
        lay = layer_layout(lp, f"{fqn}.bias" in state)
        clash = sorted(set(lay) & set(expected))
        if clash:   # two owners for one stored name (a module literally named like a layout suffix)
            raise ArtifactError(f"stored tensor name(s) {clash[:3]} of Linear {fqn} collide with another tensor's; "
                                f"the artifact layout cannot hold this model")
        expected.update(lay)
        owner.update(dict.fromkeys(lay, fqn))
    missing = sorted(set(expected) - set(tensors))
    if missing:
        raise ArtifactError(f"weights.safetensors lacks {len(missing)} tensor(s) the plan and the model need: "
                            f"{', '.join(missing[:5])}" + (f" (layer {owner[missing[0]]})" if missing[0] in owner
                                                           else ""))
    extra = sorted(set(tensors) - set(expected))
    if extra:
        raise ArtifactError(f"weights.safetensors holds tensors neither the plan nor the model has: {extra[:10]}")
    for key in sorted(expected):
        shape, dtype = expected[key]
        t = tensors[key]
        where = f"weights.safetensors: {key}" + (f" (Linear {owner[key]})" if key in owner else "")
        if t.dtype != dtype:
            raise ArtifactError(f"{where} has dtype {t.dtype}, expected {dtype} (never cast on load)")
        if tuple(t.shape) != shape:
            raise ArtifactError(f"{where} has shape {tuple(t.shape)}, expected {shape}")
        if t.is_floating_point():
            f = t.float()
            if not bool(torch.isfinite(f).all()):
                raise ArtifactError(f"{where} holds NaN or Inf")
            suffix = key.rsplit(".", 1)[-1]
            if key in owner and (suffix in SCALE_SUFFIXES or suffix == "smooth") and not bool((f > 0).all()):
                raise ArtifactError(f"{where}: {'scales' if suffix != 'smooth' else 'smoothing divisors'} must be "
                                    f"positive, found {float(f.min()):g}")
        if key in owner and key.endswith(".perm"):
            n = t.shape[0]
            if not torch.equal(torch.sort(t).values, torch.arange(n, dtype=t.dtype)):
                inside = (t >= 0) & (t < n)
                dup = int(torch.bincount(t[inside], minlength=n).gt(1).sum())
                out_of_range = int((~inside).sum())
                raise ArtifactError(f"{where} is not a permutation of [0, {n}): {out_of_range} index(es) out of range, "
                                    f"{dup} repeated")
