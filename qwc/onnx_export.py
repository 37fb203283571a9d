"""ONNX export of compiled artifacts: one deployable graph per execution mode (and precision configuration).

The exporter rebuilds the lowered model exactly as the emulator backend does (``build_fp_shell`` + ``quantize_model``),
traces every execution mode to torch.fx (``qwc.graph.trace_mode``: Linears stay leaf calls named by their FQN) and
converts the fx graph node by node into ONNX. The quantized Linears are emitted explicitly, from the tensors stored in
weights.safetensors, with the emulator's numerics (backends/emulator/linear.py) spelled out in standard ONNX ops:

* FP8 E4M3 (opset 19+): weights ``DequantizeLinear(FLOAT8E4M3FN [N, K], fp32 per-channel scale [N], axis=0)``;
  activations quantized per token IN the graph: ``s = ReduceMax(Abs(x)) / 448`` (1.0 for an all-zero row),
  ``QuantizeLinear(x, s, axis=0, saturate=1) -> FLOAT8E4M3FN``, ``DequantizeLinear(q, s, axis=0)``.
* NVFP4 (opset 23+): weights ``DequantizeLinear(FLOAT4E2M1 [N, Kp], DequantizeLinear(E4M3 block scales [N, Kp/16],
  fp32 per-tensor scale), axis=1, block_size=16)`` (the two-level scale). Activations: the per-token two-level
  quantization of ``qwc.formats.activation.nvfp4_rows`` op for op: row scale ``pts = max(amax/2688, 2^-120)``
  (1.0 for a zero row), block scale ``clip(block_amax/6/pts, 2^-6, 448)`` cast to E4M3 by ``QuantizeLinear``
  (RNE, saturate), elements ``clip(x * ((1/pts)/s), -6, 6)`` cast to FLOAT4E2M1 by ``QuantizeLinear`` (RNE), and
  ``DequantizeLinear(q4, DequantizeLinear(s8, pts, axis=0), axis=1, block_size=16)``.
* BF16 outlier channels: their own MatMul on ``Cast(Cast(x, BFLOAT16), FLOAT)`` against the BF16 initializer.
* Hadamard rotation as the emulator applies it (``qwc.hadamard.rotate``): a MatMul by the constant fp32 matrix up to
  ``hadamard.DENSE_MAX_N``, the fast Walsh-Hadamard transform (Split/Add/Sub/Concat stages) above; smoothing a Div
  by ``{fqn}.smooth``; the channel permutation a Gather by ``{fqn}.perm``. The weights are already fused (lowering).

Step-indexed schedules are exported as one graph per distinct precision configuration of a mode, plus
``onnx_manifest.json`` mapping every (mode, stream, step) to the graph file to run (see docs/onnx.md for why).
Shapes are static (the arch's example inputs at ``batch``). Initializer names are the weights.safetensors keys
(``{fqn}.weight_packed``...) and the model's state-dict names; weights go to one shared external-data file
(``weights.bin``) when the total exceeds the 2 GB protobuf limit (or when asked).

Anything that cannot be expressed is an ``ExportError`` naming the layer or node and the reason; a quantized layer is
never exported dequantized.
"""
from __future__ import annotations

import hashlib
import json
import math
import operator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from .errors import QwcError

MANIFEST_NAME = "onnx_manifest.json"
MANIFEST_FORMAT = "qwc-onnx"
MANIFEST_VERSION = 1
WEIGHTS_FILE = "weights.bin"
MIN_OPSET = 19            # FLOAT8E4M3FN QuantizeLinear/DequantizeLinear with saturate; opset-18 style Reduce/Split
NVFP4_OPSET = 23          # FLOAT4E2M1
EXPORT_W_FORMATS = ("fp32", "bf16", "fp8_e4m3", "nvfp4")
EXPORT_A_FORMATS = ("fp32", "bf16", "fp8_e4m3", "nvfp4")
EXTERNAL_THRESHOLD = int(1.8 * 2 ** 30)   # total initializer bytes above which weights go to external data
_EXTERNAL_MIN_BYTES = 1024                # initializers smaller than this stay inline
_ALIGN = 4096


class ExportError(QwcError):
    """An artifact, layer or graph node that the ONNX exporter cannot express (names it and says why)."""


def _onnx():
    try:
        import onnx  # noqa: F401
        from onnx import TensorProto, helper, numpy_helper  # noqa: F401
    except ImportError:  # pragma: no cover - onnx is an optional dependency
        raise ExportError("ONNX export needs the 'onnx' package (pip install onnx; onnxruntime to run the graphs)") \
            from None
    import onnx
    return onnx


# --------------------------------------------------------------------------------------------------------------------
# dtypes and tensors
# --------------------------------------------------------------------------------------------------------------------

def _elem_type(dtype: torch.dtype) -> int:
    from onnx import TensorProto as TP
    table = {torch.float32: TP.FLOAT, torch.float64: TP.DOUBLE, torch.float16: TP.FLOAT16,
             torch.bfloat16: TP.BFLOAT16, torch.int64: TP.INT64, torch.int32: TP.INT32, torch.int16: TP.INT16,
             torch.int8: TP.INT8, torch.uint8: TP.UINT8, torch.bool: TP.BOOL,
             torch.float8_e4m3fn: TP.FLOAT8E4M3FN, torch.float8_e5m2: TP.FLOAT8E5M2}
    if dtype not in table:
        raise ExportError(f"dtype {dtype} has no ONNX element type in qwc's exporter")
    return table[dtype]


def _tensor_proto(name: str, t: torch.Tensor):
    from onnx import TensorProto as TP
    from onnx import helper, numpy_helper
    t = t.detach().cpu().contiguous()
    if t.dtype == torch.bfloat16:
        return helper.make_tensor(name, TP.BFLOAT16, list(t.shape), t.view(torch.int16).numpy().tobytes(), raw=True)
    if t.dtype in (torch.float8_e4m3fn, torch.float8_e5m2):
        return helper.make_tensor(name, _elem_type(t.dtype), list(t.shape), t.view(torch.uint8).numpy().tobytes(),
                                  raw=True)
    return numpy_helper.from_array(t.numpy(), name)


@dataclass(frozen=True)
class TSpec:
    """Shape and dtype of a tensor value seen while recording a graph."""
    shape: tuple
    dtype: torch.dtype


def _spec_of(v):
    if isinstance(v, torch.Tensor):
        return TSpec(tuple(v.shape), v.dtype)
    if isinstance(v, (tuple, list)) and any(isinstance(x, torch.Tensor) for x in v):
        return type(v)(_spec_of(x) for x in v)
    return v


def _has_tensor(v) -> bool:
    if isinstance(v, (torch.Tensor, TSpec)):
        return True
    if isinstance(v, (tuple, list)):
        return any(_has_tensor(x) for x in v)
    if isinstance(v, dict):
        return any(_has_tensor(x) for x in v.values())
    return False


# ops whose result depends only on the (static) shape / dtype of their tensor inputs
_SHAPE_ONLY_FUNCS = {torch.zeros_like, torch.ones_like, torch.full_like, torch.empty_like}
_SHAPE_ONLY_METHODS = {"new_zeros", "new_ones", "new_full", "new_empty", "size", "dim"}


class _Recorder(fx.Interpreter):
    """Runs the graph once on example inputs; keeps every node's spec, and the value of every node that is a
    Python value or a tensor computed from Python constants only ('const' origin: folded into an initializer)."""

    def __init__(self, gm):
        super().__init__(gm)
        self.spec: dict[fx.Node, Any] = {}
        self.const: dict[fx.Node, Any] = {}    # node -> value, for const-origin nodes

    def run_node(self, n):
        v = super().run_node(n)
        self.spec[n] = _spec_of(v)
        if n.op == "placeholder":
            if not _has_tensor(v):
                self.const[n] = v          # a defaulted non-tensor argument: baked into the graph
            return v
        if n.op in ("get_attr", "output"):
            return v
        if not _has_tensor(v):
            self.const[n] = v
            return v
        shape_only = (n.op == "call_function" and n.target in _SHAPE_ONLY_FUNCS) or \
                     (n.op == "call_method" and n.target in _SHAPE_ONLY_METHODS)
        if shape_only or (n.op in ("call_function", "call_method")
                          and all(a in self.const for a in n.all_input_nodes)):
            self.const[n] = v
        return v


