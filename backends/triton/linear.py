"""TritonLinear: one quantized Linear of a qwc artifact executed by the Triton kernels, with the emulator's numerics.

Online, as backends/emulator/linear.py: x @ H (Hadamard, when planned) -> / smooth -> [:, perm] -> main [:, :K-k] (zero
padded to a multiple of 16 for NVFP4) quantized per token in the format the schedule gives for the current
(stream, step) -> main GEMM + BF16 outlier product + bias, both in one GEMM kernel. Weights stay packed as stored in the
artifact (NVFP4: 4-bit nibbles + e4m3 block scales + the fp32 per-tensor scale).

CUDA graphs: forward does no host synchronisation (no .item(), no data-dependent shapes); buffers come from the
caching allocator. The activation format is resolved on the host from qwc.runtime's step context, so a captured graph
bakes in the format of the step it was captured for: capture one graph per distinct format (e.g. protected and
unprotected steps). Run each shape once eagerly before capture (split-K workspace allocation, Triton compilation).
"""
from __future__ import annotations

import dataclasses

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from qwc import hadamard, runtime
from qwc.errors import CapabilityError
from qwc.lowering import padded
from qwc.plan import LayerPlan, QuantPlan

from . import kernels as K_
from .kernels import GemmConfig, QWeight, Rotation, act_quant, default_config, qgemm
from .kernels.act_quant import MAX_ROT_TILE, main_source_mask, permuted_smooth

KERNEL_W = ("nvfp4", "fp8_e4m3", "bf16")
KERNEL_A = ("nvfp4", "fp8_e4m3", "bf16")
TORCH_W = ("fp32", "bf16")          # with a_format fp32: the exact fp32 torch path


def supported_pair(w_fmt: str, a_fmt: str) -> bool:
    return (w_fmt in KERNEL_W and a_fmt in KERNEL_A) or (w_fmt in TORCH_W and a_fmt == "fp32")


def rotation_supported(n: int) -> Optional[str]:
    """None if the kernel can rotate size n online, else the reason."""
    d = hadamard._decompose(n)
    if d is None:
        return f"no Hadamard construction for n={n}"
    m, p = d
    m_pad = 1 if m == 1 else max(16, 1 << (m - 1).bit_length())
    if m_pad > 128 or m_pad * p > MAX_ROT_TILE:
        return (f"online Hadamard of n={n} = {m} x {p} needs a {m_pad} x {p} register tile (the kernel holds at most "
                f"{MAX_ROT_TILE} elements with a base order <= 128)")
    return None


