"""LingBot-VA: one shared-backbone WanTransformer3DModel that denoises video latents and action chunks.

Module names and shapes follow the released diffusers checkpoint (reference/wam-architectures.md, LingBot-VA): the
input embedders ``patch_embedding_mlp`` (video patches) and ``action_embedder``, the time/text embedders
``condition_embedder`` / ``condition_embedder_action`` (diffusers WanTimeTextImageEmbedding naming: time_embedder.
{linear_1, linear_2}, time_proj, text_embedder.{linear_1, linear_2}), 30 WanTransformerBlocks (attn1 self-attention,
attn2 text cross-attention, norm1/norm3 non-affine fp32 LayerNorm, norm2 affine, ffn.net.0.proj / ffn.net.2,
scale_shift_table) and the heads norm_out / proj_out / action_proj_out / scale_shift_table. Video and action tokens go
through the SAME block weights; only the embedders, the time embedders and the output heads differ. As in the released
forward, the text context always goes through ``condition_embedder.text_embedder`` (the action copy's text embedder is
loaded but unused), and the released transformer folder also holds the Wan2.2 Conv3d ``patch_embedding`` that the
forward never calls: it is kept (as ``patch_embedding``) so the strict loader matches the released 841 tensors.

Execution modes are pure functions of tensors, so torch.fx can trace them (no data-dependent Python control flow,
static shapes from the config). The persistent per-block K/V slot pool of attn1 enters as inputs (``cache_k``,
``cache_v`` [layers, B, S, H, hd] and the validity mask ``cache_mask`` [S]); each mode returns the K (after norm_k and
RoPE) and V of the tokens of this call, and the plain-Python :class:`KVCache` does the bookkeeping (write, evict,
clear predicted entries) between calls:

- ``video_denoise(latents, t, context, frame_offset, cache_k, cache_v, cache_mask) -> (velocity, k_new, v_new)``
- ``action_denoise(actions, t, context, frame_offset, cache_k, cache_v, cache_mask) -> (velocity, k_new, v_new)``
- ``commit(latents, actions, context, frame_offset, cache_k, cache_v, cache_mask) -> (k_new, v_new)``: the two
  update_cache=2 forwards at t = 0 on observed keyframes and executed actions (the action pass also attends to the
  K/V the video pass just produced, as in the released compute_kv_cache).
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qwc import runtime
from qwc.arch_plugins.fastwam.model import RMSNorm, apply_rope, attend, rope_tables, sinusoidal
from qwc.compute import _Fp32Call


@dataclass(frozen=True)
class LingBotVAConfig:
    # --- transformer (the diffusers config.json fields) ---
    num_heads: int = 24
    head_dim: int = 128
    num_layers: int = 30
    ffn_dim: int = 14336
    text_dim: int = 4096
    freq_dim: int = 256
    in_channels: int = 48
    out_channels: int = 48
    action_dim: int = 30
    patch: tuple[int, int, int] = (1, 2, 2)
    eps: float = 1e-6
    # --- deployment (LIBERO defaults) ---
    text_len: int = 512               # UMT5 tokens
    latent_h: int = 8                 # 128x128 cameras, VAE /16 -> 8 x 8, two cameras side by side -> 8 x 16
    latent_w: int = 16                # -> 4 x 8 = 32 tokens per latent frame
    frame_chunk: int = 4              # latent frames per chunk
    action_per_frame: int = 4         # actions per latent frame -> 16 actions per chunk
    used_action_channels: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
    attn_window: int = 30             # cache capacity: attn_window // 2 chunks
    video_steps: int = 20
    action_steps: int = 50
    video_shift: float = 5.0
    action_shift: float = 0.05
    video_guidance: float = 5.0
    action_guidance: float = 1.0
    cfg_prob: float = 0.1             # training-time text dropout (loss)
    train_chunks: int = 2             # chunks per teacher-forced training sequence (loss, calibration data)

    @property
    def dim(self) -> int:
        return self.num_heads * self.head_dim

    @property
    def patch_in(self) -> int:
        return self.in_channels * math.prod(self.patch)

    @property
    def patch_out(self) -> int:
        return self.out_channels * math.prod(self.patch)

    @property
    def grid_h(self) -> int:
        return self.latent_h // self.patch[1]

    @property
    def grid_w(self) -> int:
        return self.latent_w // self.patch[2]

    @property
    def tokens_per_frame(self) -> int:
        return self.grid_h * self.grid_w

    @property
    def video_tokens(self) -> int:
        """Video tokens per chunk."""
        return self.frame_chunk * self.tokens_per_frame

    @property
    def action_tokens(self) -> int:
        """Action tokens (= actions) per chunk."""
        return self.frame_chunk * self.action_per_frame

    @property
    def chunk_tokens(self) -> int:
        return self.video_tokens + self.action_tokens

    @property
    def cache_capacity(self) -> int:
        """Slots of the per-block K/V pool: attn_window // 2 chunks of video + action tokens (released sizing)."""
        return (self.attn_window // 2) * self.chunk_tokens

    @property
    def use_cfg(self) -> bool:
        return self.video_guidance > 1 or self.action_guidance > 1

    def diffusers_config(self) -> dict:
        """The transformer/config.json of this config (released field names)."""
        return {"_class_name": "WanTransformer3DModel", "_diffusers_version": "0.35.1",
                "patch_size": list(self.patch), "num_attention_heads": self.num_heads,
                "attention_head_dim": self.head_dim, "in_channels": self.in_channels,
                "out_channels": self.out_channels, "action_dim": self.action_dim, "text_dim": self.text_dim,
                "freq_dim": self.freq_dim, "ffn_dim": self.ffn_dim, "num_layers": self.num_layers,
                "cross_attn_norm": True, "eps": self.eps, "rope_max_seq_len": 1024, "pos_embed_seq_len": None,
                "attn_mode": "torch"}


# --- diffusers-named building blocks -------------------------------------------------------------------------------

class TimestepEmbedding(nn.Module):
    def __init__(self, in_channels: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_channels, dim)
        self.act = nn.SiLU()
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x):
        return self.linear_2(self.act(self.linear_1(x)))


