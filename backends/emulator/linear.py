"""EmulatedLinear: one quantized Linear executed on the CPU with the plan's exact numerics.

Online, in this order: Hadamard rotation (x R), smoothing (/ s), channel permutation, split into the main part and
the trailing outlier channels, per-token activation quantization of the main part in the format the schedule gives
for the current (stream, step), fp32 matmul with the dequantized weight, plus the BF16 outlier product, plus the
low-rank branch when the plan has one, plus bias.

Low-rank branch (LayerPlan.low_rank = r, SVDQuant): on the transformed but unquantized input x2 (all K channels),
16-bit throughout: h = bf16(bf16(x2) @ L2^T) (the [T, r] down-projection, kept in BF16 like the 16-bit kernel's
intermediate), y += h @ L1^T with fp32 accumulation; L1, L2 are the stored BF16 factors.
"""
from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from qwc import hadamard, runtime
from qwc.errors import QwcError
from qwc.formats import activation, bf16
from qwc.lowering import decode_layer, padded
from qwc.plan import LayerPlan, QuantPlan


ACT_BLOCK = {"nvfp4": 16, "int4_g128": 128}


def _k_pad(lp: LayerPlan, dec: dict, k_main: int) -> int:
    """The main part's width: zero-padded to whole NVFP4 blocks / INT4 groups of every format it meets (the weight's
    stored width, and the block of each activation format the schedule can select; zeros add nothing)."""
    blocks = [ACT_BLOCK.get(f, 1) for f in (lp.a_format, lp.a_format_protected) if f]
    return max([dec["main"].shape[1]] + [padded(k_main, b) for b in blocks])


def _prepared(dec: dict, k_pad: int) -> dict:
    """The tensors an EmulatedLinear runs on, from a decoded layer (qwc.lowering.decode_layer): the main weight in
    fp32 zero-padded to ``k_pad`` columns, the outlier columns, bias, smoothing vector and low-rank factors in fp32,
    the permutation as int64 (None where the layer has none)."""
    main = dec["main"].float()
    if main.shape[1] < k_pad:
        main = F.pad(main, (0, k_pad - main.shape[1]))
    up, down = dec.get("lora_up"), dec.get("lora_down")
    return {"weight_main": main.contiguous(),
            "weight_outlier": None if dec["outlier"] is None else dec["outlier"].float().contiguous(),
            "bias": None if dec["bias"] is None else dec["bias"].float(),
            "smooth": None if dec["smooth"] is None else dec["smooth"].float(),
            "perm": None if dec["perm"] is None else dec["perm"].long(),
            "lora_up": None if up is None else up.float().contiguous(),
            "lora_down": None if down is None else down.float().contiguous()}


