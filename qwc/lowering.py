"""Lowering: the plan's weight decisions -> the packed tensors of weights.safetensors, and back.

This layout is the artifact contract every backend reads. Per quantized Linear ``fqn``:

  {fqn}.weight                 fp32 / bf16 weight          (w_format fp32 / bf16)
  {fqn}.weight_packed          uint8 [N, Kp/2]             (nvfp4: E2M1 codes, first element in the low nibble)
  {fqn}.weight_scale           float8_e4m3fn [N, Kp/16]    (nvfp4 block scales)  |  fp32 [N, 1] (fp8 and int8 per
                               output channel)  |  fp32 [N, Kg/128] (int4_g128 group scales)
  {fqn}.weight_global_scale    fp32 []                     (nvfp4 per-tensor scale)
  {fqn}.weight_fp8             float8_e4m3fn [N, Km]       (fp8_e4m3)
  {fqn}.weight_int8            int8 [N, Km]                (int8: symmetric codes in [-128, 127], value = code * scale)
  {fqn}.weight_int4            uint8 [N, Kg/2]             (int4_g128: two's-complement 4-bit codes in [-8, 7], two
                               per byte, first element in the low nibble; value = code * scale of its group)
  {fqn}.weight_outlier         bf16 [N, k]                 (the k trailing input channels on the BF16 path)
  {fqn}.lora_down              bf16 [r, K]                 (low_rank = r > 0: the low-rank branch L2, all K input
  {fqn}.lora_up                bf16 [N, r]                  channels in the quantizer-input coordinates; y += x L2^T L1^T)
  {fqn}.bias, {fqn}.smooth (fp32 [K]), {fqn}.perm (int64 [K])
  {fqn}.weight_hi_mask         uint8 [N, Km] (w_hi_unit element) or [Km] (column): 1 where the main part's weight
                               runs w_hi_format (the granularity ablation); its encoding is stored beside the
  {fqn}.hi_<suffix>            w_format one under the same suffixes with a ``hi_`` prefix (e.g. hi_weight_fp8,
                               hi_weight_scale), quantized over the whole main part (so a row's scale is the one
                               the bit allocation scored); decoded weight = where(mask, hi, lo)

A Linear with per-mode weight copies (``LayerPlan.mode_copies``: per-context outlier masks on a weight that runs in
several modes) stores its main weight, ``weight_outlier`` and ``perm`` once per mode m under ``{fqn}.copies.{m}.``
+ the suffixes above; ``bias`` and ``smooth`` are stored once.

K is the Linear's input dim, k its outlier count, Km = K - k the main (quantized) part and Kp = Km rounded up to a
multiple of 16, Kg = Km rounded up to a multiple of 128: the main part's last NVFP4 block / INT4 group is zero-padded
(zeros contribute nothing to the product, and leave the group's absmax, hence its scale, unchanged: a partial last
group). Integer scales follow qwc.formats.intq: scale = clip * absmax / qmax (1.0 for an all-zero group), code =
clamp(round_half_even(w / scale)), so decoding reproduces intq.quantize_dequantize bit for bit. With a low-rank
branch the stored main/outlier weight is the residual W - L1 L2 (L1, L2 as stored in BF16). Every other model tensor
(non-candidate Linears, norms, embeddings) is stored under its own state-dict key, unchanged.
"""
from __future__ import annotations

import dataclasses

import torch

from .errors import ArtifactError, CapabilityError
from .formats import fp8, nvfp4
from .layer_weights import LayerWeights
from .plan import LayerPlan

_MAIN_SUFFIXES = ("weight", "weight_packed", "weight_scale", "weight_global_scale", "weight_fp8", "weight_int8",
                  "weight_int4")
QUANT_SUFFIXES = _MAIN_SUFFIXES + ("weight_outlier", "lora_down", "lora_up", "bias", "smooth", "perm",
                                   "weight_hi_mask") + tuple("hi_" + x for x in _MAIN_SUFFIXES)
