"""LingBot-VA on push2d: the released closed loop (persistent cache, commit keyframes + executed actions), its cache
over many chunks, the teacher-forced training sequences, D_cal, replay recording, compile + eval, and a closed-loop
smoke test of the bundled checkpoint (fails if its behaviour collapses)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import qwc
from qwc.errors import CheckpointError
from qwc.benchmark_plugins.push2d import lingbot_adapter as L
from qwc.benchmark_plugins import push2d as P2
from qwc.benchmark_plugins.push2d import fastwam_adapter as W
from qwc.evaluate import evaluate
from qwc.plugins import registry
from qwc.benchmark import calibration_for
from qwc.benchmark_plugins.push2d.plugin import LINGBOT_CHECKPOINT

BUNDLED = LINGBOT_CHECKPOINT
META = Path(str(BUNDLED) + ".json")
PUSH2D = registry().benchmark("push2d")


@pytest.fixture(scope="module")
def plugin():
    return registry().arch("lingbot_va")


@pytest.fixture(scope="module")
def model(plugin):
    return plugin.build("push2d", seed=0).eval()


@pytest.fixture(scope="module")
def demo(model):
    """Clean expert demos of two push_long training seeds (above TRAIN_SEED_OFFSET)."""
    return L.collect_sequences("push_long", [W.TRAIN_SEED_OFFSET + 5, W.TRAIN_SEED_OFFSET + 6], 0.0, L.geometry(model))


def _start(plugin, model, demo, seed=42):
    geo = L.geometry(model)
    video, acts = zip(*[L._episode_tensors(demo, i, geo, 40) for i in range(len(demo["states"]))])
    video, acts = torch.stack(video), torch.stack(acts)
    ctx = W.contexts_for(np.full(len(video), demo["task_id"]), model.cfg)
    return plugin.start_rollout(model, {"latent": video[:, :, :1], "context": ctx}, seed=seed), video, acts


# --- the chunk timeline ----------------------------------------------------------------------------------------------

def test_config_and_geometry(plugin, model):
    cfg = model.cfg
    n = sum(p.numel() for p in model.parameters())
    assert 300_000 < n < 1_500_000, n
    assert (cfg.in_channels, cfg.latent_h, cfg.latent_w) == (48, 16, 16) and cfg.used_action_channels == (0, 1)
    assert not cfg.use_cfg and cfg.cfg_prob == 0.0
    geo = L.geometry(model)
    assert geo.actions == cfg.action_tokens == 8 and geo.frame_chunk == 2 and geo.per_frame == 4
    # chunk 0 at step 0 executes frame 1's 4 actions; chunk c >= 1 at 4 (2c - 1) executes all 8
    assert [geo.call_time(c) for c in range(4)] == [0, 4, 12, 20]
    assert [geo.executed(c) for c in range(3)] == [4, 8, 8]
    assert geo.frame_times(0).tolist() == [0, 4] and geo.frame_times(2).tolist() == [16, 20]
    assert geo.slot_steps(0).tolist() == [-4, -3, -2, -1, 0, 1, 2, 3]
    assert geo.slot_steps(1).tolist() == list(range(4, 12))
    for c in range(1, 5):   # the chunk's first action is the one executed at its call time, its last keyframe ends it
        assert geo.slot_steps(c)[0] == geo.call_time(c) and geo.frame_times(c)[-1] == geo.call_time(c + 1)
    assert L.rollout_kwargs(model) == {"execute_steps": 8, "n_hist": 2, "hist_stride": 4}
    assert geo.chunks_for(250) == 32 and geo.chunks_for(4) == 1 and geo.chunks_for(5) == 2
    with pytest.raises(ValueError, match="action channels"):
        L.geometry(plugin.build("tiny"))


# --- the closed loop ---------------------------------------------------------------------------------------------

def test_closed_loop_commits_observed_keyframes_and_executed_actions(plugin, model, monkeypatch):
    from qwc.arch_plugins.lingbot_va.plugin import Rollout
    commits, obs_seen = [], []
    orig = Rollout.commit

    def spy(self, m, keyframes, executed):
        commits.append((keyframes.clone(), executed.clone(), self.chunk))
        return orig(self, m, keyframes, executed)

    monkeypatch.setattr(Rollout, "commit", spy)
    pol = L.ClosedLoopPolicy(plugin, model, seed=42)
    outs = []

    def fn(obs):
        obs_seen.append({k: np.array(v) for k, v in obs.items()})
        outs.append(pol(obs))
        return outs[-1]

    seeds = P2.data_roles(42).test[:3]
    r = P2.rollout(fn, "push_short", seeds, max_steps=28, progress=False, **L.rollout_kwargs(model))
    assert r["policy_calls"] == 4 and len(commits) == 3 and pol.state.chunk == 3
    assert [o.shape[1] for o in outs] == [4, 8, 8, 8]          # chunk 0 executes frame 1's actions only
    assert [int(o["t"][0]) for o in obs_seen] == [0, 4, 12, 20]
    for k, (kf, ex, chunk) in enumerate(commits):
        assert chunk == k
        assert torch.equal(kf, W.encode_frames(obs_seen[k + 1]["frames"]))      # the observed keyframes ...
        assert obs_seen[k + 1]["frames"].shape[1] == 2
        env = outs[k]
        sent = W.normalize_actions(env / np.maximum(1.0, np.linalg.norm(env, axis=-1, keepdims=True)))
        assert torch.allclose(ex[:, -env.shape[1]:], sent.float(), atol=1e-6)  # ... and the executed actions
        if k == 0:
            assert torch.equal(ex[:, :4], torch.zeros_like(ex[:, :4]))       # frame 0's zero action condition
    # frame 0 of chunk 0's keyframes is the first observation, its frame 1 the observation 4 steps later
    assert np.array_equal(obs_seen[1]["frames"][:, 0], obs_seen[0]["image"])
    # the loop is deterministic: same seeds, same noise seed -> same episodes
    r2 = L.closed_loop(plugin, model, "push_short", seeds, max_steps=28)
    assert np.array_equal(r2["final_dist"], r["final_dist"])


def test_next_chunk_depends_on_committed_history(plugin, model, demo):
    base, video, acts = _start(plugin, model, demo)
    base.infer_chunk(model)
    forks = [base.snapshot() for _ in range(3)]
    kf, ex = video[:, :, :2], acts[:, :8]
    forks[0].commit(model, kf, ex)
    forks[1].commit(model, kf, ex)
    changed = kf.clone()
    changed[:, :, 1] = torch.flip(changed[:, :, 1], dims=[-1])           # another observed keyframe
    forks[2].commit(model, changed, ex)
    a0, a1, a2 = (f.infer_chunk(model)[0] for f in forks)
    assert torch.equal(a0, a1)
    assert (a0 - a2).abs().max() > 1e-4
    other = base.snapshot()
    ex2 = ex.clone()
    ex2[:, 4:] = -ex2[:, 4:]                                              # other executed actions
    other.commit(model, kf, ex2)
    assert (other.infer_chunk(model)[0] - a0).abs().max() > 1e-4


def test_infer_chunk_on_given_keyframes(plugin, model, demo):
    """infer_chunk(video=...) (the history probe's "true" / "other episode" streams): the chunk's keyframes replace the
    imagined ones and only the cache-writing call runs on them; the noise drawn is the normal call's; a wrong shape
    fails naming it."""
    base, video, acts = _start(plugin, model, demo)
    base.infer_chunk(model)
    base.commit(model, video[:, :, :2], acts[:, :8])
    imagined, given, other = base.snapshot(), base.snapshot(), base.snapshot()
    kf = video[:, :, 2:4]
    calls = []
    orig = model.video_denoise
    model.video_denoise = lambda *a, **k: calls.append(1) or orig(*a, **k)
    try:
        a_img, _ = imagined.infer_chunk(model)
        n_imagined = len(calls)
        a_true, lat = given.infer_chunk(model, video=kf)
    finally:
        del model.video_denoise
    assert n_imagined == model.cfg.video_steps + 1 and len(calls) - n_imagined == 1
    assert torch.equal(lat, kf)
    assert torch.equal(given.rng_state, imagined.rng_state)              # the action loop drew the same noise
    a_other, _ = other.infer_chunk(model, video=kf.roll(1, 0))
    assert (a_other - a_true).abs().max() > 1e-6 and (a_img - a_true).abs().max() > 1e-6
    with pytest.raises(ValueError, match=r"video must be \(2, 48, 2, 16, 16\)"):
        base.snapshot().infer_chunk(model, video=kf[:, :, :1])


def test_closed_loop_refuses_a_broken_timeline(plugin, model):
    pol = L.ClosedLoopPolicy(plugin, model)
    env = P2.Push2DEnv("push_short", 2)
    obs = env.reset([1, 2])
    obs["frames"], obs["active"] = obs["image"][:, None], np.ones(2, bool)
    with pytest.raises(RuntimeError, match="first call at t > 0"):
        pol({**obs, "t": np.array([3, 3])})
    pol(obs)
    for _ in range(2):                                                      # chunk 1 is due at step 4, not 2
        obs = env.step(np.zeros((2, 2)))[0]
    with pytest.raises(RuntimeError, match="must be sampled at step 4"):
        pol({**obs, "frames": np.stack([obs["image"]] * 2, 1), "active": np.ones(2, bool)})
    for _ in range(2):
        obs = env.step(np.zeros((2, 2)))[0]
    with pytest.raises(ValueError, match="keyframes"):
        pol({**obs, "frames": obs["image"][:, None], "active": np.ones(2, bool)})
    with pytest.raises(ValueError, match="executes every action of a chunk"):
        PUSH2D.rollout(plugin, model, "push_short", [1], execute_steps=5)
    with pytest.raises(qwc.errors.BenchmarkError, match="does not support arch 'lingbot_va' config 'tiny'; it "
                                                         "supports fastwam \\(config tiny\\); lingbot_va"):
        PUSH2D.closed_loop(plugin, plugin.build("tiny"), [1])


def test_cache_over_many_chunks(plugin, model, demo):
    """Past attn_window // 2 chunks the pool evicts the oldest writes, so after every commit it holds exactly the last
    attn_window // 2 committed chunks (never a predicted entry), with the K/V each commit wrote."""
    cfg = model.cfg
    keep = cfg.attn_window // 2
    r, video, acts = _start(plugin, model, demo)
    written = []
    orig_write = r.cache.write

    def write(k, v, update_cache):
        slots = orig_write(k, v, update_cache)
        if update_cache == 2:
            written.append((slots.clone(), k.clone()))
        return slots

    r.cache.write = write
    n = 32                                                         # push_long's 250 steps
    for c in range(n):
        r.infer_chunk(model)
        assert r.cache.used <= r.cache.capacity
        r.commit(model, video[:, :, 2 * c:2 * c + 2], acts[:, 8 * c:8 * c + 8])
        assert r.cache.used == min(c + 1, keep) * cfg.chunk_tokens and not r.cache.is_pred.any()
        ids = sorted(set(r.cache.ids[r.cache.valid].tolist()))
        assert len(ids) == min(c + 1, keep)
        for slots, k in written[-min(c + 1, keep):]:               # the kept chunks are the newest, unmodified
            assert r.cache.valid[slots].all()
            assert torch.equal(r.cache.k[:, :, slots], k)
    assert r.frame == 2 * n and r.chunk == n
    a, lat = r.infer_chunk(model)
    assert torch.isfinite(a).all() and torch.isfinite(lat).all()


# --- training data ---------------------------------------------------------------------------------------------------

def test_dagger_sequences_with_every_chunk_driven_are_the_models_own_rollout(plugin, model):
    """noisy_frac 1, no noise: every chunk is the learner's, committed as executed, so the collected trajectories are
    its released closed loop's (same noise seed), chunk for chunk."""
    geo = L.geometry(model)
    seeds = [W.TRAIN_SEED_OFFSET + 11, W.TRAIN_SEED_OFFSET + 12]
    d = L.collect_sequences("push_short", seeds, 0.0, geo, noisy_frac=1.0, driver=L.ModelDriver(plugin, model, 42))
    assert all(x.all() for x in d["noisy"])            # every chunk driven: history only
    r = L.closed_loop(plugin, model, "push_short", seeds, seed=42)
    assert np.array_equal(d["length"], r["steps"])
    final = np.stack([st[-1] for st in d["states"]])
    goal_d = np.linalg.norm(final[:, 2:4] - d["goals"][:, 0], axis=1)
    assert np.allclose(goal_d, r["final_dists"][:, 0], atol=1e-4), (goal_d, r["final_dists"])
    assert not np.allclose(d["actions"][0][:16], d["actions"][1][:16])    # the driver's actions, per episode


def test_dagger_sequences_mix_expert_and_driver_chunks(plugin, model):
    """The driver's chunks are executed on the noisy chunks, the expert's on the others; the driver is committed the
    keyframes and the actions that were executed, expert chunks included."""
    from qwc.benchmark_plugins.push2d import expert_action
    geo = L.geometry(model)

    class Recorder(L.ModelDriver):
        def __init__(self):
            super().__init__(plugin, model, 42)
            self.chunks, self.commits = [], []

        def _sample(self):
            out = super()._sample()
            self.chunks.append(out)
            return out

        def next(self, keyframes, executed):
            self.commits.append((keyframes, executed))
            return super().next(keyframes, executed)

    drv = Recorder()
    seeds = [W.TRAIN_SEED_OFFSET + 21, W.TRAIN_SEED_OFFSET + 22]
    d = L.collect_sequences("push_long", seeds, 0.0, geo, noisy_frac=0.5, driver=drv)
    for i in range(2):
        nz = d["noisy"][i]
        assert nz.any() and not nz.all()
        for c in range(len(nz)):
            t0 = geo.call_time(c)
            k = geo.executed(c)
            got = d["actions"][i][t0:t0 + k]
            if nz[c]:
                want = P2._clip_norm(drv.chunks[c][i][:len(got)])
                assert np.allclose(got, want, atol=1e-6), c
            else:
                st = P2.initial_states([seeds[i]], "push_long")
                for a in d["actions"][i][:t0]:
                    st = P2.step_state(st, a[None].astype(np.float64))
                assert np.allclose(expert_action(st)[0], got[0], atol=1e-3), c
    # the commit of chunk c-1: its keyframes (rendered states at its frame times) and its executed slots
    c = 3
    kf, ex = drv.commits[c - 1]
    st = d["states"][0][geo.frame_times(c - 1)]
    want = L._render_states(st, np.repeat(d["goals"][0][None], len(st), 0))
    assert np.array_equal(kf[0], want)
    steps = geo.slot_steps(c - 1)
    assert np.allclose(ex[0], d["actions"][0][steps], atol=1e-7)
    with pytest.raises(ValueError, match="keyframes"):
        drv.next(kf[:, :1], ex)


def test_training_sequences(plugin, model):
    geo = L.geometry(model)
    cfg = model.cfg
    seeds = [W.TRAIN_SEED_OFFSET, W.TRAIN_SEED_OFFSET + 1]
    d = L.collect_sequences("push_short", seeds, [0.0, 0.5], geo, noisy_frac=0.5)
    assert d["success"].all()
    assert [len(x) for x in d["noisy"]] == [geo.chunks_for(int(n)) for n in d["length"]]
    assert not d["noisy"][0].any() and d["noisy"][1].any() and not d["noisy"][1].all()
    # the history is what was executed: replaying the executed actions reproduces the states
    for i, s0 in enumerate(seeds):
        st = P2.initial_states([s0], "push_short")
        for a in d["actions"][i]:
            st = P2.step_state(st, a[None].astype(np.float64))
        assert np.allclose(np.concatenate([st.agent, st.pucks.reshape(1, -1)], 1), d["states"][i][-1], atol=1e-5)
    # clean chunks execute the scripted expert's own actions, noisy ones do not
    from qwc.benchmark_plugins.push2d import expert_action
    for c in range(len(d["noisy"][1])):
        t = geo.call_time(c)
        st = P2.initial_states([seeds[1]], "push_short")
        for a in d["actions"][1][:t]:
            st = P2.step_state(st, a[None].astype(np.float64))
        same = np.allclose(expert_action(st)[0], d["actions"][1][t], atol=1e-3)   # float32 replay drift
        assert same != bool(d["noisy"][1][c]), c
    tab = L.chunk_table(d, geo, cfg.train_chunks - 1)
    starts = L.sequence_starts(tab, cfg.train_chunks)
    rows, first, w = L.sequence_rows(tab, starts, cfg.train_chunks)
    assert (w.sum(1) > 0).all() and first.sum() == 2 and (w[~first, 0] == 0).all()
    assert not w[tab["chunk"][rows] >= tab["n_chunks"][tab["traj"][rows]]].any()      # past the end: history only
    noisy_rows = np.concatenate([tab["first_row"][i] + np.flatnonzero(d["noisy"][i]) for i in range(2)])
    assert not tab["scored"][noisy_rows].any()
    assert np.array_equal(tab["actions"][tab["first_row"]][:, :4], np.zeros((2, 4, 2)))  # chunk 0's condition slots
    b = L.sequence_batch(tab, starts[:4], cfg)
    assert b["video"].shape == (4, 48, 6, 16, 16) and b["actions"].shape == (4, 24, 2)
    b2 = L.sequence_batch(tab, starts[:4], cfg, frames=torch.from_numpy(L.render_table(tab)))
    assert all(torch.equal(b[k], b2[k]) for k in b)
    r0 = tab["first_row"][0]
    assert torch.equal(b["video"][0, :, :2], W.encode_frames(L._render_states(
        d["states"][0][[0, 4]], np.repeat(d["goals"][:1], 2, 0))[None])[0])
    assert torch.allclose(b["actions"][0, 4:8], W.normalize_actions(d["actions"][0][:4]))
    assert r0 == 0
    # the loss ignores what it does not score: a zero-weight chunk, chunk 0's frame-0 slots
    g = lambda: torch.Generator().manual_seed(0)
    ref = plugin.loss(model, b, g())
    i = int(np.flatnonzero(~first[:4])[0])
    alt = {k: v.clone() for k, v in b.items()}
    alt["chunk_weight"][i, 1:] = 0.0
    zeroed = plugin.loss(model, alt, g())
    assert not torch.allclose(zeroed["action"], ref["action"])
    alt["actions"] = alt["actions"].clone()
    alt["video"] = alt["video"].clone()
    # changing a chunk that nothing scored sees (the last chunk of a sequence whose later chunks weigh 0) is invisible
    alt["actions"][i, 16:] += 1.0
    alt["video"][i, :, 4:] += 0.5
    assert torch.allclose(plugin.loss(model, alt, g())["action"], zeroed["action"])
    j = int(np.flatnonzero(first[:4])[0])
    alt2 = {k: v.clone() for k, v in b.items()}
    alt2["actions"][j, :4] = 5.0                    # frame 0's slots of chunk 0 are the zero condition either way
    out = plugin.loss(model, alt2, g())
    assert torch.allclose(out["action"], ref["action"]) and torch.allclose(out["video"], ref["video"])
    with pytest.raises(ValueError, match="chunk_weight"):
        plugin.loss(model, {**b, "chunk_weight": b["chunk_weight"][:, :2]}, g())


def test_training_seeds_never_touch_a_data_role():
    import importlib.util
    spec = importlib.util.spec_from_file_location("train_lb", Path(__file__).parents[1] / "scripts" /
                                                  "train_lingbot_push2d.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a = mod.parse_args([])
    used = set(P2.train_seeds(a.demos_short + a.demos_long, mod.TRAIN_OFFSET)) | set(P2.train_seeds(4000, mod.TRAIN_OFFSET))
    assert mod.TRAIN_OFFSET >= W.TRAIN_SEED_OFFSET
    for ps in (7, 42, 43, 44):
        for role, seeds in P2.data_roles(ps).as_dict().items():
            assert not used & set(seeds), (ps, role)


# --- calibration, recording ------------------------------------------------------------------------------------------

def test_calibration_set_is_d_cal(plugin, model):
    cal = calibration_for(plugin, model, 4, 42)
    roles = P2.data_roles(42, n_cal=4)
    assert [c["seed"] for c in cal] == roles.cal and [c["id"] for c in cal] == [0, 1, 2, 3]
    assert [c["task"] for c in cal] == ["push_short", "push_long"] * 2
    for c in cal:
        k = c["video"].shape[2] // 2
        assert c["video"].shape == (1, 48, 2 * k, 16, 16) and c["actions"].shape == (1, 8 * k, 2)
        first = P2.initial_states([c["seed"]], c["task"])
        img = P2.render(first.agent, first.pucks, first.goals)
        assert torch.equal(c["video"][:, :, 0], W.encode_frames(img)[:, :, 0])     # frame 0 = the first observation
        assert torch.equal(c["actions"][:, :4], torch.zeros(1, 4, 2))
    obs = plugin.trajectory_obs(cal[1])
    assert obs["history_latents"].shape[2] == cal[1]["video"].shape[2] - 2
    assert plugin.policy(model, obs).shape == (1, 8, 2)
    synth = calibration_for(plugin, plugin.build("tiny"), 1, 3)
    assert synth[0]["video"].shape[1] == 48 and "task" not in synth[0]


def test_recorded_rollout_shares_unchanged_cache_and_replays(plugin, model):
    from qwc.replay import record_calls, replay
    modes = plugin.modes(model)
    with record_calls(model, modes, {"video", "action"}) as calls:
        PUSH2D.rollout(plugin, model, "push_short", [3, 4], max_steps=20)
    per_chunk = model.cfg.video_steps + 1 + model.cfg.action_steps + 1 + 1
    assert len(calls) == 3 * per_chunk - 1                # 3 chunks sampled, 2 committed
    video = [c for c in calls if c.mode == "video_denoise"]
    # the video loop of a chunk reads one unchanged cache: one stored copy, shared by its calls
    assert video[1].args[4] is video[0].args[4] and video[6].args[4] is video[5].args[4]
    assert video[5].args[4] is not video[0].args[4]
    # each snapshot is its call's input: replaying a chunk's calls under the FP model reproduces them exactly
    s = replay(calls, model, model, "action", model.cfg.action_steps + 1)
    assert s == [0.0] * (model.cfg.action_steps + 1)


# --- compile + eval ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bundled(plugin):
    assert BUNDLED.is_dir(), f"bundled checkpoint {BUNDLED} is missing (scripts/train_lingbot_push2d.py writes it)"
    assert PUSH2D.bundled_checkpoint("lingbot_va", "push2d") == str(BUNDLED)
    assert PUSH2D.bundled_checkpoint("lingbot_va", "tiny") is None
    return plugin.load(str(BUNDLED))


def test_push2d_p2_config_is_a_benchmark_config_without_a_bundled_folder(plugin, tmp_path):
    # the (1, 2, 2)-patch config: 64 tokens per latent frame, the same loop; the one bundled folder names push2d,
    # so push2d_p2 gets no bundled checkpoint, and a saved push2d_p2 folder loads back as push2d_p2
    m = plugin.build("push2d_p2", seed=0).eval()
    assert m.cfg.video_tokens == 2 * 64 == 4 * plugin.build("push2d", seed=0).cfg.video_tokens   # 2 latent frames a chunk
    assert PUSH2D.supports_pair("lingbot_va", "push2d_p2") and PUSH2D.bundled_checkpoint("lingbot_va", "push2d_p2") is None
    plugin.save(m, tmp_path / "p2")
    assert plugin.load(str(tmp_path / "p2")).qwc_config == "push2d_p2"
    with pytest.raises(CheckpointError, match="patch"):
        plugin.load(str(tmp_path / "p2"), "push2d")
    r = PUSH2D.rollout(plugin, m, "push_short", [3, 4], max_steps=12)
    assert r["success"].shape == (2,)


@pytest.fixture(scope="module")
def rtn(tmp_path_factory, bundled):
    out = tmp_path_factory.mktemp("lb") / "rtn"
    art = qwc.compile(arch="lingbot_va", config="push2d", recipe="rtn-w4a4", out=out, progress=False)
    assert art.manifest["checkpoint"]["path"] == "bundled:lingbot_va_push2d"
    assert art.manifest["calibration"]["trajectories"] == 32
    return out


def test_cli_eval_of_a_compiled_artifact(tmp_path, rtn):
    import argparse
    from qwc.evaluate import register_cli
    p = argparse.ArgumentParser(prog="qwc")
    register_cli(p.add_subparsers(dest="cmd", required=True))
    out = tmp_path / "r.json"
    a = p.parse_args(["eval", str(rtn), "--benchmark", "push2d", "--task", "push_short", "--episodes", "2",
                      "--seeds", "42", "--json", str(out), "--quiet", "--max-steps", "20"])
    assert a.fn(a) == 0
    r = json.loads(out.read_text())
    assert r["model"]["kind"] == "artifact" and r["per_seed"][0]["policy_calls"] == 3
    assert 0 < r["expert_chunk_rel_mse"] < 2.0


def test_open_loop_error_vs_the_fp_folder(rtn):
    q = evaluate(str(rtn), task="push_short", episodes=2, protocol_seeds=(42,), progress=False, max_steps=12,
                 reference=str(BUNDLED), open_loop_trajectories=4, expert_error=False)
    ol = q["open_loop"]
    assert ol["rel_mse_mean"] > 0 and ol["noise_floor_rel_mse_mean"] > 0 and ol["states_per_seed"] >= 4 * 4
    assert q["model"]["recipe"] == "rtn-w4a4"
    fp = evaluate(str(BUNDLED), task="push_short", episodes=2, protocol_seeds=(42,), progress=False, max_steps=12,
                  reference=str(BUNDLED), open_loop_trajectories=4, expert_error=False)
    assert fp["model"]["kind"] == "checkpoint" and fp["open_loop"]["rel_mse_mean"] == 0.0


def test_replay_schedule_compiles_on_closed_loop_rollouts(tmp_path, plugin, bundled):
    """quantwams' replay-audited schedule, CI-sized: FP and all-low-bit rollouts through the released loop recorded,
    their calls replayed, the audit run on D_val episodes."""
    art = qwc.compile(arch="lingbot_va", config="push2d", out=tmp_path / "rep", progress=False, calib_size=2,
                      pipeline="assign_formats{w=nvfp4,a=nvfp4},schedule{stream=action,k=2,method=replay,rollouts=2,"
                               "val_episodes=2,task=push_short}")
    s = art.plan.schedules["action"]
    ev = s.evidence
    steps = bundled.cfg.action_steps + 1
    assert len(s.protected_steps) == 2 and len(ev["S_replay"]) == len(ev["S_syn"]) == steps
    assert ev["recorded_states"] > 0 and ev["recorded_states"] % steps == 0       # whole chunks of action calls
    assert s.method in ("replay", "synthetic (replay rejected)") and "audit" in ev
    assert all(v > 0 for v in ev["S_replay"])


def test_bundled_checkpoint_closed_loop_smoke(plugin, bundled):
    """16 push_short episodes of protocol seed 42 with the bundled FP folder, and its open-loop chunk error vs the
    expert (chunks sampled against the cache of clean expert demos of D_val seeds). Thresholds follow what the
    checkpoint measured (its JSON, docs/push2d.md). While the closed loop barely pushes (the bundled CPU-trained
    model's pushing progress is ~0), the chunk error is what catches a collapse: it may not exceed
    max(1.25 x measured, measured + 0.1), capped below 0.95 (a model that stands still scores 1.0, an untrained one
    ~2.9); success may not fall below 60% of the measured success minus 10 points, and where the measured pushing
    progress (the share of the initial puck-goal distance removed) is above 0.05, the smoke's may not fall below half
    of it."""
    meta = json.loads(META.read_text())
    assert bundled.qwc_config == meta["config"] == "push2d"
    measured = meta["test"]["push_short"]
    r = evaluate(bundled, plugin, "push_short", episodes=16, protocol_seeds=(42,), progress=False)

    def initial_dist(seeds):
        return float(P2.initial_states(list(seeds), "push_short").distances().mean())

    n = measured["episodes_per_seed"]
    init_measured = np.mean([initial_dist(P2.data_roles(s).test[:n]) for s in measured["protocol_seeds"]])
    progress_measured = 1.0 - measured["final_dist_mean"] / init_measured
    progress = 1.0 - r["final_dist_mean"] / initial_dist(P2.data_roles(42).test[:16])
    m = measured["expert_chunk_rel_mse"]
    bound = min(0.95, max(1.25 * m, m + 0.1))
    print(f"\n[push2d smoke] bundled LingBot-VA push_short: success {r['success_mean']:.3f} (measured "
          f"{measured['success_mean']:.3f}), progress {progress:.3f} (measured {progress_measured:.3f}), chunk error "
          f"vs expert {r['expert_chunk_rel_mse']:.3f} (measured {m:.3f}, bound {bound:.3f})")
    assert r["success_mean"] >= 0.6 * measured["success_mean"] - 0.1
    assert r["expert_chunk_rel_mse"] <= bound
    if progress_measured > 0.05:
        assert progress >= 0.5 * progress_measured


def test_default_recipe_follows_the_config_benchmark(plugin):
    """quantwams (replay-audited schedules, closed-loop rollouts) only where the config has the push2d loop."""
    from qwc.compiler import default_recipe
    reg = registry()
    assert default_recipe(reg, plugin, "push2d") == "quantwams"
    assert default_recipe(reg, plugin, "tiny") == "quantwams-synthetic"
    assert default_recipe(reg, reg.arch("fastwam"), "tiny") == "quantwams"


def test_history_probe_splits_chunk0_from_later_chunks(plugin, model):
    """benchmarks/lingbot_history_probe.py: the copy baseline is a property of the demos (the same for any model), and
    an untrained model is worse than standing still on every chunk."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("probe", Path(__file__).parents[1] / "benchmarks" /
                                                  "lingbot_history_probe.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a = mod.probe(plugin, model, "push_short", 42, 2)
    b = mod.probe(plugin, plugin.build("push2d", seed=1).eval(), "push_short", 42, 2)
    assert set(a) == {"chunk0", "later", "copy"} and a["copy"] == b["copy"] and 0 < a["copy"] < 1
    assert a["chunk0"] > 1 and a["later"] > 1 and a["chunk0"] != b["chunk0"]
    # the other video streams: same labels and copy baseline, other chunk errors (a random model reads its frames)
    t = mod.probe(plugin, model, "push_short", 42, 2, video_stream="true")
    o = mod.probe(plugin, model, "push_short", 42, 2, video_stream="other episode")
    assert t["copy"] == o["copy"] == a["copy"] and len({a["later"], t["later"], o["later"]}) == 3
    with pytest.raises(ValueError, match="video_stream"):
        mod.probe(plugin, model, "push_short", 42, 2, video_stream="noise")


def test_loss_drops_the_action_history_of_chosen_sequences_only(plugin, model, demo, monkeypatch):
    geo = L.geometry(model)
    tab = L.chunk_table(demo, geo, model.cfg.train_chunks - 1)
    starts = L.sequence_starts(tab, model.cfg.train_chunks)[:3]
    b = L.sequence_batch(tab, starts, model.cfg, "cpu")
    seen = []
    orig = model.forward_train

    def spy(xv, video, tv, xa, clean_actions, ta, ctx):
        seen.append((xa.clone(), clean_actions.clone()))
        return orig(xv, video, tv, xa, clean_actions, ta, ctx)

    monkeypatch.setattr(model, "forward_train", spy)
    g = lambda: torch.Generator().manual_seed(0)
    ref = plugin.loss(model, b, g())
    out = plugin.loss(model, {**b, "drop_action_history": torch.tensor([False, True, False])}, g())
    (xa0, ca0), (xa1, ca1) = seen
    assert torch.equal(xa0, xa1)                                    # same noisy inputs, same targets
    assert torch.equal(ca1[[0, 2]], ca0[[0, 2]]) and not ca1[1].any() and ca0[1].any()
    assert not torch.equal(out["action"], ref["action"])
    with pytest.raises(ValueError, match="drop_action_history"):
        plugin.loss(model, {**b, "drop_action_history": torch.tensor([True])}, g())
