"""push2d <-> Fast-WAM adapter: exact space-to-depth, context / normalisation, training batches, D_cal calibration set,
data roles vs the training seeds."""

import numpy as np
import pytest
import torch

from qwc.benchmark_plugins import push2d as P
from qwc.benchmark_plugins.push2d import fastwam_adapter as W
from qwc.benchmark_plugins.push2d.demos import ChunkDataset, collect_demos
from qwc.plugins import registry


@pytest.fixture(scope="module")
def plugin():
    return registry().arch("fastwam")


@pytest.fixture(scope="module")
def tiny(plugin):
    return plugin.build("tiny", seed=0)


def test_space_to_depth_round_trip_and_layout():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(3, 2, 64, 64, 3), dtype=np.uint8)
    z = W.encode_frames(frames)
    assert z.shape == (3, 48, 2, 16, 16) and z.dtype == torch.float32
    assert z.min() >= -1.0 and z.max() <= 1.0
    assert np.array_equal(W.decode_latents(z), frames)                       # bit-exact inverse
    # channel c * 16 + 4 i + j of latent pixel (r, s) is colour c of image pixel (4 r + i, 4 s + j)
    b, f, c, i, j, r, s = 1, 1, 2, 3, 1, 5, 9
    assert abs(float(z[b, c * 16 + 4 * i + j, f, r, s]) - (frames[b, f, 4 * r + i, 4 * s + j, c] / 127.5 - 1.0)) < 1e-6
    # a single frame [B, 64, 64, 3] gives F = 1; real observations round-trip too
    obs = P.Push2DEnv("push_long", 2).reset([3, 4])
    z1 = W.encode_frames(obs["image"])
    assert z1.shape == (2, 48, 1, 16, 16)
    assert np.array_equal(W.decode_latents(z1)[:, 0], obs["image"])
    with pytest.raises(TypeError):
        W.encode_frames(frames.astype(np.float32))


def test_context_and_normalisation(tiny):
    a = W.contexts_for([0, 1, 0], tiny)
    assert a.shape == (3, tiny.cfg.text_len, tiny.cfg.text_dim)
    assert torch.equal(a[0], a[2]) and not torch.equal(a[0], a[1])
    assert torch.equal(a[1], W.task_context(1, tiny.cfg.text_len, tiny.cfg.text_dim))   # fixed, seeded
    assert torch.equal(W.contexts_for(torch.tensor([1, 0]), tiny), a[[1, 0]])
    p = np.array([[0.0, 1.0, 0.3, -0.4], [0.5, 0.25, 0.0, 1.0]], np.float32)
    q = W.normalize_proprio(p)
    assert torch.allclose(q[:, :2], torch.tensor([[-1.0, 1.0], [0.0, -0.5]]))
    assert torch.allclose(W.denormalize_proprio(q), torch.from_numpy(p))
    act = np.array([[0.6, -0.8]], np.float32)
    assert torch.allclose(W.denormalize_actions(W.normalize_actions(act)), torch.from_numpy(act))


def test_training_batch_matches_chunk_dataset_and_loss_runs(plugin, tiny):
    d = collect_demos("push_long", [11, 12], noise_std=0.2, frame_stride=1)
    ds = ChunkDataset(d, horizon=16, n_hist=1, hist_stride=1, video_stride=W.VIDEO_STRIDE)
    idx = np.arange(0, len(ds), 13)
    ex = ds.get_batch(idx)
    mine = W.chunk_examples(d, ex["traj"], ex["t"])                           # frames rendered from stored states
    for k in ("proprio", "actions", "action_mask", "task_id"):
        assert np.array_equal(ex[k], mine[k]), k
    for k in ("frames", "future_frames"):                                     # float32 states: <= 1 level, rarely
        diff = np.abs(ex[k].astype(int) - mine[k].astype(int))
        assert diff.max() <= 1 and (diff > 0).mean() < 1e-4, k
    b = W.training_batch(ex, tiny.cfg)
    n = len(idx)
    assert b["video"].shape == (n, 48, 3, 16, 16) and b["actions"].shape == (n, 16, 2)
    assert b["context"].shape == (n, 8, 64) and b["proprio"].shape == (n, 4)
    # frame 0 is the observed frame, frames 1, 2 the frames at t + 8 and t + 16
    assert np.array_equal(W.decode_latents(b["video"])[:, 0], ex["frames"][:, -1])
    assert np.array_equal(W.decode_latents(b["video"])[:, 1:], ex["future_frames"])
    losses = plugin.loss(tiny.train(), b, generator=torch.Generator().manual_seed(0))
    tiny.eval()
    assert all(torch.isfinite(v) for v in losses.values())
    assert torch.allclose(losses["total"], losses["video"] + losses["action"])


