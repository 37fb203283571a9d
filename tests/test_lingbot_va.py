"""LingBot-VA plugin: structure counts, modes, sampler / rollout, KV cache, checkpoint folder, groups, fx tracing."""
from __future__ import annotations

import copy
import json
import os

import pytest
import torch
import torch.fx as fx
from torch import nn

from qwc import runtime
from qwc.arch import GroupDecl, validate_groups
from qwc.arch_plugins.lingbot_va import checkpoint as ck
from qwc.arch_plugins.lingbot_va import plugin as plugin_mod
from qwc.arch_plugins.lingbot_va.model import KVCache
from qwc.arch_plugins.lingbot_va.plugin import BLOCK_LINEARS, MODES, LingBotVAPlugin
from qwc.errors import AdmissibilityError, CheckpointError

P = LingBotVAPlugin()


@pytest.fixture(scope="module")
def tiny():
    return P.build("tiny", seed=0)


@pytest.fixture(scope="module")
def traj(tiny):
    return P.calibration_set(tiny, 1, seed=3)[0]


def _obs(tiny, traj):
    return {"latent": traj["video"][:, :, :1], "context": traj["context"], "neg_context": traj["neg_context"]}


def _chunk(traj, cfg, c):
    f, a = cfg.frame_chunk, cfg.action_tokens
    return traj["video"][:, :, c * f:(c + 1) * f], traj["actions"][:, c * a:(c + 1) * a]


def _same(a, b):
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_same(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)
    return a == b


# --- structure -----------------------------------------------------------------------------------------------------

def test_full_config_counts_on_meta():
    model = P.build("full", device="meta")
    cfg = model.cfg
    assert (cfg.dim, cfg.num_layers, cfg.ffn_dim, cfg.num_heads, cfg.head_dim, cfg.text_dim) == \
        (3072, 30, 14336, 24, 128, 4096)
    assert len(model.blocks) == 30
    lins = P.candidate_linears(model)
    assert len(lins) == 300 and len({s.fqn for s in lins}) == 300
    params = sum(p.numel() for p in model.parameters())
    assert abs(params - 5.09e9) / 5.09e9 < 0.01, params
    assert params == 5_089_465_566
    sd = model.state_dict()
    assert len(sd) == 841  # the released transformer index (incl. the unused Wan2.2 Conv3d patch_embedding)
    assert all(v.device.type == "meta" for v in sd.values())
    assert sd["patch_embedding_mlp.weight"].shape == (3072, 192)
    assert sd["action_embedder.weight"].shape == (3072, 30)
    assert sd["condition_embedder.time_proj.weight"].shape == (6 * 3072, 3072)
    assert sd["condition_embedder_action.text_embedder.linear_1.weight"].shape == (3072, 4096)
    assert sd["blocks.7.scale_shift_table"].shape == (1, 6, 3072)
    assert sd["blocks.0.ffn.net.0.proj.weight"].shape == (14336, 3072)
    assert sd["blocks.29.ffn.net.2.weight"].shape == (3072, 14336)
    assert sd["blocks.0.norm2.weight"].shape == (3072,) and "blocks.0.norm1.weight" not in sd
    assert sd["proj_out.weight"].shape == (192, 3072) and sd["action_proj_out.weight"].shape == (30, 3072)
    assert sd["scale_shift_table"].shape == (1, 2, 3072)
    dims = {s.role: (s.in_features, s.out_features) for s in lins if s.depth == 0}
    assert dims["ffn.0"] == (3072, 14336) and dims["ffn.2"] == (14336, 3072) and dims["self_attn.q"] == (3072, 3072)
    assert all(s.stream == "shared" and s.modes == MODES for s in lins)
    # LIBERO deployment structure
    assert cfg.tokens_per_frame == 32 and cfg.frame_chunk == 4 and cfg.action_tokens == 16
    assert cfg.cache_capacity == 15 * (4 * 32 + 16)
    assert P.streams(model) == {"video": 21, "action": 51}
    assert sum(m.calls_per_policy_step for m in P.modes(model)) == 21 + 51 + 1
    rt = P.build("robotwin", device="meta")
    assert len(rt.state_dict()) == 841 and rt.cfg.tokens_per_frame == 120 and rt.cfg.action_tokens == 32
    assert P.streams(rt) == {"video": 26, "action": 51}


