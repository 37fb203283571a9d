"""The calibration recording kept on the host (a GPU compile's: qwc.replay's placement, qwc.blockcache's onloader),
forced here on the CPU ("cpu" placement while the calls run on "cpu"): every recorded tensor is a copy, the calls
are brought back one at a time (the onloader's copies alive at once are one call's), and the statistics, the plan
and the packed weights equal the recording kept where the calls ran, bit for bit (Fast-WAM and LingBot-VA tiny,
the block-cached sweep and the snapshot replays of the schedule's synthetic profile)."""
from dataclasses import dataclass

import pytest
import torch

from qwc.blockcache import _storage_key, recorded_storages
from qwc.compiler import init_state
from qwc.lowering import lower
from qwc.pipeline import Pass, PassManager, build_passes
from qwc.plugins import registry
from qwc.replay import SnapshotStore, _leaves, record_calls

PIPELINE = "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth"


@dataclass(frozen=True)
class Grab(Pass):
    name = "grab"
    requires = ("formats",)
    scope = "block"

    def run(self, state):
        state.cache.setdefault("grabbed", []).append(state.calibrate(hessian_for=state.layer_names()))


def _equal(a, b):
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def _run(p, model, cal, on_host, pipeline=PIPELINE, grab=True):
    passes = build_passes(registry(), pipeline) + ([Grab()] if grab else [])
    st = init_state(p, model, "t", [q.spec() for q in passes], cal, 0, False)
    st.recording_on_host = on_host
    rec = st.recording()
    PassManager(passes).run(st)
    return st, rec


def _call_bytes(c) -> int:
    """Bytes of the plain tensors of one recorded call's arguments (what the onloader brings for it)."""
    seen = {}
    for t in _leaves(c.args):
        if isinstance(t, torch.Tensor):
            seen[id(t)] = t.numel() * t.element_size()
    return sum(seen.values())


@pytest.fixture(scope="module", params=["fastwam", "lingbot_va"])
def tiny(request):
    p = registry().arch(request.param)
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    return p, model, p.calibration_set(model, 1, 0)


def test_host_recording_equals_the_device_recording(tiny):
    p, model, cal = tiny
    dev, rec_dev = _run(p, model, cal, on_host=False)
    host, rec_host = _run(p, model, cal, on_host=True)
    assert all(c.device is None for c in rec_dev.calls) and all(c.device == "cpu" for c in rec_host.calls)
    # every recorded tensor of the host recording is its own copy: no storage shared with the device recording's
    # (which references no live model tensor either) and the same values
    shared = recorded_storages(rec_host.calls) & recorded_storages(rec_dev.calls)
    assert shared <= {("cpu", 0)}     # (empty tensors: LingBot-VA's first chunk has no valid slot)
    for a, b in zip(rec_dev.calls, rec_host.calls):
        assert _equal(a.snapshot(), b.snapshot())
    for x, y in zip(dev.cache["grabbed"], host.cache["grabbed"]):
        assert _equal(x.__dict__, y.__dict__)
    assert dev.plan.to_json() == host.plan.to_json()
    la, lb = lower(dev), lower(host)
    assert sorted(la) == sorted(lb) and all(torch.equal(la[k], lb[k]) for k in la)
    # the onloader: no copies for the device recording; for the host one copies of the recorded tensors, at most
    # one call's alive at once (a call's plain tensor arguments; packed leaves bring one layer themselves)
    (sd,), (sh,) = dev.block_stats, host.block_stats
    assert sd["recording_copies"] == 0 and sd["recording_peak_bytes"] == 0
    assert sh["recording_copies"] > 0
    assert 0 < sh["recording_peak_bytes"] <= max(_call_bytes(c) for c in rec_host.calls)
    # the stored carries keep the host tensors by reference: no more carry bytes than with the device recording
    assert sh["peak_memory_bytes"] == sd["peak_memory_bytes"] and sh["carries_spilled"] == sd["carries_spilled"] == 0


def test_host_recording_schedule_replays_identical():
    """sched-synthetic's profile replays the recorded calls as snapshots (one call brought back per branch)."""
    p = registry().arch("lingbot_va")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = p.calibration_set(model, 1, 0)
    pipe = "assign_formats{w=nvfp4,a=nvfp4},schedule{method=synthetic}"
    dev, _ = _run(p, model, cal, on_host=False, pipeline=pipe, grab=False)
    host, _ = _run(p, model, cal, on_host=True, pipeline=pipe, grab=False)
    assert dev.plan.to_json() == host.plan.to_json()


def test_snapshot_store_placement_copies_once():
    """A placed store copies each (tensor, version) once onto the placement and a shared packed leaf once; the
    call's snapshot is a private copy on the call's device."""
    p = registry().arch("lingbot_va")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    obs = p.trajectory_obs(p.calibration_set(model, 1, 0)[0])
    with torch.no_grad(), record_calls(model, p.modes(model), None, p, placement="cpu") as calls:
        p.policy(model, obs)
    ctx = {_storage_key(c.args[2]) for c in calls}
    assert len(ctx) == 1              # the rollout's one text context: one host copy for every call
    snap = calls[0].snapshot()
    assert _storage_key(snap[2]) not in ctx and torch.equal(snap[2], calls[0].args[2])
    store = SnapshotStore("cpu")
    t = torch.arange(6.0)
    a, b = store.copy((t,)), store.copy((t,))
    assert a[0] is b[0] and a[0] is not t and store.placed_bytes == 24
    t.add_(1)                          # a new version: a new copy
    assert torch.equal(store.copy((t,))[0], t) and store.placed_bytes == 48


