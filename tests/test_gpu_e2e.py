"""GPU end to end (skipped without CUDA; scripts/gpu_bench_step.sh runs it):

- the Triton backend on full-width artifacts (Fast-WAM and LingBot-VA at their full widths, QWC_GPU_WIDE_LAYERS blocks,
  default 1; or any artifact named by QWC_FULL_ARTIFACT_FASTWAM / QWC_FULL_ARTIFACT_LINGBOT_VA, e.g. a full-size one):
  the GPU holds nothing but the model's tensors (packed codes, scales, outlier columns, the non-quantized rest), the
  load never allocated more, and every mode matches the emulator run on the GPU on the same artifact;
- `qwc eval --device cuda --backend triton` on the tiny push2d Fast-WAM (QWC_TINY_ARTIFACT, else an rtn-w4a4 compile
  of the bundled checkpoint): open-loop chunks close to the GPU emulator's and per-seed success within the
  closed-loop tolerance (below);
- `qwc bench` on CUDA, and the FP8 row-wise baseline's numerics.

Tolerances (benchmarks/push2d_backend_tolerance.py, docs/benchmarks.md): a seeded relative change of 1e-7 in every
quantized Linear's output of the CPU emulator (the size of fp32 accumulation-order differences; 1e-5 is the Triton
kernel tests' layer bound) moves one policy call's action chunks (10 chained denoising steps, 32 held-out states) by
4.4% relative (10.6% at 1e-5) and flips a quarter of the push_short episodes, while success moves by at most 3 of 64. So: one call within 1e-3 (the model-level bound of test_triton_backend.py),
chunks within 0.2, and per-seed success within three standard errors of a difference of two binomial rates,
3 sqrt(2 p (1 - p) / N) at the pooled success p (at least 1 / N).
"""
import math
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

import qwc
from qwc import runtime
from qwc.artifact import read_artifact
from qwc.plugins import registry

CUDA = torch.cuda.is_available() and os.environ.get("TRITON_INTERPRET", "0") != "1"
pytestmark = pytest.mark.skipif(not CUDA, reason="needs a CUDA device (with TRITON_INTERPRET unset)")

WIDE_LAYERS = int(os.environ.get("QWC_GPU_WIDE_LAYERS", "1"))
EPISODES = int(os.environ.get("QWC_GPU_EVAL_EPISODES", "128"))
SEEDS = (42, 43, 44)


