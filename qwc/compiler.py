"""qwc.compile / qwc.load: checkpoint + calibration + recipe -> verified artifact directory -> runnable model."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from .arch import compile_units, validate_blocks, validate_groups
from .artifact import FORMAT_NAME, Artifact, claimed_output, read_artifact, sha256_file, write_artifact
from .benchmark import calibration_for, compile_benchmark, has_closed_loop
from .calib_source import resolve as resolve_calib
from .compute import fp32_forwards
from .contract import ContractError, require_contract
from .device import describe as describe_device
from .device import resolve_device
from .errors import CalibrationError, CheckpointError, QwcError
from .extremes import check_weights
from .graph import graph_text, trace_mode
from .lowering import lowered_parts
from .memory import check_compile, check_random_init, unit_fqns
from .offload import BlockOffloader, resolve_offload
from .pipeline import BLOCK_INPUTS, CompileState, LayerWeights, PassManager, build_passes
from .plan import GroupPlan, LayerPlan, QuantPlan, StreamSchedule
from .plugins import registry
from .provenance import arch_for_artifact, plugin_provenance
from .schema import check_calibration_schema
from .spool import TensorSpool
from .threads import check_threads, default_threads, torch_threads

DEFAULT_RECIPE = "rtn-w4a4"
DEFAULT_CALIB_SIZE = 32
MAX_CALIB_SIZE = 100_000     # trajectories a compile draws from the arch's calibration_set at most


def calibration_digest(calibration: list[dict]) -> str:
    """sha256 over every calibration tensor (keys in order, dtype, shape, bytes): the set's identity."""
    h = hashlib.sha256()
    for traj in calibration:
        for k in sorted(traj):
            v = traj[k]
            h.update(k.encode())
            if isinstance(v, torch.Tensor):
                t = v.detach().contiguous().cpu()
                h.update(f"{t.dtype}{tuple(t.shape)}".encode())
                h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
            else:
                h.update(json.dumps(v, sort_keys=True).encode())
    return h.hexdigest()


def check_calibration(calibration: list[dict]) -> None:
    if not calibration:
        raise CalibrationError("the calibration set is empty")
    for i, t in enumerate(calibration):
        if not isinstance(t.get("id"), int) or isinstance(t.get("id"), bool):
            raise CalibrationError(f"calibration trajectory #{i}: 'id' must be an integer, got {t.get('id')!r}")
    ids = [t.get("id") for t in calibration]
    if len(set(ids)) != len(ids):
        raise CalibrationError(f"calibration trajectory ids repeat: {sorted(i for i in set(ids) if ids.count(i) > 1)}")
    for t in calibration:
        for k, v in t.items():
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all():
                raise CalibrationError(f"calibration trajectory {t.get('id')}: input {k!r} holds NaN or Inf")


def check_data_roles(benchmark, calibration: list[dict], seed: int) -> None:
    """D_cal must be disjoint from the other data roles of the compile benchmark's protocol seed (D_prof, D_val,
    D_test): a calibration trajectory whose initial-state seed is an evaluation episode would leak it into the
    compile. No benchmark: nothing to be disjoint from."""
    if benchmark is None:
        return
    roles = benchmark.data_roles(seed).as_dict()
    for t in calibration:
        s = t.get("seed")
        if not isinstance(s, int) or isinstance(s, bool):
            continue
        for role in ("prof", "val", "test"):
            if s in set(roles[role]):
                raise CalibrationError(f"calibration trajectory {t.get('id')} (initial-state seed {s}) is also in "
                                       f"D_{role} of protocol seed {seed}: data roles must be disjoint")


