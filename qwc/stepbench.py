"""``qwc bench``: the time and memory of one control step of an artifact's policy, beside the FP model in BF16 and FP8
W8A8 row-wise through ``torch._scaled_mm``.

A control step is the network calls of one policy call at deployment as the arch plugin lists them
(``ArchPlugin.control_step_calls``; Fast-WAM: the video prefill and the 10 action denoising steps; LingBot-VA: one
chunk, the video loop, the action loop and the cache commit), each with fixed inputs and run inside its
``qwc.runtime.step_context``, so a quantized model switches activation formats across steps as its schedule says. The
sampler's host logic between calls (Euler updates, cache bookkeeping) is not timed.

Methods, each built alone on the device after the previous one is freed:
  - ``qwc``: the artifact loaded through a backend (triton, emulator);
  - ``bf16``: the arch's FP model with seeded random weights (time and memory do not depend on the values), every
    Linear and Conv in BF16, norms, modulation tables and buffers fp32, run under ``torch.autocast(bfloat16)``;
  - ``fp8_rowwise``: ``bf16`` with every candidate Linear as ``qwc.fp8_rowwise.ScaledMMLinear`` (CUDA sm_89+ only).
With ``dtype="bf16"`` the qwc model's non-quantized Linears and Convs are BF16 under autocast the same way (its
quantized Linears keep their plan's numerics: they switch autocast off inside).

Paths: ``eager`` (every call launched from Python) and, on CUDA, ``cuda_graphs`` (one graph captured per call inside
its step context, replayed in order; a call that cannot be captured runs eagerly, with the reason recorded). A method's
figure is its faster path, named. Times are medians over ``reps`` control steps after ``warmup`` ones; per-call
medians come from events recorded between the calls. Memory (CUDA only): ``weights`` is what the built model holds,
``peak`` is ``torch.cuda.max_memory_allocated`` over one eager control step after a reset (weights + the fixed inputs +
activations), both counted from the allocation before the model was built.
"""
from __future__ import annotations

import contextlib
import gc
import platform
import statistics
import time
from importlib import metadata
from pathlib import Path
from typing import Callable, Optional, Sequence

import torch
from torch import nn

from .device import cpu_or_cuda
from .errors import QwcError
from .runtime import step_context

METHODS = ("qwc", "bf16", "fp8_rowwise")
DTYPES = ("bf16", "fp32")
MIB = 2 ** 20


