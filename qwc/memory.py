"""Up-front memory check of a compile: what it needs against what the chosen device has, before anything large is
allocated; and the same message for an allocation that fails anyway.

Available on the CPU = the smallest of
  - MemAvailable of /proc/meminfo (what the kernel can hand out without swapping),
  - the address space left under RLIMIT_AS (``ulimit -v``): the soft limit minus this process's VmSize,
  - the cgroup's memory.max minus memory.current (v2; v1: memory.limit_in_bytes minus memory.usage_in_bytes),
    for this process's cgroup and each of its ancestors;
on CUDA the free memory torch.cuda.mem_get_info reports for the device (the host part of a CUDA compile is checked
against the CPU's availability: qwc.device keeps the plan's tensors on the host, so there working, lowering, graphs,
the calibration set and the model as loaded; on the device the model, fp32 Hessians and activations; with block
offloading, qwc.offload, the device's model part is the tensors outside the blocks plus resident + prefetch blocks).

Needed (``estimate_compile``; every term is bytes, listed in the error message and in ``MemoryEstimate.parts``):
  model          the model as the compile holds it: the Linear weights in their storage dtype (the checkpoint's,
                 memory-mapped: file-backed pages, counted in RSS once read; fp32 for random init), every other
                 parameter and buffer in fp32 (qwc.compute casts those, about 0.01 GiB at full size)
  working        the transformed weights the passes make: with a pass that assigns new weights (every pass but those
                 with ``keeps_weights``, e.g. assign_formats), a copy in the storage dtype (the passes transform in
                 float64 / fp32 and store the result back in it) of the candidate Linears resident at once (all of
                 them: they stay until lowering; or the largest compile unit's when ``resident="block"``,
                 qwc.arch.compile_units); 0 otherwise (the passes read the model's own tensors)
  hessians       for a pipeline with GPTQ: K x K per candidate Linear whose Hessian is alive at once (every one
                 for a whole-model compile; the largest compile unit's for a block-sequential one, which frees a
                 unit's Hessians before the next), in the accumulation dtype (float64 on the CPU, fp32 on a GPU or
                 with gptq{precision=float32}), plus the larger of the calibration hook's two K x K transients (x^T x
                 and the running sum's update) and GPTQ's three K x K work arrays (the work copy, its Cholesky
                 factor, H^-1; in GPTQ's work dtype) of the widest input
  compute        the fp32 copy of one Linear weight held in a 16-bit storage dtype (the largest Linear's), made for
                 each call (qwc.compute)
  emulated       for a pass that runs emulated models of the plan (the schedule, ``Pass.emulated_models()`` > 0; all
                 of one qwc.emulation.Emulation): the candidates' stored tensors once (4.5 bits per weight; on the
                 host with block offloading, onloaded per block), the decoded fp32 layers its cache keeps (up to
                 qwc.emulation.DEFAULT_DECODED_CACHE_BYTES), one layer decoded at a time (2 x 4 K N of the largest:
                 the weight and the decoding's intermediate) and the lowering that makes the stored tensors, one
                 Linear at a time (LOWERING_BYTES_PER_WEIGHT x the largest)
  recording      the calibration recording a pipeline with a block-scoped pass or the schedule replays: the arch
                 plugin's ``recording_bytes(model, trajectory, dtype)`` summed over the calibration trajectories (the
                 recorded calls' inputs as packed, bf16 K/V slots on a GPU); 0 for a plugin that does not declare it.
                 A GPU compile keeps it on the host (pinned, qwc.replay's placement) and brings one call at a time to
                 the device: there it counts the largest trajectory's recording (a bound on one call's tensors)
  activations    the arch plugin's ``activation_bytes(model, trajectory)`` for the first calibration trajectory (the
                 state a policy call keeps across its network calls, e.g. K/V, plus the largest block's transients
                 with the calibration hooks' copies, qwc.memory.block_transient_bytes); 0 for a plugin that does not
                 declare it
  calibration    the calibration set's tensors
  lowering       one Linear lowered at a time (qwc.compiler.lower_into: the tensors go to an anonymous spool file on
                 the output's file system, qwc.spool, and weights.safetensors is streamed from it): the transients of
                 the widest candidate (its fp32 and padded copies, the NVFP4 encoding's intermediates, the decoded
                 copy and the weight check's), LOWERING_BYTES_PER_WEIGHT per weight as measured, or the largest
                 other tensor of the model in fp32
  graphs         the graphs of each mode are traced on the meta device (compiler.lowered_graphs): one Linear decoded
                 at a time (4 K N of the widest); an arch that cannot be built on the meta device: the fp32 model
Needed = the largest of three phases: passes (model + working + hessians + compute + emulated + activations +
recording + calibration), lowering (model + working + lowering + calibration) and graphs (graphs + calibration): the compile
frees the model and the working weights before it traces the graphs. The spool (the artifact's tensors, about 4.5
bits per candidate weight) is on disk, not in memory. The estimate is a lower bound of the peak of the code as it is (python, torch and
allocator overheads are not in it); benchmarks/bench_compile.py prints it next to the measured peak RSS.
"""
from __future__ import annotations

