"""Block-sequential compilation: declared blocks and compile units, one unit's statistics alive at a time, results
equal to a whole-model calibration, FP vs quantized block inputs, no weight copies, packed LingBot-VA recordings."""
import itertools
from dataclasses import dataclass

import pytest
import torch

from qwc.arch import BlockDecl, compile_units, validate_blocks
from qwc.compiler import init_state
from qwc.errors import PluginError
from qwc.lowering import lower
from qwc.pipeline import Pass, PassManager, build_passes
from qwc.plugins import registry
from qwc.replay import record_calls
from qwc import runtime
from qwc.benchmark import calibration_for

PIPELINE = "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth,outliers{bootstrap=4}"


@dataclass(frozen=True)
class HessianProbe(Pass):
    """Collects the full Hessian of every Linear of the unit it runs on (as gptq does), keeps nothing."""
    name = "hessian_probe"
    requires = ("formats",)
    scope = "block"

    def run(self, state):
        stats = state.calibrate(hessian_for=state.layer_names())
        assert sorted(stats.hessian) == sorted(state.layer_names())


@pytest.fixture(scope="module")
def fastwam_tiny():
    p = registry().arch("fastwam")
    model = p.build("tiny", seed=0)
    model.requires_grad_(False)
    return p, model, calibration_for(p, model, 2, 0)


def _compile(p, model, cal, passes=None, **kw):
    passes = passes or build_passes(registry(), PIPELINE)
    st = init_state(p, model, "t", [q.spec() for q in passes], cal, 0, False, **kw)
    PassManager(passes).run(st)
    return st


@pytest.fixture(scope="module")
def fp_state(fastwam_tiny):
    p, model, cal = fastwam_tiny
    before = {k: v.clone() for k, v in model.state_dict().items()}
    return _compile(p, model, cal), before


def test_fastwam_units_join_the_experts_blocks_of_one_depth(fastwam_tiny):
    p, model, _ = fastwam_tiny
    blocks = p.blocks(model)
    linears = {s.fqn: s for s in p.candidate_linears(model)}
    validate_blocks(blocks, linears)
    assert [b.name for b in blocks] == ["video.blocks.0", "video.blocks.1", "action.blocks.0", "action.blocks.1"]
    units = compile_units(blocks, p.groups(model))       # the paired attn.o group spans video i and action i
    assert [u.name for u in units] == ["video.blocks.0+action.blocks.0", "video.blocks.1+action.blocks.1"]
    assert sorted(f for u in units for f in u.fqns) == sorted(linears)
    # pooling across depth spans every block: one unit
    assert len(compile_units(blocks, p.groups(model, exchangeable_depth=True))) == 1


def test_block_declarations_are_validated(fastwam_tiny):
    p, model, _ = fastwam_tiny
    linears = {s.fqn: s for s in p.candidate_linears(model)}
    blocks = p.blocks(model)
    with pytest.raises(PluginError, match="belong to no block"):
        validate_blocks(blocks[:-1], linears)
    with pytest.raises(PluginError, match="is in two blocks"):
        validate_blocks(blocks + [BlockDecl("again", blocks[0].fqns[:1])], linears)
    with pytest.raises(PluginError, match="is not a candidate Linear"):
        validate_blocks(blocks + [BlockDecl("x", ("mot.nope",))], linears)


def test_one_unit_of_hessians_alive(fastwam_tiny):
    p, model, cal = fastwam_tiny
    passes = build_passes(registry(), "assign_formats") + [HessianProbe()]
    seq = _compile(p, model, cal, passes)
    assert [len(u.fqns) for u in seq.units] == [20, 20]
    assert seq.hessians.peak == 20 and seq.hessians.alive == 0
    whole = _compile(p, model, cal, passes, sequential=False)
    assert whole.hessians.peak == 40                     # the instrument sees every Linear's Hessian at once


def test_sequential_results_equal_whole_model(fastwam_tiny, fp_state):
    p, model, cal = fastwam_tiny
    seq, before = fp_state
    whole = _compile(p, model, cal, sequential=False)
    a, b = lower(seq), lower(whole)
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert seq.plan.to_json() == whole.plan.to_json()
    # the FP model is untouched: no pass wrote into the weights the layers started from (no copy was made)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert all(type(model.get_submodule(f)) is torch.nn.Linear for f in seq.plan.layers)


def test_quantized_block_inputs_change_only_the_later_units(fastwam_tiny, fp_state):
    p, model, cal = fastwam_tiny
    fp = lower(fp_state[0])
    q_state = _compile(p, model, cal, block_inputs="quantized")
    q = lower(q_state)
    first, second = (set(u.fqns) for u in q_state.units)
    owner = {k: k.rsplit(".", 1)[0] for k in fp}
    keys = [k for k in fp if owner[k] in first | second]
    assert all(torch.equal(fp[k], q[k]) for k in keys if owner[k] in first)    # unit 0 sees the model's inputs
    assert not all(torch.equal(fp[k], q[k]) for k in keys if owner[k] in second)
    # the Linears swapped in for the sweep are back
    assert all(type(model.get_submodule(f)) is torch.nn.Linear for f in q_state.plan.layers)


