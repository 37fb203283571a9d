"""The LingBot-VA architecture plugin: configs, the diffusers checkpoint folder, modes, groups, sampler, rollout, loss.

Streams and step indices (what ``step_context`` receives):
  - stream "video", mode "video_denoise": steps 0 .. T-1 are the Euler steps, step T is the extra t = 0 call that
    writes the predicted video K/V (update_cache=1);
  - stream "action", mode "action_denoise": likewise 0 .. Ta-1, and Ta = the t = 0 call writing predicted action K/V;
  - mode "commit" runs under stream "video" at step T (it is a t = 0 forward, like the video loop's last call).
So ``streams()`` reports T + 1 and Ta + 1 step indices per stream (the sampler's ``video_steps`` / ``action_steps``
config fields stay the Euler step counts: 20 / 50 on LIBERO).

A chunk (released ``_infer`` + ``_compute_kv_cache``): video loop T + 1 calls, action loop Ta + 1 calls, then commit:
clear the predicted entries and keep the K/V of the observed keyframes + executed actions (update_cache=2). With
classifier-free guidance every call runs batch 2B (conditional context first, then the negative context) and the cache
holds both halves, as in the released server.
"""
from __future__ import annotations

import copy
import weakref
from dataclasses import dataclass, replace
from typing import Optional

import torch

from qwc import batch_rows
from qwc import device as noise
from qwc.arch import ArchPlugin, BlockDecl, BlockProgram, CalibField, GroupDecl, LinearSpec, ModeSpec, StepCall
from qwc.arch_plugins.fastwam.plugin import flow_sigmas
from qwc.plugins import hookimpl
from qwc.runtime import step_context

from . import checkpoint as ckpt
from .model import KVCache, LingBotVAConfig, WanTransformer3DModel

FULL = LingBotVAConfig()
CONFIGS = {
    "full": FULL,
    # the full widths with 4 blocks: the full model's code paths and per-Linear sizes at 0.83B params
    "mid": replace(FULL, num_layers=4),
    # RoboTwin post-train: same transformer; 2 latent frames / chunk, 16 actions / frame, 120 tokens / frame
    # (T-shaped three-camera canvas 24 x 20 latents), attn_window 72, 16 used action channels, 25 / 50 steps.
    "robotwin": replace(FULL, latent_h=24, latent_w=20, frame_chunk=2, action_per_frame=16,
                        used_action_channels=tuple(range(16)), attn_window=72, video_steps=25, action_steps=50,
                        action_shift=1.0),
    # CPU-sized: same loop structure, fewer steps (steps are config fields)
    "tiny": replace(FULL, num_heads=4, head_dim=32, num_layers=2, ffn_dim=256, text_dim=64, freq_dim=64, text_len=8,
                    in_channels=48, out_channels=48, action_dim=30, latent_h=4, latent_w=4, frame_chunk=2,
                    action_per_frame=2, used_action_channels=(0, 1, 2, 3), attn_window=6, video_steps=4,
                    action_steps=6),
    # push2d (the push2d benchmark's LingBot-VA adapter): 48 x 16 x 16 latents from the space-to-depth "VAE", (1, 4, 4)
    # patches -> 16 tokens per latent frame (for CPU speed; docs/push2d.md); 2 latent frames x 4 actions = 8 actions
    # per chunk (keyframes every 4 steps); 2-D actions in channels 0, 1 of the released 30; cache of attn_window // 2
    # = 3 chunks, trained on sequences of train_chunks = 3 chunks; no CFG (guidance 1, no text dropout); short
    # CPU-sized sampler loops.
    "push2d": replace(FULL, num_heads=4, head_dim=32, num_layers=3, ffn_dim=512, text_dim=64, freq_dim=64, text_len=8,
                      in_channels=48, out_channels=48, action_dim=30, patch=(1, 4, 4), latent_h=16, latent_w=16, frame_chunk=2,
                      action_per_frame=4, used_action_channels=(0, 1), attn_window=6, video_steps=4, action_steps=8,
                      video_shift=5.0, action_shift=1.0, video_guidance=1.0, action_guidance=1.0, cfg_prob=0.0,
                      train_chunks=3),
}
# push2d with the released (1, 2, 2) patch: 64 tokens per latent frame, one token = an 8x8-pixel tile (192 values into
# 128 dimensions, as Fast-WAM tiny). The (1, 4, 4) model does not read the scene (docs/push2d.md, LingBot-VA); this is
# the config its retraining uses. Four times the video tokens: about 4x the CPU cost of a rollout.
CONFIGS["push2d_p2"] = replace(CONFIGS["push2d"], patch=(1, 2, 2))