import os
import resource
from dataclasses import dataclass, field

import torch

from .arch import compile_units, validate_blocks
from .errors import QwcError

GIB = 1024 ** 3


class MemoryBudgetError(QwcError):
    """A compile that needs more memory than the device (or the process's limits) can give."""


def gib(n: float) -> str:
    return f"{n / GIB:.2f} GiB"


# --- what is available ------------------------------------------------------------------------------------------

def _proc_kib(path: str, key: str) -> int | None:
    """The ``key: N kB`` line of a /proc file, in bytes."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _meminfo(key: str) -> int | None:
    return _proc_kib("/proc/meminfo", key)


def _proc_status(key: str) -> int | None:
    return _proc_kib("/proc/self/status", key)


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            s = f.read().strip()
    except OSError:
        return None
    if not s or s == "max":
        return None
    try:
        return int(s)
    except ValueError:
        return None


def _cgroup_room(root: str = "/sys/fs/cgroup", proc_cgroup: str = "/proc/self/cgroup") -> tuple[int, str] | None:
    """(bytes left, where) under the tightest cgroup memory limit of this process, or None without a limit."""
    try:
        with open(proc_cgroup) as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    best = None
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":       # cgroup v2: check the group and every ancestor
            rel = path.strip("/")
            chain = [rel]
            while rel:
                rel = os.path.dirname(rel)
                chain.append(rel)
            for c in chain:
                d = os.path.join(root, c)
                lim, cur = _read_int(os.path.join(d, "memory.max")), _read_int(os.path.join(d, "memory.current"))
                if lim is not None:
                    room = lim - (cur or 0)
                    if best is None or room < best[0]:
                        best = (room, f"cgroup {d}/memory.max {gib(lim)}, {gib(cur or 0)} in use")
        elif "memory" in controllers.split(","):   # cgroup v1
            for d in (os.path.join(root, "memory", path.strip("/")), os.path.join(root, "memory")):
                lim = _read_int(os.path.join(d, "memory.limit_in_bytes"))
                cur = _read_int(os.path.join(d, "memory.usage_in_bytes"))
                if lim is not None and lim < 1 << 60:     # v1 writes a huge number for "no limit"
                    room = lim - (cur or 0)
                    if best is None or room < best[0]:
                        best = (room, f"cgroup {d}/memory.limit_in_bytes {gib(lim)}, {gib(cur or 0)} in use")
                    break
    return best


def host_available() -> tuple[int, list[str]]:
    """(bytes this process can still allocate on the host, the limits that were considered)."""
    limits: list[tuple[int, str]] = []
    avail = _meminfo("MemAvailable")
    if avail is not None:
        limits.append((avail, f"MemAvailable {gib(avail)}"))
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        used = _proc_status("VmSize") or 0
        limits.append((soft - used, f"RLIMIT_AS {gib(soft)} with {gib(used)} of address space in use"))
    cg = _cgroup_room()
    if cg is not None:
        limits.append(cg)
    if not limits:
        raise MemoryBudgetError("cannot tell how much host memory is available (no /proc/meminfo, no limits)")
    return max(0, min(b for b, _ in limits)), [w for _, w in limits]


def available(device: str | torch.device) -> tuple[int, list[str]]:
    """(bytes available on ``device``, the limits considered, for the message)."""
    dev = torch.device(device)
    if dev.type == "cpu":
        return host_available()
    if dev.type == "cuda":
        free, total = torch.cuda.mem_get_info(dev)
        return int(free), [f"torch.cuda.mem_get_info: {gib(free)} free of {gib(total)}"]
    raise MemoryBudgetError(f"no memory check for device type {dev.type!r}")


# --- what is needed ---------------------------------------------------------------------------------------------

@dataclass
class MemoryEstimate:
    device: str
    parts: dict[str, int] = field(default_factory=dict)          # on ``device``
    host_parts: dict[str, int] = field(default_factory=dict)     # on the host, when ``device`` is not the CPU

    @property
    def total(self) -> int:
        return _peak(self.parts)

    @property
    def host_total(self) -> int:
        return _peak(self.host_parts)

    def describe(self, parts: dict[str, int]) -> str:
        return " + ".join(f"{k} {gib(v)}" for k, v in parts.items() if v)

    def as_json(self) -> dict:
        return {"device": self.device, "parts": dict(self.parts), "host_parts": dict(self.host_parts),
                "total": self.total, "host_total": self.host_total}


# the compile frees the model and the working weights after lowering (qwc.compiler), before it traces the graphs on
# the meta device: the peak is the largest of the three phases
PASSES_PHASE = ("model", "working", "hessians", "compute", "emulated", "activations", "recording", "calibration")
LOWERING_PHASE = ("model", "working", "lowering", "calibration")
GRAPHS_PHASE = ("graphs", "calibration")
PHASES = (("passes", PASSES_PHASE), ("lowering", LOWERING_PHASE), ("graphs", GRAPHS_PHASE))
# the anonymous memory lowering one NVFP4 Linear takes, per weight: 1.25-1.4 GiB above the compile's baseline for the
# widest Fast-WAM Linear (3072 x 14336) in the mid rtn-w4a4 benchmark (docs/performance.md), about 30 bytes
LOWERING_BYTES_PER_WEIGHT = 32


def _peak(parts: dict[str, int]) -> int:
    return max(sum(parts.get(k, 0) for k in phase) for _, phase in PHASES)


def tensor_bytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def model_bytes(model: torch.nn.Module, dtype: torch.dtype | None = None, linears_only: bool = False) -> int:
    """Parameters (in ``dtype`` where given: a meta model prices a load; with ``linears_only`` only the Linear
    weights in ``dtype``, every other parameter in its own, as qwc.compute holds a loaded model) and buffers (in
    their own dtype)."""
    size = None if dtype is None else torch.empty((), dtype=dtype).element_size()
    if linears_only and size is not None:
        lin = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
        return (sum(t.numel() * (size if id(t) in lin else t.element_size()) for t in model.parameters())
                + tensor_bytes(model.buffers()))
    return (sum(t.numel() * (size or t.element_size()) for t in model.parameters())
            + tensor_bytes(model.buffers()))


def calibration_bytes(calibration: list[dict]) -> int:
    return sum(tensor_bytes(v for v in t.values() if isinstance(v, torch.Tensor)) for t in calibration)


def unit_fqns(arch, model: torch.nn.Module) -> list[tuple[str, ...]]:
    """The fqns of each compile unit, as init_state builds them (qwc.arch.compile_units over the arch's validated
    ``blocks()`` and its ``groups()``): Fast-WAM's video and action block i are one unit (the paired attn.o group)."""
    linears = {s.fqn: s for s in arch.candidate_linears(model)}
    blocks = arch.blocks(model)
    validate_blocks(blocks, linears)
    return [u.fqns for u in compile_units(blocks, arch.groups(model))]


