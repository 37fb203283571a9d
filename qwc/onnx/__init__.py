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

from .builder import MIN_OPSET, NVFP4_OPSET
from .cli import register_cli
from .converter import convert_graph_module
from .errors import ExportError
from .export import EXTERNAL_THRESHOLD, export_onnx
from .manifest import (MANIFEST_FORMAT, MANIFEST_NAME, MANIFEST_VERSION, WEIGHTS_FILE, graph_for, layer_taps,
                       read_manifest)
from .quant import EXPORT_A_FORMATS, EXPORT_W_FORMATS, emit_activation_quant
from .validate import compare_with_emulator, run_graph

__all__ = [
    "export_onnx", "ExportError", "graph_for", "read_manifest", "compare_with_emulator", "run_graph", "layer_taps",
    "convert_graph_module", "register_cli", "emit_activation_quant",
    "MANIFEST_NAME", "MANIFEST_FORMAT", "MANIFEST_VERSION", "WEIGHTS_FILE", "MIN_OPSET", "NVFP4_OPSET",
    "EXPORT_W_FORMATS", "EXPORT_A_FORMATS", "EXTERNAL_THRESHOLD",
]