# (role, submodule path inside a block): roles use the same vocabulary as Fast-WAM so the core can compare archs
BLOCK_LINEARS = (("self_attn.q", "attn1.to_q"), ("self_attn.k", "attn1.to_k"), ("self_attn.v", "attn1.to_v"),
                 ("self_attn.o", "attn1.to_out.0"), ("cross_attn.q", "attn2.to_q"), ("cross_attn.k", "attn2.to_k"),
                 ("cross_attn.v", "attn2.to_v"), ("cross_attn.o", "attn2.to_out.0"), ("ffn.0", "ffn.net.0.proj"),
                 ("ffn.2", "ffn.net.2"))
MODES = ("video_denoise", "action_denoise", "commit")
COMMIT_STREAM = "video"   # commit runs at step index video_steps (t = 0) of the video stream


def _cfg_batch(x: torch.Tensor, use_cfg: bool) -> torch.Tensor:
    return torch.cat([x, x], dim=0) if use_cfg else x


def _guide(pred: torch.Tensor, scale: float, use_cfg: bool) -> torch.Tensor:
    if not use_cfg:
        return pred
    cond, uncond = pred.chunk(2, dim=0)
    return uncond + scale * (cond - uncond) if scale > 1 else cond


@dataclass
class Rollout:
    """Episode state of the closed loop: the persistent K/V cache, the chunk position and the sampler RNG state.

    ``snapshot()`` / ``restore()`` deep-copy everything (tensors included), so a branch replayed from a snapshot never
    mutates the recorded state.
    """
    cfg: LingBotVAConfig
    cache: KVCache
    context: torch.Tensor            # [B, Lt, text_dim]
    neg_context: torch.Tensor        # [B, Lt, text_dim]
    init_latent: torch.Tensor        # [B, C, 1, H, W]: the first observation (conditions chunk 0)
    rng_state: torch.Tensor          # CPU generator state for the per-chunk noise
    chunk: int = 0
    frame: int = 0                   # latent frame index of the next chunk (frame_st_id)
    last_latents: torch.Tensor | None = None
    last_actions: torch.Tensor | None = None

    @classmethod
    def start(cls, model, obs: dict, seed: int = 42) -> "Rollout":
        cfg = model.cfg
        ctx = obs["context"]
        b = ctx.shape[0]
        neg = obs.get("neg_context")
        neg = torch.zeros_like(ctx) if neg is None else neg
        p = next(model.parameters())
        g = torch.Generator().manual_seed(int(seed))
        return cls(cfg, KVCache.empty(cfg, 2 * b if cfg.use_cfg else b, device=p.device, dtype=p.dtype),
                   ctx, neg, obs["latent"], g.get_state())

    @property
    def batch(self) -> int:
        return self.context.shape[0]

    def snapshot(self) -> "Rollout":
        return copy.deepcopy(self)

    @staticmethod
    def restore(snap: "Rollout") -> "Rollout":
        return copy.deepcopy(snap)

    def _ctx(self) -> torch.Tensor:
        """The calls' text context (with the negative one under CFG): one tensor for the whole rollout, so the
        recorded calls share one copy of it (qwc.replay.SnapshotStore)."""
        if not self.cfg.use_cfg:
            return self.context
        c = self.__dict__.get("_ctx_both")
        if c is None or c[0] is not self.context or c[1] is not self.neg_context:
            c = self.__dict__["_ctx_both"] = (self.context, self.neg_context,
                                              torch.cat([self.context, self.neg_context], dim=0))
        return c[2]

    def _call(self, fn, mode: str, stream: str, step: int, update_cache: int, n_new: int, *args):
        """One network call inside its step context; keeps the returned K/V according to update_cache."""
        self.cache.make_room(n_new)
        off = torch.tensor([float(self.frame)], device=self.cache.k.device)
        with step_context(mode, stream, step):
            out = fn(*args, self._ctx(), off, *self.cache.inputs())
        *head, k_new, v_new = out
        self.cache.write(k_new, v_new, update_cache)
        return head[0] if head else None

    @torch.no_grad()
    def infer_chunk(self, model, video: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Video loop then action loop of the current chunk. Returns (actions [B, A, used channels], latents).

        ``video`` [B, C, F, H, W] (a diagnostic, benchmarks/lingbot_history_probe.py): the chunk's true keyframes
        replace the imagined ones; the video loop's Euler steps are skipped, its cache-writing call runs on them (the
        same noise is drawn, so the action loop's noise is the one of the normal call)."""
        cfg, b = self.cfg, self.batch
        dev = self.cache.k.device
        use_cfg = cfg.use_cfg
        g = torch.Generator().manual_seed(0)
        g.set_state(self.rng_state)
        # rows of the full episode batch's draw where this batch is a shard of it (qwc.batch_rows)
        latents = batch_rows.randn(b, cfg.in_channels, cfg.frame_chunk, cfg.latent_h, cfg.latent_w, generator=g).to(dev)
        actions = batch_rows.randn(b, cfg.action_tokens, cfg.action_dim, generator=g).to(dev)
        self.rng_state = g.get_state()
        first = self.chunk == 0
        amask = torch.zeros(cfg.action_dim, device=dev)
        amask[list(cfg.used_action_channels)] = 1.0   # from the config: a quantized model need not carry buffers

        if video is not None:
            if tuple(video.shape) != tuple(latents.shape):
                raise ValueError(f"infer_chunk: video must be {tuple(latents.shape)}, got {tuple(video.shape)}")
            latents = video.to(dev, latents.dtype).clone()
        sig = flow_sigmas(cfg.video_steps, cfg.video_shift)     # sig[T] = 0: the cache-writing call
        # given keyframes: only the cache-writing call (step T) runs
        for i in (range(cfg.video_steps + 1) if video is None else [cfg.video_steps]):
            last = i == cfg.video_steps
            t = torch.full((b, cfg.frame_chunk), float(sig[i]) * 1000.0, device=dev)
            if first:
                latents[:, :, :1] = self.init_latent
                t[:, 0] = 0.0
            v = self._call(model.video_denoise, "video_denoise", "video", i, 1 if last else 0, cfg.video_tokens,
                           _cfg_batch(latents, use_cfg), _cfg_batch(t, use_cfg))
            if not last:
                latents = latents + _guide(v, cfg.video_guidance, use_cfg) * float(sig[i + 1] - sig[i])
        if first:
            latents[:, :, :1] = self.init_latent

        sig = flow_sigmas(cfg.action_steps, cfg.action_shift)
        for i in range(cfg.action_steps + 1):
            last = i == cfg.action_steps
            t = torch.full((b, cfg.frame_chunk), float(sig[i]) * 1000.0, device=dev)
            if first:  # chunk 0: the first latent frame's actions are the (zero) action condition at t = 0
                actions[:, :cfg.action_per_frame] = 0.0
                t[:, 0] = 0.0
            actions = actions * amask
            v = self._call(model.action_denoise, "action_denoise", "action", i, 1 if last else 0, cfg.action_tokens,
                           _cfg_batch(actions, use_cfg), _cfg_batch(t, use_cfg))
            if not last:
                actions = actions + _guide(v, cfg.action_guidance, use_cfg) * float(sig[i + 1] - sig[i])
        if first:
            actions[:, :cfg.action_per_frame] = 0.0
        actions = actions * amask
        self.last_latents, self.last_actions = latents, actions
        return actions[..., list(cfg.used_action_channels)], latents

    @torch.no_grad()
    def commit(self, model, keyframes: torch.Tensor, executed: torch.Tensor) -> None:
        """compute_kv_cache: drop the predicted entries, keep the K/V of the observed keyframes [B, C, F, H, W] and the
        executed actions [B, A, used channels] (update_cache=2), advance to the next chunk."""
        cfg, b = self.cfg, self.batch
        self.cache.clear_predicted()
        acts = executed.new_zeros(b, cfg.action_tokens, cfg.action_dim)
        acts[..., list(cfg.used_action_channels)] = executed
        use_cfg = cfg.use_cfg
        self._call(model.commit, "commit", COMMIT_STREAM, cfg.video_steps, 2, cfg.chunk_tokens,
                   _cfg_batch(keyframes, use_cfg), _cfg_batch(acts, use_cfg))
        self.chunk += 1
        self.frame += cfg.frame_chunk


class LingBotVAPlugin(ArchPlugin):
    name = "lingbot_va"
    configs = CONFIGS
    loss_weights = {"video": 1.0, "action": 1.0}
    model_class = WanTransformer3DModel

    # --- model ---------------------------------------------------------------------------------------------------

    def save(self, model, path, max_shard_bytes=None):
        ckpt.save(model, path, max_shard_bytes=max_shard_bytes)

    def load(self, path, config=None, dtype=None, device="cpu"):
        return ckpt.load(path, config=config, plugin=self, dtype=dtype, device=device)

    def activation_bytes(self, model, trajectory):
        """The K/V slot pool of the rollout (batch doubled under CFG, the model's dtype), the embedded text and every
        block's text K/V the model keeps across the calls of a rollout (model._TextMemo, fp32), plus one block's
        transients (qwc.memory.block_transient_bytes) on the largest call against a full pool, fp32."""
        from qwc.memory import block_transient_bytes, tensor_bytes
        cfg = model.cfg
        b = int(trajectory["video"].shape[0]) * (2 if cfg.use_cfg else 1)
        dtype = next(model.parameters()).dtype
        cache = KVCache.empty(cfg, b, device="meta", dtype=dtype)
        q = max(cfg.video_tokens, cfg.action_tokens, cfg.chunk_tokens)
        dim = cfg.num_heads * cfg.head_dim
        text = 4 * b * cfg.text_len * dim * (1 + 2 * cfg.num_layers)
        return tensor_bytes((cache.k, cache.v)) + text + block_transient_bytes(
            b, q, max(cfg.cache_capacity + q, cfg.text_len), dim, dim, cfg.ffn_dim, cfg.num_heads)

    def recording_bytes(self, model, trajectory, dtype):
        """The policy's recorded calls (pack_call_args): per chunk the valid K/V slots of each pool version its calls
        read (the video loop's, the action loop's with the chunk's predicted video K/V, the commit's), in ``dtype``;
        the text context with the negative one (fp32, one copy); each call's noisy input, timesteps, frame offset
        and pool mask."""
        cfg = model.cfg
        b = int(trajectory["video"].shape[0]) * (2 if cfg.use_cfg else 1)
        chunks = int(trajectory["video"].shape[2]) // cfg.frame_chunk
        cap, ct, vt = cfg.cache_capacity, cfg.chunk_tokens, cfg.video_tokens
        slots = sum(min(cap, c * ct) + min(cap, c * ct + vt) + (min(cap, c * ct) if c < chunks - 1 else 0)
                    for c in range(chunks))
        per_slot = 2 * cfg.num_layers * b * cfg.num_heads * cfg.head_dim * torch.empty((), dtype=dtype).element_size()
        context = 4 * b * cfg.text_len * cfg.text_dim
        video_in = 4 * b * (cfg.in_channels * cfg.frame_chunk * cfg.latent_h * cfg.latent_w + cfg.frame_chunk)
        action_in = 4 * b * (cfg.action_tokens * cfg.action_dim + cfg.frame_chunk)
        per_call = 4 + cap          # frame offset, pool mask
        calls = chunks * ((cfg.video_steps + 1) * (video_in + per_call) + (cfg.action_steps + 1) * (action_in + per_call))
        commits = (chunks - 1) * (video_in + action_in + per_call)
        return slots * per_slot + context + calls + commits

    # --- structure -----------------------------------------------------------------------------------------------
    def modes(self, model):
        cfg = model.cfg
        return [ModeSpec("video_denoise", "video_denoise", "video", cfg.video_steps + 1),
                ModeSpec("action_denoise", "action_denoise", "action", cfg.action_steps + 1),
                ModeSpec("commit", "commit", COMMIT_STREAM, 1)]

    def schedule_defaults(self, model):
        """Paper defaults on LIBERO: video K = 2 of 20, action K = 6 of 50; the tiny config keeps the proportions."""
        cfg = model.cfg
        return {"video": max(1, round(2 * cfg.video_steps / 20)), "action": max(1, round(6 * cfg.action_steps / 50))}

    def streams(self, model):
        """Stream -> number of step indices (Euler steps + the t = 0 cache-writing call)."""
        return {"video": model.cfg.video_steps + 1, "action": model.cfg.action_steps + 1}

    def candidate_linears(self, model):
        out = []
        for i in range(model.cfg.num_layers):
            for role, sub in BLOCK_LINEARS:
                fqn = f"blocks.{i}.{sub}"
                lin = model.get_submodule(fqn)
                out.append(LinearSpec(fqn, "shared", lin.in_features, lin.out_features, MODES, i, role))
        return out

    def blocks(self, model):
        """The shared backbone's transformer blocks, in order; each runs in every mode."""
        return [BlockDecl(f"blocks.{i}", tuple(f"blocks.{i}.{sub}" for _, sub in BLOCK_LINEARS))
                for i in range(model.cfg.num_layers)]

    def pack_call_args(self, mode, args, store):
        """A recorded call keeps only the valid slots of the K/V pool instead of the whole pool: attention masks the
        invalid slots, so the call replays to the same outputs with zeros there. The slots are kept in the compile's
        activation dtype: the pool's own on the CPU (fp32: the same inputs exactly), the autocast dtype where the
        recording runs under autocast (bf16 on a GPU compile: half the bytes, the slot values rounded to bf16, which
        the bf16 attention of those forwards reads anyway); unpacked in the pool's dtype, on the pool's device
        (also when the recording is kept on the host, qwc.replay's placement). Calls that read an unchanged pool
        share one packed copy."""
        *head, k, v, mask = args
        dev = k.device.type      # under autocast (a GPU compile's bf16 forwards) the slots are kept in its dtype
        dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else k.dtype
        pk = store.shared((k, mask), lambda: PackedSlots(k[:, :, mask].to(dtype), mask.clone(), k.dtype, k.device))
        pv = store.shared((v, mask), lambda: PackedSlots(v[:, :, mask].to(dtype), mask.clone(), v.dtype, v.device))
        return (*head, pk, pv, mask)

    def block_program(self, model, mode):
        """Step i runs backbone block i: once in video_denoise and action_denoise, and in commit for the video pass
        then for the action pass (which attends to the cache and the K/V block i just produced for the video
        tokens: the same values as the method's two stacked passes). The carry keeps the per-frame time projection
        (expanded to the tokens in each step) and the call's K/V pool arguments as recorded (packed: one layer is
        unpacked per step)."""
        cfg, blocks = model.cfg, tuple((f"blocks.{i}",) for i in range(model.cfg.num_layers))
        texts: dict[int, tuple] = {}        # the recorded calls of a rollout share one context: embedded once

        def embed_text(context):
            hit = texts.get(id(context))
            if hit is None or hit[0]() is not context or hit[1] != context._version:
                hit = texts[id(context)] = (weakref.ref(context), context._version, model.embed_text(context))
            return hit[2]
        if mode in ("video_denoise", "action_denoise"):
            video = mode == "video_denoise"

            def enter(x_in, t, context, frame_offset, cache_k, cache_v, cache_mask):
                ctx = embed_text(context)
                if video:
                    x, emb = model.patchify_embed(x_in), model.condition_embedder
                    grid, per, n = model.video_grid, cfg.tokens_per_frame, cfg.video_tokens
                else:
                    x, emb = model.action_embedder(x_in), model.condition_embedder_action
                    grid, per, n = model.action_grid, cfg.action_per_frame, cfg.action_tokens
                cos, sin = model._rope(grid, frame_offset)
                return (x, ctx, emb.time(t)[1], per, cos, sin, cache_k, cache_v, model._key_mask(cache_mask, n))

            def step(i, c):
                x, ctx, e, per, cos, sin, ck, cv, mask = c
                x, _, _ = model.blocks[i](x, ctx, e.repeat_interleave(per, dim=1), cos, sin, _pool_layer(ck, i),
                                          _pool_layer(cv, i), mask)
                return (x, *c[1:])
            return BlockProgram(enter, step, blocks)
        if mode == "commit":
            def enter(latents, actions, context, frame_offset, cache_k, cache_v, cache_mask):
                ctx = embed_text(context)
                t0 = latents.new_zeros(latents.shape[0], cfg.frame_chunk)
                xv, ev = model.patchify_embed(latents), model.condition_embedder.time(t0)[1]
                xa, ea = model.action_embedder(actions), model.condition_embedder_action.time(t0)[1]
                cos_v, sin_v = model._rope(model.video_grid, frame_offset)
                cos_a, sin_a = model._rope(model.action_grid, frame_offset)
                mask_v = model._key_mask(cache_mask, cfg.video_tokens)
                mask_a = model._key_mask(mask_v[0], cfg.action_tokens)
                return (xv, xa, ctx, ev, ea, cos_v, sin_v, cos_a, sin_a, cache_k, cache_v, mask_v, mask_a)

            def step(i, c):
                xv, xa, ctx, ev, ea, cos_v, sin_v, cos_a, sin_a, ck, cv, mask_v, mask_a = c
                blk, k_i, v_i = model.blocks[i], _pool_layer(ck, i), _pool_layer(cv, i)
                xv, kv, vv = blk(xv, ctx, ev.repeat_interleave(cfg.tokens_per_frame, dim=1), cos_v, sin_v, k_i, v_i,
                                 mask_v)
                xa, _, _ = blk(xa, ctx, ea.repeat_interleave(cfg.action_per_frame, dim=1), cos_a, sin_a,
                               torch.cat([k_i, kv], dim=1), torch.cat([v_i, vv], dim=1), mask_a)
                return (xv, xa, *c[2:])
            return BlockProgram(enter, step, blocks)
        return None

    def value_pathways(self, model):
        out = {}
        for i in range(model.cfg.num_layers):
            out[f"blocks.{i}.attn1.to_out.0"] = f"attention_output.{i}"
            out[f"blocks.{i}.attn2.to_out.0"] = f"cross_attention_output.{i}"
        return out

    def groups(self, model, exchangeable_depth=False):
        """Each physical Linear's three modes share its input columns: one "same_linear" group per Linear
        (cross-mode sharing); with exchangeable_depth, one role pooled over depth and modes."""
        layers = range(model.cfg.num_layers)
        if exchangeable_depth:
            return [GroupDecl(role, tuple((f"blocks.{i}.{sub}", m) for i in layers for m in MODES),
                              "same_role_across_depth", True) for role, sub in BLOCK_LINEARS]
        return [GroupDecl(f"blocks.{i}.{sub}", tuple((f"blocks.{i}.{sub}", m) for m in MODES), "same_linear")
                for i in layers for role, sub in BLOCK_LINEARS]

    def example_inputs(self, model, mode, batch=1, seed=0):
        """Inputs of one ``mode`` call against a cache that already holds one committed chunk."""
        if mode not in MODES:
            raise KeyError(mode)
        return self._mode_inputs(model, batch, seed)[mode]

    def control_step_calls(self, model, batch=1, seed=0):
        """One chunk of the released loop: video loop steps 0 .. T, action loop 0 .. Ta, then the commit (at step T of
        the video stream), each call at batch 2B under classifier-free guidance, against one shared cache holding a
        committed chunk (the slot pool has a fixed size: a call costs the same at any fill). The cache bookkeeping
        between calls (slot allocation, eviction) is host logic, not timed."""
        cfg = model.cfg
        inputs = self._mode_inputs(model, 2 * batch if cfg.use_cfg else batch, seed)
        calls = [StepCall("video_denoise", "video", i, "video_denoise", inputs["video_denoise"])
                 for i in range(cfg.video_steps + 1)]
        calls += [StepCall("action_denoise", "action", i, "action_denoise", inputs["action_denoise"])
                  for i in range(cfg.action_steps + 1)]
        return calls + [StepCall("commit", COMMIT_STREAM, cfg.video_steps, "commit", inputs["commit"])]

    def _mode_inputs(self, model, batch, seed):
        """mode -> inputs of one call, all against one cache that already holds one committed chunk."""
        cfg = model.cfg
        g = torch.Generator().manual_seed(seed)
        p = next(model.parameters())
        latents = torch.randn(batch, cfg.in_channels, cfg.frame_chunk, cfg.latent_h, cfg.latent_w, generator=g)
        actions = torch.randn(batch, cfg.action_tokens, cfg.action_dim, generator=g)
        context = torch.randn(batch, cfg.text_len, cfg.text_dim, generator=g)
        latents, actions, context = (x.to(p.device, p.dtype) for x in (latents, actions, context))
        cache = KVCache.empty(cfg, batch, device=p.device, dtype=p.dtype)
        off0 = torch.zeros(1, device=p.device)
        with torch.no_grad(), step_context("commit", COMMIT_STREAM, cfg.video_steps):
            k, v = model.commit(latents, actions, context, off0, *cache.inputs())
        cache.write(k, v, 2)
        off = torch.full((1,), float(cfg.frame_chunk), device=p.device)
        t = torch.full((batch, cfg.frame_chunk), 500.0, device=p.device)
        return {"video_denoise": (latents, t, context, off, *cache.inputs()),
                "action_denoise": (actions, t, context, off, *cache.inputs()),
                "commit": (latents, actions, context, off, *cache.inputs())}

    # --- behaviour -----------------------------------------------------------------------------------------------
    def start_rollout(self, model, obs, seed=42) -> Rollout:
        """A fresh episode: obs["latent"] [B, C, 1, H, W] (first observed latent frame), obs["context"]
        [B, Lt, text_dim], optional obs["neg_context"] (default zeros: the unconditional CFG context)."""
        return Rollout.start(model, obs, seed)

    @torch.no_grad()
    def policy(self, model, obs, seed=42):
        """One policy call: the action chunk [B, A, used channels] of the current chunk.

        The persistent cache makes a chunk depend on the episode so far: optional obs["history_latents"]
        [B, C, k*F, H, W] and obs["history_actions"] [B, k*A, used channels] hold k executed chunks (observed keyframes,
        executed actions); each is replayed as infer + commit before the returned chunk is sampled. Without history
        this is chunk 0 of a fresh episode.
        """
        cfg = model.cfg
        r = self.start_rollout(model, obs, seed)
        hl, ha = obs.get("history_latents"), obs.get("history_actions")
        k = 0 if hl is None else hl.shape[2] // cfg.frame_chunk
        for c in range(k):
            r.infer_chunk(model)
            r.commit(model, hl[:, :, c * cfg.frame_chunk:(c + 1) * cfg.frame_chunk],
                     ha[:, c * cfg.action_tokens:(c + 1) * cfg.action_tokens])
        actions, _ = r.infer_chunk(model)
        return actions

    def snapshot(self, state):
        return state.snapshot() if isinstance(state, Rollout) else copy.deepcopy(state)

    def restore(self, snap):
        return Rollout.restore(snap) if isinstance(snap, Rollout) else copy.deepcopy(snap)

    def loss(self, model, batch, generator=None):
        """Teacher-forced co-training loss over n chunks: batch video [B, C, n*F, H, W], actions [B, n*A, used
        channels], context [B, Lt, text_dim] (optional neg_context). One shifted sigma per chunk and stream; the clean
        copies are the conditioning; flow-matching targets noise - x, action loss over the used channels only; the
        context is replaced by the negative one with probability cfg_prob (per sample).

        Optional keys (push2d training, benchmark_plugins/push2d/lingbot_adapter.py):
          - ``first_chunk`` [B] bool: chunk 0 of the sequence is the episode's chunk 0, sampled as the rollout does:
            latent frame 0 is the observation (clean, t = 0) and its action slots are the zero condition (t = 0),
            neither scored;
          - ``chunk_weight`` [B, n]: per-chunk loss weight (0: the chunk is history only, e.g. the first chunk of a
            sequence cut from mid-episode, which sees no observation);
          - ``drop_action_history`` [B] bool: the sequence's clean action copies (the committed-action history every
            later chunk attends to) are zeroed, its targets kept: the action stream must read the video to denoise, a
            regulariser against copying the history (benchmarks/lingbot_history_probe.py).
        """
        cfg = model.cfg
        g = generator
        video, used = batch["video"], batch["actions"]
        b = video.shape[0]
        n = video.shape[2] // cfg.frame_chunk
        dev = video.device
        ch = list(cfg.used_action_channels)

        def full_actions(u):
            out = u.new_zeros(b, u.shape[1], cfg.action_dim)
            out[..., ch] = u
            return out

        actions = full_actions(used)
        tv, ta = video, actions                        # what the noisy copies denoise to
        shift = lambda s, k: k * s / (1 + (k - 1) * s)
        sv = shift(noise.rand((b, n), g, dev), cfg.video_shift)
        sa = shift(noise.rand((b, n), g, dev), cfg.action_shift)
        nv = noise.randn(video.shape, g, dev)
        na = noise.randn(actions.shape, g, dev)
        drop = noise.rand((b,), g, dev) < cfg.cfg_prob
        sv_f = sv.repeat_interleave(cfg.frame_chunk, dim=1)                     # [B, n*F]
        sa_f = sa.repeat_interleave(cfg.frame_chunk, dim=1)                     # [B, n*F] (actions per latent frame)
        wv = torch.ones(b, n * cfg.frame_chunk, device=dev)                     # video loss weight per latent frame
        wa = torch.ones(b, n * cfg.frame_chunk, device=dev)                     # action loss weight per latent frame
        first = batch.get("first_chunk")
        if first is not None:
            first = first.to(dev).bool()
            keep = (~first).float()[:, None]
            sv_f = torch.cat([sv_f[:, :1] * keep, sv_f[:, 1:]], 1)
            sa_f = torch.cat([sa_f[:, :1] * keep, sa_f[:, 1:]], 1)
            wv = torch.cat([wv[:, :1] * keep, wv[:, 1:]], 1)
            wa = torch.cat([wa[:, :1] * keep, wa[:, 1:]], 1)
            zero = torch.cat([first[:, None].expand(b, cfg.action_per_frame),
                              first.new_zeros(b, ta.shape[1] - cfg.action_per_frame)], 1)
            actions = actions.masked_fill(zero[..., None], 0.0)      # the zero action condition, as the rollout
            ta = actions
        cw = batch.get("chunk_weight")
        if cw is not None:
            if tuple(cw.shape) != (b, n):
                raise ValueError(f"lingbot_va loss: chunk_weight must be [{b}, {n}], got {tuple(cw.shape)}")
            cw_f = cw.to(dev).float().repeat_interleave(cfg.frame_chunk, dim=1)
            wv, wa = wv * cw_f, wa * cw_f
        clean_actions = actions
        dh = batch.get("drop_action_history")
        if dh is not None:
            if tuple(dh.shape) != (b,):
                raise ValueError(f"lingbot_va loss: drop_action_history must be [{b}], got {tuple(dh.shape)}")
            clean_actions = actions.masked_fill(dh.to(dev).bool()[:, None, None], 0.0)
        sa_t = sa_f.repeat_interleave(cfg.action_per_frame, dim=1)              # [B, n*A]
        xv = (1 - sv_f[:, None, :, None, None]) * tv + sv_f[:, None, :, None, None] * nv
        xa = (1 - sa_t[..., None]) * ta + sa_t[..., None] * na
        ctx = batch["context"]
        neg = batch.get("neg_context")
        neg = torch.zeros_like(ctx) if neg is None else neg
        ctx = torch.where(drop[:, None, None], neg, ctx)
        pv, pa = model.forward_train(xv, video, sv_f * 1000, xa, clean_actions, sa_f * 1000, ctx)
        amask = model.action_channel_mask.to(pa.device).float()
        ev = ((pv - (nv - tv)) ** 2).mean(dim=(1, 3, 4))                        # [B, n*F]
        wa_t = wa.repeat_interleave(cfg.action_per_frame, dim=1)                # [B, n*A]
        ea = (((pa - (na - ta)) ** 2) * amask).sum(-1) / amask.sum()            # [B, n*A]
        lv = (ev * wv).sum() / wv.sum().clamp_min(1.0)
        la = (ea * wa_t).sum() / wa_t.sum().clamp_min(1.0)
        lw = self.loss_weights
        return {"video": lv, "action": la, "total": lw["video"] * lv + lw["action"] * la}

    def calibration_set(self, model, n, seed):
        """The arch's own synthetic calibration set (synthetic_calibration_set). A benchmark's D_cal (push2d's expert
        episodes for configs push2d / push2d_p2, qwc compile's default there) comes from the benchmark plugin."""
        return self.synthetic_calibration_set(model, n, seed)

    def synthetic_calibration_set(self, model, n, seed):
        """n synthetic seeded trajectories of ``train_chunks`` chunks (2 observation points each): observed latent
        keyframes (frame 0 = the first observation), executed actions, text and negative context."""
        cfg = model.cfg
        out = []
        for i in range(n):
            s = seed * 100003 + i
            g = torch.Generator().manual_seed(s)
            points, k = 2, cfg.train_chunks
            out.append({
                "id": i, "seed": s, "frame_chunk": cfg.frame_chunk, "action_tokens": cfg.action_tokens,
                "video": torch.randn(points, cfg.in_channels, k * cfg.frame_chunk, cfg.latent_h, cfg.latent_w,
                                     generator=g),
                "actions": torch.randn(points, k * cfg.action_tokens, len(cfg.used_action_channels),
                                       generator=g).clamp(-1, 1),
                "context": torch.randn(points, cfg.text_len, cfg.text_dim, generator=g),
                "neg_context": torch.randn(points, cfg.text_len, cfg.text_dim, generator=g) * 0.1,
            })
        return out

    def calibration_schema(self, model):
        """P observation points, k chunks of frame_chunk latent frames and action_tokens actions each."""
        cfg = model.cfg
        text = ("P", cfg.text_len, cfg.text_dim)
        return {"id": CalibField("int"), "seed": CalibField("int", required=False),
                "task": CalibField("str", required=False),
                "frame_chunk": CalibField("int", value=cfg.frame_chunk),
                "action_tokens": CalibField("int", value=cfg.action_tokens),
                "video": CalibField(shape=("P", cfg.in_channels, f"k*{cfg.frame_chunk}", cfg.latent_h, cfg.latent_w)),
                "actions": CalibField(shape=("P", f"k*{cfg.action_tokens}", len(cfg.used_action_channels))),
                "context": CalibField(shape=text), "neg_context": CalibField(shape=text)}

    def trajectory_obs(self, traj):
        """Policy inputs of a trajectory: all chunks but the last are history (infer + commit each), the policy then
        samples the last chunk's actions."""
        f, a = traj["frame_chunk"], traj["action_tokens"]
        k = traj["video"].shape[2] // f - 1
        return {"latent": traj["video"][:, :, :1], "context": traj["context"], "neg_context": traj["neg_context"],
                "history_latents": traj["video"][:, :, :k * f], "history_actions": traj["actions"][:, :k * a]}


@dataclass(frozen=True)
class PackedSlots:
    """The valid slots [layers, B, n_valid, H, hd] of a K or V slot pool (in the recording's activation dtype), the
    pool's validity mask [S], the pool's dtype (None: the slots') and the device the pool was on (None: the slots'):
    a recording kept on the host (qwc.replay's placement) unpacks there, one layer at a time for a block program."""
    slots: torch.Tensor
    mask: torch.Tensor
    dtype: torch.dtype | None = None
    device: torch.device | None = None

    def _on(self, t: torch.Tensor) -> torch.Tensor:
        dev = t.device if self.device is None else torch.device(self.device)
        return t if t.device == dev else t.to(dev, non_blocking=t.is_pinned())

    def unpack(self) -> torch.Tensor:
        """The pool [layers, B, S, H, hd] with these slots at their places and zeros in the invalid ones."""
        s, mask = self._on(self.slots), self._on(self.mask)
        full = torch.zeros((*s.shape[:2], mask.numel(), *s.shape[3:]), dtype=self.dtype or s.dtype,
                           device=s.device)
        full[:, :, mask] = s.to(full.dtype)
        return full

    def layer(self, i: int) -> torch.Tensor:
        """Layer i of the pool [B, S, H, hd]: ``unpack()[i]``, without expanding (or bringing) the other layers."""
        s, mask = self._on(self.slots[i]), self._on(self.mask)
        full = torch.zeros((s.shape[0], mask.numel(), *s.shape[2:]), dtype=self.dtype or s.dtype,
                           device=s.device)
        full[:, mask] = s.to(full.dtype)
        return full


def _pool_layer(pool, i: int) -> torch.Tensor:
    """Layer i of a K or V pool argument: a tensor [layers, ...] or its packed form (PackedSlots)."""
    return pool.layer(i) if isinstance(pool, PackedSlots) else pool[i]


@hookimpl
def qwc_archs():
    return [LingBotVAPlugin()]
