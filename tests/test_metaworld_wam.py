"""Meta-World <-> Fast-WAM glue (benchmark_plugins/metaworld/fastwam_adapter.py); skips without the extra qwc[metaworld]."""
import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from qwc.benchmark_plugins.metaworld import fastwam_adapter as M  # noqa: E402
from qwc.benchmark_plugins.metaworld.env import IMG  # noqa: E402
from qwc.plugins import registry  # noqa: E402

TASK = "reach-v3"


@pytest.fixture(scope="module")
def plugin():
    return registry().arch("fastwam")


@pytest.fixture(scope="module")
def demos():
    return M.collect_dart_demos(TASK, M.seeds_for("train", 2), [0.0, 0.2], max_steps=20)


def test_seed_roles_disjoint():
    sets = [set(M.seeds_for("train", 500)), set(M.seeds_for("val", 500)), set(M.seeds_for("cal", 500))]
    sets += [set(M.seeds_for("test", 500, p)) for p in (42, 43, 44)]
    assert sum(len(s) for s in sets) == len(set().union(*sets))
    with pytest.raises(ValueError):
        M.seeds_for("test", 5, protocol_seed=3)


def test_config_and_context(plugin):
    cfg = plugin.get_config(M.CONFIG)
    assert (cfg.action_size, cfg.proprio_dim, cfg.chunk, cfg.latent_frames) == (4, M.PROPRIO_DIM, 16, 3)
    assert (cfg.latent_channels, cfg.latent_h, cfg.latent_w) == (M.LATENT_CHANNELS, M.LATENT_HW, M.LATENT_HW)
    c = M.contexts_for(TASK, 3, cfg)
    assert c.shape == (3, cfg.text_len, cfg.text_dim) and torch.equal(c[0], c[2])
    assert torch.equal(M.task_context(TASK, 8, 64), M.task_context(TASK, 8, 64))
    assert not torch.equal(M.task_context(TASK, 8, 64), M.task_context("push-v3", 8, 64))


def test_demos_proprio_and_training_batch(plugin, demos):
    cfg = plugin.get_config(M.CONFIG)
    for d in demos:
        T = d["T"]
        assert d["frames"].shape == (T + 1, IMG, IMG, 3) and d["frames"].dtype == np.uint8
        assert d["states"].shape == (T + 1, 39) and d["labels"].shape == (T, 4) and d["executed"].shape == (T, 4)
        assert np.abs(d["labels"]).max() <= 1.0
    assert np.allclose(demos[0]["labels"], demos[0]["executed"])          # noise 0: executed = expert
    assert not np.allclose(demos[1]["labels"], demos[1]["executed"])
    p = M.proprio_from_state(demos[0]["states"][:2])
    goal = demos[0]["states"][0, -3:]
    assert p.shape == (2, 7) and np.allclose(p[0, 4:].numpy() * M.POS_SCALE + M.POS_CENTER, goal, atol=1e-6)
    assert np.allclose(p[0, :3].numpy() * M.POS_SCALE + M.POS_CENTER, demos[0]["states"][0, :3], atol=1e-6)
    T = demos[0]["T"]
    ex = M.training_examples(demos, [0, 0, 1], [0, T - 3, 5])
    assert ex["frames"].shape == (3, 3, IMG, IMG, 3)
    assert np.array_equal(ex["frames"][0, 1], demos[0]["frames"][8]) and np.array_equal(ex["frames"][0, 2],
                                                                                         demos[0]["frames"][16])
    assert np.array_equal(ex["frames"][1, 1], demos[0]["frames"][T])                 # clamped at the end
    assert np.array_equal(ex["actions"][1, :3], demos[0]["labels"][T - 3:])
    assert np.array_equal(ex["actions"][1, 3:], np.repeat(demos[0]["labels"][T - 1:], 13, 0))   # last repeated
    assert ex["action_mask"][1].sum() == 3 and ex["action_mask"][0].all()
    b = M.training_batch(ex, TASK, cfg)
    assert b["video"].shape == (3, 48, 3, 16, 16) and b["actions"].shape == (3, 16, 4)
    assert b["context"].shape == (3, 8, 64) and b["proprio"].shape == (3, 7)
    assert torch.equal(b["video"][:, :, :1], M.encode_frames(ex["frames"][:, 0]))
    model = plugin.build(M.CONFIG, seed=0)
    losses = plugin.loss(model, b, generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in losses.values())


def test_closed_loop_smoke_random_model(plugin):
    model = plugin.build(M.CONFIG, seed=0).eval()
    fn = M.make_policy_fn(plugin, model, TASK)
    r = M.rollout_wam(fn, TASK, M.seeds_for("val", 2), execute_steps=8, max_steps=24)
    assert r["success"].shape == (2,) and r["success"].dtype == bool
    assert r["steps_to_success"].shape == (2,)
    assert r["policy_calls"] >= 1


def test_results_are_those_before_the_move_into_a_benchmark_plugin(plugin, tmp_path):
    """The Meta-World closed loop and D_cal through the benchmark plugin: the figures measured by the same calls at
    commit fc98381 (qwc/bench/metaworld_wam.py, before issue 25's move); and `--calib metaworld` draws the same D_cal
    as the hand-made calibration file of scripts/eval_fastwam_metaworld.py."""
    from qwc.benchmark_plugins.metaworld.plugin import CHECKPOINT
    from qwc.compiler import calibration_digest
    m = plugin.load(str(CHECKPOINT), M.CONFIG)
    r = M.evaluate(m, plugin, TASK, 4, (42, 43), 8, 40, progress=False)
    assert [e["outcomes"] for e in r["per_seed"]] == ["0100", "0000"] and r["steps_to_success_mean"] == 40.0
    cal = M.calibration_set(m, TASK, 2)
    assert calibration_digest(cal) == "27f49fc52479fd7f17aae3ffd3d3758343416d0029d86754640177b807bfe502"
    bench = registry().benchmark("metaworld")
    assert calibration_digest(bench.calibration_set(plugin, m, 2, 42)) == calibration_digest(cal)
    import qwc
    art = qwc.compile(arch="fastwam", config=M.CONFIG, calib="metaworld", recipe="rtn-w4a4", calib_size=2,
                      out=tmp_path / "mw", progress=False)
    assert art.manifest["calibration"]["sha256"] == calibration_digest(cal)
    assert art.manifest["checkpoint"]["path"] == "bundled:fastwam_metaworld_reach.pt"