# --------------------------------------------------------------------------------------------------------------------
# ONNX graph builder
# --------------------------------------------------------------------------------------------------------------------

class _Builder:
    def __init__(self, opset: int):
        self.opset = opset
        self.nodes: list = []
        self.inits: dict[str, Any] = {}
        self.names: set[str] = set()
        self.value_info: dict[str, TSpec] = {}
        self.scope = "g"
        self._consts: dict = {}
        self.taps: dict[str, dict] = {}    # quantized layer FQN -> names of its input / quantized input / output

    def uniq(self, base: str) -> str:
        name, i = base, 1
        while name in self.names:
            name = f"{base}_{i}"
            i += 1
        self.names.add(name)
        return name

    def op(self, op_type: str, inputs: list, n_out: int = 1, **attrs):
        from onnx import helper
        outs = [self.uniq(f"{self.scope}/{op_type}" + (f":{i}" if n_out > 1 else "")) for i in range(n_out)]
        attrs = {k: v for k, v in attrs.items() if v is not None}
        self.nodes.append(helper.make_node(op_type, [x if x is not None else "" for x in inputs], outs,
                                           name=outs[0], **attrs))
        return outs[0] if n_out == 1 else outs

    def init(self, name: str, t: torch.Tensor) -> str:
        if name in self.inits:
            return name
        if name in self.names:
            raise ExportError(f"initializer name {name!r} collides with a value of the graph")
        self.names.add(name)
        self.inits[name] = _tensor_proto(name, t)
        return name

    def init_proto(self, proto) -> str:
        if proto.name not in self.inits:
            self.names.add(proto.name)
            self.inits[proto.name] = proto
        return proto.name

    def const(self, value, dtype: torch.dtype = torch.float32) -> str:
        """A shared scalar (or small 1-D) constant initializer."""
        t = torch.as_tensor(value, dtype=dtype)
        key = (str(dtype), tuple(t.shape), t.view(-1).tolist().__repr__() if t.dtype != torch.bfloat16 else
               t.float().view(-1).tolist().__repr__())
        if key not in self._consts:
            tag = str(dtype).replace("torch.", "")
            flat = t.reshape(-1).tolist()
            shown = (repr(flat[0]) if t.dim() == 0 else "[" + ",".join(map(repr, flat[:8])) +
                     (",..." if len(flat) > 8 else "") + "]")
            self._consts[key] = self.init(self.uniq_init(f"qwc.const.{tag}.{shown}"), t)
        return self._consts[key]

    def ints(self, values) -> str:
        return self.const([int(v) for v in values], torch.int64)

    def uniq_init(self, base: str) -> str:
        name, i = base, 1
        while name in self.names or name in self.inits:
            name = f"{base}_{i}"
            i += 1
        return name


# --------------------------------------------------------------------------------------------------------------------
# quantized Linear emission (the emulator's numerics, backends/emulator/linear.py)
# --------------------------------------------------------------------------------------------------------------------

