"""The ONNX graph under construction: nodes, initializers, shared constants, unique value names, and the
conversion of torch dtypes / tensors to ONNX element types / TensorProtos."""
from __future__ import annotations

from typing import Any

import torch

from .errors import ExportError
from .recorder import TSpec

MIN_OPSET = 19            # FLOAT8E4M3FN QuantizeLinear/DequantizeLinear with saturate; opset-18 style Reduce/Split
NVFP4_OPSET = 23          # FLOAT4E2M1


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


def _qwc_version() -> str:
    from ..version import __version__
    return __version__
