"""Sequential block onloading (qwc.offload) without CUDA: the same hooks with a stand-in "device" copy (a recording
clone on the CPU). Residency stays bounded, every offloaded leaf runs on its device copy, forwards and gradients are
bit-identical to the plain model's, writes to a weight reach the master, and a whole compile through the offloader
writes the same bytes as one without it."""
import functools
import json

import pytest
import torch

from qwc import gradients, runtime
from qwc.arch import BlockDecl
from qwc.contract import check_structure
from qwc.errors import PluginError, QwcError
from qwc.offload import (BlockOffloader, block_module_path, block_module_violations, offloaded_leaves,
                         partition_bytes, resolve_offload)
from qwc.plugins import registry

ARCHS = ("fastwam", "lingbot_va")


class Recorder:
    """The stand-in device: ``move`` clones and remembers which copies are device copies; residency events are
    replayed to check the bound at every instant."""

    def __init__(self):
        self.copies: set[int] = set()
        self.keep: list = []
        self.resident: set[int] = set()
        self.inflight: set[int] = set()
        self.peak_resident = self.peak_total = 0

    def move(self, t):
        c = t.detach().clone()
        self.copies.add(c.data_ptr())
        self.keep.append(c)         # ids stay unique while the test runs
        return c

    def event(self, kind, i):
        if kind == "prefetch":
            self.inflight.add(i)
        elif kind == "load":
            self.inflight.discard(i)
            self.resident.add(i)
        elif kind == "evict":
            self.resident.discard(i)
        elif kind == "drop":
            self.inflight.discard(i)
        self.peak_resident = max(self.peak_resident, len(self.resident))
        self.peak_total = max(self.peak_total, len(self.resident) + len(self.inflight))


def _model(arch):
    p = registry().arch(arch)
    m = p.build("tiny", seed=3)
    m.requires_grad_(False)
    return p, m


def _offloader(p, m, rec, **kw):
    return BlockOffloader(m, p.blocks(m), "cpu", move=rec.move, on_event=rec.event, **kw).install()


def _run_modes(p, m):
    outs = []
    with torch.no_grad():
        for md in p.modes(m):
            args = p.example_inputs(m, md.name, seed=1)
            with runtime.step_context(md.name, md.stream, 0):
                outs.append(getattr(m, md.method)(*args))
    return outs


def _flat(x):
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, (tuple, list)):
        return [t for v in x for t in _flat(v)]
    return []


def _assert_identical(a, b):
    fa, fb = _flat(a), _flat(b)
    assert len(fa) == len(fb) and fa
    for x, y in zip(fa, fb):
        assert x.dtype == y.dtype and torch.equal(x, y)


def test_resolve_offload():
    assert resolve_offload("auto", torch.device("cpu")) == "none"
    assert resolve_offload("none", torch.device("cpu")) == "none"
    with pytest.raises(QwcError, match="GPU"):
        resolve_offload("blocks", torch.device("cpu"))
    with pytest.raises(QwcError, match="unknown offload"):
        resolve_offload("disk", torch.device("cpu"))
    with pytest.raises(QwcError, match="CUDA"):
        BlockOffloader(torch.nn.Linear(2, 2), [], "cpu")        # no stand-in: a real device is required


@pytest.mark.parametrize("arch", ARCHS)
def test_block_modules_and_partition(arch):
    p, m = _model(arch)
    blocks = p.blocks(m)
    paths = [block_module_path(b) for b in blocks]
    want = ([f"mot.mixtures.{s}.blocks.{i}" for s in ("video", "action") for i in range(m.cfg.num_layers)]
            if arch == "fastwam" else [f"blocks.{i}" for i in range(m.cfg.num_layers)])
    assert paths == want and not list(block_module_violations(m, blocks))
    stay, per_block = partition_bytes(m, paths)
    total = sum(t.numel() * t.element_size() for t in list(m.parameters()) + list(m.buffers()))
    assert stay + sum(per_block) == total and min(per_block) > 0
    # a block's own tensors (Fast-WAM's modulation, LingBot-VA's scale_shift_table) stay on the device: no hook
    # could onload them (the block's methods read them without a module call)
    blk = m.get_submodule(paths[0])
    assert all(t is not None for t in blk._parameters.values()) and blk not in offloaded_leaves(blk)


