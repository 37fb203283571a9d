"""Reading an export: the ``onnx_manifest.json`` format, the graph to run per (mode, step), the per-layer value
names stored in a graph's metadata, and the cleanup of an earlier export's files."""
from __future__ import annotations

import json
from pathlib import Path

from .errors import ExportError

MANIFEST_NAME = "onnx_manifest.json"
MANIFEST_FORMAT = "qwc-onnx"
MANIFEST_VERSION = 1
WEIGHTS_FILE = "weights.bin"


def layer_taps(model) -> dict:
    """{fqn: {w_format, a_format, input, transformed, quantizer_input, quantized, output}}: the value names of every
    quantized Linear in an exported model (its 'qwc.layers' metadata), e.g. to extract or probe one layer: ``input``
    [T, K] fp32, ``transformed`` after rotation / smoothing / permutation, ``quantizer_input`` the (padded) main part,
    ``quantized`` its dequantized activations, ``output`` [T, N] before the final reshape."""
    for e in model.metadata_props:
        if e.key == "qwc.layers":
            return json.loads(e.value)
    return {}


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