class PixArtAlphaTextProjection(nn.Module):
    def __init__(self, in_features: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_features, dim)
        self.act_1 = nn.GELU(approximate="tanh")
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x):
        return self.linear_2(self.act_1(self.linear_1(x)))


class WanTimeTextImageEmbedding(nn.Module):
    def __init__(self, dim: int, freq_dim: int, text_dim: int):
        super().__init__()
        self.freq_dim = freq_dim
        self.time_embedder = TimestepEmbedding(freq_dim, dim)
        self.act_fn = nn.SiLU()
        self.time_proj = nn.Linear(dim, 6 * dim)
        self.text_embedder = PixArtAlphaTextProjection(text_dim, dim)

    def time(self, t):
        """t [B, L] in [0, 1000] -> (temb [B, L, D], timestep_proj [B, L, 6, D])."""
        temb = self.time_embedder(sinusoidal(t, self.freq_dim))  # diffusers Timesteps(flip_sin_to_cos=True)
        return temb, self.time_proj(self.act_fn(temb)).unflatten(-1, (6, -1))


class WanAttention(nn.Module):
    def __init__(self, dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(dim, dim)
        self.to_v = nn.Linear(dim, dim)
        self.to_out = nn.ModuleList([nn.Linear(dim, dim), nn.Dropout(0.0)])
        self.norm_q = RMSNorm(dim, eps)
        self.norm_k = RMSNorm(dim, eps)

    def project_out(self, out):
        """out [B, L, H, hd] -> [B, L, D]."""
        return self.to_out[1](self.to_out[0](out.flatten(-2)))


class GELUProj(nn.Module):
    """diffusers' GELU activation module: ``proj`` then tanh-approximate GELU (ffn.net.0)."""

    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)

    def forward(self, x):
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    def __init__(self, dim: int, inner: int):
        super().__init__()
        self.net = nn.ModuleList([GELUProj(dim, inner), nn.Dropout(0.0), nn.Linear(inner, dim)])

    def forward(self, x):
        for m in self.net:
            x = m(x)
        return x


