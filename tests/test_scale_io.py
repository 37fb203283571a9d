"""Issue 23 (loaders, memory, threads, synthetic checkpoints): the memory check refuses before anything large is
allocated, an allocation failure is one line, the thread default follows the load, and the synthetic checkpoints load
strictly through the real loaders with their planted heavy channels visible to calibration."""
import importlib.util
import os
import resource
from pathlib import Path

import pytest
import torch

from qwc import memory, threads
from qwc.calib import Calibrator
from qwc.cli import main
from qwc.errors import CheckpointError, QwcError
from qwc.plugins import registry
from qwc.benchmark import calibration_for

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("make_synthetic_checkpoint",
                                                  ROOT / "scripts" / "make_synthetic_checkpoint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _small_rlimit(monkeypatch, room: int):
    """RLIMIT_AS set to this process's address space plus ``room`` bytes (as ``ulimit -v`` would)."""
    used = memory._proc_status("VmSize")
    monkeypatch.setattr(memory.resource, "getrlimit",
                        lambda which: (used + room, resource.RLIM_INFINITY) if which == resource.RLIMIT_AS
                        else resource.getrlimit(which))


def test_compile_refused_up_front_under_a_small_limit(tmp_path, monkeypatch, capsys):
    _small_rlimit(monkeypatch, 1 << 20)
    out = tmp_path / "art"
    assert main(["compile", "--quiet", "--recipe", "rtn-w4a4", "--calib-size", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "compiling fastwam/tiny with rtn-w4a4 needs" in err and "available on cpu" in err and "RLIMIT_AS" in err
    assert "model " in err and "lowering " in err and "Traceback" not in err
    assert not out.exists()


def test_full_random_init_refused_before_allocating(tmp_path, monkeypatch, capsys):
    _small_rlimit(monkeypatch, 1 << 30)
    rss = memory._proc_status("VmRSS")
    assert main(["compile", "--quiet", "--config", "full", "--recipe", "rtn-w4a4", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "random initialisation of fastwam/full (no checkpoint) needs 22.43 GiB" in err, err
    assert memory._proc_status("VmRSS") - rss < 1 << 30        # nothing of the 22 GiB was allocated


def test_estimate_terms():
    """The formula, term by term, on the full Fast-WAM (shapes only, meta device)."""
    p = registry().arch("fastwam")
    m = p.build("full", device="meta")
    cal = calibration_for(p, m, 2, 0)
    from qwc.pipeline import build_passes
    reg = registry()
    rtn = memory.estimate_compile(p, m, build_passes(reg, reg.recipe("rtn-w4a4").pipeline), cal,
                                  storage_dtype=torch.bfloat16)
    gptq = memory.estimate_compile(p, m, build_passes(reg, reg.recipe("quantwams-synthetic").pipeline), cal)
    specs = p.candidate_linears(m)
    params = sum(t.numel() for t in m.parameters())
    lin = [mm.weight for mm in m.modules() if isinstance(mm, torch.nn.Linear)]
    buffers = sum(b.numel() * b.element_size() for b in m.buffers())
    # the Linear weights in their storage dtype, every other parameter in fp32 (qwc.compute)
    other = params - sum(w.numel() for w in lin)
    assert rtn.parts["model"] == 2 * (params - other) + 4 * other + buffers
    assert gptq.parts["model"] == 4 * params + buffers
    largest = max(s.in_features * s.out_features for s in specs)
    # rtn-w4a4: assign_formats keeps the model's weights (no working copies); one Linear's fp32 copy per call; one
    # Linear lowered at a time (the spool is on disk); graphs traced on meta, one Linear decoded at a time
    assert rtn.parts["working"] == 0 and rtn.parts["compute"] == 4 * max(w.numel() for w in lin)
    assert rtn.parts["lowering"] == memory.LOWERING_BYTES_PER_WEIGHT * largest and rtn.parts["graphs"] == 4 * largest
    assert gptq.parts["compute"] == 0          # an fp32 model casts nothing per call
    assert gptq.parts["working"] == 4 * sum(s.in_features * s.out_features for s in specs)
    assert rtn.parts["hessians"] == 0 and gptq.parts["hessians"] > 8 * sum(s.in_features ** 2 for s in specs)
    assert rtn.total == sum(rtn.parts[k] for k in memory.LOWERING_PHASE) < 13 * 1024 ** 3     # was 51.3 GiB
    block = memory.estimate_compile(p, m, build_passes(reg, reg.recipe("quantwams-synthetic").pipeline), cal,
                                    resident="block")
    assert block.parts["working"] < gptq.parts["working"] / 20
    # resident = one compile unit: the paired attn.o group joins video block i and action block i
    unit = [s for s in specs if s.depth == 0]
    assert {s.stream for s in unit} == {"video", "action"}
    assert block.parts["working"] == 4 * sum(s.in_features * s.out_features for s in unit)
    # block-sequential: one compile unit's Hessians alive at a time (Fast-WAM: video block i + action block i)
    from qwc.memory import unit_fqns
    units = unit_fqns(p, m)
    seq = memory.estimate_compile(p, m, build_passes(reg, reg.recipe("quantwams-synthetic").pipeline), cal,
                                  hessian_units=units)
    k = {s.fqn: s.in_features for s in specs}
    assert len(units) == 30 and sorted(f for u in units for f in u) == sorted(k)
    # + GPTQ's three float64 K x K work arrays of the widest input (more than the hook's two transients)
    assert seq.parts["hessians"] == 8 * (max(sum(k[f] ** 2 for f in u) for u in units) + 3 * max(k.values()) ** 2)
    assert seq.parts["hessians"] < gptq.parts["hessians"] / 10
    # gptq{precision=float32}: fp32 Hessians and work arrays, half the bytes
    f32 = memory.estimate_compile(p, m, build_passes(reg, reg.recipe("quantwams-synthetic").pipeline.replace(
        "gptq", "gptq{precision=float32}")), cal, hessian_units=units)
    assert 2 * f32.parts["hessians"] == seq.parts["hessians"]


def test_compile_estimate_counts_one_unit_of_hessians(tmp_path):
    """The manifest's estimate of a block-sequential GPTQ compile counts the largest unit's Hessians, a
    --whole-model one every Linear's."""
    import json
    p = registry().arch("fastwam")
    k = {s.fqn: s.in_features for s in p.candidate_linears(p.build("tiny", device="meta"))}
    args = ["compile", "--quiet", "--calib-size", "2", "--recipe", "gptq-w4a16", "--threads", "1"]
    hess = {}
    for name, extra in (("seq", []), ("whole", ["--whole-model"])):
        assert main(args + extra + ["--out", str(tmp_path / name)]) == 0
        man = json.loads((tmp_path / name / "manifest.json").read_text())
        hess[name] = man["memory_estimate"]["parts"]["hessians"]
    from qwc.memory import unit_fqns
    units = unit_fqns(p, p.build("tiny", device="meta"))
    assert len(units) == 2
    widest = 3 * max(k.values()) ** 2       # GPTQ's three float64 work arrays of the widest input
    assert hess["seq"] == 8 * (max(sum(k[f] ** 2 for f in u) for u in units) + widest)
    assert hess["whole"] == 8 * (sum(v ** 2 for v in k.values()) + widest) > hess["seq"]


def test_cgroup_v2_limit_is_the_tightest_ancestor(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "memory.max").write_text(str(8 << 30))
    (tmp_path / "a" / "memory.current").write_text(str(1 << 30))
    (tmp_path / "a" / "b" / "memory.max").write_text("max")
    (tmp_path / "a" / "b" / "memory.current").write_text(str(1 << 30))
    proc = tmp_path / "cgroup"
    proc.write_text("0::/a/b\n")
    room, where = memory._cgroup_room(str(tmp_path), str(proc))
    assert room == 7 << 30 and "memory.max 8.00 GiB" in where


def test_allocation_failure_is_one_line(tmp_path, monkeypatch, capsys):
    import qwc.compiler

    def boom(*a, **k):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: not enough memory: you "
                           "tried to allocate 88080384000 bytes.")
    monkeypatch.setattr(qwc.compiler, "init_state", boom)
    assert main(["compile", "--quiet", "--recipe", "rtn-w4a4", "--calib-size", "2", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("qwc: error: out of memory: RuntimeError:") and "available on cpu now" in err
    assert len(err.strip().splitlines()) == 1
    # any other RuntimeError is not disguised as memory
    assert not memory.is_allocation_failure(RuntimeError("mat1 and mat2 shapes cannot be multiplied"))


def test_thread_default_and_range():
    assert threads.default_threads(cores=2, load=8.7, current=2) == 1      # this machine, shared by ~8 agents
    assert threads.default_threads(cores=2, load=0.1, current=2) == 2
    assert threads.default_threads(cores=32, load=2.0, current=32) == 4
    assert threads.default_threads(cores=6, load=3.4, current=6) == 3
    assert threads.default_threads(cores=8, load=0.0, current=1) == 1      # OMP_NUM_THREADS=1 is kept
    for bad in (0, -1, 10 ** 6, 1.5, True, "2"):
        with pytest.raises(QwcError, match="threads must be an integer"):
            threads.check_threads(bad)
    before = torch.get_num_threads()
    with threads.torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def _gaussian_trajectory(p, cfg, seed=0):
    g = torch.Generator().manual_seed(seed)
    if p.name == "fastwam":
        return {"id": 0, "seed": seed,
                "video": torch.randn(1, cfg.latent_channels, cfg.latent_frames, cfg.latent_h, cfg.latent_w, generator=g),
                "actions": torch.randn(1, cfg.chunk, cfg.action_size, generator=g),
                "context": torch.randn(1, cfg.text_len, cfg.text_dim, generator=g),
                "proprio": torch.randn(1, cfg.proprio_dim, generator=g)}
    return dict(p.synthetic_calibration_set(p.build("tiny", device="meta"), 1, seed)[0])


@pytest.mark.parametrize("arch", ["fastwam", "lingbot_va"])
def test_synthetic_checkpoint_loads_strictly_with_visible_heavy_channels(arch, tmp_path):
    mk = _script()
    out = str(tmp_path / ("ck.pt" if arch == "fastwam" else "ck"))
    heavy = mk.make(arch, "tiny", out, seed=3, heavy_channels=3, heavy_scale=12.0, shard_gib=1e-4)
    assert os.path.exists(out)
    with pytest.raises(QwcError, match="exists"):
        mk.make(arch, "tiny", out)
    p = registry().arch(arch)
    model = p.load(out, "tiny")
    assert {t.dtype for t in model.parameters()} == {torch.bfloat16}        # the stored dtype is kept
    if arch == "lingbot_va":
        assert len(list((tmp_path / "ck" / "transformer").glob("*.safetensors"))) > 1   # sharded + index
    other = str(tmp_path / ("b.pt" if arch == "fastwam" else "b"))         # deterministic from the seed
    mk.make(arch, "tiny", other, seed=3, heavy_channels=3, heavy_scale=12.0, shard_gib=1e-4)
    again = p.load(other, "tiny")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))
    model = model.float()
    specs = {s.fqn: s for s in p.candidate_linears(model)}
    stats = Calibrator(model, list(specs), lambda f: None, progress=False).run(p, [_gaussian_trajectory(p, model.cfg)])
    roles = ("self_attn.q", "self_attn.k", "self_attn.v", "ffn.0", "cross_attn.q")
    checked = 0
    for prefix, chans in heavy.items():
        for fqn, s in specs.items():
            if not fqn.startswith(prefix) or s.role not in roles:
                continue
            e = torch.stack([stats.energy[c] for c in stats.contexts(fqn)]).sum(0).sum(0)
            top = set(torch.topk(e, len(chans)).indices.tolist())
            assert top == set(chans), (fqn, sorted(top), chans)
            checked += 1
    assert checked == len(heavy) * len(roles)


def test_fastwam_loader_maps_and_refuses_a_flipped_byte(tmp_path):
    mk = _script()
    out = tmp_path / "ck.pt"
    mk.make("fastwam", "tiny", str(out), seed=1)
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.pt"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="CRC|corrupt"):
        registry().arch("fastwam").load(str(bad), "tiny")


@pytest.mark.parametrize("arch", ["fastwam", "lingbot_va"])
def test_recording_bytes_match_the_recorded_calls(arch):
    """ArchPlugin.recording_bytes (the estimate's recording term) against the bytes a recording of the policy on
    the calibration trajectories keeps (each distinct stored tensor once, packed K/V slots included)."""
    from qwc.replay import _leaves, record_calls
    p = registry().arch(arch)
    m = p.build("tiny", seed=0)
    cal = calibration_for(p, m, 2, 0)
    with torch.no_grad(), record_calls(m, p.modes(m), None, p) as calls:
        for t in cal:
            p.policy(m, p.trajectory_obs(t))
    seen, kept = set(), 0      # each distinct stored tensor once (a copy of an unchanged input shares its bytes)
    for c in calls:
        for a in _leaves(c.args):
            for t in ([a.slots, a.mask] if hasattr(a, "slots") else [a]):
                key = isinstance(t, torch.Tensor) and (t.dtype, tuple(t.shape), t.numpy().tobytes())
                if key and key not in seen:
                    seen.add(key)
                    kept += t.numel() * t.element_size()
    declared = sum(p.recording_bytes(m, t, torch.float32) for t in cal)
    assert kept <= declared <= 1.05 * kept, (kept, declared)     # the masks of equal content counted apart


def test_estimate_counts_one_emulation_of_stored_tensors():
    """The schedule's emulated models (qwc.emulation) hold the candidates' stored tensors once, a bounded cache of
    decoded layers and one layer decoding at a time: not 4 bytes per weight and model; with block offloading the
    stored tensors are on the host."""
    from qwc.emulation import DEFAULT_DECODED_CACHE_BYTES
    from qwc.pipeline import build_passes
    p, reg = registry().arch("fastwam"), registry()
    m = p.build("full", device="meta")
    cal = calibration_for(p, m, 2, 0)
    passes = build_passes(reg, reg.recipe("quantwams-synthetic").pipeline)
    specs = p.candidate_linears(m)
    cand = sum(s.in_features * s.out_features for s in specs)
    largest = max(s.in_features * s.out_features for s in specs)
    cpu = memory.estimate_compile(p, m, passes, cal, storage_dtype=torch.bfloat16)
    stored = int(cand * 4.5 / 8) + memory.LOWERING_BYTES_PER_WEIGHT * largest
    decoded = DEFAULT_DECODED_CACHE_BYTES + 8 * largest
    assert cpu.parts["emulated"] == stored + decoded < 4 * cand / 3     # was 3 x 4 x cand (25.5 GiB)
    gpu = memory.estimate_compile(p, m, passes, cal, "cuda", storage_dtype=torch.bfloat16, offload="blocks")
    assert gpu.parts["emulated"] == decoded and gpu.host_parts["emulated"] == stored
    rtn = memory.estimate_compile(p, m, build_passes(reg, reg.recipe("rtn-w4a4").pipeline), cal)
    assert rtn.parts["emulated"] == 0 and rtn.parts["recording"] == 0 < cpu.parts["recording"]