def estimate_compile(arch, meta_model: torch.nn.Module, passes, calibration: list[dict], device="cpu",
                     storage_dtype: torch.dtype | None = None, resident: str = "all",
                     hessian_units: list[tuple[str, ...]] | None = None, offload: str = "none") -> MemoryEstimate:
    """The bytes a compile of ``meta_model`` (built on the meta device) with ``passes`` needs on ``device``; see the
    module docstring for the formula. ``resident``: "all" (every candidate Linear's working copy at once) or "block"
    (the largest compile unit's). ``hessian_units``: the fqns of each compile unit of a block-sequential compile
    (``unit_fqns``; its Hessians are alive one unit at a time); None: every candidate's Hessian at once
    (``--whole-model``). ``offload`` "blocks" (a GPU compile, qwc.offload): the device holds the tensors outside the
    blocks and at most resident + prefetch blocks (counted as the largest), the host the whole model."""
    if resident not in ("all", "block"):
        raise ValueError(f"resident must be 'all' or 'block', got {resident!r}")
    specs = arch.candidate_linears(meta_model)
    work = specs
    if resident == "block":     # the largest compile unit's: the units the compiler sweeps, never a (stream, depth)
        by_fqn = {s.fqn: s for s in specs}
        work = max(([by_fqn[f] for f in u] for u in (hessian_units or unit_fqns(arch, meta_model))),
                   key=lambda ss: sum(s.in_features * s.out_features for s in ss))
    names = {s.fqn for s in specs}
    linears = [m for m in meta_model.modules() if isinstance(m, torch.nn.Linear)]
    emulated = max([int(p.emulated_models()) for p in passes if callable(getattr(p, "emulated_models", None))] or [0])
    cand = sum(s.in_features * s.out_features for s in specs)
    transforms = any(not getattr(p, "keeps_weights", False) for p in passes)
    gptq = next((p for p in passes if getattr(p, "name", "") == "gptq"), None)
    widest = max(s.in_features for s in specs)
    largest = max(s.in_features * s.out_features for s in specs)
    k_of = {s.fqn: s.in_features for s in specs}
    alive = (sum(s.in_features ** 2 for s in work) if hessian_units is None
             else max(sum(k_of[f] ** 2 for f in u if f in k_of) for u in hessian_units))
    stored = storage_dtype or next((m.weight.dtype for m in linears), torch.float32)
    size = torch.empty((), dtype=stored).element_size()
    bypass_max = max([m.weight.numel() for n, m in meta_model.named_modules()
                      if isinstance(m, torch.nn.Linear) and n not in names] or [0])
    recording = _recording_bytes(arch, meta_model, passes, calibration, device)     # per trajectory
    parts = {
        "model": model_bytes(meta_model, storage_dtype, linears_only=storage_dtype is not None),
        "working": size * sum(s.in_features * s.out_features for s in work) if transforms else 0,
        "hessians": _hessian_bytes(gptq, alive, widest, device) if gptq else 0,
        "compute": 4 * max(m.weight.numel() for m in linears) if size < 4 else 0,
        "emulated": sum(_emulated_bytes(cand, largest)) if emulated else 0,
        "activations": int(arch.activation_bytes(meta_model, calibration[0]) or 0),
        "recording": sum(recording),
        "calibration": calibration_bytes(calibration),
        "lowering": max(LOWERING_BYTES_PER_WEIGHT * largest, 4 * bypass_max),
        "graphs": 4 * largest if _meta_buildable(arch, meta_model) else model_bytes(meta_model, torch.float32),
    }
    dev = torch.device(device)
    if dev.type == "cpu":
        return MemoryEstimate(str(dev), parts)
    # a GPU compile (qwc.device): the model, the fp32 Hessians and the activations on the device; the model as loaded,
    # the plan's working weights, the lowering, the graphs and the calibration set on the host
    host = {"model": parts["model"], "working": parts.pop("working"), "calibration": parts["calibration"],
            "lowering": parts.pop("lowering"), "graphs": parts.pop("graphs")}
    if parts["recording"]:   # on the host (CompileState.recording_on_host), one call at a time on the device
        host["recording"], parts["recording"] = parts["recording"], max(recording)
    if offload == "blocks" and parts["emulated"]:    # the stored tensors are host masters, onloaded per block
        host["emulated"], parts["emulated"] = _emulated_bytes(cand, largest)
    if offload == "blocks":
        from .offload import DEFAULT_PREFETCH, DEFAULT_RESIDENT, check_block_modules, partition_bytes
        stay, per_block = partition_bytes(meta_model, check_block_modules(meta_model, arch.blocks(meta_model)),
                                          storage_dtype)
        parts["model"] = stay + (DEFAULT_RESIDENT + DEFAULT_PREFETCH) * max(per_block, default=0)
    return MemoryEstimate(str(dev), parts, host)