class EmulatedLinear(nn.Module):
    _qwc_leaf = True

    def __init__(self, lp: LayerPlan, plan: QuantPlan, dec: dict):
        super().__init__()
        self.fqn, self.lp = lp.fqn, lp
        self.in_features, self.out_features = lp.in_features, lp.out_features
        self.k_out = lp.outlier_channels
        self.k_main = lp.in_features - self.k_out
        # the main part is zero-padded to whole NVFP4 blocks / INT4 groups of every format it meets: the weight's
        # stored width, and the block of each activation format the schedule can select (zeros add nothing)
        self.k_pad = _k_pad(lp, dec, self.k_main)
        for name, t in _prepared(dec, self.k_pad).items():
            self.register_buffer(name, t)
        self.a_clip = lp.a_clip_ratio
        # the schedule lookup: (stream, step) -> activation format, resolved once per distinct key
        self._formats = {}
        self._fixed = None if plan.step_dependent(lp.fqn) else lp.a_format
        self._plan = plan

    def a_format(self) -> str:
        if self._fixed is not None:
            return self._fixed
        ctx = runtime.require_current(f"quantized Linear {self.fqn}")
        key = (ctx.stream, ctx.step)
        if key not in self._formats:
            self._formats[key] = self._plan.activation_format(self.fqn, ctx.stream, ctx.step)
        return self._formats[key]

    def describe(self) -> str:
        lp = self.lp
        a = lp.a_format + (f"|{lp.a_format_protected}@protected" if lp.a_format_protected else "")
        extra = "".join([f" rot={lp.rotation}" if lp.rotation else "", " smooth" if lp.smoothing else "",
                         f" outliers={lp.outlier_channels}" if lp.outlier_channels else "",
                         f" {lp.weight_method}" if lp.weight_method != "rtn" else "",
                         f" low_rank={lp.low_rank}" if lp.low_rank else "",
                         f" +{lp.w_hi_format}@{lp.w_hi_count}{lp.w_hi_unit[0]}" if lp.w_hi_format else "",
                         f" a_clip={lp.a_clip_ratio:g}" if lp.a_clip_ratio != 1.0 else ""])
        return f"EmulatedLinear {lp.in_features}->{lp.out_features} w={lp.w_format} a={a}{extra}"

    def tensors(self):
        """What the forward runs on (weight_main, weight_outlier, bias, smooth, perm, lora_up, lora_down): the
        module's own buffers here; a PackedEmulatedLinear decodes them from its stored form."""
        return self

    def transform_input(self, x2: torch.Tensor, w=None) -> torch.Tensor:
        """The quantizer-input coordinates: ((x R) / s)[:, perm]."""
        w = self if w is None else w
        if self.lp.rotation:
            x2 = hadamard.rotate(x2, self.in_features, block_diagonal=self.lp.rotation == "hadamard_blockdiag")
        if w.smooth is not None:
            x2 = x2 / w.smooth
        if w.perm is not None:
            x2 = x2.index_select(-1, w.perm)
        return x2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_autocast_enabled(x.device.type):   # the plan fixes this Linear's numerics: no outer autocast
            with torch.autocast(x.device.type, enabled=False):
                return self._forward(x)
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        fmt = self.a_format()
        w = self.tensors()
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features).float()
        lp = self.lp
        if fmt == "fp32" and lp.w_format == "fp32" and not (lp.rotation or w.smooth is not None
                                                            or w.perm is not None or self.k_out
                                                            or w.lora_up is not None):
            return F.linear(x2, w.weight_main, w.bias).reshape(*lead, self.out_features).to(x.dtype)
        x2 = self.transform_input(x2, w)
        main = x2[:, :self.k_main]
        if self.k_pad != self.k_main:
            main = F.pad(main, (0, self.k_pad - self.k_main))
        clip = self.a_clip if fmt == "int4_g128" else 1.0
        y = activation.fake_quant(main, fmt, name=self.fqn, clip_ratio=clip) @ w.weight_main.T
        if self.k_out:
            y = y + bf16.quantize_dequantize(x2[:, self.k_main:], name=self.fqn) @ w.weight_outlier.T
        if w.lora_up is not None:
            h = bf16.quantize_dequantize(bf16.quantize_dequantize(x2, name=self.fqn) @ w.lora_down.T, name=self.fqn)
            y = y + h @ w.lora_up.T
        if w.bias is not None:
            y = y + w.bias
        return y.reshape(*lead, self.out_features).to(x.dtype)


class ModeCopies(nn.Module):
    """A Linear with one weight copy per execution mode (LayerPlan.mode_copies: per-context outlier masks on a weight
    shared by several modes): runs the EmulatedLinear of the mode executing now (qwc.runtime), never a guess."""
    _qwc_leaf = True

    def __init__(self, lp: LayerPlan, plan: QuantPlan, decoded: dict, make=None):
        super().__init__()
        self.fqn, self.lp = lp.fqn, lp
        self.in_features, self.out_features = lp.in_features, lp.out_features
        one = dataclasses.replace(lp, mode_copies=[])
        make = make or (lambda mode, lp1, dec: EmulatedLinear(lp1, plan, dec))
        self.copies = nn.ModuleDict({m: make(m, one, decoded[m]) for m in lp.mode_copies})

    def describe(self) -> str:
        return f"ModeCopies[{', '.join(self.lp.mode_copies)}] of {self.copies[self.lp.mode_copies[0]].describe()}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ctx = runtime.require_current(f"quantized Linear {self.fqn} (one weight copy per mode)")
        if ctx.mode not in self.copies:
            raise QwcError(f"quantized Linear {self.fqn} has weight copies for modes {', '.join(self.lp.mode_copies)}, "
                           f"not for the executing mode {ctx.mode!r}")
        return self.copies[ctx.mode](x)


