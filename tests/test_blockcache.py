"""Block-boundary caching of calibration inputs (qwc.blockcache): the cached block inputs give the statistics of the
replayed calls bit for bit (Fast-WAM and LingBot-VA, FP and quantized block inputs), the number of block steps is
what the module says, the bounded store spills and cleans up, and the contract refuses a block program that is not
the mode's method."""
from dataclasses import dataclass

import pytest
import torch

from qwc.arch import BlockProgram
from qwc.blockcache import BlockInputStore
from qwc.compiler import init_state
from qwc.contract import ContractError, check_contract, require_contract
from qwc.lowering import lower
from qwc.pipeline import Pass, PassManager, build_passes
from qwc.plugins import registry

PIPELINE = "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth"      # rotate: no calibration; smooth: one per unit


@dataclass(frozen=True)
class Grab(Pass):
    """Keeps every unit's statistics (with Hessians, as gptq asks for them): a second calibration per unit."""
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


def _run(p, model, cal, block_inputs, cache_blocks, budget=None, spill_dir=None):
    passes = build_passes(registry(), PIPELINE) + [Grab()]
    st = init_state(p, model, "t", [q.spec() for q in passes], cal, 0, False, block_inputs=block_inputs)
    st.cache_blocks = cache_blocks
    if budget is not None:
        st.block_cache_bytes, st.spill_dir = budget, spill_dir
    PassManager(passes).run(st)
    return st


@pytest.fixture(scope="module", params=["fastwam", "lingbot_va"])
def tiny(request):
    p = registry().arch(request.param)
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    return p, model, p.calibration_set(model, 1, 0)


@pytest.mark.parametrize("block_inputs", ["fp", "quantized"])
def test_cached_block_inputs_equal_the_replayed_calls(tiny, block_inputs):
    p, model, cal = tiny
    replayed = _run(p, model, cal, block_inputs, cache_blocks=False)
    cached = _run(p, model, cal, block_inputs, cache_blocks=True)
    a, b = replayed.cache["grabbed"], cached.cache["grabbed"]
    assert len(a) == len(b) == len(cached.units) == 2
    for x, y in zip(a, b):          # energies, per-step sums, absmax, Hessians: bit for bit
        assert _equal(x.__dict__, y.__dict__)
    la, lb = lower(replayed), lower(cached)
    assert replayed.plan.to_json() == cached.plan.to_json()
    assert sorted(la) == sorted(lb) and all(torch.equal(la[k], lb[k]) for k in la)
    assert not replayed.block_stats and len(cached.block_stats) == 1     # one sweep (rotate, smooth, grab)
    # the block steps run: every calibration (smooth, grab: 2 per unit) runs each call's steps of the unit once;
    # with quantized inputs the boundary then moves past unit 0's steps once per call; with FP inputs that carry
    # came with unit 0's first calibration
    rec = cached.cache.get("calib_recording") or cached.recording()
    steps = sum(len(prog.blocks) for c in rec.calls for prog in [p.block_program(model, c.mode)])
    unit0 = sum(1 for c in rec.calls for bs in p.block_program(model, c.mode).blocks
                if set(cached.units[0].fqns) & {f for b in p.blocks(model) if b.name in bs for f in b.fqns})
    s = cached.block_stats[0]
    assert s["calls"] == len(rec.calls) and s["enters"] == len(rec.calls)
    assert s["steps_run"] == 2 * steps + (unit0 if block_inputs == "quantized" else 0)
    assert s["carries_spilled"] == 0


def test_spilled_block_inputs_give_the_same_statistics_and_are_removed(tmp_path):
    p = registry().arch("fastwam")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = p.calibration_set(model, 1, 0)
    mem = _run(p, model, cal, "quantized", True)
    disk = _run(p, model, cal, "quantized", True, budget=0, spill_dir=str(tmp_path))
    assert disk.block_stats[0]["carries_spilled"] > 0 and disk.block_stats[0]["peak_memory_bytes"] == 0
    assert all(_equal(x.__dict__, y.__dict__) for x, y in zip(mem.cache["grabbed"], disk.cache["grabbed"]))
    assert list(tmp_path.iterdir()) == []          # the spill directory is gone with the sweep


def test_store_spills_over_its_budget_and_cleans_up(tmp_path):
    ext = torch.arange(6.0)
    small, big = torch.ones(4), torch.arange(1000.0)
    with BlockInputStore(budget=100, spill_dir=tmp_path, external={("cpu", ext.untyped_storage().data_ptr())}) as s:
        s.put("a", (small, ext, 3))                 # 16 bytes: in memory; the recording's tensor is not counted
        assert s.bytes == 16 and s.spilled == 0
        s.put("b", {"x": big[10:20], "y": [big, ext]})    # over the budget: to disk
        assert s.spilled == 1 and s.bytes == 16
        (d,) = tmp_path.iterdir()
        assert len(list(d.iterdir())) == 1
        got = s.get("b")
        assert torch.equal(got["x"], big[10:20]) and torch.equal(got["y"][0], big) and got["y"][1] is ext
        a = s.get("a")
        assert a[0] is small and a[1] is ext and a[2] == 3
        s.put("b", (small,))                        # replaced: the file goes, the entry fits in memory now
        assert list(d.iterdir()) == [] and s.bytes == 16 and len(s) == 2   # one storage of two entries: once
        s.put("c", (big,))
        assert len(list(d.iterdir())) == 1
        s.pop("a")
        assert s.bytes == 16                        # still held by "b"
        s.pop("b")
        assert s.bytes == 0
    assert not d.exists()
    with pytest.raises(ValueError, match="budget"):
        BlockInputStore(budget=-1)


class _SkippingPlugin(type(registry().arch("fastwam"))):
    """Fast-WAM whose action program forgets the video K/V of the layer (a program that is not the method)."""

    def block_program(self, model, mode):
        prog = super().block_program(model, mode)
        if mode != "action_denoise":
            return prog

        def step(i, c):
            x, e, cos, sin, kv, actx = c
            return (model.action_block(i, x, e, cos, sin, torch.zeros_like(kv), actx), *c[1:])
        return BlockProgram(prog.enter, step, prog.blocks)


class _MislabelledPlugin(type(registry().arch("fastwam"))):
    """Fast-WAM whose video program declares block 1 for step 0."""

    def block_program(self, model, mode):
        prog = super().block_program(model, mode)
        if mode != "video_prefill":
            return prog
        return BlockProgram(prog.enter, prog.step, tuple(reversed(prog.blocks)))


@pytest.mark.parametrize("plugin, message", [(_SkippingPlugin(), "differs from the method's"),
                                             (_MislabelledPlugin(), "which declares blocks")])
def test_contract_refuses_a_block_program_that_is_not_the_method(plugin, message):
    model = plugin.build("tiny", seed=0)
    model.requires_grad_(False)
    cal = plugin.calibration_set(model, 1, 0)
    report = check_contract(plugin, model, cal, thorough=False)
    bad = [v for v in report.violations if v.hook == "block_program"]
    assert bad and all(message in str(v) for v in bad[:1]), report.text()
    with pytest.raises(ContractError, match="block_program"):
        require_contract(plugin, model, cal)
    good = registry().arch("fastwam")
    assert "block_program" in check_contract(good, model, cal, thorough=False).checked
