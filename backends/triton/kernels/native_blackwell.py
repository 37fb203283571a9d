"""Native NVFP4 W4A4 GEMM through ``tl.dot_scaled`` (FP4 tensor cores with hardware E4M3 block scales, group 16) for
Blackwell (sm_100 / sm_120), selected by device capability (``native_supported``).

UNTESTED: no Blackwell GPU is available to this project. It is never selected on Hopper (Triton 3.6 fails to compile
nvfp4 dot_scaled on sm_90: an isIntOrIndex assertion in TritonGPUAccelerateMatmul), and the CPU interpreter reads
E4M3 scale bits as E8M0, so it cannot be checked there either (reference/formats-kernels-peers.md). Do not report it as
tested. Set QWC_TRITON_NATIVE_FP4=0 to force the portable kernel on Blackwell.

Same operands and epilogue as gemm_nvfp4._qgemm_kernel with W_FMT = A_FMT = 0 (packed nibbles, first element in the
low nibble; e4m3 block scales; the per-token / per-tensor fp32 scales, BF16 outliers and bias in the epilogue).
"""
from __future__ import annotations

import os

import triton
import triton.language as tl

from .common import splitk_epilogue


def native_supported(device) -> bool:
    """True on sm_100 / sm_120 unless QWC_TRITON_NATIVE_FP4=0."""
    import torch
    if os.environ.get("QWC_TRITON_NATIVE_FP4", "1") == "0" or os.environ.get("TRITON_INTERPRET") == "1":
        return False
    if not (isinstance(device, torch.device) and device.type == "cuda"):
        return False
    major, _ = torch.cuda.get_device_capability(device)
    return major in (10, 12)


@triton.jit
def _nvfp4_dot_scaled_kernel(
    w_ptr, stride_wn, wsc_ptr, stride_wsn, colscale_ptr,
    a_ptr, stride_at, asc_ptr, stride_ast, rowscale_ptr,
    xo_ptr, stride_xot, wo_ptr, stride_won, bias_ptr,
    y_ptr, stride_yt, ws_ptr, cnt_ptr,
    T, N, KP, KOUT, k_per_split,
    HAS_OUT: tl.constexpr, HAS_BIAS: tl.constexpr, OUT_KIND: tl.constexpr, SPLIT_K: tl.constexpr,
    BN: tl.constexpr, BT: tl.constexpr, BK: tl.constexpr, KO_BLOCK: tl.constexpr, DOT_F32: tl.constexpr,
):
    pid_n = tl.program_id(0)
    pid_t = tl.program_id(1)
    pid_k = tl.program_id(2)
    num_t_tiles = tl.cdiv(T, BT)
    offs_n = pid_n * BN + tl.arange(0, BN)
    offs_t = pid_t * BT + tl.arange(0, BT)
    n_mask = offs_n < N
    t_mask = offs_t < T
    k_start = (pid_k * (k_per_split // BK)) * BK      # (written so that the compiler knows: a multiple of BK)
    k_end = tl.minimum(k_start + k_per_split, KP)
    acc = tl.zeros((BT, BN), dtype=tl.float32)
    for k0 in range(k_start, k_end, BK):
        pk = k0 // 2 + tl.arange(0, BK // 2)
        sk = k0 // 16 + tl.arange(0, BK // 16)
        a = tl.load(a_ptr + offs_t[:, None] * stride_at + pk[None, :],
                    mask=t_mask[:, None] & (pk[None, :] < KP // 2), other=0)
        a_s = tl.load(asc_ptr + offs_t[:, None] * stride_ast + sk[None, :],
                      mask=t_mask[:, None] & (sk[None, :] < KP // 16), other=0)
        w = tl.load(w_ptr + offs_n[:, None] * stride_wn + pk[None, :],
                    mask=n_mask[:, None] & (pk[None, :] < KP // 2), other=0)
        w_s = tl.load(wsc_ptr + offs_n[:, None] * stride_wsn + sk[None, :],
                      mask=n_mask[:, None] & (sk[None, :] < KP // 16), other=0)
        acc = tl.dot_scaled(a, a_s.to(tl.float8e4nv, bitcast=True), "e2m1",
                            tl.trans(w), w_s.to(tl.float8e4nv, bitcast=True), "e2m1", acc)
    splitk_epilogue(tl.trans(acc), pid_n, pid_t, pid_k, num_t_tiles, offs_n, offs_t, N, T,
                    y_ptr, stride_yt, colscale_ptr, rowscale_ptr, xo_ptr, stride_xot, wo_ptr, stride_won, KOUT,
                    bias_ptr, ws_ptr, cnt_ptr, True, HAS_OUT, HAS_BIAS, KO_BLOCK, OUT_KIND, SPLIT_K, DOT_F32)
