"""Step schedules and fixed-intervention replay on the tiny Fast-WAM in push2d closed loop."""
import copy

import pytest
import torch

import qwc
from qwc.errors import PipelineError, QwcError
from qwc.passes.schedule import topk_steps
from qwc.replay import record_calls, replay

from helpers import compile_tiny, fastwam, tiny_checkpoint


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sched")
    p = fastwam()
    fp = p.load(str(tiny_checkpoint(tmp)), "tiny")
    q0 = qwc.load(compile_tiny(tmp, "rtn-w4a4").path)
    return p, fp, q0, tmp


def _record(p, fp, seeds):
    with record_calls(fp, p.modes(fp), {"action"}) as calls:
        qwc.plugins.registry().benchmark("push2d").closed_loop(p, fp, seeds, "push_short")
    return calls


def test_replay_is_deterministic_and_never_mutates_the_recording(models):
    p, fp, q0, _ = models
    calls = _record(p, fp, [10_000_001, 10_000_002])
    assert {c.step for c in calls} == set(range(10)) and all(c.mode == "action_denoise" for c in calls)
    before = copy.deepcopy([c.args for c in calls])
    s1 = replay(calls, q0, fp, "action", 10)
    s2 = replay(calls, q0, fp, "action", 10)
    assert s1 == s2 and all(v > 0 for v in s1)
    for a, b in zip(before, [c.args for c in calls]):
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    # the FP model replayed against itself scores exactly zero: inputs and noise are matched
    assert replay(calls, fp, fp, "action", 10) == [0.0] * 10


def test_replay_takes_the_recorded_models_branch_from_its_kept_outputs(models):
    p, fp, q0, _ = models
    seeds = [10_000_003, 10_000_004]
    bench = qwc.plugins.registry().benchmark("push2d")      # the schedule pass's rollouts: the compile's benchmark
    with record_calls(fp, p.modes(fp), {"action"}, keep_outputs=True) as fp_calls:
        bench.closed_loop(p, fp, seeds, "push_short")
    with record_calls(q0, p.modes(q0), {"action"}, keep_outputs=True) as q0_calls:
        bench.closed_loop(p, q0, seeds, "push_short")
    assert all(isinstance(c.output, torch.Tensor) for c in fp_calls + q0_calls)
    # the kept output is the recorded model's own forward on the recorded inputs: bit for bit the rerun's
    assert replay(fp_calls, q0, fp, "action", 10, outputs_of="fp") == replay(fp_calls, q0, fp, "action", 10)
    assert replay(q0_calls, q0, fp, "action", 10, outputs_of="q") == replay(q0_calls, q0, fp, "action", 10)
    plain = _record(p, fp, seeds[:1])     # no kept outputs: every branch runs
    assert replay(plain, q0, fp, "action", 10, outputs_of="fp") == replay(plain, q0, fp, "action", 10)
    with pytest.raises(QwcError, match="outputs_of"):
        replay(fp_calls, q0, fp, "action", 10, outputs_of="both")


def test_topk_steps():
    assert topk_steps([0.1, 0.5, 0.2, 0.5], 2) == [1, 3]
    assert topk_steps([3.0, 1.0, 2.0], 1) == [0]


def test_replay_schedule_keeps_counts_and_records_evidence(models):
    _, _, _, tmp = models
    art = compile_tiny(tmp, "fp16", name="replay", calib_size=3,
                       pipeline="assign_formats{w=nvfp4,a=nvfp4},schedule{method=replay,rollouts=3,val_episodes=4,"
                                "task=push_short}")
    s = art.plan.schedules["action"]
    assert len(s.protected_steps) == 1 and s.protected_format == "fp8_e4m3"
    ev = s.evidence
    assert len(ev["S_replay"]) == len(ev["S_syn"]) == len(ev["delta_prof"]) == 10
    assert ev["recorded_states"] > 0 and "audit" in ev and "T_replay" in ev
    assert s.method in ("replay", "synthetic (replay rejected)")
    # the protected step really switches the target Linears to FP8 activations
    m = qwc.load(art.path)
    lin = m.get_submodule("mot.mixtures.action.blocks.0.ffn.0")
    from qwc.runtime import step_context
    with step_context("action_denoise", "action", s.protected_steps[0]):
        assert lin.a_format() == "fp8_e4m3"
    other = next(t for t in range(10) if t not in s.protected_steps)
    with step_context("action_denoise", "action", other):
        assert lin.a_format() == "nvfp4"


def test_schedule_option_errors(models):
    _, _, _, tmp = models
    for pipe, msg in [("assign_formats,schedule{stream=action,k=11,method=synthetic}", "above the action"),
                      ("assign_formats,schedule{stream=joint,k=1,method=synthetic}", "unknown stream 'joint'"),
                      ("assign_formats,schedule{method=magic}", "unknown method 'magic'"),
                      ("assign_formats{w=fp8_e4m3,a=fp8_e4m3},schedule{method=synthetic}", "no NVFP4-activation")]:
        with pytest.raises(PipelineError, match=msg):
            compile_tiny(tmp, "fp16", name="bad", calib_size=2, pipeline=pipe)


def test_lingbot_profiles_are_the_same_with_the_packed_emulation():
    """The schedule's emulated model (qwc.emulation: stored tensors, decoded per forward or once into a cache) scores
    the tiny LingBot-VA's recorded calls exactly as the fully decoded emulated model (EmulatedLinears of
    lower(state)) does, in every stream: the same synthetic profiles, so the same schedule decisions."""
    from qwc.backends.emulator.backend import quantize_model
    from qwc.benchmark import calibration_for
    from qwc.compiler import init_state
    from qwc.emulation import Emulation, structural_copy
    from qwc.lowering import lower
    from qwc.pipeline import PassManager, build_passes
    reg = qwc.plugins.registry()
    p = reg.arch("lingbot_va")
    model = p.build("tiny", seed=0)
    st = init_state(p, model, "t", [], calibration_for(p, model, 2, 0), 0, False)
    PassManager(build_passes(reg, "assign_formats{w=nvfp4,a=nvfp4}")).run(st)
    ref = quantize_model(structural_copy(model), st.plan, lower(st)).eval()
    rec = st.recording().calls
    for stream, sched in st.plan.schedules.items():
        calls = [c for c in rec if c.stream == stream]
        want = replay(calls, ref, model, stream, sched.steps)
        for budget in (0, 2 ** 40):
            assert replay(calls, Emulation(st, budget).model(), model, stream, sched.steps) == want
