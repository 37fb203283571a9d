"""Running exported graphs (onnx.reference.ReferenceEvaluator, onnxruntime) and comparing them with the emulator."""
from __future__ import annotations

import math
from pathlib import Path

import torch

from .errors import ExportError
from .manifest import read_manifest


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
    from ..artifact import read_artifact
    from ..compiler import load
    from ..plugins import registry
    from ..runtime import step_context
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
