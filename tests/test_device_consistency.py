"""Every tensor the training losses create follows the batch's device. Run on the ``meta`` device, which (like CUDA)
refuses to mix with CPU tensors, so CI catches a tensor created on the CPU by default without a GPU (the push2d
LingBot-VA's first GPU run died on exactly that: RoPE frequencies built on the CPU)."""
import math
import torch

from qwc.plugins import registry


def _meta(batch):
    return {k: torch.zeros_like(v, device="meta") for k, v in batch.items()}


def test_rope_tables_follow_positions():
    from qwc.arch_plugins.fastwam.model import rope_tables
    cos, sin = rope_tables(torch.zeros(5, 3, device="meta"), 32)
    assert cos.device.type == sin.device.type == "meta" and tuple(cos.shape) == (5, 16)


def test_lingbot_push2d_loss_on_meta():
    p = registry().arch("lingbot_va")
    m = p.build("push2d", device="meta")
    cfg = m.cfg
    n, b = cfg.train_chunks, 2
    batch = {"video": torch.zeros(b, cfg.in_channels, n * cfg.frame_chunk, cfg.latent_h, cfg.latent_w),
             "actions": torch.zeros(b, n * cfg.action_tokens, len(cfg.used_action_channels)),
             "context": torch.zeros(b, cfg.text_len, cfg.text_dim),
             "first_chunk": torch.tensor([True, False]), "chunk_weight": torch.ones(b, n)}
    out = p.loss(m, _meta(batch))
    assert {v.device.type for v in out.values()} == {"meta"}


def test_fastwam_push2d_loss_on_meta():
    import numpy as np
    from qwc.benchmark_plugins.push2d import fastwam_adapter as W
    p = registry().arch("fastwam")
    m = p.build("tiny", device="meta")
    b, cfg = 2, m.cfg
    ex = {"frames": np.zeros((b, 1, 64, 64, 3), np.uint8),
          "future_frames": np.zeros((b, cfg.latent_frames - 1, 64, 64, 3), np.uint8),
          "proprio": np.zeros((b, 4), np.float32), "actions": np.zeros((b, cfg.chunk, 2), np.float32),
          "task_id": np.zeros(b, np.int64)}
    out = p.loss(m, _meta(W.training_batch(ex, cfg)))
    assert {v.device.type for v in out.values()} == {"meta"}


# --- the compile device (qwc.device, --device) ------------------------------------------------------------------
import json  # noqa: E402

import pytest  # noqa: E402

import qwc  # noqa: E402
from qwc import calib as calib_mod  # noqa: E402
from qwc import gradients as grad_mod  # noqa: E402
from qwc.compiler import init_state  # noqa: E402
from qwc.device import resolve_device  # noqa: E402
from qwc.errors import QwcError  # noqa: E402
from qwc.passes.gptq import gptq_quantize  # noqa: E402

from helpers import compile_tiny, rel_err, tiny_checkpoint  # noqa: E402
from qwc.benchmark import calibration_for