def init_state(arch, model, recipe_name, pipeline, calibration, seed, progress, exchangeable_depth=False,
               block_inputs="fp", sequential=True, benchmark=None):
    linears = {s.fqn: s for s in arch.candidate_linears(model)}
    groups = arch.groups(model, exchangeable_depth=exchangeable_depth)
    validate_groups(groups, linears, arch.value_pathways(model))
    blocks = arch.blocks(model)
    validate_blocks(blocks, linears)
    group_of = {}
    for g in groups:
        for fqn in g.fqns:
            group_of.setdefault(fqn, g.id)
    plan = QuantPlan(arch=arch.name, config=model.qwc_config, recipe=recipe_name, pipeline=pipeline, seed=seed)
    for fqn, s in linears.items():
        plan.layers[fqn] = LayerPlan(fqn=fqn, stream=s.stream, in_features=s.in_features, out_features=s.out_features,
                                     modes=list(s.modes), group=group_of[fqn])
    for g in groups:
        plan.groups[g.id] = GroupPlan(id=g.id, members=[list(m) for m in g.members], coupling=g.coupling,
                                      dim=linears[g.members[0][0]].in_features,
                                      exchangeable_depth=g.exchangeable_depth)
    plan.bypass = sorted(n for n, m in model.named_modules() if isinstance(m, torch.nn.Linear) and n not in linears)
    for stream, steps in arch.streams(model).items():
        plan.schedules[stream] = StreamSchedule(stream=stream, steps=steps)
    # no copy: a layer's weight is the model's own tensor, in its storage dtype, until a pass transforms it (passes
    # assign new tensors, never write into these)
    weights = {}
    for fqn in linears:
        lin = model.get_submodule(fqn)
        # no copy on the CPU: a layer's weight is the model's own tensor, in its storage dtype, until a pass transforms
        # it (passes assign new tensors, never write into these); the plan's tensors live on the CPU whatever device
        # the model runs on (the passes mix them with CPU statistics)
        weights[fqn] = LayerWeights(lin.weight.detach().to("cpu"),
                                    None if lin.bias is None else lin.bias.detach().to("cpu"))
    return CompileState(arch=arch, model=model, plan=plan, linears=linears, groups=groups, calibration=calibration,
                        seed=seed, progress=progress, weights=weights, units=compile_units(blocks, groups),
                        block_inputs=block_inputs, sequential=sequential, benchmark=benchmark)