def _pad16(k: int) -> int:
    return -(-k // 16) * 16


def emit_activation_quant(b: _Builder, x: str, fmt: str, T: int, K: int, who: str) -> str:
    """Quantize-dequantize the fp32 activations x [T, K] per token in ``fmt`` (fp32 out), exactly as
    ``qwc.formats.activation.fake_quant``."""
    from onnx import TensorProto as TP
    f32 = torch.float32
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
    from . import hadamard as had
    from .errors import HadamardError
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
    from . import hadamard as had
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
    K, N, k_out = lp.in_features, lp.out_features, lp.outlier_channels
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


# --------------------------------------------------------------------------------------------------------------------
# fx -> ONNX
# --------------------------------------------------------------------------------------------------------------------

_BINARY = {operator.add: "Add", torch.add: "Add", "add": "Add", "__add__": "Add", "__radd__": "Add",
           operator.sub: "Sub", torch.sub: "Sub", "sub": "Sub", "__sub__": "Sub", "__rsub__": "RSub",
           operator.mul: "Mul", torch.mul: "Mul", "mul": "Mul", "__mul__": "Mul", "__rmul__": "Mul",
           operator.truediv: "Div", torch.div: "Div", torch.true_divide: "Div", "div": "Div", "truediv": "Div",
           "__truediv__": "Div", "__rtruediv__": "RDiv",
           torch.maximum: "Max", "maximum": "Max", torch.minimum: "Min", "minimum": "Min",
           operator.eq: "Equal", torch.eq: "Equal", "eq": "Equal", operator.lt: "Less", torch.lt: "Less", "lt": "Less",
           operator.gt: "Greater", torch.gt: "Greater", "gt": "Greater", operator.le: "LessOrEqual",
           "le": "LessOrEqual", operator.ge: "GreaterOrEqual", "ge": "GreaterOrEqual",
           operator.and_: "And", torch.logical_and: "And", operator.or_: "Or", torch.logical_or: "Or"}
_UNARY = {torch.exp: "Exp", "exp": "Exp", torch.cos: "Cos", "cos": "Cos", torch.sin: "Sin", "sin": "Sin",
          torch.tanh: "Tanh", "tanh": "Tanh", torch.sigmoid: "Sigmoid", "sigmoid": "Sigmoid", torch.sqrt: "Sqrt",
          "sqrt": "Sqrt", torch.abs: "Abs", "abs": "Abs", operator.neg: "Neg", torch.neg: "Neg", "neg": "Neg",
          torch.erf: "Erf", "erf": "Erf", torch.log: "Log", "log": "Log", torch.relu: "Relu", F.relu: "Relu",
          "relu": "Relu", torch.reciprocal: "Reciprocal", "reciprocal": "Reciprocal",
          torch.logical_not: "Not", operator.invert: "Not"}
_ALIAS_METHODS = {"contiguous", "clone", "detach", "cpu", "cuda"}
_CAST_METHODS = {"float": torch.float32, "double": torch.float64, "half": torch.float16, "bfloat16": torch.bfloat16,
                 "long": torch.int64, "int": torch.int32, "bool": torch.bool}
_RESHAPE_METHODS = {"reshape", "view", "flatten", "unflatten", "unsqueeze", "squeeze", "view_as", "reshape_as"}
_RESHAPE_FUNCS = {torch.reshape, torch.flatten, torch.unflatten, torch.unsqueeze, torch.squeeze}
_COMPARE = {"Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "And", "Or"}


class _Converter:
    def __init__(self, gm: fx.GraphModule, rec: _Recorder, b: _Builder, tensors: dict, formats: dict,
                 where: str, param_names: dict):
        self.gm, self.rec, self.b, self.tensors, self.formats = gm, rec, b, tensors, formats
        self.where = where
        self.env: dict[fx.Node, Any] = {}
        self.param_names = param_names     # storage data_ptr -> FQN (parameters and buffers of the model)
        self.inputs: list = []
        self.outputs: list = []
        self.baked: dict = {}

    # --- helpers ----------------------------------------------------------------------------------------------
    def fail(self, n: fx.Node, why: str):
        tgt = n.target if isinstance(n.target, str) else getattr(n.target, "__name__", str(n.target))
        mod = (getattr(n.target, "__module__", "") or "") if not isinstance(n.target, str) else ""
        mod = mod.replace("torch._C._nn", "torch.nn.functional")
        raise ExportError(f"{self.where}: node %{n.name} ({n.op} {mod + '.' if mod else ''}{tgt}) cannot be "
                          f"exported to ONNX: {why}")

    def spec(self, a) -> TSpec:
        s = self.rec.spec[a]
        if not isinstance(s, TSpec):
            raise ExportError(f"{self.where}: %{a.name} is not a tensor")
        return s

    def is_tensor(self, a) -> bool:
        return isinstance(a, fx.Node) and isinstance(self.rec.spec.get(a), TSpec)

    def val(self, a):
        """The ONNX name (or list of names / Python value) of an fx argument."""
        if isinstance(a, fx.Node):
            v = self.env[a]
            if isinstance(v, _Lazy):
                v = self.env[a] = v.materialize(self.b)
            if isinstance(v, list) and any(isinstance(x, _Lazy) for x in v):
                v = self.env[a] = [x.materialize(self.b) if isinstance(x, _Lazy) else x for x in v]
            return v
        if isinstance(a, (list, tuple)):
            return type(a)(self.val(x) for x in a)
        return a

    def pyval(self, a):
        """A Python value of an fx argument (constants recorded while tracing)."""
        if isinstance(a, fx.Node):
            if a not in self.rec.const or isinstance(self.rec.const[a], torch.Tensor):
                raise ExportError(f"{self.where}: %{a.name} is used as a Python value but depends on the inputs")
            return self.rec.const[a]
        if isinstance(a, (list, tuple)):
            return type(a)(self.pyval(x) for x in a)
        if isinstance(a, dict):
            return {k: self.pyval(x) for k, x in a.items()}
        return a

    def tensor(self, a, dtype: torch.dtype | None = None) -> str:
        """ONNX name of a tensor argument (a Python number becomes a constant of ``dtype``), cast to ``dtype``."""
        if isinstance(a, fx.Node) and self.is_tensor(a):
            name = self.val(a)
            if dtype is not None and self.spec(a).dtype != dtype:
                name = self.b.op("Cast", [name], to=_elem_type(dtype))
            return name
        v = self.pyval(a)
        if isinstance(v, torch.Tensor):
            return self.b.init(self.b.uniq_init(f"const.{getattr(a, 'name', 'tensor')}"), v.to(dtype or v.dtype))
        if isinstance(v, (bool, int, float)):
            return self.b.const(v, dtype or (torch.float32 if isinstance(v, float) else torch.int64))
        raise ExportError(f"{self.where}: expected a tensor or a number, got {v!r}")

    def out_spec(self, n) -> TSpec:
        return self.spec(n)

    # --- main loop --------------------------------------------------------------------------------------------
    def run(self):
        for n in self.gm.graph.nodes:
            self.b.scope = n.name
            if n.op == "placeholder":
                self._placeholder(n)
            elif n.op == "get_attr":
                self._get_attr(n)
            elif n.op == "output":
                self._output(n)
            elif n in self.rec.const:
                v = self.rec.const[n]
                if isinstance(v, torch.Tensor):
                    self.env[n] = _Lazy(f"const.{n.name}", v)
                elif isinstance(v, (tuple, list)) and any(isinstance(x, torch.Tensor) for x in v):
                    self.env[n] = [_Lazy(f"const.{n.name}.{i}", x) if isinstance(x, torch.Tensor) else x
                                   for i, x in enumerate(v)]
                else:
                    self.env[n] = v
            else:
                out = self._convert(n)
                self.env[n] = out
                s = self.rec.spec[n]
                if isinstance(out, str) and isinstance(s, TSpec):
                    self.b.value_info.setdefault(out, s)

    def _placeholder(self, n):
        if n in self.rec.const:
            self.env[n] = self.rec.const[n]
            self.baked[n.name] = repr(self.rec.const[n])
            return
        s = self.rec.spec[n]
        if not isinstance(s, TSpec):
            raise ExportError(f"{self.where}: input {n.name!r} is a {type(s).__name__} of tensors; qwc exports "
                              f"tensor inputs only")
        name = self.b.uniq(n.name)
        self.inputs.append((name, s))
        self.env[n] = name

    def _get_attr(self, n):
        obj = self.gm
        for part in n.target.split("."):
            obj = getattr(obj, part)
        if not isinstance(obj, torch.Tensor):
            self.fail(n, f"attribute of type {type(obj).__name__} is not a tensor")
        name = n.target if not n.target.startswith("_tensor_constant") else self._constant_name(n.target, obj)
        self.env[n] = _Lazy(name, obj.detach(), exact_name=True)

    def _constant_name(self, target, t):
        """A traced tensor constant: name it after the model buffer whose storage it views, when there is one."""
        ptr = t.untyped_storage().data_ptr() if t.numel() else None
        fqn = self.param_names.get(ptr)
        return f"{fqn}[{target}]" if fqn else f"const.{target}"

    def _output(self, n):
        leaves = []

        def walk(a):
            if isinstance(a, (list, tuple)):
                for x in a:
                    walk(x)
            elif isinstance(a, dict):
                for k in sorted(a):
                    walk(a[k])
            elif isinstance(a, fx.Node):
                if not self.is_tensor(a):
                    if isinstance(self.rec.spec.get(a), (list, tuple)):
                        for i, x in enumerate(self.val(a)):
                            leaves.append((x, self.rec.spec[a][i]))
                        return
                    self.fail(n, f"output %{a.name} is not a tensor")
                leaves.append((self.val(a), self.spec(a)))
            elif a is not None:
                self.fail(n, f"output {a!r} is not a tensor")
        walk(n.args[0])
        for i, (name, s) in enumerate(leaves):
            out = self.b.uniq(f"output_{i}")
            self.b.nodes.append(_onnx().helper.make_node("Identity", [name], [out], name=out))
            self.outputs.append((out, s))

    # --- dispatch ---------------------------------------------------------------------------------------------
    def _convert(self, n):
        if n.op == "call_module":
            return self._module(n, self.gm.get_submodule(n.target))
        key = n.target
        if n.op == "call_function" and key is operator.getitem:
            return self._getitem(n)
        if key in _BINARY:
            return self._binary(n, _BINARY[key])
        if key in _UNARY:
            s = self.out_spec(n)
            return self.b.op(_UNARY[key], [self.tensor(n.args[0], s.dtype if _UNARY[key] != "Not" else None)])
        h = _HANDLERS.get(key)
        if h is None:
            name = key if isinstance(key, str) else getattr(key, "__name__", str(key))
            self.fail(n, f"no ONNX converter for {'method' if n.op == 'call_method' else 'function'} {name!r}")
        return h(self, n)

    def _binary(self, n, op):
        a, c = n.args[0], n.args[1] if len(n.args) > 1 else n.kwargs.get("other")
        if n.kwargs.get("alpha", 1) != 1 or n.kwargs.get("rounding_mode") is not None:
            self.fail(n, f"unsupported keyword arguments {dict(n.kwargs)}")
        if op in ("RSub", "RDiv"):
            a, c, op = c, a, op[1:]
        s = self.out_spec(n)
        if op in _COMPARE:
            dt = None
            for x in (a, c):
                if self.is_tensor(x):
                    dt = self.spec(x).dtype if dt is None else torch.promote_types(dt, self.spec(x).dtype)
            dt = torch.bool if op in ("And", "Or") else dt
            return self.b.op(op, [self.tensor(a, dt), self.tensor(c, dt)])
        return self.b.op(op, [self.tensor(a, s.dtype), self.tensor(c, s.dtype)])

    def arg(self, n, i, name, default=None):
        if len(n.args) > i:
            return n.args[i]
        return n.kwargs.get(name, default)

    # --- modules ----------------------------------------------------------------------------------------------
    def _module(self, n, mod):
        from onnx import TensorProto as TP
        fqn = n.target
        b = self.b
        b.scope = fqn
        from qwc.backends.emulator.linear import EmulatedLinear
        lp = getattr(mod, "lp", None)
        if isinstance(mod, (nn.Linear, EmulatedLinear)):
            xs = self.spec(n.args[0])
            K = xs.shape[-1]
            T = math.prod(xs.shape[:-1])
            x2 = b.op("Reshape", [self.tensor(n.args[0]), b.ints([T, K])])
            if xs.dtype != torch.float32:
                x2 = b.op("Cast", [x2], to=TP.FLOAT)
            who = f"{self.where}: layer {fqn}"
            if isinstance(mod, nn.Linear):
                ins = [x2, b.init(f"{fqn}.weight", mod.weight.detach().float())]
                if mod.bias is not None:
                    ins.append(b.init(f"{fqn}.bias", mod.bias.detach().float()))
                y = b.op("Gemm", ins, transB=1)
                N = mod.out_features
            else:
                y = emit_emulated_linear(b, x2, lp, self.formats.get(fqn, lp.a_format), self.tensors, T, who)
                N = lp.out_features
            y = b.op("Reshape", [y, b.ints(list(xs.shape[:-1]) + [N])])
            if xs.dtype != torch.float32:
                y = b.op("Cast", [y], to=_elem_type(xs.dtype))
            return y
        if getattr(mod, "_qwc_leaf", False):
            self.fail(n, f"backend module {type(mod).__name__} at {fqn} is not an emulator Linear; export the "
                         f"artifact (the exporter rebuilds the emulator model itself)")
        if isinstance(mod, (nn.Dropout, nn.Identity)):
            return self.val(n.args[0])
        if isinstance(mod, nn.LayerNorm):
            return self._layer_norm(n.args[0], mod.normalized_shape, mod.weight, mod.bias, mod.eps, fqn)
        if isinstance(mod, nn.GELU):
            return self._gelu(n.args[0], mod.approximate)
        if isinstance(mod, nn.SiLU):
            x = self.tensor(n.args[0])
            return b.op("Mul", [x, b.op("Sigmoid", [x])])
        if isinstance(mod, (nn.ReLU, nn.Sigmoid, nn.Tanh)):
            return b.op({nn.ReLU: "Relu", nn.Sigmoid: "Sigmoid", nn.Tanh: "Tanh"}[type(mod)],
                        [self.tensor(n.args[0])])
        if isinstance(mod, (nn.Conv1d, nn.Conv2d, nn.Conv3d)):
            if mod.padding_mode != "zeros" or isinstance(mod.padding, str) and mod.padding != "valid":
                self.fail(n, f"convolution padding {mod.padding!r} / mode {mod.padding_mode!r}")
            pads = [0] * len(mod.kernel_size) if isinstance(mod.padding, str) else list(mod.padding)
            ins = [self.tensor(n.args[0]), b.init(f"{fqn}.weight", mod.weight.detach())]
            if mod.bias is not None:
                ins.append(b.init(f"{fqn}.bias", mod.bias.detach()))
            return b.op("Conv", ins, kernel_shape=list(mod.kernel_size), strides=list(mod.stride),
                        pads=pads + pads, dilations=list(mod.dilation), group=mod.groups)
        self.fail(n, f"no ONNX converter for module type {type(mod).__name__} (at {fqn})")

    def _layer_norm(self, x, normalized_shape, weight, bias, eps, fqn=None):
        b = self.b
        s = self.spec(x)
        nd = len(normalized_shape)
        shape = list(s.shape[-nd:])

        def param(p, what, fill):
            if isinstance(p, fx.Node):
                return self.tensor(p, s.dtype)
            if p is None:   # no affine parameter: one shared constant per shape
                tag = str(s.dtype).replace("torch.", "")
                return b.init(f"qwc.{'ones' if fill else 'zeros'}.{tag}.{list(shape)}".replace(" ", ""),
                              torch.full(shape, float(fill), dtype=s.dtype))
            return b.init(f"{fqn}.{what}", p.detach().to(s.dtype))
        ins = [self.tensor(x), param(weight, "weight", 1)]
        if bias is not None:
            ins.append(param(bias, "bias", 0))
        return b.op("LayerNormalization", ins, axis=-nd, epsilon=float(eps))

    def _gelu(self, x, approximate):
        b = self.b
        xn = self.tensor(x)
        if approximate not in ("none", "tanh"):
            raise ExportError(f"{self.where}: GELU approximate={approximate!r}")
        if b.opset >= 20:
            return b.op("Gelu", [xn], approximate=approximate)
        if approximate == "none":
            inner = b.op("Erf", [b.op("Mul", [xn, b.const(1 / math.sqrt(2))])])
        else:
            x3 = b.op("Mul", [b.op("Mul", [xn, xn]), xn])
            inner = b.op("Tanh", [b.op("Mul", [b.const(math.sqrt(2 / math.pi)),
                                               b.op("Add", [xn, b.op("Mul", [b.const(0.044715), x3])])])])
        return b.op("Mul", [b.op("Mul", [xn, b.const(0.5)]), b.op("Add", [inner, b.const(1.0)])])

    # --- indexing ---------------------------------------------------------------------------------------------
    def _getitem(self, n):
        src, idx = n.args
        if isinstance(src, fx.Node) and not self.is_tensor(src):
            seq = self.val(src)
            i = self.pyval(idx)
            if isinstance(seq, (list, tuple)):
                return seq[i]
            self.fail(n, f"indexing a {type(seq).__name__}")
        s = self.spec(src)
        items = list(idx) if isinstance(idx, (tuple, list)) and not isinstance(idx, fx.Node) else [idx]
        items = [it if isinstance(it, fx.Node) and self.is_tensor(it) else self.pyval(it) for it in items]
        if len(items) == 1 and isinstance(items[0], tuple):
            items = list(items[0])
        if any(isinstance(it, (fx.Node, torch.Tensor, list)) for it in items):
            tensor_items = [k for k, it in enumerate(items) if isinstance(it, (fx.Node, torch.Tensor, list))]
            if len(tensor_items) != 1:
                self.fail(n, "advanced indexing with more than one index tensor")
        n_spec = sum(1 for it in items if it is not None and it is not Ellipsis)
        if Ellipsis in items:
            k = items.index(Ellipsis)
            items = items[:k] + [slice(None)] * (len(s.shape) - n_spec) + items[k + 1:]
        else:
            items = items + [slice(None)] * (len(s.shape) - n_spec)
        b = self.b
        x = self.tensor(src)
        starts, ends, axes, steps, squeeze, unsq, gathers = [], [], [], [], [], [], []
        dim = out = 0
        for it in items:
            if it is None:
                unsq.append(out)
                out += 1
                continue
            size = s.shape[dim]
            if isinstance(it, bool):
                self.fail(n, "boolean index")
            if isinstance(it, int):
                i = it + size if it < 0 else it
                starts.append(i), ends.append(i + 1), axes.append(dim), steps.append(1)
                squeeze.append(dim)
            elif isinstance(it, slice):
                st, en, sp = it.indices(size)
                if (st, en, sp) != (0, size, 1):
                    if sp < 0 and en < 0:
                        en = -(2 ** 62)
                    starts.append(st), ends.append(en), axes.append(dim), steps.append(sp)
                out += 1
            else:
                gathers.append((dim, out, it))
                out += 1
            dim += 1
        if starts:
            x = b.op("Slice", [x, b.ints(starts), b.ints(ends), b.ints(axes), b.ints(steps)])
        for d, o, it in gathers:
            ind = self.tensor(it, torch.int64) if isinstance(it, fx.Node) else \
                b.init(b.uniq_init(f"const.{n.name}.index"), torch.as_tensor(it, dtype=torch.int64))
            ishape = self.spec(it).shape if isinstance(it, fx.Node) else tuple(torch.as_tensor(it).shape)
            if len(ishape) != 1:
                self.fail(n, "indexing with a tensor of rank != 1")
            x = b.op("Gather", [x, ind], axis=d)
        if squeeze:
            x = b.op("Squeeze", [x, b.ints(squeeze)])
        if unsq:
            x = b.op("Unsqueeze", [x, b.ints(unsq)])
        return x


class _Lazy:
    """A constant tensor that becomes an initializer the first time an op reads it."""

    def __init__(self, name, value, exact_name=False):
        self.name, self.value, self.exact = name, value, exact_name

    def materialize(self, b: _Builder) -> str:
        if self.exact and self.name in b.inits:
            return self.name
        return b.init(self.name if self.exact else b.uniq_init(self.name), self.value)


# --- handlers of call_function / call_method targets -------------------------------------------------------------

def _h_reshape(c: _Converter, n):
    return c.b.op("Reshape", [c.tensor(n.args[0]), c.b.ints(c.out_spec(n).shape)])


def _h_transpose(c: _Converter, n):
    r = len(c.spec(n.args[0]).shape)
    d0, d1 = c.pyval(c.arg(n, 1, "dim0")) % r, c.pyval(c.arg(n, 2, "dim1")) % r
    perm = list(range(r))
    perm[d0], perm[d1] = perm[d1], perm[d0]
    return c.b.op("Transpose", [c.tensor(n.args[0])], perm=perm)


def _h_permute(c: _Converter, n):
    r = len(c.spec(n.args[0]).shape)
    dims = c.pyval(list(n.args[1:]) if len(n.args) > 2 else (n.args[1] if len(n.args) > 1 else n.kwargs["dims"]))
    dims = list(dims) if isinstance(dims, (list, tuple)) else [dims]
    return c.b.op("Transpose", [c.tensor(n.args[0])], perm=[d % r for d in dims])


def _h_expand(c: _Converter, n):
    return c.b.op("Expand", [c.tensor(n.args[0]), c.b.ints(c.out_spec(n).shape)])


def _h_repeat(c: _Converter, n):
    s_in, s_out = c.spec(n.args[0]), c.out_spec(n)
    x = c.tensor(n.args[0])
    if len(s_out.shape) > len(s_in.shape):
        x = c.b.op("Reshape", [x, c.b.ints((1,) * (len(s_out.shape) - len(s_in.shape)) + s_in.shape)])
    reps = c.pyval(list(n.args[1:]) if len(n.args) > 2 else n.args[1])
    return c.b.op("Tile", [x, c.b.ints(list(reps))])


def _h_repeat_interleave(c: _Converter, n):
    reps = c.arg(n, 1, "repeats")
    if isinstance(reps, fx.Node) and c.is_tensor(reps):
        c.fail(n, "tensor repeats")
    reps = c.pyval(reps)
    dim = c.pyval(c.arg(n, 2, "dim"))
    s = c.spec(n.args[0])
    if dim is None:
        c.fail(n, "repeat_interleave without dim")
    dim %= len(s.shape)
    x = c.b.op("Unsqueeze", [c.tensor(n.args[0]), c.b.ints([dim + 1])])
    shape = list(s.shape[:dim + 1]) + [int(reps)] + list(s.shape[dim + 1:])
    x = c.b.op("Expand", [x, c.b.ints(shape)])
    return c.b.op("Reshape", [x, c.b.ints(c.out_spec(n).shape)])


def _h_cast(c: _Converter, n):
    s_in, s_out = c.spec(n.args[0]), c.out_spec(n)
    x = c.tensor(n.args[0])
    if s_in.dtype == s_out.dtype:
        return x
    return c.b.op("Cast", [x], to=_elem_type(s_out.dtype))


def _h_alias(c: _Converter, n):
    return c.tensor(n.args[0])


def _h_cat(c: _Converter, n):
    s = c.out_spec(n)
    dim = c.pyval(c.arg(n, 1, "dim", 0)) % len(s.shape)
    ins = [c.tensor(x, s.dtype) for x in n.args[0] if not (c.is_tensor(x) and 0 in c.spec(x).shape)]
    return c.b.op("Concat", ins, axis=dim) if len(ins) > 1 else c.b.op("Identity", ins)


def _h_stack(c: _Converter, n):
    s = c.out_spec(n)
    dim = c.pyval(c.arg(n, 1, "dim", 0)) % len(s.shape)
    ins = [c.b.op("Unsqueeze", [c.tensor(x, s.dtype), c.b.ints([dim])]) for x in n.args[0]]
    return c.b.op("Concat", ins, axis=dim) if len(ins) > 1 else ins[0]


def _split_outputs(c: _Converter, n, dim, sizes, squeeze):
    x = c.tensor(n.args[0])
    outs = c.b.op("Split", [x, c.b.ints(sizes)], n_out=len(sizes), axis=dim) if len(sizes) > 1 else [x]
    if squeeze:
        outs = [c.b.op("Squeeze", [o, c.b.ints([dim])]) for o in outs]
    return list(outs)


def _h_unbind(c: _Converter, n):
    s = c.spec(n.args[0])
    dim = c.pyval(c.arg(n, 1, "dim", 0)) % len(s.shape)
    return _split_outputs(c, n, dim, [1] * s.shape[dim], True)


def _h_split(c: _Converter, n):
    s = c.spec(n.args[0])
    dim = c.pyval(c.arg(n, 2, "dim", 0)) % len(s.shape)
    return _split_outputs(c, n, dim, [o.shape[dim] for o in c.rec.spec[n]], False)


def _h_chunk(c: _Converter, n):
    s = c.spec(n.args[0])
    dim = c.pyval(c.arg(n, 2, "dim", 0)) % len(s.shape)
    return _split_outputs(c, n, dim, [o.shape[dim] for o in c.rec.spec[n]], False)


def _reduce(op):
    def h(c: _Converter, n):
        s = c.spec(n.args[0])
        dim = c.pyval(c.arg(n, 1, "dim"))
        keep = bool(c.pyval(c.arg(n, 2, "keepdim", False)))
        if n.kwargs.get("dtype") is not None:
            c.fail(n, "reduction with dtype=")
        dims = list(range(len(s.shape))) if dim is None else ([dim] if isinstance(dim, int) else list(dim))
        x = c.tensor(n.args[0], c.out_spec(n).dtype)
        return c.b.op(op, [x, c.b.ints([d % len(s.shape) for d in dims])], keepdims=int(keep))
    return h


def _h_pow(c: _Converter, n):
    s = c.out_spec(n)
    base, e = n.args[0], n.args[1]
    if not (isinstance(e, fx.Node) and c.is_tensor(e)):
        ev = c.pyval(e)
        x = c.tensor(base, s.dtype)
        if ev == 2:
            return c.b.op("Mul", [x, x])     # torch computes x**2 as x*x
        if ev == 0.5:
            return c.b.op("Sqrt", [x])
        if ev == 1:
            return c.b.op("Identity", [x])
        return c.b.op("Pow", [x, c.b.const(float(ev), s.dtype)])
    return c.b.op("Pow", [c.tensor(base, s.dtype), c.tensor(e, s.dtype)])


def _h_rsqrt(c: _Converter, n):
    return c.b.op("Reciprocal", [c.b.op("Sqrt", [c.tensor(n.args[0], c.out_spec(n).dtype)])])


def _h_softmax(c: _Converter, n):
    s = c.out_spec(n)
    dim = c.pyval(c.arg(n, 1, "dim"))
    return c.b.op("Softmax", [c.tensor(n.args[0], s.dtype)], axis=dim % len(s.shape))


def _h_silu(c: _Converter, n):
    x = c.tensor(n.args[0])
    return c.b.op("Mul", [x, c.b.op("Sigmoid", [x])])


def _h_gelu(c: _Converter, n):
    return c._gelu(n.args[0], c.pyval(c.arg(n, 1, "approximate", "none")))


def _h_layer_norm(c: _Converter, n):
    shape = c.pyval(c.arg(n, 1, "normalized_shape"))
    w, bias = c.arg(n, 2, "weight"), c.arg(n, 3, "bias")
    eps = c.pyval(c.arg(n, 4, "eps", 1e-5))
    return c._layer_norm(n.args[0], shape, w, bias, eps)


def _h_linear(c: _Converter, n):
    s = c.out_spec(n)
    x, w, bias = n.args[0], c.arg(n, 1, "weight"), c.arg(n, 2, "bias")
    y = c.b.op("MatMul", [c.tensor(x, s.dtype), c.b.op("Transpose", [c.tensor(w, s.dtype)], perm=[1, 0])])
    return c.b.op("Add", [y, c.tensor(bias, s.dtype)]) if bias is not None else y


def _h_matmul(c: _Converter, n):
    s = c.out_spec(n)
    return c.b.op("MatMul", [c.tensor(n.args[0], s.dtype), c.tensor(n.args[1], s.dtype)])


def _h_where(c: _Converter, n):
    s = c.out_spec(n)
    return c.b.op("Where", [c.tensor(n.args[0], torch.bool), c.tensor(n.args[1], s.dtype),
                            c.tensor(n.args[2], s.dtype)])


def _h_masked_fill(c: _Converter, n):
    s = c.out_spec(n)
    return c.b.op("Where", [c.tensor(c.arg(n, 1, "mask"), torch.bool), c.tensor(c.arg(n, 2, "value"), s.dtype),
                            c.tensor(n.args[0], s.dtype)])


def _h_clamp(c: _Converter, n):
    s = c.out_spec(n)
    lo, hi = c.arg(n, 1, "min"), c.arg(n, 2, "max")
    x = c.tensor(n.args[0], s.dtype)
    if lo is not None:
        x = c.b.op("Max", [x, c.tensor(lo, s.dtype)])
    if hi is not None:
        x = c.b.op("Min", [x, c.tensor(hi, s.dtype)])
    return x


def _h_sdpa(c: _Converter, n):
    b = c.b
    q, k, v = n.args[0], c.arg(n, 1, "key"), c.arg(n, 2, "value")
    mask = c.arg(n, 3, "attn_mask")
    if c.pyval(c.arg(n, 4, "dropout_p", 0.0)) != 0.0:
        c.fail(n, "dropout_p != 0")
    causal = bool(c.pyval(c.arg(n, 5, "is_causal", False)))
    scale = c.pyval(c.arg(n, 6, "scale"))
    if n.kwargs.get("enable_gqa"):
        c.fail(n, "enable_gqa")
    sq, sk = c.spec(q), c.spec(k)
    dt = c.out_spec(n).dtype
    r = len(sk.shape)
    E = sq.shape[-1]
    scale = 1.0 / math.sqrt(E) if scale is None else float(scale)
    kt = b.op("Transpose", [c.tensor(k, dt)], perm=list(range(r - 2)) + [r - 1, r - 2])
    s = b.op("Mul", [b.op("MatMul", [c.tensor(q, dt), kt]), b.const(scale, dt)])
    L, S = sq.shape[-2], sk.shape[-2]
    if causal:
        s = b.op("Where", [b.init(b.uniq_init(f"const.{n.name}.causal"),
                                  torch.ones(L, S, dtype=torch.bool).tril()), s, b.const(float("-inf"), dt)])
    if mask is not None:
        if c.spec(mask).dtype == torch.bool:
            s = b.op("Where", [c.tensor(mask), s, b.const(float("-inf"), dt)])
        else:
            s = b.op("Add", [s, c.tensor(mask, dt)])
    p = b.op("Softmax", [s], axis=-1)
    return b.op("MatMul", [p, c.tensor(v, dt)])


def _h_size(c: _Converter, n):   # only reached for non-constant (never: sizes are static)
    c.fail(n, "dynamic size")


_HANDLERS: dict = {}
for _k in _RESHAPE_METHODS | _RESHAPE_FUNCS:
    _HANDLERS[_k] = _h_reshape
for _k in ("transpose", torch.transpose, "swapaxes"):
    _HANDLERS[_k] = _h_transpose
_HANDLERS.update({
    "permute": _h_permute, torch.permute: _h_permute, "expand": _h_expand, "expand_as": _h_expand,
    "repeat": _h_repeat, "repeat_interleave": _h_repeat_interleave, torch.repeat_interleave: _h_repeat_interleave,
    "to": _h_cast, "type": _h_cast, "type_as": _h_cast,
    torch.cat: _h_cat, torch.concat: _h_cat, torch.stack: _h_stack, torch.unbind: _h_unbind, "unbind": _h_unbind,
    torch.split: _h_split, "split": _h_split, torch.chunk: _h_chunk, "chunk": _h_chunk,
    "mean": _reduce("ReduceMean"), torch.mean: _reduce("ReduceMean"), "sum": _reduce("ReduceSum"),
    torch.sum: _reduce("ReduceSum"), "amax": _reduce("ReduceMax"), torch.amax: _reduce("ReduceMax"),
    "amin": _reduce("ReduceMin"), torch.amin: _reduce("ReduceMin"),
    "pow": _h_pow, torch.pow: _h_pow, operator.pow: _h_pow, "rsqrt": _h_rsqrt, torch.rsqrt: _h_rsqrt,
    "softmax": _h_softmax, torch.softmax: _h_softmax, F.softmax: _h_softmax,
    F.silu: _h_silu, F.gelu: _h_gelu, F.layer_norm: _h_layer_norm, F.linear: _h_linear,
    torch.matmul: _h_matmul, "matmul": _h_matmul, torch.bmm: _h_matmul, torch.mm: _h_matmul, operator.matmul: _h_matmul,
    torch.where: _h_where, "masked_fill": _h_masked_fill, torch.clamp: _h_clamp, "clamp": _h_clamp,
    torch.clip: _h_clamp, "clip": _h_clamp, F.scaled_dot_product_attention: _h_sdpa,
    "size": _h_size,
})
for _k, _dt in _CAST_METHODS.items():
    _HANDLERS[_k] = _h_cast
for _k in _ALIAS_METHODS:
    _HANDLERS[_k] = _h_alias


# --------------------------------------------------------------------------------------------------------------------
# model assembly
# --------------------------------------------------------------------------------------------------------------------

def _param_storage_names(model: nn.Module) -> dict:
    out = {}
    for name, t in list(model.named_buffers()) + list(model.named_parameters()):
        if t is not None and t.numel():
            out.setdefault(t.untyped_storage().data_ptr(), name)
    return out


def convert_graph_module(gm: fx.GraphModule, example_inputs: tuple, *, opset: int = 23, name: str = "graph",
                         tensors: dict | None = None, formats: dict | None = None, where: str | None = None,
                         param_names: dict | None = None):
    """Convert one traced fx.GraphModule (Linears and EmulatedLinears as leaves) into an onnx.ModelProto with static
    shapes taken from ``example_inputs``. ``formats`` maps an EmulatedLinear FQN to the activation format to emit
    (default: its plan's a_format); ``tensors`` are the artifact's stored tensors (weights.safetensors)."""
    onnx = _onnx()
    from onnx import helper
    if not MIN_OPSET <= opset <= onnx.defs.onnx_opset_version():
        raise ExportError(f"opset {opset} is outside what qwc's exporter emits ({MIN_OPSET}.."
                          f"{onnx.defs.onnx_opset_version()}, the installed onnx's newest)")
    where = where or f"graph {name!r}"
    rec = _Recorder(gm)
    with torch.no_grad():
        rec.run(*example_inputs)
    b = _Builder(opset)
    conv = _Converter(gm, rec, b, tensors or {}, formats or {}, where,
                      param_names if param_names is not None else _param_storage_names(gm))
    conv.run()
    io = {k for k, _ in conv.inputs} | {k for k, _ in conv.outputs}
    vi = [helper.make_tensor_value_info(k, _elem_type(s.dtype), list(s.shape)) for k, s in b.value_info.items()
          if k not in b.inits and k not in io]
    graph = helper.make_graph(
        b.nodes, name,
        [helper.make_tensor_value_info(k, _elem_type(s.dtype), list(s.shape)) for k, s in conv.inputs],
        [helper.make_tensor_value_info(k, _elem_type(s.dtype), list(s.shape)) for k, s in conv.outputs],
        initializer=list(b.inits.values()), value_info=vi)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="qwc",
                              producer_version=_qwc_version())
    model.ir_version = helper.find_min_ir_version_for([helper.make_opsetid("", opset)])
    model.doc_string = where
    helper.set_model_props(model, {"qwc.layers": json.dumps(b.taps, sort_keys=True)})
    return model, conv


def _qwc_version() -> str:
    from . import __version__
    return __version__


def _check_plan(plan, opset: int, modes: set | None) -> None:
    """Every planned layer must be expressible at ``opset`` (ExportError naming the first one that is not)."""
    for fqn, lp in plan.layers.items():
        if modes is not None and not set(lp.modes) & modes:
            continue
        who = f"layer {fqn}"
        if lp.w_format not in EXPORT_W_FORMATS:
            raise ExportError(f"{who}: weight format {lp.w_format!r} cannot be exported to ONNX (supported: "
                              f"{', '.join(EXPORT_W_FORMATS)})")
        for a in (lp.a_format, lp.a_format_protected):
            if a is not None and a not in EXPORT_A_FORMATS:
                raise ExportError(f"{who}: activation format {a!r} cannot be exported to ONNX (supported: "
                                  f"{', '.join(EXPORT_A_FORMATS)})")
        if lp.low_rank or lp.a_clip_ratio != 1.0:
            raise ExportError(f"{who}: the low-rank branch / activation clipping of this plan has no ONNX emission "
                              f"yet (low_rank={lp.low_rank}, a_clip_ratio={lp.a_clip_ratio})")
        fmts = {lp.w_format, lp.a_format, lp.a_format_protected}
        if "nvfp4" in fmts and opset < NVFP4_OPSET:
            raise ExportError(f"{who}: NVFP4 (FLOAT4E2M1) needs ONNX opset {NVFP4_OPSET}+, the export asked for "
                              f"opset {opset}")
        if lp.rotation == "hadamard":
            from . import hadamard as had
            if not had.is_supported(lp.in_features):
                raise ExportError(f"{who}: no Hadamard construction of size {lp.in_features}")


def _variants(plan, mode, fqns: list[str], steps: int) -> list[tuple[list[int], dict]]:
    """Distinct precision configurations of ``mode`` over its stream's steps: [(steps, {fqn: a_format})]."""
    groups: dict = {}
    for t in range(steps):
        cfg = {f: plan.activation_format(f, mode.stream, t) for f in fqns}
        key = tuple(sorted(cfg.items()))
        groups.setdefault(key, ([], cfg))[0].append(t)
    return list(groups.values())


def _variant_files(mode: str, variants: list, base: dict) -> list[str]:
    """<mode>.onnx for the configuration outside protected steps, <mode>.protected.onnx for the other one;
    <mode>.v<i>.onnx when there are more (or no unprotected one)."""
    n = len(variants)
    names = [f"{mode}.onnx" if n == 1 or cfg == base else f"{mode}.protected.onnx" if n == 2 else f"{mode}.v{i}.onnx"
             for i, (_, cfg) in enumerate(variants)]
    if len(set(names)) != n:
        names = [f"{mode}.v{i}.onnx" for i in range(n)]
    return names


def _externalize(models: list, out: Path, force: bool | None) -> bool:
    """Move the large initializers of ``models`` into one shared file (identical tensors stored once)."""
    from onnx import TensorProto
    total = sum(len(t.raw_data) for m in models for t in m.graph.initializer)
    if force is False or (force is None and total <= EXTERNAL_THRESHOLD):
        return False
    index: dict = {}
    with open(out / WEIGHTS_FILE, "wb") as f:
        for m in models:
            for t in m.graph.initializer:
                raw = t.raw_data
                if len(raw) < _EXTERNAL_MIN_BYTES:
                    continue
                key = (t.name, hashlib.sha256(raw).hexdigest())
                if key not in index:
                    pad = (-f.tell()) % _ALIGN
                    f.write(b"\0" * pad)
                    index[key] = (f.tell(), len(raw))
                    f.write(raw)
                off, ln = index[key]
                t.ClearField("raw_data")
                t.data_location = TensorProto.EXTERNAL
                del t.external_data[:]
                for k, v in (("location", WEIGHTS_FILE), ("offset", str(off)), ("length", str(ln))):
                    e = t.external_data.add()
                    e.key, e.value = k, v
    return True


def _add_props(model, props: dict) -> None:
    for k, v in props.items():
        e = model.metadata_props.add()
        e.key, e.value = k, str(v)


def layer_taps(model) -> dict:
    """{fqn: {w_format, a_format, input, transformed, quantizer_input, quantized, output}}: the value names of every
    quantized Linear in an exported model (its 'qwc.layers' metadata), e.g. to extract or probe one layer: ``input``
    [T, K] fp32, ``transformed`` after rotation / smoothing / permutation, ``quantizer_input`` the (padded) main part,
    ``quantized`` its dequantized activations, ``output`` [T, N] before the final reshape."""
    for e in model.metadata_props:
        if e.key == "qwc.layers":
            return json.loads(e.value)
    return {}


def _io(specs) -> list[dict]:
    return [{"name": k, "shape": list(s.shape), "dtype": str(s.dtype).replace("torch.", "")} for k, s in specs]


def export_onnx(artifact_dir, mode: str | None = None, opset: int = 23, out=None, *, batch: int = 1,
                external_data: bool | None = None) -> list[Path]:
    """Export a compiled artifact to ONNX: one model per execution mode and distinct precision configuration.

    artifact_dir: a qwc artifact directory (or ``Artifact``). mode: export only this mode (default: all).
    opset: 19..the installed onnx's newest; NVFP4 layers need 23+. out: output directory (default
    ``<artifact>-onnx`` next to the artifact). batch: the static batch size of the graphs' inputs.
    external_data: True / False / None (auto: when the initializers exceed ~1.8 GB) to store the weights in one shared
    ``weights.bin``. Writes ``onnx_manifest.json`` (the (mode, stream, step) -> graph map) and returns the paths of
    the .onnx files. Raises ExportError naming the layer or node that cannot be expressed."""
    onnx = _onnx()
    from .artifact import Artifact, read_artifact
    from .graph import linear_calls, trace_mode
    from .plugins import registry
    from .runtime import step_context
    from qwc.backends.emulator.backend import build_fp_shell, quantize_model

    art = artifact_dir if isinstance(artifact_dir, Artifact) else read_artifact(artifact_dir)
    plan = art.plan
    if not isinstance(opset, int) or not MIN_OPSET <= opset <= onnx.defs.onnx_opset_version():
        raise ExportError(f"opset {opset!r} is outside what qwc's exporter emits ({MIN_OPSET}.."
                          f"{onnx.defs.onnx_opset_version()}, the installed onnx's newest)")
    if not isinstance(batch, int) or batch < 1:
        raise ExportError(f"batch must be a positive int, got {batch!r}")
    plugin = registry().arch(plan.arch)
    tensors = art.tensors()
    model = quantize_model(build_fp_shell(plan, tensors), plan, tensors).eval()
    all_modes = plugin.modes(model)
    names = [m.name for m in all_modes]
    if mode is not None and mode not in names:
        raise ExportError(f"artifact {art.path} ({plan.arch}) has no mode {mode!r} (modes: {', '.join(names)})")
    modes = [m for m in all_modes if mode is None or m.name == mode]
    _check_plan(plan, opset, {m.name for m in modes})
    out = Path(out) if out is not None else art.path.parent / f"{art.path.name}-onnx"
    if out.resolve() == art.path.resolve() or art.path.resolve() in out.resolve().parents:
        raise ExportError(f"output directory {out} is inside the artifact {art.path} (its files are hash-checked); "
                          f"choose another --out")
    if out.exists() and not out.is_dir():
        raise ExportError(f"output path {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    _remove_previous_export(out)
    streams = plugin.streams(model)
    param_names = _param_storage_names(model)
    built: list = []       # (file, model proto)
    manifest_modes: dict = {}
    for m in modes:
        where = f"mode {m.name!r}"
        gm = trace_mode(model, m)
        fqns = [f for f in linear_calls(gm) if f in plan.layers]
        steps = plan.schedules[m.stream].steps if m.stream in plan.schedules else int(streams.get(m.stream, 1))
        variants = _variants(plan, m, fqns, steps)
        base = {f: plan.layers[f].a_format for f in fqns}
        inputs = plugin.example_inputs(model, m.name, batch=batch, seed=0)
        entry = {"method": m.method, "stream": m.stream, "steps": steps, "graphs": {}, "schedule": {}}
        for fname, (vsteps, cfg) in zip(_variant_files(m.name, variants, base), variants):
            with step_context(m.name, m.stream, vsteps[0]):
                proto, conv = convert_graph_module(gm, inputs, opset=opset, name=f"{plan.arch}.{m.name}",
                                                   tensors=tensors, formats=cfg, where=where,
                                                   param_names=param_names)
            proto.doc_string = (f"qwc {_qwc_version()} export of {plan.arch}/{plan.config} recipe {plan.recipe}, "
                                f"mode {m.name}, stream {m.stream} steps {vsteps}")
            _add_props(proto, {"qwc.arch": plan.arch, "qwc.config": plan.config, "qwc.recipe": plan.recipe,
                               "qwc.mode": m.name, "qwc.stream": m.stream, "qwc.steps": json.dumps(vsteps)})
            fmts: dict = {}
            for f in fqns:
                key = f"w={plan.layers[f].w_format},a={cfg[f]}"
                fmts[key] = fmts.get(key, 0) + 1
            uses_fp4 = any(plan.layers[f].w_format == "nvfp4" or cfg[f] == "nvfp4" for f in fqns)
            uses_fp8 = any(plan.layers[f].w_format == "fp8_e4m3" or cfg[f] == "fp8_e4m3" for f in fqns)
            entry["graphs"][fname] = {
                "steps": vsteps, "layer_formats": fmts, "float4e2m1": uses_fp4, "float8e4m3fn": uses_fp8,
                "min_opset": NVFP4_OPSET if uses_fp4 else MIN_OPSET,
                "runtimes": (["onnx.reference"] if uses_fp4 else ["onnx.reference", "onnxruntime"]),
                "activation_formats": {f: cfg[f] for f in fqns}}
            for t in vsteps:
                entry["schedule"][str(t)] = fname
            entry["inputs"], entry["outputs"] = _io(conv.inputs), _io(conv.outputs)
            if conv.baked:
                entry["baked_arguments"] = conv.baked
            built.append((fname, proto))
        manifest_modes[m.name] = entry
    ext = _externalize([p for _, p in built], out, external_data)
    paths = []
    for fname, proto in built:
        path = out / fname
        onnx.save_model(proto, str(path))
        paths.append(path)
    if not ext and (out / WEIGHTS_FILE).exists():
        (out / WEIGHTS_FILE).unlink()
    manifest = {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "qwc_version": _qwc_version(),
        "artifact": str(art.path), "artifact_files_sha256": art.manifest.get("files", {}),
        "arch": plan.arch, "config": plan.config, "recipe": plan.recipe, "opset": opset, "batch": batch,
        "external_data": WEIGHTS_FILE if ext else None, "modes": manifest_modes,
        "schedule": [{"mode": mn, "stream": e["stream"], "step": int(t), "graph": g}
                     for mn, e in manifest_modes.items() for t, g in sorted(e["schedule"].items(),
                                                                           key=lambda kv: int(kv[0]))]}
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return paths


def _remove_previous_export(out: Path) -> None:
    """Delete the graphs, weights and manifest of an earlier export into ``out`` (nothing else)."""
    p = out / MANIFEST_NAME
    if not p.is_file():
        return
    try:
        man = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return
    if not isinstance(man, dict) or man.get("format") != MANIFEST_FORMAT:
        return
    names = {f for e in man.get("modes", {}).values() for f in e.get("graphs", {})}
    if man.get("external_data"):
        names.add(man["external_data"])
    for name in names:
        q = out / name
        if q.parent == out and q.is_file():
            q.unlink()
    p.unlink()


def read_manifest(onnx_dir) -> dict:
    p = Path(onnx_dir) / MANIFEST_NAME
    if not p.is_file():
        raise ExportError(f"{onnx_dir} holds no {MANIFEST_NAME} (not a qwc ONNX export)")
    man = json.loads(p.read_text())
    if man.get("format") != MANIFEST_FORMAT or man.get("version", 0) > MANIFEST_VERSION:
        raise ExportError(f"{p}: format {man.get('format')!r} version {man.get('version')!r} is not readable")
    return man


def graph_for(onnx_dir, mode: str, step: int) -> Path:
    """The graph file to run for ``mode`` at denoising step ``step`` of its stream (from the manifest)."""
    man = read_manifest(onnx_dir)
    if mode not in man["modes"]:
        raise ExportError(f"{onnx_dir}: no mode {mode!r} (modes: {', '.join(man['modes'])})")
    sched = man["modes"][mode]["schedule"]
    if str(step) not in sched:
        raise ExportError(f"{onnx_dir}: mode {mode!r} has no step {step} (steps 0..{len(sched) - 1})")
    return Path(onnx_dir) / sched[str(step)]


# --------------------------------------------------------------------------------------------------------------------
# running and comparing
# --------------------------------------------------------------------------------------------------------------------

def _flatten(v) -> list:
    if isinstance(v, torch.Tensor):
        return [v]
    if isinstance(v, (list, tuple)):
        return [x for e in v for x in _flatten(e)]
    if isinstance(v, dict):
        return [x for k in sorted(v) for x in _flatten(v[k])]
    return []


def run_graph(path, feeds: dict, runtime: str = "reference") -> list:
    """Run an exported graph with numpy ``feeds`` on 'reference' (onnx.reference.ReferenceEvaluator) or
    'onnxruntime' (CPU). Returns the outputs as numpy arrays."""
    import numpy as np
    if runtime == "reference":
        from onnx.reference import ReferenceEvaluator
        return [np.asarray(o) for o in ReferenceEvaluator(str(path)).run(None, feeds)]
    if runtime == "onnxruntime":
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.log_severity_level = 3
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        return sess.run(None, feeds)
    raise ExportError(f"unknown runtime {runtime!r} (reference, onnxruntime)")


def compare_with_emulator(artifact_dir, onnx_dir, runtime="reference", seed: int = 1,
                          graphs: list | None = None) -> list[dict]:
    """Run every exported graph (or those named in ``graphs``) on ``runtime`` ('reference', 'onnxruntime' or a
    tuple of both) and the emulator on the same example inputs (seed ``seed``, the manifest's batch), at the graph's
    first step. Returns one dict per (graph, runtime): graph, mode, step, runtime, status ('ok' or the runtime's own
    error, e.g. onnxruntime's NOT_IMPLEMENTED for FLOAT4E2M1), max_abs, rel (||onnx - emulator|| / ||emulator||
    over all outputs) and ref_max."""
    import numpy as np
    from .artifact import read_artifact
    from .compiler import load
    from .plugins import registry
    from .runtime import step_context
    runtimes = (runtime,) if isinstance(runtime, str) else tuple(runtime)
    art = read_artifact(artifact_dir)
    man = read_manifest(onnx_dir)
    model = load(art)
    plugin = registry().arch(art.plan.arch)
    results = []
    for mname, e in man["modes"].items():
        inputs = plugin.example_inputs(model, mname, batch=man["batch"], seed=seed)
        feeds = {io["name"]: t.numpy() for io, t in zip(e["inputs"], _flatten(inputs))}
        for fname, g in e["graphs"].items():
            if graphs is not None and fname not in graphs:
                continue
            step = g["steps"][0]
            with torch.no_grad(), step_context(mname, e["stream"], step):
                ref = [t.detach().float().numpy() for t in _flatten(getattr(model, e["method"])(*inputs))]
            for rt in runtimes:
                res = {"graph": fname, "mode": mname, "step": step, "runtime": rt}
                try:
                    got = run_graph(Path(onnx_dir) / fname, feeds, rt)
                except Exception as exc:  # the runtime's own error, reported (the caller decides)
                    res.update(status=f"{type(exc).__name__}: {exc}".splitlines()[0][:500])
                    results.append(res)
                    continue
                worst, num, den = 0.0, 0.0, 0.0
                for a, r in zip(got, ref):
                    a, r = np.asarray(a, dtype=np.float64), r.astype(np.float64)
                    worst = max(worst, float(np.abs(a - r).max()) if a.size else 0.0)
                    num += float(((a - r) ** 2).sum())
                    den += float((r ** 2).sum())
                res.update(status="ok", max_abs=worst, rel=math.sqrt(num / max(den, 1e-300)),
                           ref_max=max(float(np.abs(r).max()) for r in ref))
                results.append(res)
    return results


# --------------------------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------------------------

def _cmd_export_onnx(a) -> int:
    paths = export_onnx(a.dir, mode=a.mode, opset=a.opset, out=a.out, batch=a.batch,
                        external_data=True if a.external_data else None)
    out = paths[0].parent if paths else Path(a.out or ".")
    for p in paths:
        print(f"wrote {p}")
    print(f"wrote {out / MANIFEST_NAME}")
    if a.check:
        failed = False
        for r in compare_with_emulator(a.dir, out, runtime=("reference", "onnxruntime")):
            if r["status"] == "ok":
                print(f"  {r['runtime']:<12} {r['graph']:<32} rel {r['rel']:.2e}  max_abs {r['max_abs']:.2e}")
            else:
                print(f"  {r['runtime']:<12} {r['graph']:<32} {r['status'][:100]}")
                failed |= r["runtime"] == "reference"
        return 1 if failed else 0
    return 0


def register_cli(subparsers) -> None:
    """Add ``qwc export-onnx DIR [--mode M] [--opset N] [--out DIR] [--batch B] [--external-data] [--check]``."""
    p = subparsers.add_parser("export-onnx", help="export a compiled artifact to ONNX (one graph per mode and "
                                                  "precision configuration, plus onnx_manifest.json)")
    p.add_argument("dir", help="artifact directory")
    p.add_argument("--mode", default=None, help="export only this execution mode")
    p.add_argument("--opset", type=int, default=23, help=f"ONNX opset ({MIN_OPSET}+; NVFP4 needs {NVFP4_OPSET}+)")
    p.add_argument("--out", default=None, help="output directory (default: <artifact>-onnx)")
    p.add_argument("--batch", type=int, default=1, help="static batch size of the graph inputs")
    p.add_argument("--external-data", action="store_true", help="store the weights in weights.bin even when small")
    p.add_argument("--check", action="store_true", help="run the graphs (ReferenceEvaluator, onnxruntime) against "
                                                        "the emulator and print the errors")
    p.set_defaults(fn=_cmd_export_onnx)