def test_policy_fn_shapes_and_fixed_noise(plugin, tiny):
    obs = P.Push2DEnv("push_short", 3).reset([1, 2, 3])
    fn = W.make_policy_fn(plugin, tiny, seed=42)
    a, b = fn(obs), fn(obs)
    assert a.shape == (3, 16, 2) and a.dtype == np.float64
    assert np.array_equal(a, b)                                               # same noise every call
    assert not np.array_equal(a, W.make_policy_fn(plugin, tiny, seed=43)(obs))


def test_calibration_set_deterministic_and_from_dcal_only(plugin, tiny):
    c1 = W.calibration_set(plugin, tiny, n=6, protocol_seed=42)
    c2 = W.calibration_set(plugin, tiny, n=6, protocol_seed=42)
    roles = P.data_roles(42, n_cal=6)
    assert [t["seed"] for t in c1] == roles.cal
    assert [t["id"] for t in c1] == list(range(6))
    held_out = set(roles.prof) | set(roles.val) | set(roles.test)
    assert not set(roles.cal) & held_out
    for t1, t2 in zip(c1, c2):
        assert set(t1) == {"id", "seed", "video", "actions", "context", "proprio"}
        for k in ("video", "actions", "context", "proprio"):
            assert torch.equal(t1[k], t2[k]), k
        p = t1["video"].shape[0]
        assert p >= 2
        assert t1["video"].shape == (p, 48, 3, 16, 16) and t1["actions"].shape == (p, 16, 2)
        assert t1["context"].shape == (p, 8, 64) and t1["proprio"].shape == (p, 4)
        assert t1["video"].abs().max() <= 1.0 and torch.isfinite(t1["actions"]).all()
    # tasks alternate: trajectory 0 is push_short, 1 push_long (context differs by task id)
    assert not torch.equal(c1[0]["context"][0], c1[1]["context"][0])
    assert torch.equal(c1[0]["context"][0], c1[2]["context"][0])
    # the observed frame is the expert demo's initial state at point 0
    s0 = P.initial_state(c1[1]["seed"], "push_long")
    img = P.render(s0.agent, s0.pucks, s0.goals)
    assert np.abs(W.decode_latents(c1[1]["video"][:1])[0, 0].astype(int) - img[0].astype(int)).max() <= 1
    # usable as the policy input, as FastWAMPlugin.trajectory_obs takes it
    obs = plugin.trajectory_obs(c1[0])
    assert plugin.policy(tiny, obs).shape == (c1[0]["video"].shape[0], 16, 2)
    # another protocol seed draws another D_cal
    assert [t["seed"] for t in W.calibration_set(plugin, tiny, n=6, protocol_seed=43)] == P.data_roles(43, n_cal=6).cal


def test_data_roles_disjoint_from_training_demos():
    train = set(P.train_seeds(3000, W.TRAIN_SEED_OFFSET))
    for ps in (42, 43, 44, 0, 7):
        r = P.data_roles(ps)
        sets = {k: set(v) for k, v in r.as_dict().items()}
        names = sorted(sets)
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                assert not sets[names[i]] & sets[names[j]], (ps, names[i], names[j])
        for k in names:
            assert not sets[k] & train, (ps, k)          # training demos never touch D_cal / D_prof / D_val / D_test
        assert sets["cal"] <= set(P.train_seeds(W.TRAIN_SEED_OFFSET))