def test_block_module_violations_are_named():
    p, m = _model("lingbot_va")
    good = p.blocks(m)
    bad = [BlockDecl(good[0].name, good[0].fqns, module="blocks.7"),
           BlockDecl(good[1].name, good[1].fqns, module="blocks.0.attn1")]
    msgs = list(block_module_violations(m, bad))
    assert any("'blocks.7' does not exist" in s for s in msgs)
    assert any("does not hold its Linear" in s for s in msgs)
    mixed = [BlockDecl("both", good[0].fqns + good[1].fqns)]      # common prefix "blocks": the whole stack
    assert list(block_module_violations(m, mixed + [BlockDecl("b1", good[1].fqns)]))
    with pytest.raises(PluginError, match="overlapping"):
        BlockOffloader(m, mixed + [BlockDecl("b1", good[1].fqns)], "cpu", move=lambda t: t.clone())

    class Bad(type(p)):
        def blocks(self, model):
            return [BlockDecl(b.name, b.fqns, module="blocks") for b in super().blocks(model)]
    report = check_structure(Bad(), p.build("tiny", device="meta"))
    assert any(v.hook == "blocks" and "overlapping" in v.message for v in report.violations)


@pytest.mark.parametrize("arch", ARCHS)
def test_forward_bit_identical_and_bounded(arch):
    p, m = _model(arch)
    ref = _run_modes(p, m)
    masters = {id(t) for t in list(m.parameters()) + list(m.buffers())}
    rec = Recorder()
    off = _offloader(p, m, rec)
    seen = []

    def probe(mod, args):       # runs after the offloader's pre-hook: the leaf holds device copies now
        for t in list(mod._parameters.values()) + list(mod._buffers.values()):
            if t is not None:
                assert t.data_ptr() in rec.copies, f"{type(mod).__name__} runs on a master, not its device copy"
        seen.append(mod)
    leaves = [leaf for path in off.paths for leaf in offloaded_leaves(m.get_submodule(path))]
    handles = [leaf.register_forward_pre_hook(probe) for leaf in leaves]
    try:
        out = _run_modes(p, m)
        _assert_identical(out, ref)
        # a policy call (every mode, every step) as well
        obs = p.trajectory_obs(p.calibration_set(m, 1, 0)[0])
        got = p.policy(m, obs)
    finally:
        for h in handles:
            h.remove()
        off.remove()
    assert torch.equal(got, p.policy(m, obs))
    assert {id(x) for x in seen} >= {id(x) for x in leaves if any(True for _ in x.parameters())}
    # after every call the module holds its masters again
    assert {id(t) for t in list(m.parameters()) + list(m.buffers())} == masters
    assert rec.peak_resident <= 2 and rec.peak_total <= 3
    assert off.stats.peak_blocks <= 3 and off.stats.prefetch_used > 0


@pytest.mark.parametrize("arch", ARCHS)
def test_gradients_bit_identical_under_checkpointing(arch):
    """The co-training gradients with checkpointed blocks: the backward recomputes each block, and the hooks onload
    it there too (the learned backward order prefetches in reverse)."""
    p, m = _model(arch)
    cal = p.calibration_set(m, 2, 0)
    fqns = [s.fqn for s in p.candidate_linears(m)]
    run = functools.partial(gradients.collect, p, m, cal, fqns, seed=5, progress=False, checkpoint=True)
    ref = run()
    rec = Recorder()
    off = _offloader(p, m, rec)
    try:
        got = run()
    finally:
        off.remove()
    for st in ref.traj:
        for f in fqns:
            assert torch.equal(ref.traj[st][f], got.traj[st][f]), (st, f)
    for f in fqns:
        assert torch.equal(ref.sumsq[f], got.sumsq[f])
    assert ref.losses == got.losses
    assert rec.peak_resident <= 2 and rec.peak_total <= 3


def test_writes_reach_the_master():
    """A pass that writes a weight between forwards (in place, or a new tensor) changes the model: the next
    offloaded forward sees it, and the plain model afterwards holds it."""
    p, m = _model("fastwam")
    fqn = p.blocks(m)[1].fqns[0]
    plain = _model("fastwam")[1]
    rec = Recorder()
    off = _offloader(p, m, rec)
    try:
        _run_modes(p, m)                        # blocks resident with copies of the old weights
        lin = m.get_submodule(fqn)
        assert lin.weight.data_ptr() not in rec.copies     # between forwards the module holds its master
        with torch.no_grad():
            lin.weight.mul_(0.5)                    # in place: the version counter tells the stale copy
            plain.get_submodule(fqn).weight.mul_(0.5)
        _assert_identical(_run_modes(p, m), _run_modes(p, plain))
        lin.bias = torch.nn.Parameter(lin.bias.detach() + 1.0, requires_grad=False)   # a new tensor
        plain.get_submodule(fqn).bias = torch.nn.Parameter(plain.get_submodule(fqn).bias.detach() + 1.0,
                                                           requires_grad=False)
        _assert_identical(_run_modes(p, m), _run_modes(p, plain))
    finally:
        off.remove()
    assert torch.equal(m.get_submodule(fqn).weight, plain.get_submodule(fqn).weight)


