"""push2d benchmark: determinism, expert / crude / random success, batched == per-episode,
data roles, demos round-trip, chunk examples, rendering precision, timing."""

import time

import numpy as np
import pytest

from qwc.benchmark_plugins import push2d as P
from qwc.benchmark_plugins.push2d.demos import ChunkDataset, Demos, collect_demos

TASKS = ["push_short", "push_long"]


def _run_expert(task, seeds, noise_std=0.0, quant_levels=None, seed=0):
    s = P.initial_states(seeds, task)
    rng = np.random.default_rng(seed)
    while not s.done.all():
        a = P.crude_action(P.expert_action(s), noise_std, quant_levels, rng)
        s = P.step_state(s, a)
    return s


def _state_equal(a, b):
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in
               ["agent", "vel", "pucks", "goals", "stage", "pending_exit", "t", "done", "success",
                "steps_to_success", "seeds"])


# ------------------------------------------------------------------ initial states / determinism

@pytest.mark.parametrize("task", TASKS)
def test_initial_state_deterministic_and_valid(task):
    spec = P.get_task(task)
    a, b = P.initial_state(123, task), P.initial_state(123, task)
    assert _state_equal(a, b)
    c = P.initial_state(124, task)
    assert not np.array_equal(a.pucks, c.pucks)
    s = P.initial_states(range(200), task)
    assert s.pucks.shape == (200, spec.num_pucks, 2)
    assert np.all((s.pucks >= 0.2) & (s.pucks <= 0.8)) and np.all((s.goals >= 0.2) & (s.goals <= 0.8))
    d = s.distances()
    assert np.all(d >= spec.min_push) and np.all(d <= spec.max_push)
    assert np.all(np.linalg.norm(s.agent[:, None] - s.pucks, axis=-1) > P.R_AGENT + P.R_PUCK)
    assert not s.done.any() and np.all(s.stage == 0)


def test_rollout_deterministic():
    seeds = [5, 17, 99, 1234]
    for task in TASKS:
        pol = lambda: P.ExpertChunkPolicy(task, horizon=16, noise_std=0.5, seed=3)  # noqa: E731
        r1 = P.rollout(pol(), task, seeds, execute_steps=8, privileged=True, progress=False)
        r2 = P.rollout(pol(), task, seeds, execute_steps=8, privileged=True, progress=False)
        for k in ["success", "final_dist", "steps_to_success", "steps", "stage"]:
            assert np.array_equal(r1[k], r2[k]), k


# ------------------------------------------------------------------ success rates

@pytest.mark.parametrize("task", TASKS)
def test_expert_solves_task(task):
    s = _run_expert(task, range(1000, 1060))
    rate = s.success.mean()
    print(f"\n[push2d] expert {task}: success {rate:.3f} over 60 seeds, "
          f"median steps {np.median(s.steps_to_success[s.success]):.0f}, "
          f"max {s.steps_to_success.max()} / horizon {P.get_task(task).max_steps}")
    assert rate >= 0.95
    assert np.all(s.distances()[s.success] <= P.get_task(task).tol)


def test_expert_through_rollout_with_chunks_and_images():
    # the image-producing closed loop (chunked, replanning every 8 steps) also solves both tasks
    for task in TASKS:
        r = P.rollout(P.ExpertChunkPolicy(task, horizon=16), task, list(range(2000, 2016)),
                      execute_steps=8, privileged=True, progress=False)
        assert r["success"].mean() >= 0.95
        assert np.all(r["steps_to_success"][r["success"]] > 0)
        assert np.all(r["final_dist"][r["success"]] <= P.get_task(task).tol)


@pytest.mark.parametrize("task", TASKS)
def test_random_and_zero_policies_fail(task):
    seeds = list(range(3000, 3064))
    rng = np.random.default_rng(0)
    rand = P.rollout(lambda o: rng.uniform(-1, 1, (len(o["t"]), 8, 2)), task, seeds, execute_steps=8,
                     progress=False)
    zero = P.rollout(lambda o: np.zeros((len(o["t"]), 8, 2)), task, seeds, execute_steps=8, progress=False)
    print(f"\n[push2d] {task}: random {rand['success'].mean():.3f}  zero {zero['success'].mean():.3f}")
    assert rand["success"].mean() <= 0.05 and zero["success"].mean() <= 0.05
    assert np.all(zero["steps_to_success"] == -1)