def test_estimate_keeps_the_recording_on_the_host_on_cuda():
    """A GPU compile's estimate counts the recording on the host and one trajectory's (a bound on one call) on the
    device; a CPU compile's, all of it where it runs."""
    from qwc import memory
    from qwc.pipeline import build_passes
    reg = registry()
    p = reg.arch("lingbot_va")
    m = p.build("full", device="meta")
    cal = p.calibration_set(m, 3, 0)
    passes = build_passes(reg, reg.recipe("quantwams-synthetic").pipeline)
    per = [p.recording_bytes(m, t, torch.bfloat16) for t in cal]
    gpu = memory.estimate_compile(p, m, passes, cal, "cuda", storage_dtype=torch.bfloat16, offload="blocks")
    assert gpu.host_parts["recording"] == sum(per) and gpu.parts["recording"] == max(per) < sum(per)
    cpu = memory.estimate_compile(p, m, passes, cal, storage_dtype=torch.bfloat16)
    assert cpu.parts["recording"] == sum(p.recording_bytes(m, t, torch.float32) for t in cal)
    assert "recording" not in cpu.host_parts
    assert gpu.host_total >= sum(gpu.host_parts[k] for k in memory.PASSES_PHASE if k in gpu.host_parts)


def test_host_arena_views():
    """HostArena (the pinned chunks of a GPU compile's host recording; unpinned here): contiguous aligned views
    that never overlap, a tensor larger than a chunk in a chunk of its own, first fit in the chunks with room."""
    from qwc.replay import HostArena
    a = HostArena(pin=False, chunk_bytes=1024)
    x = a.empty((10, 3), torch.float32)        # 120 -> 128 bytes
    y = a.empty((5,), torch.bfloat16)
    big = a.empty((300,), torch.float32)       # 1200 bytes: its own chunk
    z = a.empty((0,), torch.float32)
    w = a.empty((150,), torch.float32)         # 600 bytes: fits the first chunk's rest (768)
    assert a.bytes == 1024 + 1216 and len(a._chunks) == 2
    for t in (x, y, big, w):
        assert t.is_contiguous() and t.data_ptr() % HostArena.ALIGN == 0
    x.fill_(1.0), y.fill_(2.0), big.fill_(3.0), w.fill_(4.0)
    assert bool((x == 1).all() and (y == 2).all() and (big == 3).all() and (w == 4).all()) and z.numel() == 0


def test_snapshot_store_replaces_a_freed_tensors_entry():
    """A stale entry (a freed tensor whose id and version a live input reuses) is replaced by the live input's copy,
    so the next calls share it: before, every later call of the input made its own copy (what the push2d Fast-WAM
    recording below showed inside pytest: 11 copies of the video K/V for 2 trajectories)."""
    import weakref
    store = SnapshotStore()
    t = torch.arange(4.0)
    dead = torch.zeros(1)
    ref = weakref.ref(dead)
    del dead
    assert ref() is None
    store._copies[(id(t), t._version)] = (ref, torch.zeros(4))
    a, b, c = store.copy((t,)), store.copy((t,)), store.copy((t,))
    assert torch.equal(a[0], t) and a[0] is not t and b[0] is a[0] and c[0] is a[0]


def test_recording_keeps_one_video_kv_per_trajectory():
    """Fast-WAM on its push2d D_cal: the recorded action calls of a trajectory share one copy of its video K/V."""
    from qwc.benchmark import calibration_for
    p = registry().arch("fastwam")
    m = p.build("tiny", seed=0)
    cal = calibration_for(p, m, 2, 0)
    with torch.no_grad(), record_calls(m, p.modes(m), None, p) as calls:
        for t in cal:
            p.policy(m, p.trajectory_obs(t))
    kvs = {c.args[2].untyped_storage().data_ptr() for c in calls if c.mode == "action_denoise"}
    assert len(kvs) == len(cal) == 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("arch", ["fastwam", "lingbot_va"])
def test_cuda_host_recording_gives_the_same_artifact(tmp_path, monkeypatch, arch):
    """On a GPU: a compile with the recording in pinned host chunks (the default) and one with it on the GPU give the
    same plan.json and weights.safetensors (a GPU's kernels are deterministic for these shapes: the two compiles
    differ only in where the recorded tensors wait between their calls)."""
    import qwc.compiler as compiler
    from helpers import compile_tiny
    host = compile_tiny(tmp_path, "quantwams-synthetic", name="host", arch=arch, device="cuda")
    orig = compiler.init_state

    def on_device(*a, **k):
        st = orig(*a, **k)
        st.recording_on_host = False
        return st
    monkeypatch.setattr(compiler, "init_state", on_device)
    dev = compile_tiny(tmp_path, "quantwams-synthetic", name="dev", arch=arch, device="cuda")
    for f in ("plan.json", "weights.safetensors"):
        assert (host.path / f).read_bytes() == (dev.path / f).read_bytes(), f