def test_emulated_model_shares_the_fp_tensors(fastwam_tiny):
    p, model, cal = fastwam_tiny
    st = init_state(p, model, "t", [], cal, 0, False)
    build_passes(registry(), "assign_formats")[0].run(st)
    q = st.emulated_model()
    fp_ptr = {k: v.data_ptr() for k, v in model.state_dict().items()}
    shared = [k for k, v in q.state_dict().items() if k in fp_ptr and v.data_ptr() == fp_ptr[k]]
    assert "mot.mixtures.video.patch_embedding.weight" in shared and shared
    assert all(type(model.get_submodule(f)) is torch.nn.Linear for f in st.plan.layers)
    assert all(type(q.get_submodule(f)).__name__ == "PackedEmulatedLinear" for f in st.plan.layers)


@pytest.mark.parametrize("budget", [0, 2 ** 40])
def test_packed_emulated_model_matches_the_decoded_one(fastwam_tiny, budget):
    """The schedule's emulated model holds the stored tensors only (qwc.emulation) and decodes per forward (budget 0)
    or once (a cache holding every layer): the same outputs, bit for bit, as the EmulatedLinears of lower(state)."""
    from qwc.backends.emulator.backend import quantize_model
    from qwc.emulation import Emulation
    from qwc.pipeline import structural_copy
    p, model, cal = fastwam_tiny
    st = init_state(p, model, "t", [], cal, 0, False)
    PassManager(build_passes(registry(), "assign_formats,rotate,smooth,outliers{rho=0.05}")).run(st)
    ref = quantize_model(structural_copy(model), st.plan, lower(st)).eval()
    emu = Emulation(st, budget)
    packed = emu.model()
    stored = sum(b.numel() * b.element_size() for f in st.plan.layers for b in packed.get_submodule(f).buffers())
    decoded = sum(b.numel() * b.element_size() for f in st.plan.layers for b in ref.get_submodule(f).buffers())
    assert stored < decoded / 4       # packed NVFP4 codes and scales, not fp32 weights
    for call in itertools.islice(p.control_step_calls(model, batch=1, seed=0), 4):
        with torch.no_grad(), runtime.step_context(call.mode, call.stream, call.step):
            a, b = getattr(ref, call.method)(*call.args), getattr(packed, call.method)(*call.args)
        for x, y in zip(torch.utils._pytree.tree_leaves(a), torch.utils._pytree.tree_leaves(b)):
            assert torch.equal(x, y)
    held = sum(emu.cache.used.values())
    assert (held == 0) if budget == 0 else (held > 0 and emu.cache.hits > 0)
    assert emu.cache.decodes >= len(st.plan.layers)


def test_lingbot_recording_keeps_only_valid_kv_slots():
    p = registry().arch("lingbot_va")
    model = p.build("tiny", seed=0)
    obs = p.trajectory_obs(calibration_for(p, model, 1, 0)[0])
    outs = []
    for arch in (None, p):
        with record_calls(model, p.modes(model), None, arch) as calls:
            p.policy(model, obs)
        outs.append(calls)
    full, packed = outs
    assert len(full) == len(packed) > 0

    def nbytes(calls):
        seen, n = set(), 0
        for c in calls:
            for a in c.args:
                t = getattr(a, "slots", a)
                if isinstance(t, torch.Tensor) and id(t) not in seen:
                    seen.add(id(t))
                    n += t.numel() * t.element_size()
        return n
    assert nbytes(packed) < nbytes(full)
    from qwc import runtime
    for cf, cp in zip(full, packed):
        assert (cf.mode, cf.step) == (cp.mode, cp.step)
        with torch.no_grad(), runtime.step_context(cf.mode, cf.stream, cf.step):
            a, b = getattr(model, cf.method)(*cf.snapshot()), getattr(model, cp.method)(*cp.snapshot())
        assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_lingbot_recording_under_autocast_keeps_the_slots_in_its_dtype():
    """A recording made under bf16 autocast (a GPU compile's forwards; here the CPU's autocast) keeps the valid K/V
    slots in bf16 (half the bytes) and unpacks them into the pool's dtype, the values rounded to bf16."""
    from qwc.arch_plugins.lingbot_va.plugin import PackedSlots
    p = registry().arch("lingbot_va")
    model = p.build("tiny", seed=0)
    obs = p.trajectory_obs(calibration_for(p, model, 1, 0)[0])
    pools = []
    orig = p.pack_call_args

    def spy(mode, args, store):
        pools.append(args[-3].clone())     # the live pool is written in place later
        return orig(mode, args, store)
    with record_calls(model, p.modes(model), None, type("A", (), {"pack_call_args": staticmethod(spy)})()) as calls, \
            torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        p.policy(model, obs)
    packed = [c.args[-3] for c in calls]
    assert all(isinstance(k, PackedSlots) and k.slots.dtype == torch.bfloat16 for k in packed)
    k, pool = next((k, pool) for k, pool in zip(packed, pools) if k.mask.any())
    full = k.unpack()
    assert full.dtype == pool.dtype == torch.float32
    assert torch.equal(full[:, :, k.mask], pool[:, :, k.mask].to(torch.bfloat16).float())