def test_registration():
    archs = plugin_mod.qwc_archs()
    assert len(archs) == 1 and archs[0].name == "lingbot_va" and isinstance(archs[0], LingBotVAPlugin)
    assert {"tiny", "full", "robotwin"} <= set(P.configs)


def test_groups_validate_and_negative(tiny):
    linears = {s.fqn: s for s in P.candidate_linears(tiny)}
    vp = P.value_pathways(tiny)
    g = P.groups(tiny)
    validate_groups(g, linears, vp)
    assert len(g) == 10 * tiny.cfg.num_layers and all(x.coupling == "same_linear" and len(x.members) == 3 for x in g)
    gx = P.groups(tiny, exchangeable_depth=True)
    validate_groups(gx, linears, vp)
    assert len(gx) == 10 and all(len(x.members) == 3 * tiny.cfg.num_layers for x in gx)
    bad = [x for x in g if x.id not in ("blocks.0.attn1.to_q", "blocks.0.ffn.net.2")]
    bad.append(GroupDecl("mixed", tuple((f, m) for f in ("blocks.0.attn1.to_q", "blocks.0.ffn.net.2") for m in MODES),
                         "shared_value_pathway"))
    with pytest.raises(AdmissibilityError, match=r"blocks\.0\.attn1\.to_q.*blocks\.0\.ffn\.net\.2"):
        validate_groups(bad, linears, vp)


# --- fx tracing ----------------------------------------------------------------------------------------------------

class _LeafLinear(fx.Tracer):
    def is_leaf_module(self, m, qualname):
        return isinstance(m, nn.Linear)


@pytest.mark.parametrize("mode", MODES)
def test_fx_trace_every_mode(tiny, mode):
    spec = {m.name: m for m in P.modes(tiny)}[mode]
    cls = type("M", (type(tiny),), {"forward": getattr(type(tiny), spec.method)})
    root = copy.copy(tiny)
    root.__class__ = cls
    graph = _LeafLinear().trace(root)
    gm = fx.GraphModule(root, graph)
    targets = {n.target for n in graph.nodes if n.op == "call_module"}
    want = {f"blocks.{i}.{sub}" for i in range(tiny.cfg.num_layers) for _, sub in BLOCK_LINEARS}
    assert want <= targets, sorted(want - targets)
    inputs = P.example_inputs(tiny, mode, batch=2, seed=1)
    with torch.no_grad():
        assert _same(tuple(gm(*inputs)), tuple(getattr(tiny, spec.method)(*inputs)))


# --- sampler, rollout, cache ---------------------------------------------------------------------------------------

def test_chunk_loop_runs_in_step_contexts_and_is_deterministic(tiny, traj):
    cfg = tiny.cfg
    seen = []
    model = copy.copy(tiny)  # instance attributes shadow the methods: record the context of every network call
    for name in MODES:
        fn = getattr(tiny, name)
        setattr(model, name, (lambda f, n: lambda *a: (seen.append((n, runtime.current())), f(*a))[1])(fn, name))

    def run(seed):
        r = P.start_rollout(model, _obs(tiny, traj), seed=seed)
        a0, lat0 = r.infer_chunk(model)
        r.commit(model, *_chunk(traj, cfg, 0))
        a1, lat1 = r.infer_chunk(model)
        return a0, lat0, a1, lat1, r

    a0, lat0, a1, lat1, r = run(7)
    per_chunk = (cfg.video_steps + 1) + (cfg.action_steps + 1)
    assert len(seen) == 2 * per_chunk + 1
    assert all(ctx is not None and ctx.mode == n for n, ctx in seen)
    steps = [(c.mode, c.stream, c.step) for _, c in seen]
    assert steps[:cfg.video_steps + 1] == [("video_denoise", "video", i) for i in range(cfg.video_steps + 1)]
    assert steps[cfg.video_steps + 1:per_chunk] == [("action_denoise", "action", i)
                                                    for i in range(cfg.action_steps + 1)]
    assert steps[per_chunk] == ("commit", "video", cfg.video_steps)
    assert a0.shape == (2, cfg.action_tokens, len(cfg.used_action_channels))
    assert lat0.shape == (2, cfg.in_channels, cfg.frame_chunk, cfg.latent_h, cfg.latent_w)
    assert torch.equal(lat0[:, :, :1], traj["video"][:, :, :1])        # chunk 0 is conditioned on the observation
    assert torch.equal(a0[:, :cfg.action_per_frame], torch.zeros_like(a0[:, :cfg.action_per_frame]))
    assert torch.isfinite(a1).all() and torch.isfinite(lat1).all()
    assert r.chunk == 1 and r.frame == cfg.frame_chunk
    # cache: committed chunk kept (2 = ground truth), chunk 1's predicted video + action K/V kept as predicted
    assert r.cache.used == cfg.chunk_tokens + cfg.video_tokens + cfg.action_tokens
    assert int(r.cache.is_pred.sum()) == cfg.video_tokens + cfg.action_tokens
    assert r.cache.k.shape[1] == 4  # CFG: batch 2B
    b0, blat0, b1, blat1, _ = run(7)
    assert _same((a0, lat0, a1, lat1), (b0, blat0, b1, blat1))
    c0, *_ = run(8)
    assert not torch.equal(a0, c0)