def test_crude_policy_worse_on_long():
    """A very noisy expert fails clearly more often. A 3-level-quantised one does not: the expert replans every step
    and counts a puck within 0.7 tol as placed, so actuation resolution alone is not what push2d tests (it was while
    the expert insisted on 0.35 tol: 0.92); a learned chunk policy's errors are systematic (docs/push2d.md)."""
    seeds = list(range(4000, 4100))
    expert = _run_expert("push_long", seeds).success.mean()
    quant3 = _run_expert("push_long", seeds, quant_levels=3).success.mean()
    noisy = _run_expert("push_long", seeds, noise_std=1.0, seed=1).success.mean()
    print(f"\n[push2d] push_long success over 100 seeds: expert {expert:.2f}  "
          f"3-level-quantised expert {quant3:.2f}  expert+N(0,1) noise {noisy:.2f}")
    assert expert >= 0.95
    assert quant3 >= 0.95
    assert noisy <= expert - 0.3


# ------------------------------------------------------------------ dynamics semantics

def test_vectorised_step_equals_per_episode():
    for task in TASKS:
        seeds = [7, 8, 9, 10, 11, 12]
        env = P.Push2DEnv(task, len(seeds))
        env.reset(seeds)
        singles = [P.Push2DEnv(task, 1) for _ in seeds]
        for e, s in zip(singles, seeds):
            e.reset([s])
        rng = np.random.default_rng(1)
        for t in range(120):
            a = P.expert_action(env.state) + 0.7 * rng.standard_normal((len(seeds), 2))
            obs, rew, done, info = env.step(a)
            for i, e in enumerate(singles):
                o1, r1, d1, _ = e.step(a[i:i + 1])
                assert np.array_equal(o1["image"][0], obs["image"][i])
                assert np.array_equal(o1["proprio"][0], obs["proprio"][i])
                assert d1[0] == done[i] and r1[0] == rew[i]
                assert _state_equal(e.state, env.state.select(i))


def test_finished_episodes_stay_finished_and_no_penetration():
    s = _run_expert("push_short", [21, 22, 23])
    assert s.success.all()
    s2 = P.step_state(s, np.ones((3, 2)))
    assert _state_equal(s, s2)
    # hammer a puck into the wall: it stays inside, agent and puck do not overlap
    s = P.initial_states([0], "push_short")
    s.agent[:] = s.pucks[:, 0] - np.array([[0.0, 0.1]])
    for _ in range(200):
        s = P.step_state(s, np.array([[0.0, 1.0]]))
        s.done[:] = False
        assert np.all(s.pucks >= P.R_PUCK - 1e-9) and np.all(s.pucks <= 1 - P.R_PUCK + 1e-9)
    assert abs(s.pucks[0, 0, 1] - (1 - P.R_PUCK)) < 1e-9
    assert np.linalg.norm(s.agent[0] - s.pucks[0, 0]) >= P.R_AGENT + P.R_PUCK - 1e-3


def test_long_task_order_matters():
    spec = P.get_task("push_long")
    s = P.initial_states([0], "push_long")
    s.agent[:] = [[0.05, 0.05]]
    s.pucks[0, 1] = s.goals[0, 1]                    # B already in goal B during stage 0
    s = P.step_state(s, np.zeros((1, 2)))
    assert s.stage[0] == 0 and not s.success[0]
    s.pucks[0, 0] = s.goals[0, 0]                    # now A placed: stage 1, but B does not count
    s = P.step_state(s, np.zeros((1, 2)))
    assert s.stage[0] == 1 and not s.success[0] and s.pending_exit[0]
    s.pucks[0, 1] += [0.05, 0.0]                     # B leaves and comes back after A -> success
    s = P.step_state(s, np.zeros((1, 2)))
    s.pucks[0, 1] = s.goals[0, 1]
    s = P.step_state(s, np.zeros((1, 2)))
    assert s.success[0] and s.done[0] and s.steps_to_success[0] == 4
    assert spec.tol == 0.02