class DecodedCache:
    """Decoded layers (``_prepared`` tensors) of PackedEmulatedLinears, shared by the emulated models built from the
    same stored tensors (the schedule's q0 and its trial schedules: a trial changes activation formats, never a
    weight), up to ``budget`` bytes per device. A layer that does not fit is decoded again in every forward; nothing
    is evicted: the forwards visit the Linears in the same order every call, where keeping the first ones decoded
    saves the most (a least-recently-used cache smaller than the model would miss every time)."""

    def __init__(self, budget: int):
        if budget < 0:
            raise QwcError(f"decoded-weight cache budget {budget} must be >= 0 bytes")
        self.budget = int(budget)
        self._held: dict = {}
        self.used: dict[str, int] = {}
        self.hits = self.decodes = 0

    def get(self, key, make):
        """The decoded tensors of ``key`` (a (layer key, device) pair), ``make()`` on a miss; kept while the budget
        of that device allows."""
        got = self._held.get(key)
        if got is not None:
            self.hits += 1
            return got
        self.decodes += 1
        got = make()
        n = sum(t.numel() * t.element_size() for t in vars(got).values() if isinstance(t, torch.Tensor))
        dev = str(key[-1])
        if self.used.get(dev, 0) + n <= self.budget:
            self._held[key] = got
            self.used[dev] = self.used.get(dev, 0) + n
        return got

    def stats(self) -> dict:
        return {"budget_bytes": self.budget, "held_bytes": dict(self.used), "hits": self.hits,
                "decodes": self.decodes}


class PackedEmulatedLinear(EmulatedLinear):
    """An EmulatedLinear that holds only its layer's stored tensors (packed NVFP4 / INT codes, scales, BF16 outlier
    columns and factors, vectors: about 4.5 bits per weight) and decodes them for a forward, on the device they are
    on then (a block offloader onloads them with the block); the decoded tensors come from ``cache`` where it kept
    them. The same numerics as an EmulatedLinear of the same tensors: the decoding is the same function
    (qwc.lowering.decode_layer and ``_prepared``) of the same stored bytes."""

    def __init__(self, lp: LayerPlan, plan: QuantPlan, stored: dict, cache: DecodedCache, key, main_width: int):
        nn.Module.__init__(self)
        self.fqn, self.lp = lp.fqn, lp
        self.in_features, self.out_features = lp.in_features, lp.out_features
        self.k_out = lp.outlier_channels
        self.k_main = lp.in_features - self.k_out
        self.k_pad = _k_pad(lp, {"main": torch.empty(0, main_width, device="meta")}, self.k_main)
        prefix = lp.fqn + "."
        self._suffixes = []
        for k, t in stored.items():
            if not k.startswith(prefix):
                raise QwcError(f"{lp.fqn}: stored tensor {k} is not the layer's")
            self._suffixes.append(k[len(prefix):])
            self.register_buffer("stored_" + k[len(prefix):], t)
        self.a_clip = lp.a_clip_ratio
        self._formats = {}
        self._fixed = None if plan.step_dependent(lp.fqn) else lp.a_format
        self._plan = plan
        self._cache, self._key = cache, (key, self.k_pad)

    def _device(self) -> torch.device:
        return getattr(self, "stored_" + self._suffixes[0]).device

    def tensors(self):
        def make():
            stored = {f"{self.fqn}.{s}": getattr(self, "stored_" + s) for s in self._suffixes}
            return _Decoded(_prepared(decode_layer(self.lp, stored), self.k_pad))
        return self._cache.get((self._key, self._device()), make)

    def describe(self) -> str:
        return "Packed" + super().describe()


class _Decoded:
    """A decoded layer's tensors as attributes (what EmulatedLinear's forward reads)."""

    def __init__(self, tensors: dict):
        self.__dict__.update(tensors)
