"""Meta-World adapter (optional extra qwc[metaworld]): the tests that need metaworld skip cleanly without it."""
import sys

import numpy as np
import pytest

from qwc.benchmark_plugins.metaworld import env as mwa


@pytest.fixture
def no_metaworld(monkeypatch):
    """Make ``import metaworld`` fail, whether or not the extra is installed."""
    monkeypatch.setenv("MUJOCO_GL", "egl")
    for name in ("metaworld", "metaworld.env_dict", "metaworld.policies"):
        monkeypatch.setitem(sys.modules, name, None)


def test_without_the_extra_the_factories_name_it(no_metaworld):
    for make in (lambda: mwa.MetaWorldEnv("reach-v3"), lambda: mwa.MetaWorldBatch("reach-v3", 2),
                 lambda: mwa.ExpertPolicy("reach-v3")):
        with pytest.raises(ImportError, match=r"qwc\[metaworld\]"):
            make()
    from qwc.benchmark_plugins.metaworld.demos import collect_demos
    with pytest.raises(ImportError, match=r"qwc\[metaworld\]"):
        collect_demos("reach-v3", [0])


@pytest.fixture(scope="module")
def mw():
    return pytest.importorskip("metaworld")


def test_unknown_task_and_bad_calls_fail_loudly(mw):
    with pytest.raises(ValueError, match="reach-v3"):
        mwa.MetaWorldEnv("reach-v2", render=False)
    with mwa.MetaWorldEnv("reach-v3", render=False) as env:
        with pytest.raises(RuntimeError, match="before reset"):
            env.step(np.zeros(4))
        env.reset(0)
        with pytest.raises(ValueError, match="4-d action"):
            env.step(np.zeros(3))
        with pytest.raises(RuntimeError, match="render=False"):
            env.render()


def test_seeded_reset_is_a_function_of_the_seed(mw):
    with mwa.MetaWorldEnv("push-v3") as a, mwa.MetaWorldEnv("push-v3") as b:
        first = a.reset(3)
        for _ in range(5):
            a.step(np.array([0.5, -0.3, 0.2, 1.0]))
        again, fresh, other = a.reset(3), b.reset(3), b.reset(4)
    for o in (again, fresh):
        np.testing.assert_array_equal(o["state"], first["state"])
        np.testing.assert_array_equal(o["image"], first["image"])
    assert not np.allclose(other["state"][-3:], first["state"][-3:])       # another seed, another goal


def test_step_observation_layout(mw):
    with mwa.MetaWorldEnv("pick-place-v3") as env:
        obs = env.reset(0)
        obs2, reward, success, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))
    assert obs["state"].shape == (mwa.STATE_DIM,) and obs["proprio"].dtype == np.float32
    np.testing.assert_array_equal(obs2["proprio"], obs2["state"][:4].astype(np.float32))
    assert obs2["state"][2] > obs["state"][2]                                 # +z moved the hand up
    assert int(obs2["t"]) == 1 and isinstance(reward, float) and success == bool(info["success"])


@pytest.mark.parametrize("task", ["reach-v3", "button-press-v3"])
def test_render_shape_dtype_and_upright_orientation(mw, task):
    with mwa.MetaWorldEnv(task) as env:
        img = env.reset(1)["image"]
    assert img.shape == (mwa.IMG, mwa.IMG, 3) and img.dtype == np.uint8
    f = img.astype(np.float32)
    wood = f[..., 0] - f[..., 2]                                  # the brown table top
    red = f[..., 0] - (f[..., 1] + f[..., 2]) / 2                 # the red Sawyer arm
    # upright corner view: table in the lower left, grey backdrop above it, the robot on the right. A raw (turned)
    # frame has the table at the top and the arm on the left; a mirror flip gets one of the two wrong.
    assert wood[40:, :32].mean() > wood[:24, :32].mean() + 8
    assert red[:, 32:].mean() > red[:, :32].mean() + 10