def test_masters_restored_when_a_forward_raises():
    p, m = _model("lingbot_va")
    rec = Recorder()
    off = _offloader(p, m, rec)
    lin = m.get_submodule(p.blocks(m)[0].fqns[0])
    master = lin.weight

    def boom(mod, args, out):
        raise RuntimeError("stop here")
    h = lin.register_forward_hook(boom)
    try:
        with pytest.raises(RuntimeError, match="stop here"):
            _run_modes(p, m)
        assert lin.weight is master
    finally:
        h.remove()
        off.remove()


PIPELINE = ("assign_formats{w=nvfp4,a=nvfp4},rotate,gptq,"
            "schedule{method=synthetic}")


@pytest.mark.parametrize("block_inputs", ["quantized"])
def test_compile_through_the_offloader_writes_the_same_bytes(tmp_path, monkeypatch, block_inputs):
    """A CPU compile whose model runs through the offloader's hooks (stand-in device): calibration replays, the
    co-training gradients, the quantized block swaps and the schedule's emulated model all run on device copies;
    the plan and the weights are byte-identical to the plain compile's."""
    import qwc
    from qwc import compiler
    from helpers import tiny_checkpoint
    ckpt = tiny_checkpoint(tmp_path)
    kw = dict(arch="fastwam", config="tiny", checkpoint=str(ckpt), pipeline=PIPELINE, progress=False, calib_size=2,
              device="cpu", block_inputs=block_inputs)
    plain = qwc.compile(out=tmp_path / "plain", **kw)
    made = []

    class StandIn(BlockOffloader):
        def __init__(self, model, blocks, device, **k):
            rec = Recorder()
            super().__init__(model, blocks, "cpu", move=rec.move, on_event=rec.event, **k)
            made.append((self, rec))
    monkeypatch.setattr(compiler, "BlockOffloader", StandIn)
    monkeypatch.setattr(compiler, "resolve_offload", lambda choice, dev: "blocks")
    got = qwc.compile(out=tmp_path / "offloaded", **kw)
    for name in ("plan.json", "weights.safetensors"):
        assert (plain.path / name).read_bytes() == (got.path / name).read_bytes(), name
    (off, rec), = made
    assert rec.peak_resident <= 2 and rec.peak_total <= 3 and off.stats.tensor_copies > 0
    manifest = json.loads((got.path / "manifest.json").read_text())
    assert manifest["offload"]["mode"] == "blocks" and manifest["offload"]["stats"]["block_loads"] > 0
    assert json.loads((plain.path / "manifest.json").read_text())["offload"] == {"mode": "none"}


def test_memory_estimate_counts_blocks_on_the_device():
    """A CUDA compile with offload "blocks": the device holds the non-block tensors plus resident + prefetch of
    the largest block, the host the whole model (full Fast-WAM, shapes only on the meta device)."""
    from qwc.memory import estimate_compile, model_bytes
    from qwc.offload import DEFAULT_PREFETCH, DEFAULT_RESIDENT
    from qwc.plugins import registry as reg
    p = reg().arch("fastwam")
    meta = p.build("full", device="meta")
    passes = [type("P", (), {"name": "gptq"})()]
    cal = [{"video": torch.zeros(1, 16, 5, 8, 8)}]
    whole = estimate_compile(p, meta, passes, cal, "cuda", resident="block")
    off = estimate_compile(p, meta, passes, cal, "cuda", resident="block", offload="blocks")
    stay, per_block = partition_bytes(meta, [block_module_path(b) for b in p.blocks(meta)])
    assert whole.parts["model"] == model_bytes(meta) == stay + sum(per_block)
    assert off.parts["model"] == stay + (DEFAULT_RESIDENT + DEFAULT_PREFETCH) * max(per_block)
    assert off.parts["model"] < 0.2 * whole.parts["model"]
    assert off.host_parts["model"] == whole.host_parts["model"] == model_bytes(meta)