def test_policy_matches_rollout_and_calibration(tiny, traj):
    cfg = tiny.cfg
    obs = P.trajectory_obs(traj)
    assert obs["history_latents"].shape[2] == cfg.frame_chunk
    a = P.policy(tiny, obs, seed=5)
    r = P.start_rollout(tiny, obs, seed=5)
    r.infer_chunk(tiny)
    r.commit(tiny, obs["history_latents"], obs["history_actions"])
    b, _ = r.infer_chunk(tiny)
    assert torch.equal(a, b)
    assert torch.equal(P.policy(tiny, obs, seed=5), a)
    c1, c2 = P.calibration_set(tiny, 2, seed=3), P.calibration_set(tiny, 2, seed=3)
    assert _same([c["video"] for c in c1], [c["video"] for c in c2]) and not torch.equal(c1[0]["video"], c1[1]["video"])
    assert torch.equal(c1[0]["video"], traj["video"])


def test_text_path_is_computed_once_per_rollout_where_nothing_can_tell(tiny, traj, monkeypatch):
    """The embedded text and each block's cross-attention text K/V are kept across the calls of a rollout
    of one mode (model._TextMemo): the same actions, bit for bit, as recomputing them in every call (any module hook,
    e.g. a calibration statistic, turns the memo off, but the contract's once-per-mode record); a weight written in
    place starts afresh."""
    from qwc.arch_plugins.lingbot_va import model as lm
    obs = P.trajectory_obs(traj)
    n = {"kv": 0}
    kv = lm.WanTransformerBlock.text_kv

    def counted(self, ctx):
        n["kv"] += 1
        return kv(self, ctx)
    monkeypatch.setattr(lm.WanTransformerBlock, "text_kv", counted)
    m = copy.deepcopy(tiny)
    a = P.policy(m, obs, seed=5)
    memo_calls, n["kv"] = n["kv"], 0
    hooks = [mod.register_forward_hook(lambda *x: None) for mod in m.modules()]
    b = P.policy(m, obs, seed=5)
    for h in hooks:
        h.remove()
    # once per block and run of calls of one mode: (video, action) x 2 chunks + the commit between
    runs = 5
    assert obs["history_latents"].shape[2] == m.cfg.frame_chunk
    assert torch.equal(a, b) and memo_calls == runs * m.cfg.num_layers < n["kv"]
    with torch.no_grad():
        m.blocks[0].attn2.to_k.weight.mul_(1.5)       # a new version of a weight: recomputed, and it matters
    n["kv"] = 0
    c = P.policy(m, obs, seed=5)
    assert n["kv"] == runs * m.cfg.num_layers and not torch.equal(a, c)
    ref = copy.deepcopy(m)
    for mod in ref.modules():
        mod.register_forward_hook(lambda *x: None)
    assert torch.equal(P.policy(ref, obs, seed=5), c)


