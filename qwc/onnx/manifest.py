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


def _plain_name(p: Path, name, what: str) -> None:
    """A file the manifest names must be a bare file name in the export folder, and not a symlink."""
    d = p.parent
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ExportError(f"{p}: {what} {name!r} is not a file name inside {d} (refused)")
    if (d / name).is_symlink():
        raise ExportError(f"{p}: {what} {name} is a symlink (refused: it can point outside {d})")


def read_manifest(onnx_dir) -> dict:
    """The export's manifest, checked: its format and version, a digest that matches (when it has one: exports of
    this qwc do), and every file it names confined to the folder (no path, no symlink)."""
    from ..artifact import manifest_digest
    p = Path(onnx_dir) / MANIFEST_NAME
    if p.is_symlink() or not p.is_file():
        raise ExportError(f"{onnx_dir} holds no {MANIFEST_NAME} (not a qwc ONNX export)")
    try:
        man = json.loads(p.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise ExportError(f"{p}: not valid JSON ({type(exc).__name__})") from None
    if not isinstance(man, dict) or man.get("format") != MANIFEST_FORMAT or \
            not isinstance(man.get("version", 0), int) or man.get("version", 0) > MANIFEST_VERSION:
        raise ExportError(f"{p}: format {man.get('format') if isinstance(man, dict) else man!r} version "
                          f"{man.get('version') if isinstance(man, dict) else None!r} is not readable")
    if "manifest_sha256" in man and man["manifest_sha256"] != manifest_digest(man):
        raise ExportError(f"{p}: the manifest does not match its manifest_sha256 (changed or corrupt)")
    modes = man.get("modes")
    if not isinstance(modes, dict) or not all(isinstance(e, dict) for e in modes.values()):
        raise ExportError(f"{p}: 'modes' must map each mode to its graphs and schedule")
    for mname, e in modes.items():
        for f in e.get("graphs", {}):
            _plain_name(p, f, f"mode {mname!r} graph")
        for t, f in dict(e.get("schedule", {})).items():
            _plain_name(p, f, f"mode {mname!r} step {t} graph")
    if man.get("external_data") is not None:
        _plain_name(p, man["external_data"], "external data file")
    for f in man.get("files", {}) or {}:
        _plain_name(p, f, "file")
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