def descriptors(plan: QuantPlan) -> dict:
    """Average bits as the paper counts them (by Linear count and by parameter count) and emulated weight memory."""
    from .formats import get_format
    layers = list(plan.layers.values())
    n = len(layers)
    params = sum(lp.in_features * lp.out_features for lp in layers)

    def mean_bits(lp):      # a main-part weight's mean bits
        lo = get_format(lp.w_format).bits
        return lo + lp.w_hi_share * (get_format(lp.w_hi_format).bits - lo) if lp.w_hi_format else lo

    def wbits(lp):
        k = lp.outlier_channels
        return (mean_bits(lp) * (lp.in_features - k) + 16 * k) / lp.in_features

    weight_bytes = low_rank_bytes = 0.0
    for lp in layers:
        b = get_format(lp.w_format).bits
        km = lp.in_features - lp.outlier_channels
        if lp.w_format == "int4_g128":        # codes of the zero-padded groups + one fp32 scale per 128
            groups = -(-km // 128)
            main_bits = groups * (128 * b + 32)
        else:
            scale_bits = 8 / 16 if lp.w_format == "nvfp4" else (32 / km if lp.w_format in ("fp8_e4m3", "int8")
                                                                 else 0)
            main_bits = km * (b + scale_bits)
        if lp.w_hi_format:          # nominal: the selected weights' codes at the high format plus a 1-bit mask
            main_bits += km * (lp.w_hi_share * (get_format(lp.w_hi_format).bits - b) + 1)
        copies = max(1, len(lp.mode_copies))     # per-mode weight copies each store their own main + outliers
        weight_bytes += copies * lp.out_features * (main_bits + 16 * lp.outlier_channels) / 8
        low_rank_bytes += 2 * lp.low_rank * (lp.in_features + lp.out_features)   # BF16 L1 [N, r] + L2 [r, K]
    extra = {"low_rank_bytes": int(low_rank_bytes)} if low_rank_bytes else {}
    return {**extra,
        "linears": n,
        "avg_weight_bits_by_count": sum(mean_bits(lp) for lp in layers) / max(n, 1),
        "avg_activation_bits_by_count": sum(get_format(lp.a_format).bits for lp in layers) / max(n, 1),
        "avg_weight_bits_by_params_incl_outliers": sum(wbits(lp) * lp.in_features * lp.out_features
                                                       for lp in layers) / max(params, 1),
        "candidate_params": params,
        "weight_bytes_quantized": int(round(weight_bytes)),
        "weight_bytes_bf16": params * 2,
    }


def compile(arch: str = "fastwam", config: str | None = None, checkpoint: str | None = None,
            recipe: str | None = None, calib: str | None = None, backend: str = "emulator",
            out: str | Path = "qwc-out", seed: int = 42, force: bool = False, progress: bool = True,
            calib_size: int = DEFAULT_CALIB_SIZE, pipeline: str | None = None, threads: int | None = None,
            device: str = "auto", block_inputs: str = "fp", sequential: bool = True,
            offload: str = "auto") -> Artifact:
    """Compile a WAM to an artifact directory and return it (the same object `qwc compile` writes). ``threads``:
    torch's intra-op threads for the compile (default qwc.threads.default_threads()), recorded in the manifest.
    ``device``: auto / cuda / cuda:N / cpu, where the model's forwards, statistics, gradients and GPTQ run
    (qwc.device), recorded in the manifest. ``offload``: auto / none / blocks; ``blocks`` keeps the model on the
    host and onloads one declared block at a time to the GPU (qwc.offload); auto: blocks on a CUDA compile, none on
    the CPU; recorded in the manifest.

    Block-sequential (qwc.pipeline): ``block_inputs`` "fp" calibrates each block on the FP model's activations,
    "quantized" on those of the earlier blocks quantized so far; ``sequential=False`` calibrates the whole model at
    once (every Linear's statistics alive together; the same results as "fp")."""
    dev = resolve_device(device)     # a CUDA request without CUDA fails before any work
    offload = resolve_offload(offload, dev)
    n = default_threads() if threads is None else check_threads(threads)
    with torch_threads(n):
        return _compile(arch, config, checkpoint, recipe, calib, backend, out, seed, force, progress, calib_size,
                        pipeline, n, dev, block_inputs, sequential, offload)


def _compile(arch, config, checkpoint, recipe, calib, backend, out, seed, force, progress, calib_size, pipeline,
             threads, dev, block_inputs, sequential, offload="none") -> Artifact:
    reg = registry()
    plugin = reg.arch(arch)
    backend_obj = reg.backend(backend)
    # --calib SPEC: a calibration set on disk, or a benchmark whose D_cal (drawn, not read), rollouts, data roles and
    # bundled checkpoint the compile uses (qwc.calib_source tells them apart)
    source = resolve_calib(calib) if calib else None
    calib_bench = source.spec if source is not None and source.kind == "benchmark" else None
    if pipeline:   # an explicit pipeline is its own recipe: the manifest must not claim a named one
        recipe_name = "custom"
        passes = build_passes(reg, pipeline)
    else:
        recipe_name = recipe or default_recipe(reg, plugin, config, calib_bench if config else None)
        passes = build_passes(reg, reg.recipe(recipe_name).pipeline)   # unknown names/options fail before any work
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise QwcError(f"seed must be a non-negative integer, got {seed!r}")
    if block_inputs not in BLOCK_INPUTS:
        raise QwcError(f"block_inputs must be one of {', '.join(BLOCK_INPUTS)}, got {block_inputs!r}")
    drawn = source is None or source.kind == "benchmark"
    if drawn and (not isinstance(calib_size, int) or isinstance(calib_size, bool) or calib_size < 1):
        raise CalibrationError(f"calib_size must be a positive number of trajectories, got {calib_size!r}")
    if drawn and calib_size > MAX_CALIB_SIZE:
        raise CalibrationError(f"calib_size {calib_size} is above {MAX_CALIB_SIZE} trajectories (pass a calibration "
                               f"file with --calib for a larger set)")
    out = Path(out)
    config = config if checkpoint else (config or getattr(plugin, "default_config", "tiny"))
    # the compile's benchmark (--calib BENCHMARK, else the default one for the pair): its bundled checkpoint, D_cal,
    # data roles and closed-loop rollouts; resolved again from the checkpoint's config once it is loaded
    bench = compile_benchmark(reg, plugin.name, config, calib_bench) if config else None
    bundled = None if checkpoint or bench is None else bench.bundled_checkpoint(plugin.name, config)
    inputs = [p for p in (checkpoint, bundled, source and source.path) if p]
    # validated, locked (a concurrent compile to the same --out fails now) and recovered before any work
    with claimed_output(out, force, inputs):
        return _compile_into(out, force, inputs, plugin, reg, backend_obj, config, checkpoint, bundled, recipe,
                             recipe_name, pipeline, passes, source, calib_size, seed, progress, threads, dev,
                             block_inputs, sequential, calib_bench, offload)


def _compile_into(out, force, inputs, plugin, reg, backend_obj, config, checkpoint, bundled, recipe, recipe_name,
                  pipeline, passes, source, calib_size, seed, progress, threads, dev, block_inputs,
                  sequential, calib_bench, offload="none") -> Artifact:
    if checkpoint:
        model = plugin.load(checkpoint, config)
        ckpt_id = {"path": str(checkpoint), "sha256": _checkpoint_sha(checkpoint)}
    elif bundled:
        model = plugin.load(bundled, config)
        ckpt_id = {"path": f"bundled:{Path(bundled).name}", "sha256": _checkpoint_sha(bundled)}
    else:
        check_random_init(plugin.build(config, device="meta"), "cpu",
                          f"random initialisation of {plugin.name}/{config} (no checkpoint)")
        model = plugin.build(config, seed=seed)
        ckpt_id = {"path": None, "seeded_random_init": seed}
    model = fp32_forwards(model)    # fp32 forwards, the weights in their storage dtype: no fp32 copy (qwc.compute)
    model.requires_grad_(False)
    bench = compile_benchmark(reg, plugin.name, model.qwc_config, calib_bench)   # the loaded checkpoint's config
    if not pipeline and not recipe and default_recipe(reg, plugin, model.qwc_config, bench) != recipe_name:
        recipe_name = default_recipe(reg, plugin, model.qwc_config, bench)  # this config has no closed-loop benchmark
        passes = build_passes(reg, reg.recipe(recipe_name).pipeline)
    calibration = (source.load(plugin, model, calib_size, seed) if source and source.kind == "path"  # validated
                   else _drawn_calibration(plugin, model, calib_size, seed, bench))          # on load (qwc.calibset)
    check_calibration(calibration)
    check_calibration_schema(plugin, model, calibration)
    check_data_roles(bench, calibration, seed)
    # every hook of the plugin contract, before any pass runs (on the user's data, if given: its errors name it)
    user_data = str(source.path) if source and source.path else None
    contract = require_contract(plugin, model, calibration, data_source=user_data, defer_numeric=True)
    for p in passes:        # options that depend on the arch (e.g. a saliency source named by a loss term)
        if callable(getattr(p, "check_arch", None)):
            p.check_arch(plugin)
    estimate = check_compile(plugin, model, passes, calibration, dev,
                             f"compiling {plugin.name}/{model.qwc_config} with {recipe_name}",
                             hessian_units=unit_fqns(plugin, model) if sequential else None, offload=offload)
    # after the CPU-side checks (calibration draw, schema, contract): the passes run on ``dev``, the whole model
    # there, or (offload "blocks") the blocks' weights on the host, onloaded block by block (qwc.offload)
    off = BlockOffloader(model, plugin.blocks(model), dev).install() if offload == "blocks" else None
    if off is None:
        model = model.to(dev)
    state = init_state(plugin, model, recipe_name, [p.spec() for p in passes], calibration, seed, progress,
                       block_inputs=block_inputs, sequential=sequential, benchmark=bench)
    state.offload = off
    offload_record = {"mode": offload}
    try:
        PassManager(passes).run(state)
    finally:
        if off is not None:     # hooks stripped, device copies dropped; the masters are the model's weights
            offload_record = off.describe()
            off.remove()
    state.offload = off = None
    if "activation_screen" in state.cache:   # calibration inputs that flush or overflow under the final plan
        state.cache["activation_screen"].recheck()
    state.plan.descriptors = {**state.plan.descriptors, **descriptors(state.plan)}
    backend_obj.check(state.plan)
    with TensorSpool(out.parent if str(out.parent) else ".") as tensors:
        lower_into(state, tensors)
        if not contract.ok and ckpt_id.get("path") is None:     # seeded weights: the plugin's own fault
            raise ContractError(contract)
        if not contract.ok:     # finite checkpoint weights whose forward overflows: refused, never a NaN artifact
            raise CheckpointError(f"checkpoint {ckpt_id['path']}: the {plugin.name} model's outputs are NaN or Inf "
                                  f"on the plugin's example inputs ({'; '.join(map(str, contract.violations))}): "
                                  f"its weights overflow float32 in the forward pass")
        plan, config, units = state.plan, model.qwc_config, [u.name for u in state.units]
        del state, model   # past lowering the FP model and the working weights are dead: free them before the graphs
        files = {"plan.json": plan.to_json().encode(),
                 "weights.safetensors": tensors.safetensors(metadata={"format": FORMAT_NAME})}
        graphs, traced_on = lowered_graphs(plugin, plan, tensors)
        files.update(graphs)
        manifest = {"arch": plugin.name, "arch_plugin": plugin_provenance(plugin.name, reg),   # checked on load
                    "config": config, "recipe": recipe_name,
                    "pipeline": plan.pipeline, "backend": backend_obj.name, "seed": seed, "checkpoint": ckpt_id,
                    "device": describe_device(dev),
                    "calibration": {"source": str(source.path) if source and source.kind == "path" else
                                    calibration_source(plugin, bench, calib_size, seed),
                                    "benchmark": bench.name if bench is not None else None,
                                    "trajectories": len(calibration),
                                    "sha256": calibration_digest(calibration)},
                    "threads": threads, "memory_estimate": estimate.as_json(),
                    "offload": offload_record,
                    "compilation": {"sequential": sequential, "block_inputs": block_inputs, "units": units,
                                    "graphs_traced_on": traced_on}}
        path = write_artifact(out, files, manifest, force=force, inputs=inputs)
        return read_artifact(path)


def lower_into(state, tensors: TensorSpool) -> None:
    """Lower the compile state part by part into ``tensors`` (qwc.lowering.lowered_parts), checking each planned
    Linear's decoded weight against its compile-state weight as it is lowered (rows a format flushes to zero or that
    overflow, qwc.extremes): one Linear's lowered tensors in memory at a time."""
    for fqn, part in lowered_parts(state):
        if fqn is not None:
            check_weights(state.plan, state.weights, part, [fqn])
        tensors.update(part)


def lowered_graphs(plugin, plan: QuantPlan, tensors: dict) -> tuple[dict[str, bytes], str]:
    """graphs/<mode>.txt: the fx graph of each mode of the lowered (emulated) model, and the device it was traced
    on: "meta" (no weight is materialised: the arch is built on the meta device and each emulated Linear gets meta
    tensors of its decoded shapes), or "cpu" for an arch that cannot be built on the meta device."""
    from qwc.backends.emulator.backend import build_fp_shell, meta_model, quantize_model
    model, on = meta_model(plan, tensors), "meta"
    if model is None:
        model, on = quantize_model(build_fp_shell(plan, tensors), plan, tensors), "cpu"
    return {f"graphs/{m.name}.txt": graph_text(trace_mode(model, m)).encode() for m in plugin.modes(model)}, on


def default_recipe(reg, plugin=None, config: str | None = None, benchmark=None) -> str:
    """The best registered recipe for this arch and config (default: the arch's default config): quantwams
    (replay-audited schedules) where the compile's benchmark (``benchmark``: a Benchmark, or a ``--calib`` value
    naming one; else the default benchmark of the pair, qwc.benchmark.compile_benchmark) runs closed-loop rollouts,
    quantwams-synthetic where there is none, else rtn-w4a4. The choice is in the manifest."""
    if plugin is not None and (benchmark is None or isinstance(benchmark, str)):
        config = config or getattr(plugin, "default_config", None)
        benchmark = compile_benchmark(reg, plugin.name, config, benchmark)
    order = ("quantwams", "quantwams-synthetic") if has_closed_loop(benchmark) else ("quantwams-synthetic",)
    for name in order + (DEFAULT_RECIPE,):
        if name in reg.names("recipe"):
            return name
    return DEFAULT_RECIPE


def calibration_source(plugin, benchmark, n: int, seed: int) -> str:
    """The manifest's name of a drawn calibration set."""
    if benchmark is None:
        return f"{plugin.name}.calibration_set(n={n}, seed={seed})"
    return f"{benchmark.name}.calibration_set({plugin.name}, n={n}, seed={seed})"


def _checkpoint_sha(path) -> str:
    """sha256 of a checkpoint file, or of a folder: every file under it (relative name and content digest, in name
    order), so it covers every byte an arch's loader reads there (the loaders read nothing outside their folder).
    A symlink that leaves the folder is refused: the digest would not name what it points at."""
    import os
    p = Path(path)
    if not p.is_dir():
        return sha256_file(p)
    real = os.path.realpath(p)
    found = []
    for root, dirs, names in os.walk(p, followlinks=False):
        for name in dirs + names:
            q = Path(root) / name
            if q.is_symlink() and os.path.commonpath([real, os.path.realpath(q)]) != real:
                raise CheckpointError(f"checkpoint {p}: {q.relative_to(p)} is a symlink to {os.path.realpath(q)}, "
                                      f"outside the checkpoint folder (refused: its digest would not cover it)")
        found += [Path(root) / n for n in names if (Path(root) / n).is_file()]
    h = hashlib.sha256()
    for f in sorted(found):     # the order (and so the digest) of earlier qwc versions
        h.update(str(f.relative_to(p)).encode())
        h.update(sha256_file(f).encode())
    return h.hexdigest()


def _drawn_calibration(plugin, model, n: int, seed: int, benchmark=None) -> list[dict]:
    """The compile benchmark's D_cal, else the arch's own synthetic set; a request it cannot serve (e.g. more
    trajectories than its seed pool) is named."""
    try:
        return calibration_for(plugin, model, n, seed, benchmark) if benchmark is not None else \
            plugin.calibration_set(model, n, seed)
    except ValueError as exc:
        raise CalibrationError(f"{calibration_source(plugin, benchmark, n, seed)} cannot be drawn: {exc}") from None


def load(path, backend: str = "emulator", strict: bool | None = None, **kwargs):
    """Load an artifact (a directory or an Artifact) with ``backend``; returns a module with the FP model's call API.

    The arch plugin that compiled it must be installed; if its package, version or model source changed since, a
    PluginChangedWarning names what changed, and ``strict=True`` (default: the CLI's --strict) refuses instead."""
    art = path if isinstance(path, Artifact) else read_artifact(path)
    arch_for_artifact(art.manifest, strict)
    be = registry().backend(backend)
    _check_load_kwargs(be, kwargs)
    be.check(art.plan)   # an unsupported plan is a hard error naming the layer, whatever the backend's load does
    model = be.load(art, **kwargs)
    model.qwc_artifact = art
    return model


def _check_load_kwargs(be, kwargs: dict) -> None:
    """A keyword the backend's load does not take is an error naming it, never silently ignored."""
    import inspect
    params = inspect.signature(be.load).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    bad = sorted(k for k in kwargs if k not in params or params[k].kind is inspect.Parameter.POSITIONAL_ONLY)
    if bad:
        takes = [n for n, p in params.items() if n != "artifact" and p.kind is not p.VAR_POSITIONAL]
        raise QwcError(f"qwc.load: backend {be.name!r} takes no keyword argument(s) {', '.join(map(repr, bad))} "
                       f"(it takes: {', '.join(takes) or 'none'})")