class TritonLinear(nn.Module):
    _qwc_leaf = True

    def __init__(self, lp: LayerPlan, plan: QuantPlan, parts: dict, device=None):
        super().__init__()
        self.fqn, self.lp = lp.fqn, lp
        self.in_features, self.out_features = lp.in_features, lp.out_features
        self.k_out = lp.outlier_channels
        self.k_main = lp.in_features - self.k_out
        self.w_format = lp.w_format
        dev = torch.device(device) if device is not None else torch.device("cpu")
        if getattr(lp, "low_rank", 0) or getattr(lp, "a_clip_ratio", 1.0) != 1.0:
            raise CapabilityError(f"backend 'triton' cannot run {lp.fqn}: low-rank branch / activation clipping "
                                  f"unsupported")
        for a in filter(None, (lp.a_format, lp.a_format_protected)):
            if not supported_pair(lp.w_format, a):
                raise CapabilityError(f"backend 'triton' cannot run {lp.fqn}: weight format {lp.w_format!r} with "
                                      f"activation format {a!r}")

        def buf(name, t, dtype=None):
            self.register_buffer(name, None if t is None else t.to(dev, dtype).contiguous())

        fmt = lp.w_format
        buf("weight_packed", parts.get("weight_packed") if fmt == "nvfp4" else None)
        ws = parts.get("weight_scale") if fmt == "nvfp4" else None
        buf("weight_scale_bits", None if ws is None else ws.view(torch.uint8))
        if ws is not None:
            self.weight_scale_bits = K_.aligned_rows(self.weight_scale_bits)     # 16-byte rows (kernels.aligned_rows)
        buf("weight_fp8_bits", None if fmt != "fp8_e4m3" else parts["weight_fp8"].view(torch.uint8))
        w16 = parts.get("weight") if fmt in ("bf16", "fp32") else None
        buf("weight_dense", w16, None if w16 is None else (torch.bfloat16 if fmt == "bf16" else torch.float32))
        N = lp.out_features
        if fmt == "nvfp4":
            cs = parts["weight_global_scale"].float().reshape(()).expand(N)
        elif fmt == "fp8_e4m3":
            cs = parts["weight_scale"].float().reshape(N)
        else:
            cs = torch.ones(N)
        buf("colscale", cs, torch.float32)
        wo = parts.get("weight_outlier") if self.k_out else None
        if self.k_out and wo is None:
            raise CapabilityError(f"{lp.fqn}: plan has {self.k_out} outlier channels but no weight_outlier tensor")
        buf("weight_outlier", wo, torch.bfloat16)
        buf("bias", parts.get("bias"), torch.float32)
        buf("smooth", parts.get("smooth"), torch.float32)
        perm = parts.get("perm")
        buf("perm", perm, torch.int32)
        if lp.rotation == "hadamard":
            why = rotation_supported(lp.in_features)
            if why:
                raise CapabilityError(f"backend 'triton' cannot run {lp.fqn}: {why}")
            self._rot_meta = Rotation.build(lp.in_features, "cpu")
            buf("hadamard_bt", self._rot_meta.hbt, torch.float32)
        else:
            self._rot_meta = None
            self.register_buffer("hadamard_bt", None)
        if fmt == "nvfp4":
            kp = self.weight_packed.shape[1] * 2
            if self.weight_packed.shape[0] != N or kp != padded(self.k_main):
                raise CapabilityError(f"{lp.fqn}: weight_packed {tuple(self.weight_packed.shape)} does not match "
                                      f"{N} x {padded(self.k_main)}/2")
        self._formats = {}
        self._fixed = None if plan.step_dependent(lp.fqn) else lp.a_format
        self._plan = plan
        self.gemm_config: Optional[GemmConfig] = None   # override the tile heuristic (benchmarks)
        self._qw = None
        self.swizzled = False
        if (fmt == "nvfp4" and self._fixed == "nvfp4" and dev.type == "cuda" and not K_.INTERPRET
                and not K_.native_supported(dev) and K_.swz_eligible(padded(self.k_main))):
            self.swizzle_codes()

    def swizzle_codes(self) -> None:
        """Keep the packed codes in the swap kernel's swizzled byte order instead of the stored one (the same bytes
        reordered, no second copy): what a CUDA load does for a Linear whose activations are always NVFP4, which
        then runs only GemmConfig(kernel="swap", swz=True) (default_config's choice on Hopper)."""
        if self.w_format != "nvfp4" or self.swizzled:
            return
        if not K_.swz_eligible(padded(self.k_main)):
            raise CapabilityError(f"{self.lp.fqn}: packed rows of {padded(self.k_main) // 2} bytes would grow by more "
                                  f"than 1/16 padded to a multiple of {K_.SWZ_ALIGN} bytes: no swizzled layout")
        self.weight_packed = K_.swizzle_packed(self.weight_packed)
        self.swizzled = True
        self._qw = None

    # ------------------------------------------------------------------ plumbing
    def _apply(self, fn, recurse=True):
        """Device moves apply; dtype casts (model.to(bfloat16), .half()) do not touch these buffers (packed bits,
        fp32 scales / smoothing / bias, int32 permutation), which keep their values exactly."""
        for k, b in self._buffers.items():
            if b is None:
                continue
            nb = fn(b)
            if nb.dtype != b.dtype:
                nb = b.to(nb.device)
            if k == "weight_scale_bits":
                nb = K_.aligned_rows(nb)          # a device copy is dense again: re-align its rows
            self._buffers[k] = nb
        if self.swizzled and self.weight_packed.device.type != "cuda":     # off the GPU: the stored layout again
            self._buffers["weight_packed"] = K_.unswizzle_packed(self.weight_packed, padded(self.k_main) // 2)
            self.swizzled = False
        self._qw = None
        return self

    def qweight(self) -> QWeight:
        if self._qw is None or self._qw.data.device != self.colscale.device:
            N, km = self.out_features, self.k_main
            if self.w_format == "nvfp4":
                self._qw = QWeight("nvfp4", N, km, padded(km), self.weight_packed, self.weight_scale_bits,
                                   self.colscale, self.weight_outlier, self.bias, swizzled=self.swizzled)
            elif self.w_format == "fp8_e4m3":
                self._qw = QWeight("fp8_e4m3", N, km, km, self.weight_fp8_bits, None, self.colscale,
                                   self.weight_outlier, self.bias)
            else:
                self._qw = QWeight(self.w_format, N, km, km, self.weight_dense, None, self.colscale,
                                   self.weight_outlier, self.bias)
        return self._qw

    def rotation(self) -> Optional[Rotation]:
        if self._rot_meta is None:
            return None
        r = self._rot_meta
        return Rotation(r.n, r.m, r.p, r.m_pad, self.hadamard_bt, r.inv_sqrt_n)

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
                         f" outliers={lp.outlier_channels}" if lp.outlier_channels else ""])
        return f"TritonLinear {lp.in_features}->{lp.out_features} w={lp.w_format} a={a}{extra}"

    def weight_nbytes(self) -> int:
        return sum(b.untyped_storage().nbytes() for b in self._buffers.values() if b is not None)   # padding included

    # ------------------------------------------------------------------ forward
    def quantize_input(self, x2: torch.Tensor, fmt: str, cfg: Optional[GemmConfig] = None, debug: bool = False):
        grid = fmt == "nvfp4" and cfg is not None and cfg.use_grid
        return act_quant(x2, fmt, km=self.k_main, smooth=self.smooth, perm=self.perm, rotation=self.rotation(),
                         write_packed=not grid, write_grid=grid, debug=debug, main_mask=self._main_mask(),
                         smooth_perm=self._smooth_perm())

    def _smooth_perm(self):
        """The row quantizer's divisors in transformed order, smooth[perm], made once per device."""
        if self.perm is None or self.smooth is None:
            return None
        sp = getattr(self, "_sp", None)
        if sp is None or sp.device != self.smooth.device:
            sp = self._sp = permuted_smooth(self.smooth, self.perm)
        return sp

    def _main_mask(self):
        """The activation kernel's per-source-column main / outlier mask, made once per device from perm."""
        if self.perm is None:
            return None
        m = getattr(self, "_mm", None)
        if m is None or m.device != self.perm.device:
            m = self._mm = main_source_mask(self.perm, self.k_main)
        return m

    def _torch_fp32(self, x2: torch.Tensor) -> torch.Tensor:
        """a_format fp32 with fp32 / bf16 weights: the emulator's fp32 computation in torch."""
        W = self.weight_dense.float()
        if not (self.lp.rotation or self.smooth is not None or self.perm is not None or self.k_out):
            return F.linear(x2, W, self.bias)
        if self.lp.rotation == "hadamard":
            x2 = hadamard.apply_hadamard(x2, self.in_features)
        if self.smooth is not None:
            x2 = x2 / self.smooth
        if self.perm is not None:
            x2 = x2.index_select(-1, self.perm.long())
        y = x2[:, :self.k_main] @ W.T
        if self.k_out:
            y = y + x2[:, self.k_main:].to(torch.bfloat16).float() @ self.weight_outlier.float().T
        if self.bias is not None:
            y = y + self.bias
        return y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_autocast_enabled(x.device.type):   # the plan fixes this Linear's numerics: no outer autocast
            with torch.autocast(x.device.type, enabled=False):
                return self._forward(x)
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        fmt = self.a_format()
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features)
        if x2.stride(-1) != 1 or (x2.shape[0] > 1 and x2.stride(0) != self.in_features):
            x2 = x2.contiguous()
        if fmt == "fp32":
            y = self._torch_fp32(x2.float())
            return y.reshape(*lead, self.out_features).to(x.dtype)
        qw = self.qweight()
        T = x2.shape[0]
        KQ = qw.KP if (qw.fmt == "nvfp4" or fmt == "nvfp4") else qw.KM
        cfg = self.gemm_config or default_config(T, qw.N, KQ, qw.fmt, fmt, x2.device)
        if cfg.swz and not self.swizzled:     # a step-dependent Linear keeps the stored codes: no second copy
            cfg = dataclasses.replace(cfg, swz=False)
        q = self.quantize_input(x2, fmt, cfg)
        out_dtype = x.dtype if x.dtype in K_.OUT_KINDS else torch.float32
        y = qgemm(q, qw, out_dtype=out_dtype, config=cfg)
        return y.reshape(*lead, self.out_features).to(x.dtype)