def _recording_bytes(arch, model, passes, calibration, device) -> list[int]:
    """The calibration recording (CompileState.recording: every trajectory's policy calls, qwc.calib), held through
    the passes by a pipeline that replays it: a block-scoped pass (a block-sequential calibration) or one that runs
    the emulated model (the schedule's synthetic profile); the arch's ``recording_bytes`` per trajectory, with the
    forwards in bf16 on a GPU (autocast), fp32 on the CPU: one figure per trajectory ([0]: none held)."""
    hook = getattr(arch, "recording_bytes", None)
    if hook is None or not any(getattr(p, "scope", "") == "block" or (
            callable(getattr(p, "emulated_models", None)) and p.emulated_models()) for p in passes):
        return [0]
    dtype = torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
    return [int(hook(model, t, dtype) or 0) for t in calibration] or [0]


def _emulated_bytes(cand: int, largest: int) -> tuple[int, int]:
    """The emulated models of one qwc.emulation.Emulation: (where the plan's tensors are: the candidates' stored
    tensors once, 4.5 bits per weight, plus lowering one Linear at a time to make them, LOWERING_BYTES_PER_WEIGHT of
    the largest; where the forwards run: the decoded fp32 layers its cache keeps, up to
    DEFAULT_DECODED_CACHE_BYTES, and one layer decoded at a time, its fp32 weight and the decoding's intermediate of
    the same size, of the largest)."""
    from .emulation import DEFAULT_DECODED_CACHE_BYTES
    return (int(cand * 4.5 / 8) + LOWERING_BYTES_PER_WEIGHT * largest,
            min(DEFAULT_DECODED_CACHE_BYTES, 4 * cand) + 2 * 4 * largest)