def test_expert_solves_reach_within_the_horizon_in_lockstep(mw):
    seeds = [0, 1, 2, 3]
    with mwa.MetaWorldBatch("reach-v3", len(seeds), render=False) as batch:
        out = mwa.rollout(batch, mwa.ExpertPolicy("reach-v3"), seeds)
        assert batch.done.all()
    assert out["success"].all(), out
    assert (out["steps_to_success"] > 0).all() and (out["steps_to_success"] < batch.horizon).all()
    with mwa.MetaWorldBatch("reach-v3", 1, render=False) as single:        # lockstep == one episode at a time
        alone = mwa.rollout(single, mwa.ExpertPolicy("reach-v3"), seeds[2:3])
    assert alone["steps_to_success"][0] == out["steps_to_success"][2]


def test_batch_frames_match_single_envs_and_finished_episodes_freeze(mw):
    with mwa.MetaWorldBatch("reach-v3", 2, max_steps=3) as batch:
        obs = batch.reset([5, 6])
        with mwa.MetaWorldEnv("reach-v3") as env:                           # several GL contexts alive at once
            np.testing.assert_array_equal(env.reset(6)["image"], obs["image"][1])
        act = np.tile([[0.0, 1.0, 0.0, 0.0]], (2, 1)).astype(np.float32)
        for _ in range(3):
            obs, _, _, done = batch.step(act)
        assert done.all()
        frozen, _, _, _ = batch.step(act)
    np.testing.assert_array_equal(frozen["state"], obs["state"])
    np.testing.assert_array_equal(frozen["image"], obs["image"])
    assert (frozen["t"] == 3).all()


def test_demos_roundtrip_and_replay(mw, tmp_path):
    from qwc.benchmark_plugins.metaworld.demos import MetaWorldDemos, collect_demos
    demos = collect_demos("reach-v3", [10, 11], frame_stride=10)
    assert demos.success.all() and (demos.lengths == demos.steps_to_success).all()
    assert demos.frames.shape == (int((demos.lengths // 10 + 1).sum()), mwa.IMG, mwa.IMG, 3)
    path = tmp_path / "reach.npz"
    demos.save(str(path))
    back = MetaWorldDemos.load(str(path))
    for k in ("ids", "seeds", "lengths", "success", "proprio", "states", "actions", "frames"):
        np.testing.assert_array_equal(getattr(back, k), getattr(demos, k))
    tr = back.trajectory(1)
    with mwa.MetaWorldEnv("reach-v3") as env:                              # the stored actions replay from the seed
        obs = env.reset(int(tr["seed"]))
        np.testing.assert_array_equal(obs["image"], tr["frames"][0])
        for a in tr["actions"]:
            obs, _, success, _ = env.step(a, render=False)
    np.testing.assert_allclose(obs["state"], tr["states"][-1], rtol=0, atol=1e-6)
    assert success


def _reach_checkpoint() -> str:
    from pathlib import Path
    return str(Path(__file__).resolve().parents[1] / "benchmark_plugins" / "metaworld" / "data" / "fastwam_metaworld_reach.pt")


def _qwc_eval(argv):
    from qwc.evaluate import main
    return main(argv)


def test_qwc_eval_metaworld_rejects_unknown_tasks_and_references(capsys):
    """Checked before anything is loaded, so these fail loudly with or without the extra."""
    ck = _reach_checkpoint()
    assert _qwc_eval([ck, "--benchmark", "metaworld", "--task", "reach-v2"]) == 2
    assert "unknown Meta-World task 'reach-v2'" in capsys.readouterr().err
    assert _qwc_eval([ck, "--benchmark", "metaworld", "--reference", ck]) == 2
    assert "--reference" in capsys.readouterr().err


def test_qwc_eval_metaworld_runs_the_bundled_reach_model(mw, tmp_path):
    """`qwc eval CKPT --benchmark metaworld`: the MT1 protocol end to end on a few short episodes."""
    import json
    out = tmp_path / "mw.json"
    rc = _qwc_eval([_reach_checkpoint(), "--benchmark", "metaworld", "--episodes", "2",
                    "--seeds", "42,43", "--max-steps", "24", "--json", str(out), "--quiet"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["benchmark"] == "metaworld" and r["task"] == "reach-v3" and r["protocol_seeds"] == [42, 43]
    assert len(r["success_per_seed"]) == 2 and all(len(e["outcomes"]) == 2 for e in r["per_seed"])
    assert r["per_seed"][0]["seeds"] != r["per_seed"][1]["seeds"]          # each protocol seed its own test states