def test_success_needs_tolerance_and_release():
    s = P.initial_states([1], "push_short")
    s.agent[:] = [[0.05, 0.95]]
    s.pucks[0, 0] = s.goals[0, 0] + [P.get_task("push_short").tol * 1.05, 0.0]
    assert not P.step_state(s, np.zeros((1, 2))).success[0]
    s.pucks[0, 0] = s.goals[0, 0] + [0.01, 0.0]
    s.agent[0] = s.pucks[0, 0] - [P.R_AGENT + P.R_PUCK + 0.001, 0.0]   # still touching
    assert not P.step_state(s, np.zeros((1, 2))).success[0]
    s.agent[0] = s.pucks[0, 0] - [P.R_AGENT + P.R_PUCK + 0.02, 0.0]
    assert P.step_state(s, np.zeros((1, 2))).success[0]


def test_render_subpixel_position():
    ys, xs = np.mgrid[:64, :64]
    empty = np.zeros((1, 0, 2))
    for a in [[0.6, 0.2], [0.3137, 0.777], [0.50013, 0.4999]]:
        a = np.array([a])
        im = P.render(a, empty, empty)[0].astype(float)
        w = (P._BG[1] - im[..., 1]) / (P._BG[1] - P._AGENT_COL[1])   # green: no printed gradient
        cx = (w * (xs + 0.5)).sum() / w.sum() / 64
        cy = (w * (ys + 0.5)).sum() / w.sum() / 64
        assert abs(cx - a[0, 0]) < 1e-3 and abs(cy - a[0, 1]) < 1e-3   # < 1/15 pixel
    s = P.initial_states([0, 1], "push_long")
    im = P.render(s.agent, s.pucks, s.goals)
    assert im.shape == (2, 64, 64, 3) and im.dtype == np.uint8


def test_background_prints_table_coordinates():
    # every 8x8 tile of an empty table (one Fast-WAM video token) shows where it is: red grows with x, blue with y
    empty = np.zeros((1, 0, 2))
    im = P.render(np.array([[-1.0, -1.0]]), empty, empty)[0].astype(float)   # agent off the table
    tiles = im.reshape(8, 8, 8, 8, 3).mean(axis=(1, 3))                        # [row tile, col tile, rgb]
    assert np.all(np.diff(tiles[..., 0], axis=1) > 5) and np.all(np.abs(np.diff(tiles[..., 0], axis=0)) < 1e-9)
    assert np.all(np.diff(tiles[..., 2], axis=0) > 5) and np.all(np.abs(np.diff(tiles[..., 2], axis=1)) < 1e-9)
    assert np.all(tiles[..., 1] == P._BG[1])
    # and stays far from every object colour, so objects remain separable
    for col in [P._AGENT_COL, *P._PUCK_COLS, *P._GOAL_COLS]:
        assert np.abs(im - col).max(axis=-1).min() > 25


def test_step_render_timing_256():
    env = P.Push2DEnv("push_long", 256)
    env.reset(list(range(256)))
    a = np.zeros((256, 2))
    env.step(a)
    n = 20
    t0 = time.perf_counter()
    for _ in range(n):
        env.step(P.expert_action(env.state))
    dt = (time.perf_counter() - t0) / n
    print(f"\n[push2d] push_long step+render+expert, 256 envs: {dt * 1e3:.1f} ms/step")
    assert dt < 0.05   # loose bound (shared CPU); typically ~5 ms


# ------------------------------------------------------------------ data roles

def test_data_roles_disjoint_and_deterministic():
    r = P.data_roles(0, n_cal=32, n_prof=32, n_val=64, n_test=256)
    sets = {k: set(v) for k, v in r.as_dict().items()}
    for k, v in r.as_dict().items():
        assert len(v) == len(sets[k]), f"duplicates in {k}"
    names = list(sets)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert not (sets[names[i]] & sets[names[j]]), (names[i], names[j])
    train = set(P.train_seeds(1024))
    assert sets["cal"] <= train
    for k in ["prof", "val", "test"]:
        assert not (sets[k] & train)
        assert min(sets[k]) >= P.EVAL_SEED_BASE
    assert r == P.data_roles(0, n_cal=32, n_prof=32, n_val=64, n_test=256)
    r1 = P.data_roles(1)
    assert set(r1.test) != sets["test"] and set(r1.cal) != sets["cal"]
    # test set depends only on (protocol_seed, n_test); prefix-stable
    assert P.data_roles(0, n_val=8, n_prof=4).test == r.test
    assert P.data_roles(0, n_test=100).test == r.test[:100]
    # calibration from an actual demo pool
    pool = P.train_seeds(64)
    rc = P.data_roles(3, n_cal=16, train_pool=pool)
    assert set(rc.cal) <= set(pool) and len(set(rc.cal)) == 16