def resolve_device(device: Optional[str]) -> torch.device:
    """The bench device: CUDA when present unless told; ``cuda`` without a CUDA device is an error."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return cpu_or_cuda(device, "qwc bench")


def bf16_matmuls(model: nn.Module) -> nn.Module:
    """Cast every nn.Linear and Conv of ``model`` to BF16 in place (norms, tables, buffers and qwc's quantized Linears,
    which are none of these, keep their dtype); run the model under ``torch.autocast(bfloat16)``."""
    for m in model.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)):
            m.to(torch.bfloat16)
    return model


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0][:300]}"


class ControlStep:
    """The calls of one control step bound to a model: run eagerly, or captured as one CUDA graph per call."""

    def __init__(self, model: nn.Module, calls: Sequence, device: torch.device, autocast: bool):
        self.calls = list(calls)
        self.fns = [getattr(model, c.method) for c in self.calls]
        self.device, self.autocast = device, autocast
        self.graphs: list = []          # per call: (CUDAGraph, static output) or (None, reason it runs eagerly)

    def context(self, call) -> contextlib.ExitStack:
        stack = contextlib.ExitStack()
        stack.enter_context(torch.no_grad())
        stack.enter_context(step_context(call.mode, call.stream, call.step))
        if self.autocast:
            stack.enter_context(torch.autocast(self.device.type, dtype=torch.bfloat16, cache_enabled=False))
        return stack

    def run(self, i: int):
        with self.context(self.calls[i]):
            return self.fns[i](*self.calls[i].args)

    def capture(self) -> None:
        """One CUDA graph per call (a shared memory pool; the calls replay in order), after a warm-up on a side stream
        as torch.cuda.graphs asks; a call whose capture fails keeps its reason and runs eagerly."""
        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            for i in range(len(self.calls)):
                self.run(i)
        torch.cuda.current_stream(self.device).wait_stream(side)
        _sync(self.device)
        pool = torch.cuda.graph_pool_handle()
        self.graphs = []
        for i, call in enumerate(self.calls):
            g = torch.cuda.CUDAGraph()
            try:
                with self.context(call), torch.cuda.graph(g, pool=pool):
                    out = self.fns[i](*call.args)
                self.graphs.append((g, out))
            except Exception as exc:   # capture refused (host sync, data-dependent shapes): recorded, run eagerly
                _sync(self.device)
                self.graphs.append((None, _first_line(exc)))

    def replay(self, i: int) -> None:
        g, out = self.graphs[i]
        if g is None:
            self.run(i)
        else:
            g.replay()

    def eager_calls(self) -> list[dict]:
        return [{"call": i, "mode": self.calls[i].mode, "step": self.calls[i].step, "reason": why}
                for i, (g, why) in enumerate(self.graphs) if g is None]


def time_step(step: ControlStep, run: Callable[[int], object], reps: int) -> dict:
    """Median control-step time and per-call medians over ``reps`` runs of every call in order."""
    n, dev = len(step.calls), step.device
    per_call: list[list[float]] = [[] for _ in range(n)]
    totals = []
    for _ in range(reps):
        if dev.type == "cuda":
            ev = [torch.cuda.Event(enable_timing=True) for _ in range(n + 1)]
            _sync(dev)
            ev[0].record()
            for i in range(n):
                run(i)
                ev[i + 1].record()
            ev[-1].synchronize()
            d = [ev[i].elapsed_time(ev[i + 1]) * 1e-3 for i in range(n)]
            total = ev[0].elapsed_time(ev[-1]) * 1e-3
        else:
            t = [time.perf_counter()]
            for i in range(n):
                run(i)
                t.append(time.perf_counter())
            d = [t[i + 1] - t[i] for i in range(n)]
            total = t[-1] - t[0]
        totals.append(total)
        for i in range(n):
            per_call[i].append(d[i])
    return {"step_s": statistics.median(totals), "step_s_min": min(totals), "step_s_max": max(totals),
            "call_s": [statistics.median(x) for x in per_call]}


def _by_mode(calls, call_s) -> dict:
    out: dict = {}
    for c, s in zip(calls, call_s):
        e = out.setdefault(c.mode, {"calls": 0, "total_s": 0.0, "per_call": []})
        e["calls"] += 1
        e["total_s"] += s
        e["per_call"].append(s)
    for e in out.values():
        e["median_call_s"] = statistics.median(e.pop("per_call"))
    return out


def bench_method(build: Callable[[], tuple], plugin, device: torch.device, autocast: bool, warmup: int,
                 reps: int, graphs: bool, batch: int, seed: int) -> dict:
    """Build one method's model (``build() -> (model, description)``), measure its memory and its control step."""
    cuda = device.type == "cuda"
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
        _sync(device)
        base = torch.cuda.memory_allocated(device)
    t0 = time.perf_counter()
    model, desc = build()
    _sync(device)
    res = {"available": True, "description": desc, "load_s": time.perf_counter() - t0, "autocast_bf16": autocast}
    if cuda:
        res["weights_bytes"] = torch.cuda.memory_allocated(device) - base
    ac = torch.autocast(device.type, dtype=torch.bfloat16, cache_enabled=False) if autocast else contextlib.nullcontext()
    with torch.no_grad(), ac:
        calls = plugin.control_step_calls(model, batch=batch, seed=seed)
    step = ControlStep(model, calls, device, autocast)
    for _ in range(warmup):             # the first run compiles the Triton kernels
        for i in range(len(calls)):
            step.run(i)
    _sync(device)
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
        for i in range(len(calls)):
            step.run(i)
        _sync(device)
        res["peak_bytes"] = torch.cuda.max_memory_allocated(device) - base
    paths = {"eager": time_step(step, step.run, reps)}
    if cuda and graphs:
        step.capture()
        for _ in range(warmup):
            for i in range(len(calls)):
                step.replay(i)
        p = time_step(step, step.replay, reps)
        p["eager_calls"] = step.eager_calls()
        paths["cuda_graphs"] = p
    elif cuda:
        res["cuda_graphs"] = "not run (--no-graphs)"
    else:
        res["cuda_graphs"] = "n/a on the CPU"
    best = min(paths, key=lambda k: paths[k]["step_s"])
    for p in paths.values():
        p["by_mode"] = _by_mode(calls, p.pop("call_s"))
    res.update(paths=paths, best=best, step_s=paths[best]["step_s"])
    del step, calls, model
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
    return res