def test_snapshot_restore_bit_identical_and_non_mutating(tiny, traj):
    cfg = tiny.cfg
    r = P.start_rollout(tiny, _obs(tiny, traj), seed=11)
    r.infer_chunk(tiny)
    r.commit(tiny, *_chunk(traj, cfg, 0))
    snap = P.snapshot(r)
    assert _same(snap, r) and snap.cache.k is not r.cache.k and snap.cache.valid is not r.cache.valid
    record = copy.deepcopy(snap)
    branch = P.restore(snap)
    a_branch, _ = branch.infer_chunk(tiny)
    branch.commit(tiny, *_chunk(traj, cfg, 1))
    branch.infer_chunk(tiny)
    assert _same(snap, record)                      # the replayed branch did not touch the snapshot
    again = P.restore(snap)
    assert _same(again, record)                     # bit-identical round trip
    a_again, _ = again.infer_chunk(tiny)
    a_orig, _ = r.infer_chunk(tiny)
    assert torch.equal(a_branch, a_again) and torch.equal(a_branch, a_orig)
    assert _same(snap, record)


def test_kv_cache_eviction_keeps_capacity(tiny, traj):
    cfg = tiny.cfg
    c = KVCache.empty(cfg, 1)
    cap = c.capacity
    assert cap == (cfg.attn_window // 2) * cfg.chunk_tokens
    kv = lambda n, val: torch.full((cfg.num_layers, 1, n, cfg.num_heads, cfg.head_dim), float(val))
    n = cfg.chunk_tokens
    assert c.write(kv(n, 0), kv(n, 0), 0) is None and c.used == 0          # temporary: nothing kept
    for i in range(cfg.attn_window // 2):
        c.write(kv(n, i + 1), kv(n, i + 1), 2)
    assert c.used == cap
    c.write(kv(n, 99), kv(n, 99), 2)                                          # evicts the oldest chunk
    assert c.used == cap
    kept = set(c.k[0, 0, c.valid, 0, 0].tolist())
    assert 1.0 not in kept and {2.0, 99.0} <= kept
    c.write(kv(5, 7), kv(5, 7), 1)
    assert c.used == cap and int(c.is_pred.sum()) == 5
    c.clear_predicted()
    assert c.used == cap - 5 and not c.is_pred.any()
    c.make_room(cap)
    assert c.used == 0
    with pytest.raises(ValueError):
        c.make_room(cap + 1)
    # a long episode never grows the pool past its capacity
    r = P.start_rollout(tiny, _obs(tiny, traj), seed=1)
    for k in range(cfg.attn_window // 2 + 2):
        r.infer_chunk(tiny)
        r.commit(tiny, *_chunk(traj, cfg, k % 2))
        assert r.cache.used <= r.cache.capacity
    assert r.cache.used == min(r.cache.capacity, (cfg.attn_window // 2 + 2) * cfg.chunk_tokens)


def test_commit_equals_two_update2_forwards(tiny, traj):
    cfg = tiny.cfg
    lat, act = _chunk(traj, cfg, 0)
    acts = torch.zeros(2, cfg.action_tokens, cfg.action_dim)
    acts[..., list(cfg.used_action_channels)] = act
    ctx = traj["context"]
    off = torch.zeros(1)
    t0 = torch.zeros(2, cfg.frame_chunk)
    with torch.no_grad():
        c = KVCache.empty(cfg, 2)
        k, v = tiny.commit(lat, acts, ctx, off, *c.inputs())
        _, kv_, vv_ = tiny.video_denoise(lat, t0, ctx, off, *c.inputs())
        c.write(kv_, vv_, 2)
        _, ka, va = tiny.action_denoise(acts, t0, ctx, off, *c.inputs())
    torch.testing.assert_close(k, torch.cat([kv_, ka], 2), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(v, torch.cat([vv_, va], 2), rtol=1e-5, atol=1e-6)


# --- loss ----------------------------------------------------------------------------------------------------------

def test_loss_terms_and_mask(tiny, traj):
    g = lambda: torch.Generator().manual_seed(0)
    out = P.loss(tiny, traj, g())
    assert set(out) == {"video", "action", "total"} and P.loss_weights == {"video": 1.0, "action": 1.0}
    assert all(torch.isfinite(v) and v > 0 for v in out.values())
    torch.testing.assert_close(out["total"], out["video"] + out["action"])
    assert torch.equal(P.loss(tiny, traj, g())["total"], out["total"])
    out["total"].backward()
    assert tiny.blocks[1].ffn.net[2].weight.grad is not None and tiny.action_embedder.weight.grad is not None
    tiny.zero_grad(set_to_none=True)
    cfg = tiny.cfg
    m = tiny.train_mask(2)
    lv, la = cfg.video_tokens, cfg.action_tokens
    nv, cv, na, ca = 0, 2 * lv, 4 * lv, 4 * lv + 2 * la     # segment starts (2 chunks each)
    assert m.shape == (4 * lv + 4 * la,) * 2
    assert not m[nv:nv + 2 * lv, na:na + 2 * la].any()        # noisy video never sees noisy actions
    assert not m[nv:nv + lv, cv:cv + lv].any()                # ... nor the clean copy of its own chunk
    assert m[nv + lv:nv + 2 * lv, cv:cv + lv].all()           # chunk 1 noisy video sees chunk 0 clean video
    assert m[na:na + la, cv:cv + lv].all()                    # chunk 0 noisy actions see chunk 0 clean video
    assert not m[cv:cv + lv, nv:nv + 2 * lv].any()            # clean never sees noisy
    assert not m[cv:cv + lv, cv + lv:cv + 2 * lv].any()       # clean is block-causal


# --- checkpoint folder ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def saved(tiny, tmp_path_factory):
    single = tmp_path_factory.mktemp("single")
    P.save(tiny, str(single))
    sharded = tmp_path_factory.mktemp("sharded")
    P.save(tiny, str(sharded), max_shard_bytes=600_000)
    return single, sharded


def _policy_out(model, traj):
    return P.policy(model, P.trajectory_obs(traj), seed=2)


def test_checkpoint_round_trip(tiny, traj, saved):
    single, sharded = saved
    tdir = sharded / "transformer"
    index = json.loads((tdir / ck.INDEX).read_text())
    shards = sorted(set(index["weight_map"].values()))
    assert len(shards) > 1 and len(index["weight_map"]) == len(tiny.state_dict())
    assert all(ck.SHARD_RE.match(s) for s in shards) and shards[0].endswith(f"-of-{len(shards):05d}.safetensors")
    assert json.loads((single / "transformer" / "config.json").read_text())["_class_name"] == "WanTransformer3DModel"
    inputs = {mode: P.example_inputs(tiny, mode, batch=2, seed=4) for mode in MODES}
    with torch.no_grad():
        ref = {mode: getattr(tiny, mode)(*inputs[mode]) for mode in MODES}
    for path in (single, single / "transformer", sharded):
        m = P.load(str(path))
        assert m.qwc_config == "tiny"
        assert _same(list(m.state_dict().items()), list(tiny.state_dict().items()))
        with torch.no_grad():
            assert all(_same(tuple(getattr(m, mode)(*inputs[mode])), tuple(ref[mode])) for mode in MODES)
    assert torch.equal(_policy_out(m, traj), _policy_out(tiny, traj))
    assert P.load(str(single), config="tiny").cfg == tiny.cfg


def _rewrite(folder, fn):
    """Apply fn to the single-file state dict and save it back."""
    from safetensors.torch import load_file, save_file
    f = os.path.join(folder, "transformer", ck.SINGLE)
    state = load_file(f)
    fn(state)
    save_file(state, f)


@pytest.mark.parametrize("case,match", [
    ("missing", r"missing keys \(1\): blocks\.1\.attn2\.to_v\.bias"),
    ("unexpected", r"unexpected keys \(1\): blocks\.9\.extra\.weight"),
    ("shape", r"blocks\.0\.ffn\.net\.2\.weight: shape \(128, 255\), expected \(128, 256\)"),
    ("dtype", r"blocks\.0\.attn1\.to_q\.bias: dtype torch\.int64"),
])
def test_checkpoint_key_errors(tiny, tmp_path, case, match):
    P.save(tiny, str(tmp_path))
    edits = {
        "missing": lambda s: s.pop("blocks.1.attn2.to_v.bias"),
        "unexpected": lambda s: s.__setitem__("blocks.9.extra.weight", torch.zeros(2)),
        "shape": lambda s: s.__setitem__("blocks.0.ffn.net.2.weight", torch.zeros(128, 255)),
        "dtype": lambda s: s.__setitem__("blocks.0.attn1.to_q.bias", torch.zeros(128, dtype=torch.int64)),
    }
    _rewrite(str(tmp_path), edits[case])
    with pytest.raises(CheckpointError, match=match):
        P.load(str(tmp_path))


def test_checkpoint_nan(tiny, tmp_path):
    P.save(tiny, str(tmp_path))
    _rewrite(str(tmp_path), lambda s: s["proj_out.bias"].__setitem__(0, float("nan")))
    with pytest.raises(CheckpointError, match=r"proj_out\.bias .*NaN"):
        P.load(str(tmp_path))


def _sharded(tiny, tmp_path):
    P.save(tiny, str(tmp_path), max_shard_bytes=600_000)
    tdir = tmp_path / "transformer"
    return tdir, json.loads((tdir / ck.INDEX).read_text())


def test_checkpoint_missing_shard(tiny, tmp_path):
    tdir, index = _sharded(tiny, tmp_path)
    victim = sorted(set(index["weight_map"].values()))[1]
    os.remove(tdir / victim)
    with pytest.raises(CheckpointError, match=f"missing: {victim}"):
        P.load(str(tmp_path))


def test_checkpoint_key_in_two_shards(tiny, tmp_path):
    from safetensors.torch import load_file, save_file
    tdir, index = _sharded(tiny, tmp_path)
    a, b = sorted(set(index["weight_map"].values()))[:2]
    key = next(k for k, s in index["weight_map"].items() if s == a)
    st = load_file(tdir / b)
    st[key] = tiny.state_dict()[key].clone()
    save_file(st, tdir / b)
    with pytest.raises(CheckpointError, match=rf"{key}.*(two shards|index says {a})"):
        P.load(str(tmp_path))


def test_checkpoint_key_not_where_index_says(tiny, tmp_path):
    tdir, index = _sharded(tiny, tmp_path)
    a, b = sorted(set(index["weight_map"].values()))[:2]
    key = next(k for k, s in index["weight_map"].items() if s == a)
    index["weight_map"][key] = b
    (tdir / ck.INDEX).write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match=rf"{key} is in shard {a} but the index says {b}"):
        P.load(str(tmp_path))
    del index["weight_map"][key]
    (tdir / ck.INDEX).write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match=rf"{key} is in shard {a} but the index does not list it"):
        P.load(str(tmp_path))


@pytest.mark.parametrize("damage", ["truncated", "corrupt"])
def test_checkpoint_truncated_or_corrupt(tiny, tmp_path, damage):
    tdir, index = _sharded(tiny, tmp_path)
    victim = tdir / sorted(set(index["weight_map"].values()))[0]
    data = victim.read_bytes()
    victim.write_bytes(data[:-1000] if damage == "truncated" else data[:8] + b"{not json" + data[17:])
    with pytest.raises(CheckpointError, match=rf"{victim.name} cannot be read \(truncated or corrupt\?\)"):
        P.load(str(tmp_path))


def test_checkpoint_config_mismatch(tiny, saved, tmp_path):
    single, _ = saved
    with pytest.raises(CheckpointError, match=r"does not match the requested config 'full'.*num_attention_heads=4"):
        P.load(str(single), config="full")
    P.save(tiny, str(tmp_path))
    conf_path = tmp_path / "transformer" / "config.json"
    conf = json.loads(conf_path.read_text())
    conf["ffn_dim"] = 512
    conf_path.write_text(json.dumps(conf))
    with pytest.raises(CheckpointError, match=r"ffn_dim=512"):
        P.load(str(tmp_path), config="tiny")
    del conf["qwc_config"]
    conf_path.write_text(json.dumps(conf))
    with pytest.raises(CheckpointError, match=r"matches none of the configs"):
        P.load(str(tmp_path))
    with pytest.raises(CheckpointError, match=r"not a directory"):
        P.load(str(tmp_path / "nowhere"))