def test_expert_chunk_labels():
    """Clean data: the expert-chunk labels are the demo's own next actions; noisy data: frames and labels still match
    the clean expert rollout from each visited state."""
    seeds = [21, 22]
    ex = W.collect_chunk_examples("push_short", seeds, 0.0)
    d = collect_demos("push_short", seeds, 0.0, frame_stride=1)
    ds = ChunkDataset(d, horizon=16, n_hist=1, hist_stride=1, video_stride=W.VIDEO_STRIDE)
    order = np.lexsort((ex["t"], ex["traj"]))
    b = ds.get_batch(np.arange(len(ds)))
    assert len(ds) == len(order)
    assert np.array_equal(b["actions"], ex["actions"][order]) and np.array_equal(b["proprio"], ex["proprio"][order])
    r = W.render_examples(ex, order)
    assert np.abs(r["future_frames"].astype(int) - b["future_frames"].astype(int)).max() <= 1
    noisy = W.collect_chunk_examples("push_short", seeds, 0.3)
    assert noisy["success"].all() and noisy["actions"].shape[1:] == (16, 2)
    i = len(noisy["t"]) // 2
    s = P.initial_states([seeds[int(noisy["traj"][i])]], "push_short")
    s.agent[:] = noisy["state"][i, :2]
    s.pucks[:] = noisy["state"][i, 2:].reshape(1, -1, 2)
    assert np.allclose(P.expert_action(s)[0], noisy["actions"][i, 0], atol=1e-4)


def test_dagger_driver_executes_the_driver_and_labels_with_the_expert():
    """With a driver, the visited states are the driver's (here: standing still), called every execute_steps steps on
    the whole batch, and every visited state is still labelled with the clean expert chunk from it."""
    seeds = [31, 32, 33]
    calls = []

    def still(obs):
        calls.append((int(obs["t"][0]), obs["image"].shape, obs["proprio"].shape))
        return np.zeros((len(obs["t"]), 16, 2))

    ex = W.collect_chunk_examples("push_short", seeds, 0.0, driver=still, execute_steps=8)
    T = P.get_task("push_short").max_steps
    assert not ex["success"].any() and (ex["lengths"] == T).all() and len(ex["t"]) == len(seeds) * T
    assert [c[0] for c in calls] == list(range(0, T, 8))
    assert calls[0][1] == (3, 64, 64, 3) and calls[0][2] == (3, 4)
    s0 = P.initial_states(seeds, "push_short")
    first = W.collect_chunk_examples("push_short", seeds, 0.0)
    for j in range(len(seeds)):
        rows = np.flatnonzero(ex["traj"] == j)
        assert np.allclose(ex["state"][rows, :2], s0.agent[j], atol=1e-6)     # never moved
        rows = rows[ex["t"][rows] < T - 16]     # later chunks run into the horizon (the expert stops there)
        f0 = np.flatnonzero((first["traj"] == j) & (first["t"] == 0))[0]
        assert np.allclose(ex["actions"][rows], first["actions"][f0], atol=1e-6)  # the expert's chunk from that state


def test_dagger_driver_bad_chunks_fail_loudly():
    with pytest.raises(ValueError, match="driver returned chunks of shape"):
        W.collect_chunk_examples("push_short", [1, 2], 0.0, driver=lambda o: np.zeros((2, 4, 2)), execute_steps=8)


def test_training_sampler_gathers_parts_like_one_tensor():
    """The training script keeps preloaded frames in parts (DAgger appends); gathering must equal indexing the
    concatenation."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "scripts" / "train_fastwam_push2d.py"
    spec = importlib.util.spec_from_file_location("train_fastwam_push2d", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    g = torch.Generator().manual_seed(0)
    parts = [torch.randint(0, 255, (n, 3, 2, 2), generator=g, dtype=torch.uint8) for n in (5, 1, 7)]
    idx = torch.randint(0, 13, (40,), generator=g)
    assert torch.equal(mod.Sampler._gather(parts, idx), torch.cat(parts)[idx])