def _machine(device: torch.device) -> dict:
    info = {"device": device.type, "torch": torch.__version__, "python": platform.python_version()}
    try:
        info["triton"] = metadata.version("triton")
    except metadata.PackageNotFoundError:
        info["triton"] = None
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(device_name=p.name, capability=f"sm_{p.major}{p.minor}", cuda=torch.version.cuda,
                    gpu_memory_bytes=p.total_memory)
    else:
        name = platform.processor() or platform.machine()
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        info.update(device_name=name, torch_threads=torch.get_num_threads())
    return info


def run_bench(artifact_dir, device: Optional[str] = None, backend: Optional[str] = None, warmup: int = 3,
              reps: int = 20, dtype: Optional[str] = None, methods: Sequence[str] = METHODS, graphs: bool = True,
              batch: int = 1, seed: int = 0) -> dict:
    """Benchmark one control step of the artifact at ``artifact_dir`` (see the module docstring); a JSON-able dict."""
    from . import load
    from .artifact import read_artifact
    from .fp8_rowwise import fp8_rowwise_model, unsupported_reason
    from .plugins import registry
    dev = resolve_device(device)
    backend = backend or ("triton" if dev.type == "cuda" else "emulator")
    dtype = dtype or ("bf16" if dev.type == "cuda" else "fp32")
    if dtype not in DTYPES:
        raise QwcError(f"--dtype {dtype!r}: one of {', '.join(DTYPES)}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise QwcError(f"--methods {','.join(methods)}: choose from {', '.join(METHODS)}")
    if warmup < 0 or reps < 1 or batch < 1:
        raise QwcError(f"--warmup must be >= 0, --reps and --batch >= 1 (got {warmup}, {reps}, {batch})")
    art = read_artifact(artifact_dir)
    plugin = registry().arch(art.plan.arch)
    config = art.plan.config

    def build_qwc():
        m = load(art, backend=backend, device=dev)
        if dtype == "bf16":
            bf16_matmuls(m)
        return m, f"{art.manifest.get('recipe')} artifact through backend {backend}, rest in {dtype}"

    def build_fp(fp8: bool):
        def build():
            m = plugin.build(config, device=dev, seed=seed)
            for p in m.parameters():
                p.requires_grad_(False)
            bf16_matmuls(m)
            if not fp8:
                return m, "FP model, Linears and Convs in BF16 under autocast"
            fqns = [s.fqn for s in plugin.candidate_linears(m)]
            return (fp8_rowwise_model(m, fqns),
                    f"{len(fqns)} candidate Linears FP8 W8A8 row-wise (torch._scaled_mm), the rest BF16 under autocast")
        return build

    builders = {"qwc": (build_qwc, dtype == "bf16"), "bf16": (build_fp(False), True),
                "fp8_rowwise": (build_fp(True), True)}
    out = {"artifact": str(art.path), "arch": art.plan.arch, "config": config, "recipe": art.manifest.get("recipe"),
           "backend": backend, "dtype": dtype, "batch": batch, "warmup": warmup, "reps": reps, **_machine(dev),
           "methods": {}}
    for name in METHODS:
        if name not in methods:
            continue
        why = unsupported_reason(dev) if name == "fp8_rowwise" else None
        if why:
            out["methods"][name] = {"available": False, "reason": why}
            continue
        build, autocast = builders[name]
        out["methods"][name] = bench_method(build, plugin, dev, autocast, warmup, reps, graphs, batch, seed)
    first = next((m for m in out["methods"].values() if m["available"]), None)
    if first is None:
        why = "; ".join(f"{k}: {m['reason']}" for k, m in out["methods"].items())
        raise QwcError(f"qwc bench: none of the methods {', '.join(methods)} runs on {dev} ({why})")
    out["control_step"] = {"calls": sum(e["calls"] for e in first["paths"]["eager"]["by_mode"].values()),
                           "by_mode": {k: e["calls"] for k, e in first["paths"]["eager"]["by_mode"].items()}}
    ref = out["methods"].get("bf16")
    for m in out["methods"].values():
        if m["available"] and ref is not None and ref["available"]:
            m["speedup_vs_bf16"] = ref["step_s"] / m["step_s"]
            if "peak_bytes" in m:
                m["peak_vs_bf16"] = m["peak_bytes"] / ref["peak_bytes"]
    return out


def format_table(r: dict) -> str:
    """The human-readable report of :func:`run_bench`'s result."""
    cpu = r["device"] == "cpu"
    where = (f"CPU figures: {r['device_name']}, torch threads: {r.get('torch_threads')}" if cpu else
             f"{r['device_name']} ({r.get('capability')}, CUDA {r.get('cuda')})")
    cs = r["control_step"]
    lines = [f"qwc bench {r['artifact']}: {r['arch']}/{r['config']}, recipe {r['recipe']}, backend {r['backend']}, "
             f"rest {r['dtype']}; device {r['device']} ({where}); torch {r['torch']}, triton {r['triton']}",
             f"control step: {cs['calls']} calls ({', '.join(f'{k} x{v}' for k, v in cs['by_mode'].items())}), "
             f"batch {r['batch']}; median of {r['reps']} steps after {r['warmup']} warm-up",
             ""]
    hdr = f"{'method':<12} {'path':<12} {'step ms':>10} {'vs bf16':>8} {'weights MiB':>12} {'peak MiB':>10} {'peak vs bf16':>13}"
    lines += [hdr, "-" * len(hdr)]
    for name, m in r["methods"].items():
        if not m["available"]:
            lines.append(f"{name:<12} {m['reason']}")
            continue
        na = "n/a (CPU)" if cpu else "-"
        w = f"{m['weights_bytes'] / MIB:.1f}" if "weights_bytes" in m else na
        pk = f"{m['peak_bytes'] / MIB:.1f}" if "peak_bytes" in m else na
        sp = f"{m['speedup_vs_bf16']:.2f}x" if "speedup_vs_bf16" in m else "-"
        pr = f"{100 * m['peak_vs_bf16']:.1f}%" if "peak_vs_bf16" in m else "-"
        lines.append(f"{name:<12} {m['best']:<12} {m['step_s'] * 1e3:>10.3f} {sp:>8} {w:>12} {pk:>10} {pr:>13}")
    lines += ["", "per mode, best path (ms per call, median; calls x that = the mode's share of the step):"]
    avail = [(n, m) for n, m in r["methods"].items() if m["available"]]
    hdr = f"{'mode':<16} {'calls':>5} " + " ".join(f"{n:>12}" for n, _ in avail)
    lines += [hdr, "-" * len(hdr)]
    for mode, n in cs["by_mode"].items():
        vals = " ".join(f"{m['paths'][m['best']]['by_mode'][mode]['median_call_s'] * 1e3:>12.3f}" for _, m in avail)
        lines.append(f"{mode:<16} {n:>5} {vals}")
    for name, m in avail:
        eager_path = m["paths"]["eager"]["step_s"] * 1e3
        note = f"{name}: eager {eager_path:.3f} ms"
        g = m["paths"].get("cuda_graphs")
        if g is not None:
            note += f", cuda graphs {g['step_s'] * 1e3:.3f} ms"
            if g["eager_calls"]:
                e = g["eager_calls"]
                note += f" ({len(e)} of {cs['calls']} calls eager, e.g. {e[0]['mode']} step {e[0]['step']}: {e[0]['reason']})"
        else:
            note += f"; cuda graphs {m.get('cuda_graphs')}"
        lines.append(note)
    return "\n".join(lines)