CUDA = torch.cuda.is_available()


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu")
    with pytest.raises(QwcError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    if not CUDA:
        with pytest.raises(QwcError, match="no CUDA device"):
            resolve_device("cuda")


@pytest.mark.skipif(CUDA, reason="the refusal is for machines without CUDA")
def test_cli_cuda_without_cuda_is_a_clear_error(tmp_path, capsys):
    from qwc.cli import main
    out = tmp_path / "never"
    assert main(["compile", "--device", "cuda", "--out", str(out), "--quiet"]) == 2
    assert "no CUDA device" in capsys.readouterr().err and not out.exists()


def test_manifest_records_the_device_and_the_emulator_takes_one(tmp_path):
    art = compile_tiny(tmp_path, "rtn-w4a4", calib_size=1, device="cpu")
    assert art.manifest["device"] == {"type": "cpu", "name": "cpu"}
    q = qwc.load(art.path, backend="emulator", device="cpu")
    assert {t.device.type for t in q.state_dict().values()} == {"cpu"}
    if not CUDA:
        with pytest.raises(QwcError, match="no CUDA device"):
            qwc.load(art.path, backend="emulator", device="cuda")


def _tiny_state(pipeline="assign_formats{w=nvfp4,a=nvfp4},rotate,smooth,outliers"):
    from qwc.pipeline import build_passes
    from qwc.plugins import registry
    p = registry().arch("fastwam")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    passes = build_passes(registry(), pipeline)
    st = init_state(p, model, "t", [q.spec() for q in passes], calibration_for(p, model, 2, 0), 0, False)
    for q in passes:
        q.run(st)
        st.facts.update(q.provides)
    return st


def test_fp32_accumulation_is_within_its_bound_of_float64(monkeypatch):
    """What a GPU compile accumulates in fp32 (calibration energies, Hessians, gradient statistics), run on the CPU
    with the GPU's accumulation dtype, against today's float64: relative errors within 2e-6 for the calibration
    sums and 1e-5 for the gradient sums (fp32 sums of a few thousand tokens: ~sqrt(tokens) * 6e-8; measured 2e-7 on
    the Hessians), and GPTQ in float32 on the float64 and the fp32 Hessians keeps its
    proxy loss within 1% and at least 95% of the packed codes of the float64 result."""
    st = _tiny_state()
    fqns = list(st.linears)
    ref = st.calibrate(hessian_for=fqns)
    ref_g = grad_mod.collect(st.arch, st.model, st.calibration, fqns, seed=0, progress=False)
    monkeypatch.setattr(calib_mod, "accumulation_dtype", lambda dev: torch.float32)
    monkeypatch.setattr(grad_mod, "accumulation_dtype", lambda dev: torch.float32)
    st.cache.clear()
    got = st.calibrate(hessian_for=fqns)
    got_g = grad_mod.collect(st.arch, st.model, st.calibration, fqns, seed=0, progress=False)
    def rel(a, b):     # exact zeros (e.g. a Linear the action loss never reaches) must stay exact
        d, n = float((a.double() - b.double()).norm()), float(b.double().norm())
        return d / n if n else d
    for f in fqns:
        assert got.hessian[f].dtype == torch.float32 and ref.hessian[f].dtype == torch.float64
        assert rel(got.hessian[f], ref.hessian[f]) < 2e-6, f
        for c in ref.contexts(f):
            assert rel(got.energy[c], ref.energy[c]) < 2e-6, c
        for s in ("gv2", "ga2", "joint"):
            assert rel(got_g.traj[s][f], ref_g.traj[s][f]) < 1e-5, (f, s)
        assert rel(got_g.sumsq[f], ref_g.sumsq[f]) < 1e-5, f
    agree, ratios = [], []
    for f in fqns[:6]:
        lp, lw = st.plan.layers[f], st.weights[f]
        km = lp.in_features - lp.outlier_channels
        w, cols = lw.weight[:, :km], lw.perm[:km]
        r64 = gptq_quantize(w, ref.hessian[f], "nvfp4", columns=cols, losses=True)
        r32 = gptq_quantize(w, got.hessian[f], "nvfp4", columns=cols, losses=True, precision="float32")
        agree.append(float((r32.lowered["weight_packed"] == r64.lowered["weight_packed"]).float().mean()))
        ratios.append(r32.proxy["gptq"] / r64.proxy["gptq"])
        assert r64.dtype == torch.float64 and r32.dtype == torch.float32
    assert min(agree) >= 0.95, agree
    # GPTQ is greedy: one rounding decision flipped by an fp32 ulp changes every later column's update, so a layer's
    # proxy loss is a different, equally valid greedy path, not an accumulation error; fp32 must not be worse on
    # average (geometric mean within 0.5%), and no layer by more than 2.5% (the GPU host's 16-thread BLAS measured
    # 1.1% on one tiny layer on 2026-12-22, this CPU at most 0.8%)
    assert abs(math.exp(sum(math.log(r) for r in ratios) / len(ratios)) - 1) < 0.005, ratios
    assert max(abs(r - 1) for r in ratios) < 0.025, ratios


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("recipe", ["rtn-w4a4", "gptq-mixed"])
def test_cpu_and_cuda_compiles_agree(tmp_path, recipe):
    """The tiny Fast-WAM compiled on the CPU and on CUDA. Without calibration (rtn-w4a4) the artifacts are the same
    bytes. With it the GPU runs the forwards in bf16 and sums in fp32 (qwc.device), so only near-ties may flip: at
    most 2 of the 40 Linears change weight format (the top-20% saliency ranking), at least 90% of the packed weight
    bytes of the Linears that keep theirs agree (GPTQ in fp32 on bf16-calibrated Hessians), and the two artifacts'
    action chunks (each run by the emulator on its own device) stay within 2% of each other."""
    cpu = compile_tiny(tmp_path, recipe, name=f"{recipe}-cpu", device="cpu")
    gpu = compile_tiny(tmp_path, recipe, name=f"{recipe}-cuda", device="cuda")
    assert gpu.manifest["device"]["type"] == "cuda"
    pc, pg = json.loads((cpu.path / "plan.json").read_text()), json.loads((gpu.path / "plan.json").read_text())
    fc = {f: lp["w_format"] for f, lp in pc["layers"].items()}
    fg = {f: lp["w_format"] for f, lp in pg["layers"].items()}
    if recipe == "rtn-w4a4":
        assert (cpu.path / "weights.safetensors").read_bytes() == (gpu.path / "weights.safetensors").read_bytes()
        assert pc["layers"] == pg["layers"]
    else:
        assert sum(fc[f] != fg[f] for f in fc) <= 2, {f: (fc[f], fg[f]) for f in fc if fc[f] != fg[f]}
        tc, tg = cpu.tensors(), gpu.tensors()
        packed = [k for k in tc if k.endswith(("weight_packed", "weight_fp8")) and k in tg
                  and fc[k.rsplit(".", 1)[0]] == fg[k.rsplit(".", 1)[0]]]
        same = sum(int((tc[k].view(torch.uint8) == tg[k].view(torch.uint8)).sum()) for k in packed)
        total = sum(tc[k].numel() for k in packed)
        assert packed and same / total >= 0.90, same / total
    p = registry().arch("fastwam")
    fp = p.load(str(tiny_checkpoint(tmp_path)), "tiny")
    obs = p.trajectory_obs(calibration_for(p, fp, 1, 11)[0])
    a_cpu = p.policy(qwc.load(cpu.path, device="cpu"), obs)
    a_gpu = p.policy(qwc.load(gpu.path, device="cuda"), {k: v.cuda() for k, v in obs.items()}).cpu()
    assert rel_err(a_gpu, a_cpu) < 0.02


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_emulator_on_cuda_matches_the_cpu_emulator(tmp_path):
    """The emulator (the specification) runs on CUDA: the same artifact, fp32 matmuls AND convolutions without TF32,
    one policy call (10 chained denoising steps) within 1e-3, the model-level bound of test_triton_backend.py. Not
    tighter: the GPU's fp32 sums run in another order, and an activation rounding that flips at an NVFP4 step
    boundary carries through the chained steps (benchmarks/push2d_backend_tolerance.py: a 1e-7 relative change per
    quantized Linear moves a call's chunks by 4.4%); the H100 measured 2.2e-4 (2026-12-22, with and without TF32)."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        _emulator_on_cuda_vs_cpu(tmp_path)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def _emulator_on_cuda_vs_cpu(tmp_path):
    art = compile_tiny(tmp_path, "rtn-w4a4", device="cpu")
    p = registry().arch("fastwam")
    fp = p.load(str(tiny_checkpoint(tmp_path)), "tiny")
    obs = p.trajectory_obs(calibration_for(p, fp, 1, 11)[0])
    q = qwc.load(art.path, device="cuda")
    assert {t.device.type for t in q.state_dict().values()} == {"cuda"}
    got = p.policy(q, {k: v.cuda() for k, v in obs.items()}).cpu()
    assert rel_err(got, p.policy(qwc.load(art.path), obs)) < 1e-3


def test_statistics_under_bf16_autocast_accumulate_in_their_own_dtype(monkeypatch):
    """A GPU compile runs the forwards under bf16 autocast (qwc.device.forward_precision); the calibration hooks'
    online rotation GEMM and x^T x must not run under it (autocast would do them in bf16 and the Hessian sums would
    be bf16 tensors). The same autocast, here on the CPU: the GPU's fp32 sums stay fp32 and within 2e-6 of float64."""
    monkeypatch.setattr(calib_mod, "forward_precision", lambda dev: torch.autocast("cpu", dtype=torch.bfloat16))
    st = _tiny_state()
    fqns = list(st.linears)
    ref = st.calibrate(hessian_for=fqns)
    monkeypatch.setattr(calib_mod, "accumulation_dtype", lambda dev: torch.float32)
    st.cache.clear()
    got = st.calibrate(hessian_for=fqns)
    assert any(st.plan.layers[f].rotation for f in fqns)        # the online rotation's GEMM ran in the hooks
    for f in fqns:
        assert ref.hessian[f].dtype == torch.float64 and got.hessian[f].dtype == torch.float32, f
        d = float((got.hessian[f].double() - ref.hessian[f]).norm()) / float(ref.hessian[f].norm())
        assert d < 2e-6, (f, d)


def test_schedule_replays_calls_recorded_under_bf16_autocast(tmp_path, monkeypatch):
    """A GPU compile records the schedule's calibration calls under bf16 autocast (their K/V caches are bf16) and
    replays them on the models in their own dtype: the replay casts the recorded inputs, instead of failing in the
    attention on mixed dtypes (the first H100 `qwc compile --device cuda`, 2026-12-22). Here the same autocast on
    the CPU."""
    monkeypatch.setattr(calib_mod, "forward_precision", lambda dev: torch.autocast("cpu", dtype=torch.bfloat16))
    art = qwc.compile(arch="fastwam", recipe="sched-synthetic", out=tmp_path / "a", calib_size=2, progress=False,
                      device="cpu")
    assert set(art.plan.schedules) == {"video", "action"}, art.plan.schedules


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("recipe", ["rtn-w4a4", "gptq-mixed"])
def test_offloaded_cuda_compile_matches_the_resident_one(tmp_path, recipe):
    """Block offloading (qwc.offload) runs the same ops on the same device as a compile with the whole model on the
    GPU: the plan and the packed weights are the same bytes. The manifest records the choice."""
    res = compile_tiny(tmp_path, recipe, name=f"{recipe}-resident", device="cuda", offload="none")
    off = compile_tiny(tmp_path, recipe, name=f"{recipe}-offloaded", device="cuda", offload="blocks")
    assert res.manifest["offload"] == {"mode": "none"} and off.manifest["offload"]["mode"] == "blocks"
    # rtn-w4a4 runs no forward (no calibration, no schedule): nothing is onloaded; a calibrating recipe onloads blocks
    loads = off.manifest["offload"]["stats"]["block_loads"]
    assert (loads == 0) if recipe == "rtn-w4a4" else (loads > 0), loads
    for name in ("plan.json", "weights.safetensors"):
        assert (res.path / name).read_bytes() == (off.path / name).read_bytes(), name


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_offloaded_forward_peak_is_below_the_model(tmp_path):
    """A policy call (every mode, every step) of the seeded ``mid`` Fast-WAM (full widths, 4 blocks per stream) under
    block offloading: the GPU's peak allocation stays below the model's size and within the non-block tensors plus
    3 of the largest block (2 resident + 1 prefetched) plus 512 MiB of activations, and the output equals the
    model's own on the GPU."""
    from qwc.offload import BlockOffloader
    p = registry().arch("fastwam")
    m = p.build("mid", seed=0)
    m.requires_grad_(False)
    size = sum(t.numel() * t.element_size() for t in list(m.parameters()) + list(m.buffers()))
    obs = p.trajectory_obs(p.calibration_set(m, 1, 0)[0])
    dev = torch.device("cuda")
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated(dev)     # what earlier tests left (e.g. cached rotation matrices)
    off = BlockOffloader(m, p.blocks(m), dev).install()
    try:
        torch.cuda.reset_peak_memory_stats(dev)
        base = torch.cuda.memory_allocated(dev) - before
        got = p.policy(m, {k: v.to(dev) for k, v in obs.items()})
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated(dev) - before
        rec = off.describe()
    finally:
        off.remove()
    bound = rec["device_resident_bytes"] + 3 * rec["largest_block_bytes"] + 512 * 2 ** 20
    assert base <= rec["device_resident_bytes"] + 2 ** 20, (base, rec)
    assert peak < size and peak <= bound, (peak, bound, size)
    assert off.stats.peak_blocks <= 3 and off.stats.prefetch_used > 0
    m.to(dev)
    assert torch.equal(got, p.policy(m, {k: v.to(dev) for k, v in obs.items()}))