# --- the text path's memo ------------------------------------------------------------------------------------------
# Every call of a rollout embeds the same text context and projects it to each block's cross-attention K / V: at the
# full widths that is most of an action step's work (2 x 512 text tokens through 4096 -> 3072 -> 3072 and two
# 3072 x 3072 projections per block, against 32 action tokens). ``_TextMemo`` keeps the last result per module and
# returns it for the same input tensor (same object, same version) under the same weights (same tensors, same
# versions), autocast state and execution mode, only where nothing can tell: no autograd, no module hooks anywhere in
# the path (but those marked ONCE_PER_MODE) or global ones (calibration statistics, call counts, block offloading see
# every call as before), plain torch modules
# (an emulated quantized Linear's numerics may depend on the step), real tensors (fx tracing, meta builds and
# torch.compile run the path as written). The result is the same tensor the call would compute (the same ops on the
# same values), so every output is unchanged. The entry goes when its input tensor does.

_PURE = (nn.Linear, nn.GELU, RMSNorm)
# a hook with this attribute set only needs to see each module run once per execution mode (the contract's record of
# which Linear ran in which mode, qwc.contract_calls): the memo keys on the mode, so it sees that run
ONCE_PER_MODE = "qwc_once_per_mode"


def _plain(mod: nn.Module) -> bool:
    for m in mod.modules():
        if type(m) not in _PURE and not isinstance(m, PixArtAlphaTextProjection):
            return False
        if any(not getattr(h, ONCE_PER_MODE, False) for h in (*m._forward_hooks.values(),
                                                                *m._forward_pre_hooks.values())):
            return False
        fwd = m.__dict__.get("forward")
        if fwd is not None and not isinstance(fwd, _Fp32Call):
            return False
    return True


class _TextMemo:
    def __init__(self):
        self.entry = None      # (weakref to the input, its version, the weights and versions, autocast key, result)

    def __deepcopy__(self, memo):      # a copied model starts empty (a shallow copy shares it: the key decides)
        return _TextMemo()

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.entry = None

    @staticmethod
    def usable(x, mods) -> bool:
        from torch.nn.modules import module as _m
        return (type(x) is torch.Tensor and x.device.type != "meta" and not torch.is_grad_enabled()
                and not torch.compiler.is_compiling() and not (_m._global_forward_hooks
                                                                or _m._global_forward_pre_hooks)
                and all(_plain(m) for m in mods))

    @staticmethod
    def _key(x, mods):
        weights = tuple((t, t._version) for m in mods for t in m.parameters())
        dev = x.device.type
        ac = (torch.is_autocast_enabled(dev), torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else None)
        ctx = runtime.current()
        return weights, (ac, None if ctx is None else ctx.mode)

    def __call__(self, x, mods, fn):
        if not self.usable(x, mods):
            return fn(x)
        weights, ac = self._key(x, mods)
        e = self.entry
        if (e is not None and e[0]() is x and e[1] == x._version and e[3] == ac and len(e[2]) == len(weights)
                and all(a is b and va == vb for (a, va), (b, vb) in zip(e[2], weights))):
            return e[4]
        out = fn(x)
        self.entry = (weakref.ref(x, self._drop), x._version, weights, ac, out)
        return out

    def _drop(self, ref) -> None:
        if self.entry is not None and self.entry[0] is ref:
            self.entry = None