def _meta_buildable(arch, model: torch.nn.Module) -> bool:
    """Whether the arch builds ``model``'s config on the meta device (the graphs are then traced there)."""
    config = getattr(model, "qwc_config", None)
    if config is None:
        return False
    try:
        arch.build(config, device="meta")
    except (NotImplementedError, RuntimeError, TypeError):
        return False
    return True


def _hessian_bytes(gptq, alive: int, widest: int, device) -> int:
    """``alive`` K^2 elements of Hessians in their accumulation dtype, plus the larger of the calibration hook's
    two transients and GPTQ's three work arrays of the ``widest`` input."""
    cpu = torch.device(device).type == "cpu"
    precision = getattr(gptq, "precision", "auto")
    acc = 4 if precision == "float32" or not cpu else 8
    work = 8 if precision == "float64" or (precision == "auto" and cpu) else 4
    return acc * alive + max(2 * acc, 3 * work) * widest ** 2


def check_fits(est: MemoryEstimate, what: str) -> None:
    """Raise MemoryBudgetError when ``est`` does not fit its device (and the host, for a CUDA compile)."""
    checks = [(est.device, est.total, est.parts)]
    if est.host_parts:
        checks.append(("cpu", est.host_total, est.host_parts))
    for device, need, parts in checks:
        have, limits = available(device)
        if need > have:
            if len(parts) > 1:
                detail = "needed, the largest of the phases: " + "; ".join(
                    f"{name}: {est.describe({k: parts[k] for k in keys if k in parts})}"
                    for name, keys in PHASES)
            else:
                detail = f"needed: {est.describe(parts)}"
            raise MemoryBudgetError(f"{what} needs {gib(need)}, {gib(have)} available on {device} "
                                    f"({'; '.join(limits)}); {detail}")


# --- an allocation that fails anyway ----------------------------------------------------------------------------

_ALLOC_MARKERS = ("out of memory", "DefaultCPUAllocator", "can't allocate memory", "Cannot allocate memory",
                  "CUDA error: out of memory", "not enough memory")


def is_allocation_failure(exc: BaseException) -> bool:
    if isinstance(exc, MemoryError) or exc.__class__.__name__ == "OutOfMemoryError":
        return True
    return isinstance(exc, RuntimeError) and any(m in str(exc) for m in _ALLOC_MARKERS)


def allocation_failure_message(exc: BaseException, device: str | torch.device = "cpu") -> str:
    """The one-line report of an allocation failure: what failed and what the device has now."""
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        have, limits = available(device)
        now = f"{gib(have)} available on {torch.device(device)} now ({'; '.join(limits)})"
    except QwcError as e:
        now = str(e)
    return f"out of memory: {type(exc).__name__}: {first[:300]}; {now}"


def block_transient_bytes(batch: int, q_tokens: int, k_tokens: int, dim: int, attn_dim: int, ffn: int,
                          heads: int, itemsize: int = 4) -> int:
    """A transformer block's live intermediates on ``q_tokens`` queries against ``k_tokens`` keys: the FFN hidden and
    its activation (2 F) plus the calibration hook's fp32 and float64 copies of that input (3 F), the six modulation
    tensors and their sum (12 D), q / k / v and their rotated copies (6 A) per token, and the attention scores
    (H Lq Lk)."""
    return itemsize * batch * (q_tokens * (5 * ffn + 12 * dim + 6 * attn_dim) + heads * q_tokens * k_tokens)


def check_compile(arch, model: torch.nn.Module, passes, calibration: list[dict], device="cpu", what="the compile",
                  resident: str = "all", hessian_units: list[tuple[str, ...]] | None = None,
                  offload: str = "none") -> MemoryEstimate:
    """Estimate a compile of ``model`` (any device, meta included: only shapes and dtypes are read) and refuse it
    with MemoryBudgetError when it does not fit ``device``; returns the estimate (recorded in the manifest)."""
    est = estimate_compile(arch, model, passes, calibration, device, resident=resident, hessian_units=hessian_units,
                           offload=offload)
    check_fits(est, what)
    return est


def check_random_init(model: torch.nn.Module, device="cpu", what="random initialisation") -> None:
    """Refuse to materialise ``model`` (built on the meta device, or memory-mapped in another dtype) in fp32 when its
    parameters and buffers would not fit ``device``."""
    check_fits(MemoryEstimate(str(torch.device(device)), {"model": model_bytes(model, torch.float32)}), what)