# --- weights in a bf16 storage dtype --------------------------------------------------------------------------

def _bf16_exact(p):
    model = p.build("tiny", seed=0).to(torch.bfloat16).float()     # fp32 tensors holding bf16 values
    model.requires_grad_(False)
    return model


def test_a_bf16_checkpoint_compiles_to_the_artifact_of_its_fp32_values(tmp_path):
    """A bf16 checkpoint (loaded in its stored dtype) gives the same artifact bytes as an fp32 checkpoint of the
    same values, and the artifact loads and runs on the emulator."""
    import qwc
    p = registry().arch("fastwam")
    model = _bf16_exact(p)
    p.save(model, tmp_path / "fp32.pt")
    p.save(model.to(torch.bfloat16), tmp_path / "bf16.pt")
    assert p.load(tmp_path / "bf16.pt").mot.mixtures.video.blocks[0].self_attn.q.weight.dtype == torch.bfloat16
    arts = {k: qwc.compile(arch="fastwam", checkpoint=str(tmp_path / f"{k}.pt"), recipe="rtn-w4a4",
                           out=tmp_path / k, progress=False, calib_size=2, device="cpu") for k in ("bf16", "fp32")}
    for f in ("weights.safetensors", "plan.json"):
        assert (arts["bf16"].path / f).read_bytes() == (arts["fp32"].path / f).read_bytes(), f
    obs = p.trajectory_obs(calibration_for(p, model.float(), 1, 11)[0])
    got = p.policy(qwc.load(arts["bf16"].path), obs)
    assert got.isfinite().all() and torch.equal(got, p.policy(qwc.load(arts["fp32"].path), obs))


def _run_bf16_and_fp32(p, model, cal, pipeline):
    out = []
    for bf16 in (False, True):
        passes = build_passes(registry(), pipeline)
        st = init_state(p, model, "t", [q.spec() for q in passes], cal, 0, False)
        if bf16:        # the layer weights in a bf16 storage dtype (a model not cast to fp32: init_state's no-copy)
            for lw in st.weights.values():
                lw.weight = lw.weight.to(torch.bfloat16)
                lw.bias = None if lw.bias is None else lw.bias.to(torch.bfloat16)
        PassManager(passes).run(st)
        out.append((st, lower(st)))
    return out


def test_passes_on_bf16_layer_weights_compute_in_full_precision():
    """Every pass and the lowering read a bf16 storage-dtype weight exactly: outliers, saliency, allocate_bits, gptq
    and schedule on bf16 weights give the bytes of the same values in fp32 (no statistic, Hessian update or rounding
    runs in bf16); rotate and smooth compute in float64 and write back in bf16, within bf16 rounding of fp32."""
    p = registry().arch("fastwam")
    model = _bf16_exact(p)
    cal = calibration_for(p, model, 2, 0)      # outliers' screening needs two
    (a, ta), (b, tb) = _run_bf16_and_fp32(p, model, cal, "assign_formats{w=nvfp4,a=nvfp4},"
                                          "outliers{rho=0.02,grouping=screened},saliency{source=joint},"
                                          "allocate_bits{budget=0.2,granularity=layer},gptq,schedule{method=synthetic}")
    assert all(lw.weight.dtype == torch.bfloat16 for lw in b.weights.values())
    assert sorted(ta) == sorted(tb) and a.plan.to_json() == b.plan.to_json()
    assert all(ta[k].dtype == tb[k].dtype and torch.equal(ta[k], tb[k]) for k in ta)
    assert any(lp.w_format != "nvfp4" for lp in b.plan.layers.values())          # allocate_bits upgraded some
    (a, _), (b, _) = _run_bf16_and_fp32(p, model, cal, "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth{alpha=0.5}")
    for f, lw in b.weights.items():
        ref = a.weights[f].weight
        assert lw.weight.dtype == torch.bfloat16 and ref.dtype == torch.float32
        # one bf16 rounding of the rotation, a second of the smoothing by a scale computed from the rounded weight
        assert float((lw.weight.float() - ref).abs().max() / ref.abs().max()) < 3 * 2 ** -8, f
