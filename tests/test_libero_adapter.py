"""LIBERO adapter (optional extra qwc[libero]): the smoke test skips cleanly without the extra."""
import sys

import numpy as np
import pytest

from qwc.benchmark_plugins.libero import env as lba


def test_without_the_extra_the_factory_names_it(monkeypatch, tmp_path):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    for name in ("libero", "libero.libero", "libero.libero.envs"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"qwc\[libero\]"):
        lba.LiberoEnv("libero_10", 0)


def test_quat2axisangle():
    np.testing.assert_array_equal(lba.quat2axisangle([0, 0, 0, 1]), np.zeros(3))
    s = np.sqrt(0.5)
    np.testing.assert_allclose(lba.quat2axisangle([0, 0, s, s]), [0, 0, np.pi / 2], atol=1e-12)   # 90 deg about z
    np.testing.assert_allclose(lba.quat2axisangle([1, 0, 0, 0]), [np.pi, 0, 0], atol=1e-12)       # 180 deg about x


@pytest.fixture(scope="module")
def libero_10_task0(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LIBERO_CONFIG_PATH", str(tmp_path_factory.mktemp("libero_config")))   # before LIBERO's import
        pytest.importorskip("libero.libero")
        with lba.LiberoEnv("libero_10", 0, img=lba.IMG_FASTWAM) as env:
            yield env


def test_bad_suite_and_task_fail_loudly(libero_10_task0):
    with pytest.raises(ValueError, match="libero_10"):
        lba.LiberoEnv("libero_long", 0)
    with pytest.raises(ValueError, match="task_id"):
        lba.LiberoEnv("libero_10", 10)


def test_libero_long_task0_reset_and_step(libero_10_task0):
    env = libero_10_task0
    assert env.horizon == 700 and len(env.init_states) == 50 and "basket" in env.instruction
    obs = env.reset(episode=0, seed=7, wait_steps=5)
    again = env.reset(episode=0, seed=7, wait_steps=5)
    for k in ("agentview_image", "robot0_eye_in_hand_image", "proprio"):
        np.testing.assert_array_equal(obs[k], again[k])
    S = lba.IMG_FASTWAM
    for cam in ("agentview_image", "robot0_eye_in_hand_image"):
        assert obs[cam].shape == (S, S, 3) and obs[cam].dtype == np.uint8
    band = slice(3 * S // 10, 6 * S // 10)          # upright agentview: the (bright) robot at the far, top side
    top, bottom = obs["agentview_image"][:S // 4, band].mean(), obs["agentview_image"][-S // 4:, band].mean()
    assert top > bottom + 30, (top, bottom)
    p = obs["proprio"]
    assert p.shape == (lba.PROPRIO_DIM,) and p.dtype == np.float32
    np.testing.assert_allclose(p[:3], env._raw["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(p[6:], env._raw["robot0_gripper_qpos"], atol=1e-6)
    from robosuite.utils.transform_utils import quat2axisangle as robosuite_q2aa
    np.testing.assert_allclose(p[3:6], robosuite_q2aa(env._raw["robot0_eef_quat"]), atol=1e-6)
    for _ in range(3):
        obs2, reward, success, _ = env.step([0.5, 0, 0, 0, 0, 0, -1])
    assert int(obs2["t"]) == 3 and not success and isinstance(reward, float)
    assert obs2["proprio"][0] - p[0] > 1e-3                                   # +x moved the end effector
    with pytest.raises(ValueError, match="7-d action"):
        env.step(np.zeros(6))
