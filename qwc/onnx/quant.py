"""Quantized Linear emission with the emulator's numerics (backends/emulator/linear.py) in standard ONNX ops:
FP8 E4M3 / NVFP4 QuantizeLinear-DequantizeLinear of weights and per-token activations, BF16 outlier channels, and
the online transforms (Hadamard rotation, smoothing, channel permutation)."""
from __future__ import annotations

import math

import torch

from .builder import NVFP4_OPSET, _Builder
from .errors import ExportError

EXPORT_W_FORMATS = ("fp32", "bf16", "fp8_e4m3", "nvfp4")
EXPORT_A_FORMATS = ("fp32", "bf16", "fp8_e4m3", "nvfp4")


def _pad16(k: int) -> int:
    return -(-k // 16) * 16


def emit_activation_quant(b: _Builder, x: str, fmt: str, T: int, K: int, who: str) -> str:
    """Quantize-dequantize the fp32 activations x [T, K] per token in ``fmt`` (fp32 out), exactly as
    ``qwc.formats.activation.fake_quant``."""
    from onnx import TensorProto as TP
    if fmt == "fp32":
        return x
    if fmt == "bf16":
        return b.op("Cast", [b.op("Cast", [x], to=TP.BFLOAT16)], to=TP.FLOAT)
    if fmt == "fp8_e4m3":
        _need_opset(b, 19, who, "FP8 E4M3 activations (QuantizeLinear to FLOAT8E4M3FN with saturate)")
        amax = b.op("ReduceMax", [b.op("Abs", [x]), b.ints([1])], keepdims=0)          # [T]
        s0 = b.op("Div", [amax, b.const(448.0)])
        s = b.op("Where", [b.op("Equal", [s0, b.const(0.0)]), b.const(1.0), s0])      # zero row -> scale 1.0
        q = _quantize(b, x, s, TP.FLOAT8E4M3FN, axis=0, per_axis_len=T)
        return b.op("DequantizeLinear", [q, s], axis=0)
    if fmt == "nvfp4":
        _need_opset(b, NVFP4_OPSET, who, "NVFP4 activations (QuantizeLinear to FLOAT4E2M1)")
        if K % 16:
            raise ExportError(f"{who}: NVFP4 activations need K % 16 == 0, got K={K}")
        a = b.op("Abs", [x])
        amax = b.op("ReduceMax", [a, b.ints([1])], keepdims=1)                          # [T, 1]
        pts = b.op("Max", [b.op("Div", [amax, b.const(2688.0)]), b.const(2.0 ** -120)])
        pts = b.op("Where", [b.op("Equal", [amax, b.const(0.0)]), b.const(1.0), pts])   # [T, 1]
        nb = K // 16
        bmax = b.op("ReduceMax", [b.op("Reshape", [a, b.ints([T, nb, 16])]), b.ints([2])], keepdims=0)  # [T, nb]
        scaled = b.op("Div", [b.op("Div", [bmax, b.const(6.0)]), pts])
        scaled = b.op("Clip", [scaled, b.const(2.0 ** -6), b.const(448.0)])
        s8 = b.op("QuantizeLinear", [scaled, b.const(1.0)], saturate=1, output_dtype=TP.FLOAT8E4M3FN)  # [T, nb]
        recip = b.op("Div", [b.op("Div", [b.const(1.0), pts]), b.op("Cast", [s8], to=TP.FLOAT)])  # [T, nb]
        data = b.op("Mul", [b.op("Reshape", [x, b.ints([T, nb, 16])]), b.op("Unsqueeze", [recip, b.ints([2])])])
        data = b.op("Clip", [data, b.const(-6.0), b.const(6.0)])
        q4 = b.op("QuantizeLinear", [b.op("Reshape", [data, b.ints([T, K])]), b.const(1.0)],
                  output_dtype=TP.FLOAT4E2M1)                                            # [T, K] e2m1, RNE
        hp = b.op("DequantizeLinear", [s8, b.op("Reshape", [pts, b.ints([T])])], axis=0)  # pts * s8, [T, nb]
        return b.op("DequantizeLinear", [q4, hp], axis=1, block_size=16)
    raise ExportError(f"{who}: activation format {fmt!r} cannot be exported to ONNX (supported: "
                      f"{', '.join(EXPORT_A_FORMATS)})")


def _quantize(b: _Builder, x: str, scale: str, elem: int, axis: int, per_axis_len: int) -> str:
    from onnx import helper
    if b.opset >= 21:
        return b.op("QuantizeLinear", [x, scale], axis=axis, saturate=1, output_dtype=elem)
    zp = f"qwc.zero_point.{elem}.{per_axis_len}"
    if zp not in b.inits:
        b.init_proto(helper.make_tensor(zp, elem, [per_axis_len], [0] * per_axis_len))
    return b.op("QuantizeLinear", [x, scale, zp], axis=axis, saturate=1)


def _need_opset(b: _Builder, need: int, who: str, what: str) -> None:
    if b.opset < need:
        raise ExportError(f"{who}: {what} needs ONNX opset {need}+, the export asked for opset {b.opset}")


def emit_rotation(b: _Builder, x: str, T: int, K: int, block_diagonal: bool, who: str) -> str:
    """The online rotation x [T, K] @ H_K exactly as the emulator applies it (``qwc.hadamard.rotate``): one MatMul by
    the cached fp32 matrix ``hadamard(K, float64).float()`` (initializer ``qwc.hadamard.<K>``, shared by every layer of
    that size) up to ``hadamard.DENSE_MAX_N``, the fast transform (``emit_hadamard``) above it."""
    from .. import hadamard as had
    from ..errors import HadamardError
    dense_max = getattr(had, "DENSE_MAX_N", 0) if hasattr(had, "rotate") else 0
    if K > dense_max:
        return emit_hadamard(b, x, T, K, K, block_diagonal, who)
    bd = bool(block_diagonal) and not had.is_supported(K)
    try:
        H = had.hadamard(K, torch.float64, block_diagonal=bool(block_diagonal)).to(torch.float32)
    except HadamardError as exc:
        raise ExportError(f"{who}: {exc}") from None
    return b.op("MatMul", [x, b.init(f"qwc.hadamard.{K}{'.blockdiag' if bd else ''}", H)])


def emit_hadamard(b: _Builder, x: str, T: int, K: int, n: int, block_diagonal: bool, who: str) -> str:
    """x [T, K] @ H_n (per consecutive chunk of n), as qwc.hadamard.apply_hadamard computes it: the Sylvester part as
    log2(p) butterfly stages (exact fp32 adds), the base matrix (m > 1) as a constant MatMul, then * 1/sqrt(n)."""
    from .. import hadamard as had
    d = had._decompose(n)
    if d is None:
        if not block_diagonal:
            raise ExportError(f"{who}: no Hadamard construction of size {n} (rotation 'hadamard')")
        n = had.largest_supported_divisor(n)
        d = had._decompose(n)
    m, p = d
    c = K // n
    shape = [T, c, m, p]
    y = b.op("Reshape", [x, b.ints(shape)])
    h = 1
    while h < p:
        y = b.op("Reshape", [y, b.ints([T, c, m, p // (2 * h), 2, h])])
        lo, hi = b.op("Split", [y, b.ints([1, 1])], n_out=2, axis=4)
        y = b.op("Concat", [b.op("Add", [lo, hi]), b.op("Sub", [lo, hi])], axis=4)
        y = b.op("Reshape", [y, b.ints(shape)])
        h *= 2
    if m > 1:
        A = had._base_normalized_cpu(m, torch.float32).t().contiguous()
        y = b.op("MatMul", [b.init(b.uniq_init(f"qwc.hadamard_base.{m}"), A), y])
    y = b.op("Mul", [y, b.const(1.0 / math.sqrt(n))])
    return b.op("Reshape", [y, b.ints([T, K])])


def emit_weight(b: _Builder, lp, tensors: dict, k_main: int, who: str) -> tuple[str, int]:
    """The dequantized fp32 main weight [N, Kw] of ``lp`` from its stored tensors (Kw = Km or the NVFP4 padding)."""
    from onnx import TensorProto as TP
    from onnx import helper

    def get(suffix):
        key = f"{lp.fqn}.{suffix}"
        if key not in tensors:
            raise ExportError(f"{who}: weights.safetensors lacks {key} (w_format {lp.w_format})")
        return key, tensors[key]

    fmt, N = lp.w_format, lp.out_features
    if fmt in ("fp32", "bf16"):
        key, w = get("weight")
        name = b.init(key, w.to(torch.float32 if fmt == "fp32" else torch.bfloat16))
        return (name if fmt == "fp32" else b.op("Cast", [name], to=TP.FLOAT)), w.shape[1]
    if fmt == "fp8_e4m3":
        _need_opset(b, 19, who, "FP8 E4M3 weights (FLOAT8E4M3FN DequantizeLinear)")
        kq, wq = get("weight_fp8")
        ks, ws = get("weight_scale")
        if wq.dtype != torch.float8_e4m3fn or tuple(ws.shape) not in ((N, 1), (N,)):
            raise ExportError(f"{who}: fp8 weight tensors have dtype {wq.dtype} / scale shape {tuple(ws.shape)}")
        w = b.op("DequantizeLinear", [b.init(kq, wq), b.init(ks, ws.float().reshape(N))], axis=0)
        return w, wq.shape[1]
    if fmt == "nvfp4":
        _need_opset(b, NVFP4_OPSET, who, "NVFP4 weights (FLOAT4E2M1 DequantizeLinear)")
        kp, packed = get("weight_packed")
        ks, s8 = get("weight_scale")
        kg, g = get("weight_global_scale")
        kp_len = packed.shape[1] * 2
        if packed.dtype != torch.uint8 or s8.dtype != torch.float8_e4m3fn or tuple(s8.shape) != (N, kp_len // 16):
            raise ExportError(f"{who}: nvfp4 weight tensors have dtypes {packed.dtype}/{s8.dtype} and shapes "
                              f"{tuple(packed.shape)}/{tuple(s8.shape)}")
        if kp not in b.inits:
            b.names.add(kp)
            b.inits[kp] = helper.make_tensor(kp, TP.FLOAT4E2M1, [N, kp_len],
                                             packed.contiguous().numpy().tobytes(), raw=True)
        scale = b.op("DequantizeLinear", [b.init(ks, s8), b.init(kg, g.float().reshape(()))])   # pts * s8, [N, Kp/16]
        return b.op("DequantizeLinear", [kp, scale], axis=1, block_size=16), kp_len
    raise ExportError(f"{who}: weight format {fmt!r} cannot be exported to ONNX (supported: "
                      f"{', '.join(EXPORT_W_FORMATS)})")


def emit_emulated_linear(b: _Builder, x2: str, lp, a_fmt: str, tensors: dict, T: int, who: str) -> str:
    """EmulatedLinear.forward on x2 [T, K] fp32 -> [T, N] fp32."""
    from onnx import TensorProto as TP
    K, k_out = lp.in_features, lp.outlier_channels
    k_main = K - k_out
    plain = a_fmt == "fp32" and lp.w_format == "fp32" and not (lp.rotation or lp.smoothing or lp.permuted or k_out)
    if a_fmt not in EXPORT_A_FORMATS:
        raise ExportError(f"{who}: activation format {a_fmt!r} cannot be exported to ONNX (supported: "
                          f"{', '.join(EXPORT_A_FORMATS)})")
    w, kw = emit_weight(b, lp, tensors, k_main, who)
    bias = f"{lp.fqn}.bias"
    tap = b.taps[lp.fqn] = {"w_format": lp.w_format, "a_format": a_fmt, "input": x2}
    if plain:
        ins = [x2, w] + ([b.init(bias, tensors[bias].float())] if bias in tensors else [])
        y = b.op("Gemm", ins, transB=1)
        tap.update(transformed=x2, quantizer_input=x2, quantized=x2, output=y)
        return y
    if lp.rotation:
        x2 = emit_rotation(b, x2, T, K, lp.rotation == "hadamard_blockdiag", who)
    if lp.smoothing:
        x2 = b.op("Div", [x2, b.init(f"{lp.fqn}.smooth", _need(tensors, f"{lp.fqn}.smooth", who).float())])
    if lp.permuted:
        x2 = b.op("Gather", [x2, b.init(f"{lp.fqn}.perm", _need(tensors, f"{lp.fqn}.perm", who).long())], axis=1)
    tap["transformed"] = x2
    main = b.op("Slice", [x2, b.ints([0]), b.ints([k_main]), b.ints([1])]) if k_out else x2
    if kw not in (k_main, _pad16(k_main)):
        raise ExportError(f"{who}: stored main weight has {kw} input channels, the plan says {k_main}")
    if kw != k_main:
        main = b.op("Pad", [main, b.ints([0, 0, 0, kw - k_main])])
    aq = emit_activation_quant(b, main, a_fmt, T, kw, who)
    y = b.op("Gemm", [aq, w], transB=1)
    tap.update(quantizer_input=main, quantized=aq)
    if k_out:
        xo = b.op("Slice", [x2, b.ints([k_main]), b.ints([K]), b.ints([1])])
        xo = b.op("Cast", [b.op("Cast", [xo], to=TP.BFLOAT16)], to=TP.FLOAT)
        wo = _need(tensors, f"{lp.fqn}.weight_outlier", who)
        wo = b.op("Cast", [b.init(f"{lp.fqn}.weight_outlier", wo.to(torch.bfloat16))], to=TP.FLOAT)
        y = b.op("Add", [y, b.op("Gemm", [xo, wo], transB=1)])
    if bias in tensors:
        y = b.op("Add", [y, b.init(bias, tensors[bias].float())])
    tap["output"] = y
    return y


def _need(tensors, key, who):
    if key not in tensors:
        raise ExportError(f"{who}: weights.safetensors lacks {key}")
    return tensors[key]