@pytest.fixture(autouse=True)
def exact_fp32():
    """fp32 matmuls and convs without TF32 on both sides: the emulator on the GPU is the fp32 reference."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def stored_bytes(lp, swizzled=False) -> int:
    """What a quantized Linear may hold: its main weight in its format (NVFP4: 4-bit codes + one e4m3 scale per 16;
    codes kept in the swap kernel's swizzled order have their rows padded to kernels.SWZ_ALIGN bytes), the BF16
    outlier columns, and fp32 vectors (bias, per-channel scale, smoothing, permutation)."""
    from qwc.backends.triton import kernels as K
    from qwc.lowering import padded
    n, km = lp.out_features, lp.in_features - lp.outlier_channels
    codes = K.swz_rows(padded(km)) if swizzled else padded(km) // 2
    main = {"nvfp4": n * codes + n * padded(km) // 16, "fp8_e4m3": n * km, "bf16": 2 * n * km,
            "fp32": 4 * n * km}[lp.w_format]
    return main + 2 * n * lp.outlier_channels + 4 * (2 * n + 2 * lp.in_features)


def rel(a, b):
    a, b = a.float(), b.float()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


@pytest.fixture(scope="module", params=["fastwam", "lingbot_va"])
def wide_artifact(request, tmp_path_factory):
    arch = request.param
    given = os.environ.get(f"QWC_FULL_ARTIFACT_{arch.upper()}")
    if given:
        yield read_artifact(given)
        return
    plugin = registry().arch(arch)
    name = f"full_widths_{WIDE_LAYERS}_blocks"     # a test-only config: the full model's shapes, fewer blocks
    # and, for LingBot-VA, the tiny config's step counts (a step count is no shape: the compile's contract runs a
    # whole policy call, 2 chunks x 72 calls at the full config's 20 + 50 steps, most of the compile's time)
    steps = {"video_steps": 4, "action_steps": 6} if arch == "lingbot_va" else {}
    plugin.configs[name] = replace(plugin.configs["full"], num_layers=WIDE_LAYERS, **steps)
    try:
        out = tmp_path_factory.mktemp("wide") / arch
        yield qwc.compile(arch=arch, config=name, recipe="rtn-w4a4", out=out, progress=False, calib_size=2)
    finally:
        del plugin.configs[name]


def _live_blocks(snapshot) -> set:
    """(address, size) of the allocator's live blocks."""
    out = set()
    for seg in snapshot["segments"]:
        addr = seg["address"]
        for blk in seg["blocks"]:
            if blk["state"] == "active_allocated":
                out.add((addr, blk["size"]))
            addr += blk["size"]
    return out


def _unowned_blocks(snapshot, tensors, exclude=frozenset(), top=8):
    """The allocator's live blocks (not in ``exclude``) that hold no storage of ``tensors``: (bytes, the innermost
    frames of their allocation), largest first."""
    owned = [(t.untyped_storage().data_ptr(), t.untyped_storage().nbytes()) for t in tensors]
    out = []
    for seg in snapshot["segments"]:
        addr = seg["address"]
        for blk in seg["blocks"]:
            if (blk["state"] == "active_allocated" and (addr, blk["size"]) not in exclude
                    and not any(addr <= a < addr + blk["size"] for a, n in owned)):
                frames = [f"{f['filename'].rsplit('/', 1)[-1]}:{f['line']} {f['name']}" for f in blk.get("frames", [])
                          if f["filename"].endswith(".py")][:6]
                out.append((blk["size"], frames))
            addr += blk["size"]
    return sorted(out, key=lambda b: -b[0])[:top]


def test_wide_triton_holds_only_stored_tensors_and_matches_emulator(wide_artifact):
    from qwc.backends.triton import TritonLinear
    art = wide_artifact
    plugin = registry().arch(art.plan.arch)
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    before = _live_blocks(torch.cuda.memory._snapshot())
    torch.cuda.memory._record_memory_history(max_entries=200000)      # where an unexplained allocation was made
    try:
        tri = qwc.load(art, backend="triton", device="cuda")
        torch.cuda.synchronize()
        snapshot = torch.cuda.memory._snapshot()
    finally:
        torch.cuda.memory._record_memory_history(enabled=None)
    held = torch.cuda.memory_allocated() - base
    load_peak = torch.cuda.max_memory_allocated() - base
    tensors = {t.data_ptr(): t for t in list(tri.parameters()) + list(tri.buffers())}
    assert all(t.device.type == "cuda" for t in tensors.values())
    sizes = [t.untyped_storage().nbytes() for t in tensors.values()]
    nbytes = sum(sizes)
    # nothing the load allocated is owned by anything but the model's tensors (the allocations no model tensor owns
    # are named with their stack frames) ...
    unowned = _unowned_blocks(snapshot, tensors.values(), exclude=before)
    assert sum(b for b, _ in unowned) <= 64 * 1024, (held, nbytes, unowned)
    # ... and those tensors' blocks exceed their bytes only by the caching allocator's rounding: 512 bytes, and for a
    # tensor of 1 MiB or more the unsplit tail of its segment (a remainder of at most 1 MiB stays in the block: the
    # allocator splits off only larger ones), which run s13-r2 measured as 2.9 MB over 130 tensors
    slack = sum(2 ** 20 if n >= 2 ** 20 else 512 for n in sizes)
    assert held <= nbytes + slack, (held, nbytes, slack)
    assert load_peak <= held + 64 * 2 ** 20, (load_peak, held)        # and the load never held a dense copy
    planned = art.plan.layers
    assert all(isinstance(tri.get_submodule(f), TritonLinear) for f in planned)
    qbytes = sum(b.numel() * b.element_size() for f in planned
                 for n, b in tri.get_submodule(f).named_buffers() if n != "hadamard_bt")
    expected = sum(stored_bytes(lp, tri.get_submodule(f).swizzled) for f, lp in planned.items())
    assert qbytes <= expected, (qbytes, expected)       # packed codes + scales + outlier columns + vectors, no more
    bf16 = sum(2 * lp.in_features * lp.out_features for lp in planned.values())
    print(f"{art.plan.arch}/{art.plan.config}: GPU holds {held / 2**20:.1f} MiB, quantized Linears {qbytes / 2**20:.1f} "
          f"MiB = {100 * qbytes / bf16:.1f}% of their BF16 weights")
    emu = qwc.load(art, backend="emulator", device="cuda")
    seen = set()
    for call in plugin.control_step_calls(emu, batch=1, seed=0):
        if (call.mode, call.step) in seen or (call.step not in (0, 1) and call.mode != "commit"):
            continue                     # every mode, a protected and an unprotected step where schedules have them
        seen.add((call.mode, call.step))
        with torch.no_grad(), runtime.step_context(call.mode, call.stream, call.step):
            ref = getattr(emu, call.method)(*call.args)
            out = getattr(tri, call.method)(*call.args)
        flat_r = [t for t in torch.utils._pytree.tree_leaves(ref) if isinstance(t, torch.Tensor)]
        flat_o = [t for t in torch.utils._pytree.tree_leaves(out) if isinstance(t, torch.Tensor)]
        errs = [rel(o, r) for o, r in zip(flat_o, flat_r) if r.float().norm() > 0]
        print(call.mode, call.step, "relative errors vs the GPU emulator", errs)
        assert len(flat_o) == len(flat_r) and max(errs) < 1e-3, (call.mode, errs)
    assert {m.name for m in plugin.modes(emu)} == {m for m, _ in seen}


@pytest.fixture(scope="module")
def tiny_push2d(tmp_path_factory):
    given = os.environ.get("QWC_TINY_ARTIFACT")
    if given:
        return read_artifact(given)
    return qwc.compile(arch="fastwam", config="tiny", recipe="rtn-w4a4", out=tmp_path_factory.mktemp("t") / "a",
                       progress=False, calib_size=4)


def test_emulator_on_cuda_matches_cpu(tiny_push2d):
    plugin = registry().arch(tiny_push2d.plan.arch)
    cpu = qwc.load(tiny_push2d, backend="emulator")
    gpu = qwc.load(tiny_push2d, backend="emulator", device="cuda")
    args = plugin.example_inputs(cpu, "video_prefill")
    with torch.no_grad(), runtime.step_context("video_prefill", "video", 0):
        ref = cpu.video_prefill(*args)
        out = gpu.video_prefill(*(a.cuda() for a in args))
    assert max(rel(o.cpu(), r) for o, r in zip(out, ref)) < 1e-3


def test_eval_triton_matches_emulator_on_gpu(tiny_push2d):
    from qwc.benchmark_plugins.push2d.fastwam_adapter import held_out_obs as _held_out_obs, make_policy_fn
    from qwc.evaluate import evaluate, load_model
    plugin = registry().arch(tiny_push2d.plan.arch)
    models = {b: load_model(tiny_push2d, plugin, backend=b, device="cuda")[0] for b in ("emulator", "triton")}
    obs, _ = _held_out_obs("push_short", 42, 8)
    chunks = {b: make_policy_fn(plugin, m)(obs) for b, m in models.items()}
    e = float(np.linalg.norm(chunks["triton"] - chunks["emulator"]) / np.linalg.norm(chunks["emulator"]))
    print("open-loop chunk relative error, triton vs emulator on the GPU:", e)
    assert e < 0.2
    for task in ("push_short", "push_long"):
        res = {b: evaluate(m, plugin, task, EPISODES, SEEDS, progress=False, expert_error=False)
               for b, m in models.items()}
        for ps, a, b in zip(SEEDS, res["emulator"]["per_seed"], res["triton"]["per_seed"]):
            p = (a["success"] + b["success"]) / 2
            tol = max(3 * math.sqrt(2 * p * (1 - p) / EPISODES), 1 / EPISODES)
            flips = sum(x != y for x, y in zip(a["outcomes"], b["outcomes"]))
            print(f"{task} seed {ps}: emulator {a['success']:.4f}, triton {b['success']:.4f} (tolerance {tol:.4f}, "
                  f"{flips} of {EPISODES} outcomes differ)")
            assert abs(a["success"] - b["success"]) <= tol


def test_cli_eval_on_cuda_with_triton(tiny_push2d, tmp_path):
    import json
    from qwc.cli import main
    out = tmp_path / "e.json"
    assert main(["eval", str(tiny_push2d.path), "--device", "cuda", "--backend", "triton", "--task", "push_short",
                 "--episodes", "8", "--seeds", "42", "--quiet", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["model"]["backend"] == "triton" and r["model"]["device"].startswith("cuda")


def test_bench_on_cuda(tiny_push2d):
    from qwc.fp8_rowwise import unsupported_reason
    from qwc.stepbench import format_table, run_bench
    r = run_bench(tiny_push2d.path, device="cuda", backend="triton", warmup=2, reps=5)
    print(format_table(r))
    assert r["device"] == "cuda" and r["control_step"]["calls"] == 11
    fp8 = unsupported_reason("cuda") is None
    assert r["methods"]["fp8_rowwise"]["available"] == fp8
    for name, m in r["methods"].items():
        if not m["available"]:
            continue
        assert m["peak_bytes"] >= m["weights_bytes"] > 0 and m["step_s"] > 0
        g = m["paths"]["cuda_graphs"]
        assert g["eager_calls"] == [], (name, g["eager_calls"])      # every Fast-WAM call captures


@pytest.mark.skipif(CUDA and torch.cuda.get_device_capability() < (8, 9), reason="FP8 needs sm_89+")
def test_fp8_rowwise_linear_close_to_bf16():
    from torch import nn
    from qwc.fp8_rowwise import ScaledMMLinear
    g = torch.Generator().manual_seed(0)
    lin = nn.Linear(1024, 3072).to("cuda", torch.bfloat16)
    x = torch.randn(98, 1024, generator=g).to("cuda", torch.bfloat16)
    with torch.no_grad():
        ref = lin(x)
        out = ScaledMMLinear(lin)(x)
    assert out.dtype == torch.bfloat16 and rel(out, ref) < 0.05
