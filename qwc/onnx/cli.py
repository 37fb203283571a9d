"""``qwc export-onnx``: the command line of the exporter."""
from __future__ import annotations

from pathlib import Path

from .builder import MIN_OPSET, NVFP4_OPSET
from .export import export_onnx
from .manifest import MANIFEST_NAME
from .validate import compare_with_emulator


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