# ------------------------------------------------------------------ demos

def test_demos_dart_roundtrip_and_chunks(tmp_path):
    seeds = P.train_seeds(6)
    noise = [0.0, 0.0, 0.0, 0.4, 0.4, 0.4]
    d = collect_demos("push_short", seeds, noise_std=noise, frame_stride=2)
    assert d.success.all()
    # clean trajectories: executed == label; noisy: labels are clean expert actions at visited states
    for i in range(3):
        tr = d.trajectory(i)
        assert np.allclose(tr["actions"], tr["exec_actions"])
    tr = d.trajectory(4)
    assert not np.allclose(tr["actions"], tr["exec_actions"])
    st = tr["states"]
    s = P.initial_states([int(d.seeds[4])], "push_short")
    for t in range(len(tr["actions"])):        # replay executed actions; labels = expert at states
        # (stored in float32, so the replay matches to float32 precision only)
        assert np.allclose(np.concatenate([s.agent[0], s.pucks[0].ravel()]), st[t], atol=1e-5)
        assert np.allclose(P.expert_action(s)[0], tr["actions"][t], atol=1e-3)
        s = P.step_state(s, tr["exec_actions"][t:t + 1].astype(np.float64))
    # deterministic and independent of batch composition
    d2 = collect_demos("push_short", seeds[3:5], noise_std=0.4, frame_stride=2)
    assert np.array_equal(d2.trajectory(1)["exec_actions"], d.trajectory(4)["exec_actions"])
    assert np.array_equal(d2.trajectory(1)["frames"], d.trajectory(4)["frames"])
    # save / load round-trip
    path = tmp_path / "demos.npz"
    d.save(str(path))
    e = Demos.load(str(path))
    assert e.task == d.task and e.frame_stride == 2
    for k in ["ids", "seeds", "lengths", "success", "proprio", "actions", "exec_actions", "frames", "states",
              "goals", "noise_std", "steps_to_success", "final_dist"]:
        assert np.array_equal(getattr(e, k), getattr(d, k)), k
    assert np.array_equal(e.frames[e.frame_offsets[2]], P.render(*_init_arrays(d.seeds[2]))[0])
    # chunk examples
    ds = ChunkDataset(e, horizon=16, n_hist=2, hist_stride=4, video_stride=4)
    assert len(ds) == sum((int(T) + 1) // 2 for T in e.lengths)
    b = ds.get_batch(np.arange(len(ds)))
    assert b["frames"].shape == (len(ds), 2, 64, 64, 3) and b["future_frames"].shape == (len(ds), 4, 64, 64, 3)
    assert b["actions"].shape == (len(ds), 16, 2) and b["proprio"].shape == (len(ds), 4)
    j = 5
    i, t = int(b["traj"][j]), int(b["t"][j])
    assert np.array_equal(b["actions"][j], e.trajectory(i)["actions"][t:t + 16])
    assert np.array_equal(b["frames"][j, 1], e.trajectory(i)["frames"][t // 2])
    assert np.array_equal(b["future_frames"][j, 0], e.trajectory(i)["frames"][(t + 4) // 2])
    last = np.where(b["traj"] == 0)[0][-1]
    assert not b["action_mask"][last].all() and np.all(b["actions"][last][~b["action_mask"][last]] == 0)
    assert b["proprio"][j][0] == e.trajectory(i)["proprio"][t][0]


def _init_arrays(seed):
    s = P.initial_state(int(seed), "push_short")
    return s.agent, s.pucks, s.goals


def test_rollout_frame_history_matches_dataset_layout():
    seen = {}

    def pol(o):
        assert np.array_equal(o["frames"][:, -1], o["image"]) and o["frames"].shape[1] == 3
        seen[int(o["t"][0])] = o["frames"].copy()
        return np.tile(np.array([0.5, 0.0]), (len(o["t"]), 4, 1))

    r = P.rollout(pol, "push_short", [0, 1], execute_steps=4, max_steps=24, n_hist=3, hist_stride=4,
                  progress=False, record_frames=True)
    fr = r["frames"]                                   # [T+1, B, 64, 64, 3]
    assert fr.shape[0] == 25 and r["policy_calls"] == 6
    for t, f in seen.items():
        for j in range(3):
            assert np.array_equal(f[:, j], fr[max(0, t - (2 - j) * 4)])