class WanTransformerBlock(nn.Module):
    def __init__(self, dim: int, ffn_dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.attn1 = WanAttention(dim, heads, eps)
        self.attn2 = WanAttention(dim, heads, eps)
        self.norm2 = nn.LayerNorm(dim, eps=eps, elementwise_affine=True)
        self.ffn = FeedForward(dim, ffn_dim)
        self.norm3 = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 6, dim) / dim ** 0.5)

    def forward(self, x, ctx, e, cos, sin, k_prefix=None, v_prefix=None, mask=None):
        """x [B, L, D]; ctx [B, Lt, D] (embedded text); e [B, L, 6, D]; cos/sin [L, hd/2].

        attn1 attends to ``k_prefix``/``v_prefix`` [B, S, H, hd] (the cache) followed by this call's own keys; ``mask``
        is a boolean [1, S + L] key mask or a dense [L, S + L] mask (True = attend). Returns (x, k, v) with k after
        norm_k + RoPE: what the cache stores.
        """
        shift, scale, gate, c_shift, c_scale, c_gate = (self.scale_shift_table.unsqueeze(0) + e.float()).unbind(dim=2)
        h = (self.norm1(x.float()) * (1 + scale) + shift).type_as(x)
        a = self.attn1
        q = apply_rope(a.norm_q(a.to_q(h)).unflatten(-1, (self.heads, -1)), cos, sin)
        k = apply_rope(a.norm_k(a.to_k(h)).unflatten(-1, (self.heads, -1)), cos, sin)
        v = a.to_v(h).unflatten(-1, (self.heads, -1))
        k_all = k if k_prefix is None else torch.cat([k_prefix, k], dim=1)
        v_all = v if v_prefix is None else torch.cat([v_prefix, v], dim=1)
        out = attend(q, k_all, v_all, mask)
        x = (x.float() + a.project_out(out) * gate).type_as(x)
        c = self.attn2
        h = self.norm2(x.float()).type_as(x)
        cq = c.norm_q(c.to_q(h)).unflatten(-1, (self.heads, -1))
        ck, cv = self._text_memo(ctx, (c.to_k, c.norm_k, c.to_v), self.text_kv)
        x = x + c.project_out(attend(cq, ck, cv))
        h = (self.norm3(x.float()) * (1 + c_scale) + c_shift).type_as(x)
        x = (x.float() + self.ffn(h).float() * c_gate).type_as(x)
        return x, k, v

    def text_kv(self, ctx):
        """attn2's K (after norm_k) and V [B, Lt, H, hd] of the embedded text ``ctx``."""
        c = self.attn2
        return c.norm_k(c.to_k(ctx)).unflatten(-1, (self.heads, -1)), c.to_v(ctx).unflatten(-1, (self.heads, -1))

    @property
    def _text_memo(self) -> "_TextMemo":
        memo = self.__dict__.get("_qwc_text_memo")
        if memo is None:
            memo = self.__dict__["_qwc_text_memo"] = _TextMemo()
        return memo


# --- the transformer -----------------------------------------------------------------------------------------------