INT_GROUP = 128          # int4_g128 group size along K
PAD_BLOCK = {"nvfp4": 16, "int4_g128": INT_GROUP}


def padded(k: int, block: int = 16) -> int:
    return -(-k // block) * block


def int_scales(w: torch.Tensor, bits: int, group: int | None, clip: float = 1.0) -> torch.Tensor:
    """Symmetric integer scales of w [N, K] exactly as qwc.formats.intq computes them: [N, K/group] (K a multiple
    of group) or [N, 1] per row for group None."""
    qmax = 2 ** (bits - 1) - 1
    x = w.float()
    g = x.reshape(x.shape[0], x.shape[1] // group, group) if group else x
    scale = torch.amax(g.abs(), dim=-1, keepdim=True) * float(clip) / qmax
    scale = torch.where(scale == 0, torch.ones_like(scale), scale)
    return scale.reshape(x.shape[0], -1)


def int_codes(w: torch.Tensor, scale: torch.Tensor, bits: int) -> torch.Tensor:
    """int8 codes of w [N, K] under per-row [N, 1] or per-group [N, K/g] scales (intq's rounding and clamp)."""
    qmax = 2 ** (bits - 1) - 1
    n, k = w.shape
    g = k // scale.shape[1]
    x = w.float().reshape(n, scale.shape[1], g)
    q = torch.clamp(torch.round(x / scale.unsqueeze(-1)), -qmax - 1, qmax)
    return q.reshape(n, k).to(torch.int8)


def pack_int4(q: torch.Tensor) -> torch.Tensor:
    """int8 codes in [-8, 7] [N, K] (K even) -> uint8 [N, K/2], first element in the low nibble."""
    u = (q.to(torch.int16) & 0xF).to(torch.uint8)
    return (u[:, 0::2] | (u[:, 1::2] << 4)).contiguous()


def unpack_int4(packed: torch.Tensor) -> torch.Tensor:
    """uint8 [N, K/2] -> int8 codes [N, K] (two's complement nibbles)."""
    p = packed.to(torch.int16)
    nib = torch.stack([p & 0xF, (p >> 4) & 0xF], dim=-1).reshape(packed.shape[0], -1)
    return torch.where(nib >= 8, nib - 16, nib).to(torch.int8)


def int_dequantize(codes: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    n, k = codes.shape
    g = k // scale.shape[1]
    return (codes.float().reshape(n, scale.shape[1], g) * scale.float().unsqueeze(-1)).reshape(n, k)


def quantize_weight(w_main: torch.Tensor, fmt: str, fqn: str, clip: float = 1.0) -> dict[str, torch.Tensor]:
    """Round-to-nearest encoding of the main weight part [N, Km] in ``fmt`` (``clip``: integer formats' clip ratio)."""
    if clip != 1.0 and fmt not in ("int8", "int4_g128"):
        raise CapabilityError(f"{fqn}: a weight clip ratio applies to integer formats only, not {fmt!r}")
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
    if fmt == "int8":
        scale = int_scales(w_main, 8, None, clip)
        return {"weight_int8": int_codes(w_main, scale, 8), "weight_scale": scale}
    if fmt == "int4_g128":
        km = w_main.shape[1]
        wp = torch.nn.functional.pad(w_main.float(), (0, padded(km, INT_GROUP) - km))
        scale = int_scales(wp, 4, INT_GROUP, clip)
        return {"weight_int4": pack_int4(int_codes(wp, scale, 4)), "weight_scale": scale}
    raise CapabilityError(f"{fqn}: lowering of weight format {fmt!r} is not implemented")


COPY_SHARED = ("bias", "smooth")     # stored once for all per-mode copies of a Linear


def copy_key(fqn: str, mode: str, suffix: str) -> str:
    """The stored key of ``suffix`` of ``mode``'s weight copy of ``fqn`` (bias / smooth: the layer's own)."""
    return f"{fqn}.{suffix}" if suffix in COPY_SHARED else f"{fqn}.copies.{mode}.{suffix}"


def lower_layer(lp: LayerPlan, lw: LayerWeights) -> dict[str, torch.Tensor]:
    if lp.mode_copies:
        return _lower_copies(lp, lw)
    k = lp.outlier_channels
    w = lw.weight.float()
    km = w.shape[1] - k
    parts = dict(lw.lowered) if lw.lowered is not None else quantize_weight(w[:, :km], lp.w_format, lp.fqn)
    if lp.w_hi_format is not None:
        mask = lw.hi_mask
        want = (lp.out_features, km) if lp.w_hi_unit == "element" else (km,)
        if lw.lowered is not None or mask is None or tuple(mask.shape) != want:
            raise ArtifactError(f"{lp.fqn}: plan says {lp.w_hi_unit}-level {lp.w_hi_format} weights but the compile "
                                f"state holds {'a pass-quantized weight' if lw.lowered is not None else 'no ' + str(want) + ' mask'}")
        parts["weight_hi_mask"] = mask.to(torch.uint8).contiguous()
        parts.update({"hi_" + n: t for n, t in quantize_weight(w[:, :km], lp.w_hi_format, lp.fqn).items()})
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
    if lp.low_rank:
        up, down = getattr(lw, "lora_up", None), getattr(lw, "lora_down", None)
        r = lp.low_rank
        if up is None or down is None or tuple(up.shape) != (lp.out_features, r) or \
                tuple(down.shape) != (r, lp.in_features):
            raise ArtifactError(f"{lp.fqn}: plan says low_rank={r} but the compile state holds no "
                                f"[{lp.out_features}, {r}] / [{r}, {lp.in_features}] low-rank factors")
        parts["lora_up"] = up.to(torch.bfloat16).contiguous()
        parts["lora_down"] = down.to(torch.bfloat16).contiguous()
    return {f"{lp.fqn}.{name}": t for name, t in parts.items()}


def _lower_copies(lp: LayerPlan, lw: LayerWeights) -> dict[str, torch.Tensor]:
    """Each mode's copy as a layer of its own (main weight, outliers, perm) under its prefix; bias / smooth once."""
    if not lw.copies or sorted(lw.copies) != sorted(lp.mode_copies):
        raise ArtifactError(f"{lp.fqn}: plan says weight copies for modes {lp.mode_copies}, the compile state holds "
                            f"{sorted(lw.copies or {})}")
    out = {}
    for mode in lp.mode_copies:
        cw = lw.copies[mode]
        if cw.weight.shape != lw.weight.shape:
            raise ArtifactError(f"{lp.fqn}: the {mode} copy has shape {tuple(cw.weight.shape)}, the layer "
                                f"{tuple(lw.weight.shape)}")
        part = lower_layer(_single(lp), LayerWeights(cw.weight, None, smooth=None, perm=cw.perm, lowered=cw.lowered))
        out.update({copy_key(lp.fqn, mode, k[len(lp.fqn) + 1:]): t for k, t in part.items()})
    if lw.bias is not None:
        out[f"{lp.fqn}.bias"] = lw.bias.float().contiguous()
    if lp.smoothing:
        if lw.smooth is None:
            raise ArtifactError(f"{lp.fqn}: plan says smoothing but no smoothing vector was computed")
        out[f"{lp.fqn}.smooth"] = lw.smooth.float().contiguous()
    return out


def _single(lp: LayerPlan) -> LayerPlan:
    """The plan of one copy: the layer without copies, smoothing or bias (stored once beside the copies)."""
    return dataclasses.replace(lp, mode_copies=[], smoothing=False)


def lowered_parts(state):
    """The artifact's tensors, one part at a time: (None, {key: tensor}) for each model tensor outside the planned
    Linears, unchanged (a floating one in a 16-bit storage dtype, a bf16 checkpoint's bypass Linear weight that
    qwc.compute left uncast, stored as fp32: the dtype of the model built for loading), then (fqn, that planned
    Linear's lowered tensors) in plan order. Each part is made when asked for: the caller can write one away before
    the next is made."""
    at = state.cache.get("low_rank_transform_version")
    if at is not None and at != state.cache.get("transform_version", 0):
        raise ArtifactError("a pass changed the input transforms (rotation, smoothing, permutation) after low_rank: "
                            "the low-rank factors no longer match; run low_rank after every transform pass")
    quantized = set(state.plan.layers)
    for key, t in state.model.state_dict().items():
        owner = key.rsplit(".", 1)[0]
        if owner not in quantized:     # the artifact's tensors: CPU, their own (never the model's) storage
            t = t.detach()
            if t.is_floating_point() and t.element_size() < 4:
                t = t.to("cpu").float().contiguous()
            else:
                t = t.to("cpu", copy=True).contiguous()
            yield None, {key: t}
    for fqn, lp in state.plan.layers.items():
        yield fqn, lower_layer(lp, state.weights[fqn])


def lower(state) -> dict[str, torch.Tensor]:
    """Every lowered tensor in one dict (``lowered_parts`` gathered; the compile itself spools them, qwc.spool)."""
    tensors: dict[str, torch.Tensor] = {}
    for _, part in lowered_parts(state):
        tensors.update(part)
    return tensors


def copy_tensors(fqn: str, mode: str, tensors: dict) -> dict:
    """``mode``'s weight copy of ``fqn`` as the stored tensors of a layer of its own (keys ``fqn.suffix``; bias and
    smoothing vector the layer's shared ones)."""
    keys = {s: copy_key(fqn, mode, s) for s in QUANT_SUFFIXES}
    return {f"{fqn}.{s}": tensors[k] for s, k in keys.items() if k in tensors}


def decode_layer(lp: LayerPlan, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | None]:
    """Dequantize one layer's stored tensors: {'main' [N, Km or padded Km] fp32, 'outlier' [N, k] fp32 or None,
    'bias', 'smooth', 'perm', 'lora_up' [N, r] / 'lora_down' [r, K] fp32 or None}; with per-mode copies only
    {'copies': {mode: that copy's decoded dict}} (no single weight a caller could run by mistake). A missing tensor
    is an ArtifactError naming it."""
    if lp.mode_copies:
        one = dataclasses.replace(lp, mode_copies=[])
        copies = {}
        for mode in lp.mode_copies:
            sub = copy_tensors(lp.fqn, mode, tensors)
            try:
                copies[mode] = decode_layer(one, sub)
            except ArtifactError as exc:
                raise ArtifactError(f"{lp.fqn}, weight copy of mode {mode!r}: {exc}") from None
        return {"copies": copies}

    def get(name, required=True):
        key = f"{lp.fqn}.{name}"
        if key not in tensors:
            if required:
                raise ArtifactError(f"weights.safetensors lacks {key} (layer {lp.fqn}, w_format {lp.w_format})")
            return None
        return tensors[key]

    fmt = lp.w_format
    main = _decode_main(lp.fqn, fmt, get)
    k = lp.outlier_channels
    out = get("weight_outlier", required=k > 0)
    expect_main = lp.in_features - k
    pads = (expect_main, padded(expect_main, PAD_BLOCK.get(fmt, 16)))
    if main.shape[0] != lp.out_features or main.shape[1] not in pads:
        raise ArtifactError(f"{lp.fqn}: stored weight has shape {tuple(main.shape)}, plan says "
                            f"{lp.out_features}x{expect_main} (+{k} outliers)")
    if lp.w_hi_format is not None:
        main = _mix_hi(lp, main, _decode_main(lp.fqn, lp.w_hi_format, get, "hi_"), get("weight_hi_mask"))
    elif get("weight_hi_mask", False) is not None:
        raise ArtifactError(f"{lp.fqn}: weights.safetensors holds a weight_hi_mask, the plan has no w_hi_format")
    up, down = get("lora_up", lp.low_rank > 0), get("lora_down", lp.low_rank > 0)
    if lp.low_rank and (tuple(up.shape) != (lp.out_features, lp.low_rank)
                        or tuple(down.shape) != (lp.low_rank, lp.in_features)):
        raise ArtifactError(f"{lp.fqn}: low-rank factors {tuple(up.shape)} / {tuple(down.shape)} do not match "
                            f"low_rank={lp.low_rank} of a {lp.in_features}->{lp.out_features} Linear")
    if not lp.low_rank and (up is not None or down is not None):
        raise ArtifactError(f"{lp.fqn}: weights.safetensors holds low-rank factors, the plan says low_rank=0")
    return {"main": main, "outlier": None if out is None else out.float(), "bias": get("bias", False),
            "smooth": get("smooth", lp.smoothing), "perm": get("perm", lp.permuted),
            "lora_up": None if not lp.low_rank else up.float(), "lora_down": None if not lp.low_rank else down.float()}


def _decode_main(fqn: str, fmt: str, get, prefix: str = "") -> torch.Tensor:
    """The dequantized main part stored under ``prefix`` + the format's suffixes."""
    if fmt in ("fp32", "bf16"):
        return get(prefix + "weight").float()
    if fmt == "nvfp4":
        return nvfp4.dequantize(get(prefix + "weight_packed"), get(prefix + "weight_scale"),
                                get(prefix + "weight_global_scale"), name=fqn)
    if fmt == "fp8_e4m3":
        return get(prefix + "weight_fp8").float() * get(prefix + "weight_scale").float()
    if fmt == "int8":
        return int_dequantize(get(prefix + "weight_int8"), get(prefix + "weight_scale"))
    if fmt == "int4_g128":
        packed, scale = get(prefix + "weight_int4"), get(prefix + "weight_scale")
        if packed.dtype != torch.uint8 or scale.shape[0] != packed.shape[0] or \
                packed.shape[1] * 2 != scale.shape[1] * INT_GROUP:
            raise ArtifactError(f"{fqn}: int4_g128 codes {tuple(packed.shape)} ({packed.dtype}) and scales "
                                f"{tuple(scale.shape)} do not match (two codes per byte, {INT_GROUP} per scale)")
        return int_dequantize(unpack_int4(packed), scale)
    raise CapabilityError(f"{fqn}: weight format {fmt!r} cannot be decoded")


def _mix_hi(lp: LayerPlan, lo: torch.Tensor, hi: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """where(mask, hi, lo) over the first Km columns of the main part (padding stays as decoded)."""
    km = lp.in_features - lp.outlier_channels
    want = (lp.out_features, km) if lp.w_hi_unit == "element" else (km,)
    if mask.dtype != torch.uint8 or tuple(mask.shape) != want or bool((mask > 1).any()):
        raise ArtifactError(f"{lp.fqn}: weight_hi_mask must be uint8 0/1 of shape {want} ({lp.w_hi_unit}), got "
                            f"{mask.dtype} {tuple(mask.shape)}")
    m = mask.bool() if lp.w_hi_unit == "element" else mask.bool()[None, :].expand(lp.out_features, km)
    if int(m.sum()) != lp.w_hi_count:
        raise ArtifactError(f"{lp.fqn}: weight_hi_mask selects {int(m.sum())} weights, the plan says w_hi_count="
                            f"{lp.w_hi_count}")
    if hi.shape[0] != lp.out_features or hi.shape[1] < km:
        raise ArtifactError(f"{lp.fqn}: stored {lp.w_hi_format} weight has shape {tuple(hi.shape)}, plan says "
                            f"{lp.out_features}x{km}")
    out = lo.clone()
    out[:, :km] = torch.where(m, hi[:, :km], lo[:, :km])
    return out
