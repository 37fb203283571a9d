"""Exporting an artifact: one graph per execution mode and distinct precision configuration of its schedule, the
``onnx_manifest.json`` that maps every (mode, stream, step) to its graph, and the shared external-data file."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from .builder import MIN_OPSET, NVFP4_OPSET, _qwc_version
from .converter import _param_storage_names, convert_graph_module
from .errors import ExportError, _onnx
from ..artifact import claimed_output, manifest_digest, sha256_file
from ..outdir import ONNX_EXPORT, staging
from .manifest import MANIFEST_FORMAT, MANIFEST_NAME, MANIFEST_VERSION, WEIGHTS_FILE
from .quant import EXPORT_A_FORMATS, EXPORT_W_FORMATS

EXTERNAL_THRESHOLD = int(1.8 * 2 ** 30)   # total initializer bytes above which weights go to external data
_EXTERNAL_MIN_BYTES = 1024                # initializers smaller than this stay inline
_ALIGN = 4096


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
        if lp.w_hi_format is not None:
            raise ExportError(f"{who}: {lp.w_hi_unit}-level mixed weight precision ({lp.w_format} + "
                              f"{lp.w_hi_format}) has no ONNX emission")
        if lp.mode_copies:
            raise ExportError(f"{who}: per-mode weight copies ({', '.join(lp.mode_copies)}) have no ONNX emission "
                              f"(a graph per mode would each pick one copy; not built)")
        if lp.low_rank or lp.a_clip_ratio != 1.0:
            raise ExportError(f"{who}: the low-rank branch / activation clipping of this plan has no ONNX emission "
                              f"yet (low_rank={lp.low_rank}, a_clip_ratio={lp.a_clip_ratio})")
        fmts = {lp.w_format, lp.a_format, lp.a_format_protected}
        if "nvfp4" in fmts and opset < NVFP4_OPSET:
            raise ExportError(f"{who}: NVFP4 (FLOAT4E2M1) needs ONNX opset {NVFP4_OPSET}+, the export asked for "
                              f"opset {opset}")
        if lp.rotation == "hadamard":
            from .. import hadamard as had
            if not had.is_supported(lp.in_features):
                raise ExportError(f"{who}: no Hadamard construction of size {lp.in_features}")


MAX_UNROLLED_STEPS = 10_000   # steps of one stream the step -> graph map may list (a sampler runs tens)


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
    from ..artifact import Artifact, read_artifact
    from ..provenance import arch_for_artifact
    from qwc.backends.emulator.backend import build_fp_shell, quantize_model

    art = artifact_dir if isinstance(artifact_dir, Artifact) else read_artifact(artifact_dir)
    plan = art.plan
    if not isinstance(opset, int) or not MIN_OPSET <= opset <= onnx.defs.onnx_opset_version():
        raise ExportError(f"opset {opset!r} is outside what qwc's exporter emits ({MIN_OPSET}.."
                          f"{onnx.defs.onnx_opset_version()}, the installed onnx's newest)")
    if not isinstance(batch, int) or batch < 1:
        raise ExportError(f"batch must be a positive int, got {batch!r}")
    out = Path(out) if out is not None else art.path.parent / f"{art.path.name}-onnx"
    if out.resolve() == art.path.resolve() or art.path.resolve() in out.resolve().parents:
        raise ExportError(f"output directory {out} is inside the artifact {art.path} (its files are hash-checked); "
                          f"choose another --out")
    # validated, locked and recovered before any work; an existing --out is replaced only when it is a qwc export
    # whose manifest lists (with sha256) every file in it, or an empty directory
    with claimed_output(out, False, [art.path], kind=ONNX_EXPORT, replace_without_force=True):
        plugin = arch_for_artifact(art.manifest)   # unknown or changed since the compile: named
        tensors = art.tensors()
        model = quantize_model(build_fp_shell(plan, tensors), plan, tensors).eval()
        all_modes = plugin.modes(model)
        names = [m.name for m in all_modes]
        if mode is not None and mode not in names:
            raise ExportError(f"artifact {art.path} ({plan.arch}) has no mode {mode!r} (modes: {', '.join(names)})")
        modes = [m for m in all_modes if mode is None or m.name == mode]
        _check_plan(plan, opset, {m.name for m in modes})
        streams = plugin.streams(model)
        for m in modes:      # the step -> graph map is unrolled per step: bounded, checked before anything is written
            steps = plan.schedules[m.stream].steps if m.stream in plan.schedules else int(streams.get(m.stream, 1))
            if not 1 <= steps <= MAX_UNROLLED_STEPS:
                raise ExportError(f"mode {m.name!r}: stream {m.stream!r} has {steps} steps; the exporter maps at "
                                  f"most {MAX_UNROLLED_STEPS} steps to graphs")
        return _export_into(out, art, plan, plugin, model, modes, opset, batch, tensors, external_data)


def _export_into(out: Path, art, plan, plugin, model, modes, opset, batch, tensors, external_data) -> list[Path]:
    onnx = _onnx()
    from ..graph import linear_calls, trace_mode
    from ..runtime import step_context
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
    with staging(out, ONNX_EXPORT, ExportError) as (tmp, written):
        written.add(WEIGHTS_FILE)
        ext = _externalize([p for _, p in built], tmp, external_data)
        for fname, proto in built:
            written.add(fname)
            onnx.save_model(proto, str(tmp / fname))
        files = {f: sha256_file(tmp / f) for f in sorted(written) if (tmp / f).is_file()}
        manifest = {
            "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "qwc_version": _qwc_version(),
            "artifact": str(art.path), "artifact_files_sha256": art.manifest.get("files", {}),
            "arch": plan.arch, "config": plan.config, "recipe": plan.recipe, "opset": opset, "batch": batch,
            "external_data": WEIGHTS_FILE if ext else None, "modes": manifest_modes, "files": files,
            "schedule": [{"mode": mn, "stream": e["stream"], "step": int(t), "graph": g}
                         for mn, e in manifest_modes.items() for t, g in sorted(e["schedule"].items(),
                                                                               key=lambda kv: int(kv[0]))]}
        manifest["manifest_sha256"] = manifest_digest(manifest)   # what a later export verifies before replacing
        written.add(MANIFEST_NAME)
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return [out / fname for fname, _ in built]