class WanTransformer3DModel(nn.Module):
    def __init__(self, cfg: LingBotVAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        # Wan2.2 Conv3d patch embedding: present in the released transformer folder, never called by the forward
        self.patch_embedding = nn.Conv3d(cfg.in_channels, d, kernel_size=cfg.patch, stride=cfg.patch)
        self.patch_embedding_mlp = nn.Linear(cfg.patch_in, d)
        self.action_embedder = nn.Linear(cfg.action_dim, d)
        self.condition_embedder = WanTimeTextImageEmbedding(d, cfg.freq_dim, cfg.text_dim)
        self.condition_embedder_action = WanTimeTextImageEmbedding(d, cfg.freq_dim, cfg.text_dim)
        self.blocks = nn.ModuleList(WanTransformerBlock(d, cfg.ffn_dim, cfg.num_heads, cfg.eps)
                                    for _ in range(cfg.num_layers))
        self.norm_out = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.proj_out = nn.Linear(d, cfg.patch_out)
        self.action_proj_out = nn.Linear(d, cfg.action_dim)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, d) / d ** 0.5)
        self.init_buffers()

    def init_buffers(self, device=None) -> None:
        """(Re-)create the non-persistent buffers: chunk-relative token grids (frame, row, col) and the action mask."""
        cfg = self.cfg
        f, r, c = torch.meshgrid(torch.arange(cfg.frame_chunk), torch.arange(cfg.grid_h), torch.arange(cfg.grid_w),
                                 indexing="ij")
        vgrid = torch.stack([f, r, c], dim=-1).reshape(-1, 3).float()
        # action j of latent frame f sits at fractional frame f + (j + 1) / (per_frame + 1), rows / cols -1
        n = cfg.action_per_frame
        ff = (torch.arange(cfg.frame_chunk)[:, None] + torch.arange(1, n + 1)[None, :] / (n + 1)).reshape(-1)
        agrid = torch.stack([ff, torch.full_like(ff, -1.0), torch.full_like(ff, -1.0)], dim=-1).float()
        amask = torch.zeros(cfg.action_dim, dtype=torch.bool)
        amask[list(cfg.used_action_channels)] = True
        for name, value in (("video_grid", vgrid), ("action_grid", agrid), ("action_channel_mask", amask)):
            self.register_buffer(name, value.to(device) if device is not None else value, persistent=False)

    # --- helpers -------------------------------------------------------------------------------------------------
    def patchify(self, latents):
        """[B, C, F, H, W] -> [B, F*h*w, C*p1*p2*p3] (released order 'b c (f p1) (h p2) (w p3) -> b (f h w) (c p1 p2 p3)')."""
        cfg = self.cfg
        p1, p2, p3 = cfg.patch
        b = latents.shape[0]
        x = latents.reshape(b, cfg.in_channels, cfg.frame_chunk // p1, p1, cfg.grid_h, p2, cfg.grid_w, p3)
        x = x.permute(0, 2, 4, 6, 1, 3, 5, 7)
        return x.reshape(b, cfg.video_tokens, cfg.patch_in)

    def unpatchify(self, tokens):
        """[B, L, p1*p2*p3*C] (released proj_out order '(n c)') -> [B, C, F, H, W]."""
        cfg = self.cfg
        p1, p2, p3 = cfg.patch
        b = tokens.shape[0]
        x = tokens.reshape(b, cfg.frame_chunk // p1, cfg.grid_h, cfg.grid_w, p1, p2, p3, cfg.out_channels)
        x = x.permute(0, 7, 1, 4, 2, 5, 3, 6)
        return x.reshape(b, cfg.out_channels, cfg.frame_chunk, cfg.latent_h, cfg.latent_w)

    def _rope(self, grid, frame_offset):
        """grid [L, 3] chunk-relative; frame_offset: 1-element float tensor (latent frame index of the chunk)."""
        shift = torch.stack([frame_offset.reshape(()), frame_offset.new_zeros(()), frame_offset.new_zeros(())])
        return rope_tables(grid + shift.to(grid.dtype), self.cfg.head_dim)

    def _time(self, embedder, t_frames, per_frame: int):
        """t_frames [B, F] per latent frame -> per-token (temb [B, L, D], e [B, L, 6, D])."""
        temb, e = embedder.time(t_frames)
        return temb.repeat_interleave(per_frame, dim=1), e.repeat_interleave(per_frame, dim=1)

    def _head(self, x, temb, proj):
        shift, scale = (self.scale_shift_table.unsqueeze(0) + temb.unsqueeze(2)).unbind(dim=2)
        return proj((self.norm_out(x.float()) * (1 + scale) + shift).type_as(x))

    def _stack(self, x, ctx, e, cos, sin, cache_k, cache_v, mask):
        ks, vs = [], []
        for i, blk in enumerate(self.blocks):
            x, k, v = blk(x, ctx, e, cos, sin, cache_k[i], cache_v[i], mask)
            ks.append(k)
            vs.append(v)
        return x, torch.stack(ks), torch.stack(vs)

    @staticmethod
    def _key_mask(cache_mask, new_tokens: int):
        """[S] validity -> [1, S + new] key mask (True = attend); this call's own tokens are always visible."""
        return torch.cat([cache_mask, torch.ones(new_tokens, dtype=torch.bool, device=cache_mask.device)])[None]

    def _video_pass(self, latents, t, ctx, frame_offset, cache_k, cache_v, cache_mask):
        cfg = self.cfg
        x = self.patchify_embed(latents)
        temb, e = self._time(self.condition_embedder, t, cfg.tokens_per_frame)
        cos, sin = self._rope(self.video_grid, frame_offset)
        x, k, v = self._stack(x, ctx, e, cos, sin, cache_k, cache_v, self._key_mask(cache_mask, cfg.video_tokens))
        return x, temb, k, v

    def _action_pass(self, actions, t, ctx, frame_offset, cache_k, cache_v, cache_mask):
        cfg = self.cfg
        x = self.action_embedder(actions)
        temb, e = self._time(self.condition_embedder_action, t, cfg.action_per_frame)
        cos, sin = self._rope(self.action_grid, frame_offset)
        x, k, v = self._stack(x, ctx, e, cos, sin, cache_k, cache_v, self._key_mask(cache_mask, cfg.action_tokens))
        return x, temb, k, v

    def patchify_embed(self, latents):
        return self.patch_embedding_mlp(self.patchify(latents))

    def embed_text(self, context):
        # the released forward embeds the text with the video condition embedder in both modes; the same context in
        # the calls of a rollout is embedded once where nothing can tell (_TextMemo)
        emb = self.condition_embedder.text_embedder
        memo = self.__dict__.get("_qwc_text_memo")
        if memo is None:
            memo = self.__dict__["_qwc_text_memo"] = _TextMemo()
        return memo(context, (emb,), emb)

    # --- execution modes -----------------------------------------------------------------------------------------
    def video_denoise(self, latents, t, context, frame_offset, cache_k, cache_v, cache_mask):
        """One video-stream call.

        latents [B, C, F, H, W] (F = frame_chunk); t [B, F] timesteps in [0, 1000] per latent frame; context
        [B, Lt, text_dim]; frame_offset [1] float (latent frame index of the chunk's first frame, RoPE); cache_k /
        cache_v [layers, B, S, H, hd]; cache_mask [S] bool. Returns (velocity [B, C, F, H, W], k_new, v_new
        [layers, B, F*tokens_per_frame, H, hd]).
        """
        ctx = self.embed_text(context)
        x, temb, k, v = self._video_pass(latents, t, ctx, frame_offset, cache_k, cache_v, cache_mask)
        return self.unpatchify(self._head(x, temb, self.proj_out)), k, v

    def action_denoise(self, actions, t, context, frame_offset, cache_k, cache_v, cache_mask):
        """One action-stream call: actions [B, A, action_dim] (A = frame_chunk * action_per_frame, frame-major); t
        [B, F] per latent frame. Returns (velocity [B, A, action_dim], k_new, v_new [layers, B, A, H, hd])."""
        ctx = self.embed_text(context)
        x, temb, k, v = self._action_pass(actions, t, ctx, frame_offset, cache_k, cache_v, cache_mask)
        return self._head(x, temb, self.action_proj_out), k, v

    def commit(self, latents, actions, context, frame_offset, cache_k, cache_v, cache_mask):
        """The update_cache=2 forwards of compute_kv_cache at t = 0: observed keyframes [B, C, F, H, W] then executed
        actions [B, A, action_dim]; the action pass attends to the cache and the video pass's new K/V. Returns
        (k_new, v_new [layers, B, F*tokens_per_frame + A, H, hd]) in [video | action] order."""
        cfg = self.cfg
        ctx = self.embed_text(context)
        t0 = latents.new_zeros(latents.shape[0], cfg.frame_chunk)
        _, _, kv_, vv_ = self._video_pass(latents, t0, ctx, frame_offset, cache_k, cache_v, cache_mask)
        ck, cv = torch.cat([cache_k, kv_], dim=2), torch.cat([cache_v, vv_], dim=2)
        cm = self._key_mask(cache_mask, cfg.video_tokens)[0]
        _, _, ka, va = self._action_pass(actions, t0, ctx, frame_offset, ck, cv, cm)
        return torch.cat([kv_, ka], dim=2), torch.cat([vv_, va], dim=2)

    # --- training ------------------------------------------------------------------------------------------------
    def train_mask(self, chunks: int) -> torch.Tensor:
        """Dense boolean mask over [noisy video | clean video | noisy action | clean action] of ``chunks`` chunks.

        The released flex-attention mask_mod, evaluated densely: block ids 2c (video of chunk c) and 2c + 1 (actions
        of chunk c); clean attends clean with id <= own; noisy attends clean with id < own (strictly earlier) and
        noisy of the same block; everything within |id difference| <= attn_window.
        """
        cfg = self.cfg
        vid = torch.arange(chunks).repeat_interleave(cfg.video_tokens) * 2
        aid = torch.arange(chunks).repeat_interleave(cfg.action_tokens) * 2 + 1
        ids = torch.cat([vid, vid, aid, aid])
        clean = torch.cat([torch.zeros_like(vid), torch.ones_like(vid), torch.zeros_like(aid), torch.ones_like(aid)]).bool()
        q, k = ids[:, None], ids[None, :]
        qc, kc = clean[:, None], clean[None, :]
        m = (qc & kc & (k <= q)) | (~qc & kc & (k < q)) | (~qc & ~kc & (k == q))
        return m & ((q - k).abs() <= cfg.attn_window)

    def forward_train(self, noisy_video, clean_video, t_video, noisy_actions, clean_actions, t_action, context):
        """Teacher-forced co-training forward over ``n`` chunks.

        noisy_video / clean_video [B, C, n*F, H, W]; t_video [B, n*F] per latent frame; noisy_actions / clean_actions
        [B, n*A, action_dim]; t_action [B, n*F] per latent frame (of the actions). Clean copies run at t = 0 and share
        the positions of their noisy twins. Returns (video velocity [B, C, n*F, H, W], action velocity [B, n*A, a]).
        """
        cfg = self.cfg
        n = t_video.shape[1] // cfg.frame_chunk
        b = noisy_video.shape[0]
        split = lambda v: v.reshape(b, cfg.in_channels, n, cfg.frame_chunk, cfg.latent_h, cfg.latent_w) \
            .transpose(1, 2).reshape(b * n, cfg.in_channels, cfg.frame_chunk, cfg.latent_h, cfg.latent_w)
        tokens = lambda v: self.patchify_embed(split(v)).reshape(b, n * cfg.video_tokens, cfg.dim)
        xv, xvc = tokens(noisy_video), tokens(clean_video)
        xa, xac = self.action_embedder(noisy_actions), self.action_embedder(clean_actions)
        offs = torch.arange(n, dtype=torch.float32, device=xv.device) * cfg.frame_chunk
        grid = lambda g: (g[None] + torch.stack([offs, 0 * offs, 0 * offs], -1)[:, None]).reshape(-1, 3)
        vgrid, agrid = grid(self.video_grid), grid(self.action_grid)
        cos, sin = rope_tables(torch.cat([vgrid, vgrid, agrid, agrid]), cfg.head_dim)
        tv_emb, ev = self._time(self.condition_embedder, t_video, cfg.tokens_per_frame)
        tvc_emb, evc = self._time(self.condition_embedder, torch.zeros_like(t_video), cfg.tokens_per_frame)
        ta_emb, ea = self._time(self.condition_embedder_action, t_action, cfg.action_per_frame)
        tac_emb, eac = self._time(self.condition_embedder_action, torch.zeros_like(t_action), cfg.action_per_frame)
        x = torch.cat([xv, xvc, xa, xac], dim=1)
        e = torch.cat([ev, evc, ea, eac], dim=1)
        temb = torch.cat([tv_emb, tvc_emb, ta_emb, tac_emb], dim=1)
        ctx = self.embed_text(context)
        mask = self.train_mask(n).to(x.device)
        for blk in self.blocks:     # checkpointed under runtime.checkpoint_blocks()
            x, _, _ = runtime.block(blk, x, ctx, e, cos, sin, None, None, mask)
        lv, la = xv.shape[1], xa.shape[1]
        out_v = self._head(x[:, :lv], temb[:, :lv], self.proj_out)
        out_a = self._head(x[:, 2 * lv:2 * lv + la], temb[:, 2 * lv:2 * lv + la], self.action_proj_out)
        out_v = self.unpatchify(out_v.reshape(b * n, cfg.video_tokens, cfg.patch_out))
        out_v = out_v.reshape(b, n, cfg.out_channels, cfg.frame_chunk, cfg.latent_h, cfg.latent_w).transpose(1, 2)
        return out_v.reshape(b, cfg.out_channels, n * cfg.frame_chunk, cfg.latent_h, cfg.latent_w), out_a


# --- the slot pool -------------------------------------------------------------------------------------------------

@dataclass
class KVCache:
    """Persistent per-block attn1 K/V slot pool (plain Python bookkeeping; the model only reads it).

    k, v [layers, B, S, H, hd]; ``valid`` [S] marks occupied slots, ``is_pred`` those written with update_cache=1,
    ``ids`` the write number of each slot (oldest = smallest). Semantics of update_cache (released):
    0 = temporary (the call sees its own K/V, nothing is kept), 1 = kept as predicted (removed by
    :meth:`clear_predicted`), 2 = kept permanently (observed ground truth). As in the released ``allocate_slots``,
    room for a call's tokens is made before EVERY call (also temporary ones): when fewer than n slots are free the
    oldest writes are evicted.
    """
    k: torch.Tensor
    v: torch.Tensor
    valid: torch.Tensor
    is_pred: torch.Tensor
    ids: torch.Tensor
    next_id: int = 0

    @classmethod
    def empty(cls, cfg: LingBotVAConfig, batch: int, device="cpu", dtype=torch.float32) -> "KVCache":
        s = cfg.cache_capacity
        shape = (cfg.num_layers, batch, s, cfg.num_heads, cfg.head_dim)
        return cls(torch.zeros(shape, device=device, dtype=dtype), torch.zeros(shape, device=device, dtype=dtype),
                   torch.zeros(s, dtype=torch.bool, device=device), torch.zeros(s, dtype=torch.bool, device=device),
                   torch.full((s,), -1, dtype=torch.long, device=device))

    @property
    def capacity(self) -> int:
        return self.valid.numel()

    @property
    def used(self) -> int:
        return int(self.valid.sum())

    def inputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(cache_k, cache_v, cache_mask) for a mode call."""
        return self.k, self.v, self.valid

    def make_room(self, n: int) -> None:
        if n > self.capacity:
            raise ValueError(f"KV cache: a call of {n} tokens does not fit the {self.capacity}-slot pool")
        need = n - int((~self.valid).sum())
        if need <= 0:
            return
        used = self.valid.nonzero().squeeze(-1)
        victims = used[torch.argsort(self.ids[used], stable=True)[:need]]
        self.valid[victims] = False
        self.is_pred[victims] = False
        self.ids[victims] = -1

    def write(self, k_new: torch.Tensor, v_new: torch.Tensor, update_cache: int) -> torch.Tensor | None:
        """Keep this call's K/V [layers, B, n, H, hd] according to update_cache; returns the slots written."""
        if update_cache not in (0, 1, 2):
            raise ValueError(f"update_cache must be 0, 1 or 2, got {update_cache!r}")
        n = k_new.shape[2]
        self.make_room(n)
        if update_cache == 0:
            return None
        slots = (~self.valid).nonzero().squeeze(-1)[:n]
        self.k[:, :, slots] = k_new.to(self.k.dtype)
        self.v[:, :, slots] = v_new.to(self.v.dtype)
        self.valid[slots] = True
        self.is_pred[slots] = update_cache == 1
        self.ids[slots] = self.next_id
        self.next_id += 1
        return slots

    def clear_predicted(self) -> None:
        self.valid[self.is_pred] = False
        self.ids[self.is_pred] = -1
        self.is_pred[:] = False

    def clear(self) -> None:
        self.valid[:] = False
        self.is_pred[:] = False
        self.ids[:] = -1
        self.next_id = 0
