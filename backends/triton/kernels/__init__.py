"""qwc's Triton kernels and their host-side launchers.

Import order matters: without CUDA, the kernels must be created in Triton's CPU interpreter, which Triton reads from
TRITON_INTERPRET when each @triton.jit is applied. So, if no CUDA device exists and the variable is unset, it is set to
1 here, before the kernel modules are imported (CI runs every kernel on the CPU that way).
"""
from __future__ import annotations

import os

import torch

if "TRITON_INTERPRET" not in os.environ and not torch.cuda.is_available():
    os.environ["TRITON_INTERPRET"] = "1"

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"

import functools  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Optional  # noqa: E402

import triton  # noqa: E402

from .act_quant import QAct, Rotation, act_quant  # noqa: E402,F401
from .gemm_fp8 import _fp8_gemm_kernel  # noqa: E402
from .gemm_nvfp4 import _qgemm_kernel  # noqa: E402
from .gemm_swap import _qgemm_swap_kernel  # noqa: E402
from .native_blackwell import _nvfp4_dot_scaled_kernel, native_supported  # noqa: E402

W_CODES = {"nvfp4": 0, "fp8_e4m3": 1, "bf16": 2}


def aligned_rows(t: torch.Tensor, align: int = 16) -> torch.Tensor:
    """t [R, C] as a view of an [R, ceil(C / align) * align] allocation whose rows start at 16-byte boundaries (t itself
    if they already do). The GEMMs read NVFP4 block scales per row: with a row stride such as 190 bytes (K = 3040) each
    thread's scale load is 1-2 bytes wide, too narrow for an async copy, and it stalls every K iteration; aligned rows
    make it a 4-16-byte load that the pipeliner prefetches like the codes. The values are unchanged."""
    R, C = t.shape
    if t.stride(1) == 1 and (t.stride(0) * t.element_size()) % align == 0:
        return t
    per = align // t.element_size()
    buf = torch.zeros(R, -(-C // per) * per, dtype=t.dtype, device=t.device)
    buf[:, :C] = t
    return buf[:, :C]


OUT_KINDS = {torch.float32: 0, torch.bfloat16: 1, torch.float16: 2}
COUNTERS = 1 << 16


@dataclass
class QWeight:
    """A quantized Linear weight on the device, packed as stored in the artifact (4-bit weights stay 4-bit).

    fmt nvfp4:    data uint8 [N, KP/2] (E2M1 nibbles, first element low), scales uint8 [N, KP/16] (e4m3 bits),
                  colscale fp32 [N] (the per-tensor scale, broadcast; a per-row vector lets weights be concatenated)
    fmt fp8_e4m3: data uint8 [N, KM] (e4m3 bits), colscale fp32 [N] (per-channel scale)
    fmt bf16:     data bf16 [N, KM], colscale ones
    outlier: bf16 [N, k] or None; bias: fp32 [N] or None.
    """
    fmt: str
    N: int
    KM: int
    KP: int
    data: torch.Tensor
    scales: Optional[torch.Tensor]
    colscale: torch.Tensor
    outlier: Optional[torch.Tensor] = None
    bias: Optional[torch.Tensor] = None
    swz: Optional[torch.Tensor] = None   # nvfp4: swizzle_packed(data), made on the first GemmConfig(swz=True) call
    swizzled: bool = False   # nvfp4: data itself holds swizzle_packed codes (TritonLinear on CUDA keeps one copy)

    @property
    def k_out(self) -> int:
        return 0 if self.outlier is None else self.outlier.shape[1]

    def nbytes(self) -> int:
        """Device bytes held, row padding of the aligned scales included."""
        seen = {}      # a swizzled weight's data IS its swz copy: count each storage once
        for t in (self.data, self.scales, self.colscale, self.outlier, self.bias, self.swz):
            if t is not None:
                seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return sum(seen.values())

    @staticmethod
    def from_artifact(fmt: str, parts: dict, km: int, device) -> "QWeight":
        """parts: the layer's artifact tensors by suffix (weight_packed, weight_scale, weight_global_scale,
        weight_fp8, weight, weight_outlier, bias); km = the main (quantized) input width K - k."""
        dev = torch.device(device)
        outl = parts.get("weight_outlier")
        outl = None if outl is None else outl.to(dev, torch.bfloat16).contiguous()
        bias = parts.get("bias")
        bias = None if bias is None else bias.to(dev, torch.float32).contiguous()
        if fmt == "nvfp4":
            packed = parts["weight_packed"].to(dev).contiguous()
            scales = aligned_rows(parts["weight_scale"].to(dev).contiguous().view(torch.uint8))
            N, KP = packed.shape[0], packed.shape[1] * 2
            gs = parts["weight_global_scale"].to(dev, torch.float32).reshape(())
            return QWeight("nvfp4", N, km, KP, packed, scales, gs.expand(N).contiguous(), outl, bias)
        if fmt == "fp8_e4m3":
            w8 = parts["weight_fp8"].to(dev).contiguous().view(torch.uint8)
            N, KM = w8.shape
            return QWeight("fp8_e4m3", N, KM, KM, w8, None,
                           parts["weight_scale"].to(dev, torch.float32).reshape(N).contiguous(), outl, bias)
        if fmt == "bf16":
            w = parts["weight"].to(dev, torch.bfloat16).contiguous()
            N, KM = w.shape
            return QWeight("bf16", N, KM, KM, w, None, torch.ones(N, dtype=torch.float32, device=dev), outl, bias)
        raise ValueError(f"QWeight: unsupported weight format {fmt!r}")


@dataclass
class GemmConfig:
    BN: int
    BT: int
    BK: int
    split_k: int = 1
    num_warps: int = 4
    num_stages: int = 3
    use_grid: bool = False     # nvfp4 activations: read the fp16 grid values instead of decoding the packed codes
    swap: Optional[bool] = None  # weight rows as the MMA M dimension (default: when BT < 64, i.e. few tokens)
    fast: Optional[bool] = None  # inline-PTX nibble decoder (default: on the GPU; the interpreter cannot run PTX)
    kernel: str = "portable"   # "portable": gemm_nvfp4._qgemm_kernel; "swap": gemm_swap._qgemm_swap_kernel (v5:
    #                            NVFP4 x NVFP4 fp16 grid only, weight rows = MMA M, decoded weight = register A)
    tma: Optional[bool] = None   # kernel "swap": activation tile by TMA descriptor (default: when Triton has it)
    swz: bool = False            # kernel "swap": read the swizzled copy of the packed weight (QWeight.swz; BK 128/256)

    def key(self):
        return (self.BN, self.BT, self.BK, self.split_k, self.num_warps, self.num_stages, self.use_grid,
                self.swap, self.fast, self.kernel, self.tma, self.swz)


@dataclass
class _Scratch:
    ws: Optional[torch.Tensor] = None
    cnt: Optional[torch.Tensor] = None


_SCRATCH: dict = {}


def _scratch(device, ws_elems: int) -> _Scratch:
    """Split-K workspace and tile counters, shared per device. Kernels on one stream run in order, and each reducing
    program resets its counter, so sharing is safe for single-stream use (what CUDA-graph replays are). Buffers grow
    only outside graph capture: run a layer eagerly once (warm-up) before capturing it."""
    key = str(device)
    s = _SCRATCH.get(key)
    if s is None:
        s = _SCRATCH[key] = _Scratch()
    need_ws = s.ws is None or s.ws.numel() < ws_elems
    if need_ws or s.cnt is None:
        if device.type == "cuda" and torch.cuda.is_current_stream_capturing():
            raise RuntimeError("qwc triton: split-K workspace must grow during CUDA-graph capture; run the model "
                               "eagerly once with the same shapes before capturing")
        if need_ws:
            s.ws = torch.empty(max(ws_elems, 1 << 16), dtype=torch.float32, device=device)
        if s.cnt is None:
            s.cnt = torch.zeros(COUNTERS, dtype=torch.int32, device=device)
    return s


@functools.lru_cache(maxsize=None)
def _sm_count(index: int) -> int:
    return torch.cuda.get_device_properties(index).multi_processor_count


def _fp8_mma_ok(device) -> bool:
    if INTERPRET or device.type != "cuda":
        return True
    return torch.cuda.get_device_capability(device) >= (8, 9)


def auto_split(N: int, T: int, KQ: int, BN: int, BT: int, BK: int, sms: int = 132) -> int:
    """Split-K factor: the largest s such that the grid (N/BN x T/BT x s) still fits in ONE wave of the GPU's SMs and
    every split keeps at least 2 K-iterations (the pipeline needs them). Split-K is what lets a small-token GEMM use
    every SM's share of the memory bandwidth; more programs than SMs would start a second, mostly idle wave."""
    tiles = triton.cdiv(N, BN) * triton.cdiv(T, BT)
    iters = triton.cdiv(KQ, BK)
    best = 1
    for s in range(1, 17):
        if tiles * s > sms or iters < 2 * s:
            break
        best = s
    return best


def device_sms(device) -> int:
    if device is not None and torch.device(device).type == "cuda":
        d = torch.device(device)
        return _sm_count(d.index if d.index is not None else torch.cuda.current_device())
    return 132


def default_config(T: int, N: int, KQ: int, w_fmt: str, a_fmt: str, device=None) -> GemmConfig:
    """Tile heuristic: benchmarks/bench_blocks.py's tuner winners on an H100 (docs/kernel-notes.md: run 1, and the
    v3 kernels' run r2 of 2026-12-22, whose per-candidate times are quoted at each branch below).

    Up to 64 tokens: weight rows are the MMA M dimension ("swap AB": the decoded weight stays in registers as the
    wgmma A operand) in 64-row tiles, all tokens one MMA N tile, a 256-deep K step with 4 warps; NVFP4 activations as
    the pre-decoded fp16 grid, which the pipeliner copies straight into shared memory (the wgmma B operand, no decode
    per N tile); split-K fills one wave. 65-128 tokens: 128 x 128 tiles with tokens as M (8 warps) for up to 112
    tokens, for wide outputs (N / 64 tiles past the SM count) and for K >= 8192; otherwise the swapped 64 x 128 x 256
    tile. More than 128 tokens: swapped 64 x 64 x 128 tiles (4 warps), tokens as M for wide outputs. K steps keep
    every thread's block-scale load >= 4 bytes (BN * BK / 16 bytes over
    the program's threads), the least an async copy moves, so that it is pipelined rather than awaited each step."""
    if INTERPRET:
        BT = min(64, max(16, triton.next_power_of_2(T)))   # the interpreter pays per program: few, large tiles
        return GemmConfig(BN=64, BT=BT, BK=128, split_k=1, num_warps=4, num_stages=1)
    sms = device_sms(device)
    native = w_fmt == a_fmt == "nvfp4" and device is not None and native_supported(device)
    if w_fmt == a_fmt == "nvfp4" and not native and swz_eligible(KQ):
        return swap_config(T, N, KQ, sms)
    fp8_native = w_fmt == "fp8_e4m3" and a_fmt == "fp8_e4m3"
    wide = triton.cdiv(N, 64) >= sms
    if T <= 128:
        BT = max(16, triton.next_power_of_2(T))
        if fp8_native:
            BN, BK, warps, stages, swap = 64, 128, 4, 4, True
        elif BT > 64 and (wide or KQ >= 8192 or T <= 112):
            # run r2 (H100, v3): 98 tokens q/k/v/o 22.5 us vs 25.4 swapped; ffn.0 48.9 vs 56.1; ffn.2 55.7 vs 81.4
            BN, BK, warps, stages, swap = 128, 128, 8, 3, False
        elif BT > 64:
            # run r2: 128 tokens q/k/v/o 20.9 us vs 25.0 tokens-as-M and 27.1 for 64 x 128 x 128 / 8 warps
            BN, BK, warps, stages, swap = 64, 256, 4, 3, True
        else:
            BN, BK, warps, stages, swap = 64, 256, 4, 3, True
    elif wide:
        # run r2: 294 tokens ffn.0 135.1 us vs 144.0 for the swapped 64 x 64 tiles
        BT = 128
        BN, BK, warps, stages, swap = 128, 128, 8, 3, False
    else:
        # run r2: 294 tokens q 31.2 us (64 x 64 x 128 / 4 warps) vs 40.2 (128 x 64); ffn.2 126.6 vs 169.1
        BT = 64
        BN, BK, warps, stages, swap = 64, 128, 4, 4, True
    split = auto_split(N, T, KQ, BN, BT, BK, sms)
    return GemmConfig(BN=BN, BT=BT, BK=BK, split_k=split, num_warps=warps, num_stages=stages,
                      use_grid=(a_fmt == "nvfp4" and not native), swap=swap)


def swap_config(T: int, N: int, KQ: int, sms: int = 132) -> GemmConfig:
    """The swap kernel with swizzled codes (kernel v5) at the tiles that won benchmarks/bench_gemm.py on an H100
    (run s13-r3, docs/kernel-notes.md "v5 GEMM measured"; us against the v4 heuristic's): 64-row weight tiles, a
    128-deep K step, 4 warps and 4 stages (98 tokens q 16.1 vs 23.9; 32 tokens q 7.4 vs 8.4, o 7.9 vs 9.9, ffn.0 8.0
    vs 8.6, ffn.2 9.1 vs 11.1; 128 tokens q 16.6 vs 20.9), 128-row tiles with 8 warps for wide outputs and deep K
    (98 tokens ffn.0 29.7 vs 49.3, ffn.2 37.7 vs 57.1); all tokens in one tile up to 128 (more: 128-token tiles,
    not measured by that sweep); split-K fills one wave (auto_split)."""
    BT = min(128, max(16, triton.next_power_of_2(T)))
    if T > 64 and (triton.cdiv(N, 64) >= sms or KQ >= 8192):
        BN, warps, stages = 128, 8, 3
    else:
        BN, warps, stages = 64, 4, 4
    split = auto_split(N, T, KQ, BN, BT, 128, sms)
    return GemmConfig(BN=BN, BT=BT, BK=128, split_k=split, num_warps=warps, num_stages=stages, use_grid=True,
                      swap=True, kernel="swap", tma=None, swz=True)


def qgemm(act: QAct, w: QWeight, out_dtype=torch.float32, config: Optional[GemmConfig] = None,
          out: Optional[torch.Tensor] = None, native: Optional[bool] = None) -> torch.Tensor:
    """y [T, N] = dequant(act) @ dequant(w).T (+ outliers + bias), computed by the kernel the formats and device call
    for. No host synchronisation."""
    T, N = act.T, w.N
    if act.KM != w.KM:
        raise ValueError(f"qgemm: activation main width {act.KM} != weight main width {w.KM}")
    k_out = 0 if act.outliers is None else act.outliers.shape[1]
    if k_out != w.k_out:
        raise ValueError(f"qgemm: activation has {k_out} outlier columns, the weight {w.k_out}")
    dev = w.data.device
    y = out if out is not None else torch.empty(T, N, dtype=out_dtype, device=dev)
    if T == 0:
        return y
    KW = w.KP if w.fmt == "nvfp4" else w.KM
    KA = act.KP if act.fmt == "nvfp4" else act.KM
    KQ = max(KW, KA)
    cfg = config or default_config(T, N, KQ, w.fmt, act.fmt, dev)
    if w.swizzled and not (cfg.kernel == "swap" and cfg.swz):
        raise ValueError(f"qgemm: this weight holds only its swizzled codes (a CUDA TritonLinear keeps one copy): it "
                         f"runs GemmConfig(kernel='swap', swz=True) only, not {cfg}")
    BK = cfg.BK
    split = max(1, min(cfg.split_k, triton.cdiv(KQ, BK)))
    k_per_split = triton.cdiv(triton.cdiv(KQ, split), BK) * BK
    split = triton.cdiv(KQ, k_per_split)
    grid = (triton.cdiv(N, cfg.BN), triton.cdiv(T, cfg.BT), split)
    sc = _scratch(dev, split * T * N if split > 1 else 0)
    assert grid[0] * grid[1] <= COUNTERS
    even_k = (KW == KA == KQ) and KQ % BK == 0 and k_per_split % BK == 0
    outl = act.outliers
    dummy = w.colscale
    common = dict(num_warps=cfg.num_warps, num_stages=cfg.num_stages)
    ok = OUT_KINDS[y.dtype]
    use_native = native if native is not None else (w.fmt == act.fmt == "nvfp4" and native_supported(dev))
    if cfg.kernel == "swap":
        _launch_swap(act, w, y, cfg, grid, split, k_per_split, sc, KW, KA, KQ, k_out, even_k, common)
        return y
    if cfg.kernel != "portable":
        raise ValueError(f"qgemm: unknown GemmConfig.kernel {cfg.kernel!r} (portable | swap)")
    if use_native:
        _nvfp4_dot_scaled_kernel[grid](
            w.data, w.data.stride(0), w.scales, w.scales.stride(0), w.colscale,
            act.data, act.data.stride(0), act.scales, act.scales.stride(0), act.rowscale,
            outl if k_out else dummy, outl.stride(0) if k_out else 0,
            w.outlier if k_out else dummy, w.outlier.stride(0) if k_out else 0,
            w.bias if w.bias is not None else dummy, y, y.stride(0), sc.ws, sc.cnt,
            T, N, KQ, k_out, k_per_split,
            HAS_OUT=k_out > 0, HAS_BIAS=w.bias is not None, OUT_KIND=ok, SPLIT_K=split,
            BN=cfg.BN, BT=cfg.BT, BK=BK, KO_BLOCK=32, DOT_F32=INTERPRET, **common)
        return y
    if w.fmt == act.fmt == "fp8_e4m3" and _fp8_mma_ok(dev):
        _fp8_gemm_kernel[grid](
            w.data, w.data.stride(0), w.colscale, act.data, act.data.stride(0), act.rowscale,
            outl if k_out else dummy, outl.stride(0) if k_out else 0,
            w.outlier if k_out else dummy, w.outlier.stride(0) if k_out else 0,
            w.bias if w.bias is not None else dummy, y, y.stride(0), sc.ws, sc.cnt,
            T, N, KQ, k_out, k_per_split,
            HAS_OUT=k_out > 0, HAS_BIAS=w.bias is not None, OUT_KIND=ok, SPLIT_K=split, EVEN_K=even_k,
            BN=cfg.BN, BT=cfg.BT, BK=BK, KO_BLOCK=32, DOT_F32=INTERPRET, IMPRECISE=32, **common)
        return y
    if act.fmt == "nvfp4":
        use_grid = cfg.use_grid and act.grid is not None
        if not use_grid and act.data is None:
            use_grid = True
        a_fmt = 3 if use_grid else 0
        a_data = act.grid if use_grid else act.data
        a_sc = act.scales if (not use_grid) else dummy
    else:
        a_fmt = W_CODES[act.fmt]
        a_data, a_sc = act.data, dummy
    mma_bf16 = w.fmt == "bf16" or act.fmt == "bf16"
    _qgemm_kernel[grid](
        w.data, w.data.stride(0), w.scales if w.scales is not None else dummy,
        w.scales.stride(0) if w.scales is not None else 0, w.colscale,
        a_data, a_data.stride(0), a_sc, a_sc.stride(0) if a_fmt == 0 else 0,
        act.rowscale if act.rowscale is not None else dummy,
        outl if k_out else dummy, outl.stride(0) if k_out else 0,
        w.outlier if k_out else dummy, w.outlier.stride(0) if k_out else 0,
        w.bias if w.bias is not None else dummy, y, y.stride(0), sc.ws, sc.cnt,
        T, N, KW, KA, KQ, k_out, k_per_split,
        W_FMT=W_CODES[w.fmt], A_FMT=a_fmt, MMA_BF16=mma_bf16, HAS_ROWSCALE=act.rowscale is not None,
        HAS_OUT=k_out > 0, HAS_BIAS=w.bias is not None, OUT_KIND=ok, SPLIT_K=split, EVEN_K=even_k,
        BN=cfg.BN, BT=cfg.BT, BK=BK, KO_BLOCK=32, DOT_F32=INTERPRET,
        FAST=(not INTERPRET) if cfg.fast is None else (cfg.fast and not INTERPRET),
        SWAP=(cfg.BT < 64) if cfg.swap is None else cfg.swap, **common)
    return y


def _tensor_descriptor_cls():
    """triton.tools.tensor_descriptor.TensorDescriptor (Triton >= 3.4: a host-built TMA descriptor, passed by value,
    so CUDA-graph capture needs no device allocator), or None."""
    try:
        from triton.tools.tensor_descriptor import TensorDescriptor
    except ImportError:
        return None
    return TensorDescriptor


SWZ_ALIGN = 128   # bytes: the swizzled rows are zero-padded to this (a 256-deep K step reads 128 bytes per row)


def swz_rows(KP: int) -> int:
    """Bytes of a swizzled row: the packed row (KP / 2 bytes) zero-padded to a multiple of SWZ_ALIGN."""
    return -(-(KP // 2) // SWZ_ALIGN) * SWZ_ALIGN


def swz_eligible(KP: int) -> bool:
    """The swizzled row pads the packed one by at most 1/16 (K 3040: 1520 -> 1536 bytes, 1%; the tiny configs' 32-
    and 64-byte rows would grow 2-4x and keep the stored layout): the layout a CUDA TritonLinear keeps instead of
    the stored one (the same codes, reordered, one copy)."""
    B = KP // 2
    return B > 0 and swz_rows(KP) - B <= B // 16


def unswizzle_packed(buf: torch.Tensor, nbytes: int) -> torch.Tensor:
    """The inverse of swizzle_packed: the stored packed codes [N, nbytes]."""
    N, Bp = buf.shape
    return buf.view(N, Bp // 64, 4, 16).transpose(2, 3).contiguous().view(N, Bp)[:, :nbytes].contiguous()


def swizzle_packed(data: torch.Tensor) -> torch.Tensor:
    """Packed NVFP4 codes [N, KP/2] -> the swap kernel's copy [N, ceil(KP/2 / 128) * 128]: within every 64-byte group
    of a row, byte 16q + j holds byte 4j + q of the original (q < 4, j < 16), zero past the row. In the wgmma A
    fragment layout a thread holds bytes 4 apart (lane % 4 + 4j): after the swizzle its 16 bytes are contiguous, one
    16-byte shared-memory load instead of 16 byte loads (gemm_swap, SWZ; the kernel undoes it with a reshape).
    The same values: only the byte order changes."""
    N, B = data.shape
    Bp = -(-B // SWZ_ALIGN) * SWZ_ALIGN
    buf = torch.zeros(N, Bp, dtype=torch.uint8, device=data.device)
    buf[:, :B] = data
    return buf.view(N, Bp // 64, 16, 4).transpose(2, 3).contiguous().view(N, Bp)


def _launch_swap(act: QAct, w: QWeight, y, cfg: GemmConfig, grid, split, k_per_split, sc, KW, KA, KQ, k_out, even_k,
                 common):
    """gemm_swap._qgemm_swap_kernel: NVFP4 weight x the NVFP4 activation's fp16 grid values (act.grid)."""
    if not (w.fmt == act.fmt == "nvfp4"):
        raise ValueError(f"qgemm: GemmConfig.kernel 'swap' needs NVFP4 weight and activation, got {w.fmt} x {act.fmt}")
    if act.grid is None:
        raise ValueError("qgemm: GemmConfig.kernel 'swap' reads the activation's fp16 grid: act_quant(..., "
                         "write_grid=True)")
    if cfg.BN % 64 or cfg.BT % 8 or cfg.BK % 32:
        raise ValueError(f"qgemm: kernel 'swap' needs BN % 64 == 0, BT % 8 == 0, BK % 32 == 0, got {cfg}")
    g = act.grid
    TD = _tensor_descriptor_cls()
    tma = (TD is not None) if cfg.tma is None else cfg.tma
    if tma and TD is None:
        raise ValueError("qgemm: GemmConfig.tma=True but this Triton has no triton.tools.tensor_descriptor")
    desc = TD(g, list(g.shape), list(g.stride()), [cfg.BT, cfg.BK]) if tma else None
    if cfg.swz:
        if cfg.BK not in (128, 256):
            raise ValueError(f"qgemm: GemmConfig.swz needs BK 128 or 256, got {cfg.BK}")
        if w.swizzled:
            w.swz = w.data
        elif w.swz is None:
            if w.data.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
                raise RuntimeError("qwc triton: the swizzled weight copy is made on the first swz call; run it "
                                   "eagerly once before CUDA-graph capture")
            w.swz = swizzle_packed(w.data)
        wd = w.swz
    else:
        wd = w.data
    dummy = w.colscale
    outl = act.outliers
    _qgemm_swap_kernel[grid](
        wd, wd.stride(0), w.scales, w.scales.stride(0), w.colscale,
        desc, g, g.stride(0), act.rowscale,
        outl if k_out else dummy, outl.stride(0) if k_out else 0,
        w.outlier if k_out else dummy, w.outlier.stride(0) if k_out else 0,
        w.bias if w.bias is not None else dummy, y, y.stride(0), sc.ws, sc.cnt,
        act.T, w.N, KW, KA, KQ, k_out, k_per_split,
        HAS_OUT=k_out > 0, HAS_BIAS=w.bias is not None, OUT_KIND=OUT_KINDS[y.dtype], SPLIT_K=split, EVEN_K=even_k,
        BN=cfg.BN, BT=cfg.BT, BK=cfg.BK, KO_BLOCK=32, DOT_F32=INTERPRET,
        FAST=(not INTERPRET) if cfg.fast is None else (cfg.fast and not INTERPRET), TMA=tma, SWZ=cfg.swz, **common)
