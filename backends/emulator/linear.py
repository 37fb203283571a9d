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
from qwc.lowering import padded
from qwc.plan import LayerPlan, QuantPlan


ACT_BLOCK = {"nvfp4": 16, "int4_g128": 128}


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
        blocks = [ACT_BLOCK.get(f, 1) for f in (lp.a_format, lp.a_format_protected) if f]
        self.k_pad = max([dec["main"].shape[1]] + [padded(self.k_main, b) for b in blocks])
        main = dec["main"].float()
        if main.shape[1] < self.k_pad:
            main = F.pad(main, (0, self.k_pad - main.shape[1]))
        self.register_buffer("weight_main", main.contiguous())
        self.register_buffer("weight_outlier", None if dec["outlier"] is None else dec["outlier"].float().contiguous())
        self.register_buffer("bias", None if dec["bias"] is None else dec["bias"].float())
        self.register_buffer("smooth", None if dec["smooth"] is None else dec["smooth"].float())
        self.register_buffer("perm", None if dec["perm"] is None else dec["perm"].long())
        up, down = dec.get("lora_up"), dec.get("lora_down")
        self.register_buffer("lora_up", None if up is None else up.float().contiguous())
        self.register_buffer("lora_down", None if down is None else down.float().contiguous())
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

    def transform_input(self, x2: torch.Tensor) -> torch.Tensor:
        """The quantizer-input coordinates: ((x R) / s)[:, perm]."""
        if self.lp.rotation:
            x2 = hadamard.rotate(x2, self.in_features, block_diagonal=self.lp.rotation == "hadamard_blockdiag")
        if self.smooth is not None:
            x2 = x2 / self.smooth
        if self.perm is not None:
            x2 = x2.index_select(-1, self.perm)
        return x2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_autocast_enabled(x.device.type):   # the plan fixes this Linear's numerics: no outer autocast
            with torch.autocast(x.device.type, enabled=False):
                return self._forward(x)
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        fmt = self.a_format()
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features).float()
        lp = self.lp
        if fmt == "fp32" and lp.w_format == "fp32" and not (lp.rotation or self.smooth is not None
                                                            or self.perm is not None or self.k_out
                                                            or self.lora_up is not None):
            return F.linear(x2, self.weight_main, self.bias).reshape(*lead, self.out_features).to(x.dtype)
        x2 = self.transform_input(x2)
        main = x2[:, :self.k_main]
        if self.k_pad != self.k_main:
            main = F.pad(main, (0, self.k_pad - self.k_main))
        clip = self.a_clip if fmt == "int4_g128" else 1.0
        y = activation.fake_quant(main, fmt, name=self.fqn, clip_ratio=clip) @ self.weight_main.T
        if self.k_out:
            y = y + bf16.quantize_dequantize(x2[:, self.k_main:], name=self.fqn) @ self.weight_outlier.T
        if self.lora_up is not None:
            h = bf16.quantize_dequantize(bf16.quantize_dequantize(x2, name=self.fqn) @ self.lora_down.T, name=self.fqn)
            y = y + h @ self.lora_up.T
        if self.bias is not None:
            y = y + self.bias
        return y.reshape(*lead, self.out_features).to(x.dtype)


class ModeCopies(nn.Module):
    """A Linear with one weight copy per execution mode (LayerPlan.mode_copies: per-context outlier masks on a weight
    shared by several modes): runs the EmulatedLinear of the mode executing now (qwc.runtime), never a guess."""
    _qwc_leaf = True

    def __init__(self, lp: LayerPlan, plan: QuantPlan, decoded: dict):
        super().__init__()
        self.fqn, self.lp = lp.fqn, lp
        self.in_features, self.out_features = lp.in_features, lp.out_features
        one = dataclasses.replace(lp, mode_copies=[])
        self.copies = nn.ModuleDict({m: EmulatedLinear(one, plan, decoded[m]) for m in lp.mode_copies})

    def describe(self) -> str:
        return f"ModeCopies[{', '.join(self.lp.mode_copies)}] of {self.copies[self.lp.mode_copies[0]].describe()}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ctx = runtime.require_current(f"quantized Linear {self.fqn} (one weight copy per mode)")
        if ctx.mode not in self.copies:
            raise QwcError(f"quantized Linear {self.fqn} has weight copies for modes {', '.join(self.lp.mode_copies)}, "
                           f"not for the executing mode {ctx.mode!r}")
        return self.copies[ctx.mode](x)
