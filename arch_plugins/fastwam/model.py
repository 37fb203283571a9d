"""Fast-WAM: a dual-stream Mixture of Transformers (video expert + action expert) with shared attention.

Module names and shapes follow the released code (reference/wam-architectures.md): FastWAM.mot.mixtures.{video,action}
hold the experts, each a stack of DiTBlocks with self_attn.{q,k,v,o,norm_q,norm_k}, cross_attn.{...}, norm1..norm3,
ffn.0 / ffn.2 and modulation; FastWAM.proprio_encoder maps proprio to one extra context token.

Each expert computes its own Q/K/V; the two streams meet in one attention over the concatenated sequence (video first)
under the first-frame-causal mask: video attends video only (first-frame tokens the first frame only), action attends
all action tokens and the first-frame video tokens. So at deployment the first frame is prefilled once (t = 0), its
per-layer K/V cached, and the action expert denoises against that cache.

The methods ``video_prefill`` and ``action_denoise`` are the two execution modes; both are torch.fx-traceable (no
data-dependent control flow, static shapes from the config).
"""
from __future__ import annotations

import math
from contextlib import nullcontext as _nullcontext
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qwc import runtime


@dataclass(frozen=True)
class FastWAMConfig:
    video_dim: int = 3072
    action_hidden: int = 1024
    num_heads: int = 24
    head_dim: int = 128
    num_layers: int = 30
    video_ffn: int = 14336
    action_ffn: int = 4096
    text_dim: int = 4096
    text_len: int = 128
    latent_channels: int = 48
    latent_frames: int = 3          # observed first frame + future frames predicted by the video stream
    latent_h: int = 14
    latent_w: int = 28              # LIBERO: two 224x224 cameras side by side -> 7 x 14 = 98 tokens per frame
    patch: tuple[int, int, int] = (1, 2, 2)
    freq_dim: int = 256
    action_size: int = 7
    proprio_dim: int = 8
    chunk: int = 32                 # actions per chunk
    action_steps: int = 10
    shift: float = 5.0
    eps: float = 1e-6

    @property
    def attn_dim(self) -> int:
        return self.num_heads * self.head_dim

    @property
    def tokens_per_frame(self) -> int:
        return (self.latent_h // self.patch[1]) * (self.latent_w // self.patch[2])


def sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Timestep embedding of t (any shape, in [0, 1000]) -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float32, device=t.device) * (-math.log(10000.0) / half))
    args = t.float().unsqueeze(-1) * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def rope_tables(pos: torch.Tensor, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """3-axis rotary tables for positions pos [L, 3] (frame, row, col): head_dim split into three even sections."""
    sec = [head_dim // 2 - 2 * (head_dim // 6), head_dim // 6, head_dim // 6]
    angles = []
    for axis, n in enumerate(sec):
        inv = 1.0 / (10000.0 ** (torch.arange(n, dtype=torch.float64, device=pos.device) / max(n, 1)))
        angles.append(pos[:, axis:axis + 1].double() * inv)
    ang = torch.cat(angles, dim=-1)  # [L, head_dim/2]
    return torch.cos(ang).float(), torch.sin(ang).float()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [B, L, H, hd]; rotate consecutive pairs."""
    x2 = x.unflatten(-1, (-1, 2))
    a, b = x2[..., 0], x2[..., 1]
    c, s = cos[:, None, :], sin[:, None, :]
    return torch.stack([a * c - b * s, a * s + b * c], dim=-1).flatten(-2)


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Attention(nn.Module):
    """q/k/v/o projections with RMSNorm on q and k; the attention itself happens in the caller (shared or cross)."""

    def __init__(self, dim: int, attn_dim: int, kv_dim: int, eps: float):
        super().__init__()
        self.q = nn.Linear(dim, attn_dim)
        self.k = nn.Linear(kv_dim, attn_dim)
        self.v = nn.Linear(kv_dim, attn_dim)
        self.o = nn.Linear(attn_dim, dim)
        self.norm_q = RMSNorm(attn_dim, eps)
        self.norm_k = RMSNorm(attn_dim, eps)


class DiTBlock(nn.Module):
    def __init__(self, dim: int, attn_dim: int, ffn_dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.self_attn = Attention(dim, attn_dim, dim, eps)
        self.norm3 = nn.LayerNorm(dim, eps=eps, elementwise_affine=True)
        self.cross_attn = Attention(dim, attn_dim, dim, eps)
        self.norm2 = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(ffn_dim, dim))
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim ** 0.5)

    def mods(self, e: torch.Tensor):
        """e [B, L, 6, D] per-token time projection -> six [B, L, D] modulation tensors."""
        return (self.modulation.unsqueeze(0) + e).unbind(dim=2)

    def qkv(self, x, mods, cos, sin):
        shift, scale = mods[0], mods[1]
        h = self.norm1(x) * (1 + scale) + shift
        a = self.self_attn
        q = apply_rope(a.norm_q(a.q(h)).unflatten(-1, (self.heads, -1)), cos, sin)
        k = apply_rope(a.norm_k(a.k(h)).unflatten(-1, (self.heads, -1)), cos, sin)
        v = a.v(h).unflatten(-1, (self.heads, -1))
        return q, k, v

    def post(self, x, attn_out, mods, ctx):
        """attn_out [B, L, H, hd] -> o projection, gated residual, ungated cross-attention, gated FFN."""
        x = x + self.self_attn.o(attn_out.flatten(-2)) * mods[2]
        c = self.cross_attn
        h = self.norm3(x)
        q = c.norm_q(c.q(h)).unflatten(-1, (self.heads, -1)).transpose(1, 2)
        k = c.norm_k(c.k(ctx)).unflatten(-1, (self.heads, -1)).transpose(1, 2)
        v = c.v(ctx).unflatten(-1, (self.heads, -1)).transpose(1, 2)
        x = x + c.o(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(-2))
        h = self.norm2(x) * (1 + mods[4]) + mods[3]
        return x + self.ffn(h) * mods[5]


def attend(q, k, v, mask=None):
    """[B, L, H, hd] tensors -> [B, Lq, H, hd]."""
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=mask)
    return out.transpose(1, 2)


class VideoHead(nn.Module):
    def __init__(self, dim: int, out_dim: int, eps: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.head = nn.Linear(dim, out_dim)
        self.modulation = nn.Parameter(torch.randn(1, 2, dim) / dim ** 0.5)

    def forward(self, x, t_emb):
        """t_emb [B, L, D] (the time embedding before projection)."""
        shift, scale = (self.modulation.unsqueeze(0) + t_emb.unsqueeze(2)).unbind(dim=2)
        return self.head(self.norm(x) * (1 + scale) + shift)


def _time_mlps(freq_dim: int, dim: int):
    emb = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
    proj = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
    return emb, proj


class WanVideoDiT(nn.Module):
    def __init__(self, cfg: FastWAMConfig):
        super().__init__()
        d = cfg.video_dim
        self.patch_embedding = nn.Conv3d(cfg.latent_channels, d, kernel_size=cfg.patch, stride=cfg.patch)
        self.text_embedding = nn.Sequential(nn.Linear(cfg.text_dim, d), nn.GELU(approximate="tanh"), nn.Linear(d, d))
        self.time_embedding, self.time_projection = _time_mlps(cfg.freq_dim, d)
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.attn_dim, cfg.video_ffn, cfg.num_heads, cfg.eps)
                                    for _ in range(cfg.num_layers))
        self.head = VideoHead(d, cfg.latent_channels * math.prod(cfg.patch), cfg.eps)


class ActionDiT(nn.Module):
    def __init__(self, cfg: FastWAMConfig):
        super().__init__()
        d = cfg.action_hidden
        self.action_encoder = nn.Linear(cfg.action_size, d)
        self.text_embedding = nn.Sequential(nn.Linear(cfg.text_dim, d), nn.GELU(approximate="tanh"), nn.Linear(d, d))
        self.time_embedding, self.time_projection = _time_mlps(cfg.freq_dim, d)
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.attn_dim, cfg.action_ffn, cfg.num_heads, cfg.eps)
                                    for _ in range(cfg.num_layers))
        self.norm_out = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.head = nn.Linear(d, cfg.action_size)


class MoT(nn.Module):
    def __init__(self, cfg: FastWAMConfig):
        super().__init__()
        self.mixtures = nn.ModuleDict({"video": WanVideoDiT(cfg), "action": ActionDiT(cfg)})


class FastWAM(nn.Module):
    def __init__(self, cfg: FastWAMConfig):
        super().__init__()
        self.cfg = cfg
        self.mot = MoT(cfg)
        self.proprio_encoder = nn.Linear(cfg.proprio_dim, cfg.text_dim)
        self.init_buffers(None)

    def init_buffers(self, device) -> None:
        """(Re)compute the non-persistent buffers (rope tables, training mask) on ``device`` (None: the current
        default device), e.g. after the weights of a meta-built model were assigned from a checkpoint."""
        with torch.device(device) if device is not None else _nullcontext():
            self._init_buffers()

    def _init_buffers(self) -> None:
        cfg = self.cfg
        ph, pw = cfg.latent_h // cfg.patch[1], cfg.latent_w // cfg.patch[2]
        f, r, c = torch.meshgrid(torch.arange(cfg.latent_frames), torch.arange(ph), torch.arange(pw), indexing="ij")
        vpos = torch.stack([f, r, c], dim=-1).reshape(-1, 3).float()
        # action i sits at the fractional latent frame it belongs to (4 actions per video frame in the released chunk)
        per_frame = cfg.chunk / max(cfg.latent_frames - 1, 1)
        apos = torch.stack([torch.arange(cfg.chunk) / per_frame, torch.full((cfg.chunk,), -1.0),
                            torch.full((cfg.chunk,), -1.0)], dim=-1)
        for name, pos in (("video", vpos), ("action", apos)):
            cos, sin = rope_tables(pos, cfg.head_dim)
            self.register_buffer(f"rope_{name}_cos", cos, persistent=False)
            self.register_buffer(f"rope_{name}_sin", sin, persistent=False)
        self.register_buffer("train_mask", self._train_mask(), persistent=False)

    @property
    def video(self) -> WanVideoDiT:
        return self.mot.mixtures["video"]

    @property
    def action(self) -> ActionDiT:
        return self.mot.mixtures["action"]

    def _train_mask(self) -> torch.Tensor:
        cfg = self.cfg
        n0, lv, la = cfg.tokens_per_frame, cfg.tokens_per_frame * cfg.latent_frames, cfg.chunk
        m = torch.zeros(lv + la, lv + la, dtype=torch.bool)
        m[:n0, :n0] = True            # first frame: itself only
        m[n0:lv, :lv] = True          # later frames: all video
        m[lv:, :n0] = True            # action: first-frame video ...
        m[lv:, lv:] = True            # ... and all actions; video never sees action
        return m

    # --- helpers -------------------------------------------------------------------------------------------------
    def _time(self, expert, t):
        """t [B, L] in [0, 1000] -> (t_emb [B, L, D], e [B, L, 6, D])."""
        t_emb = expert.time_embedding(sinusoidal(t, self.cfg.freq_dim))
        return t_emb, expert.time_projection(t_emb).unflatten(-1, (6, -1))

    def context_tokens(self, context, proprio):
        return torch.cat([context, self.proprio_encoder(proprio).unsqueeze(1)], dim=1)

    def _patchify(self, latents):
        return self.video.patch_embedding(latents).flatten(2).transpose(1, 2)

    def _unpatchify(self, tokens, frames: int):
        cfg = self.cfg
        pt, ph, pw = cfg.patch
        h, w = cfg.latent_h // ph, cfg.latent_w // pw
        x = tokens.unflatten(1, (frames, h, w)).unflatten(-1, (cfg.latent_channels, pt, ph, pw))
        # [B, f, h, w, C, pt, ph, pw] -> [B, C, f*pt, h*ph, w*pw]
        x = x.permute(0, 4, 1, 5, 2, 6, 3, 7)
        return x.reshape(x.shape[0], cfg.latent_channels, frames * pt, h * ph, w * pw)

    # --- execution modes -----------------------------------------------------------------------------------------
    def video_prefill(self, latent, context, proprio):
        """First observed latent frame at t = 0 -> (per-layer video K/V [layers, 2, B, N0, H, hd], action context)."""
        x, e, cos, sin, vctx, ctx = self.video_prefill_enter(latent, context, proprio)
        kvs = []
        for i in range(len(self.video.blocks)):
            x, kv = self.video_block(i, x, e, cos, sin, vctx)
            kvs.append(kv)
        return torch.stack(kvs), self.action.text_embedding(ctx)

    def action_denoise(self, x_t, t, video_kv, action_ctx):
        """One action-expert call: noisy chunk x_t [B, H, a] at timestep t [B] -> velocity [B, H, a]."""
        act = self.action
        x, e, cos, sin = self.action_denoise_enter(x_t, t)
        for i in range(len(act.blocks)):
            x = self.action_block(i, x, e, cos, sin, video_kv, action_ctx)
        return act.head(act.norm_out(x))

    # --- the modes' parts (the methods above and the plugin's block programs, qwc.arch.BlockProgram) -------------
    def video_prefill_enter(self, latent, context, proprio):
        """video_prefill before its first block: (x, e, cos, sin, vctx, ctx)."""
        cfg, vid = self.cfg, self.video
        ctx = self.context_tokens(context, proprio)
        x = self._patchify(latent)
        n0 = cfg.tokens_per_frame
        cos, sin = self.rope_video_cos[:n0], self.rope_video_sin[:n0]
        _, e = self._time(vid, torch.zeros_like(x[..., 0]))
        vctx = vid.text_embedding(ctx)
        return x, e, cos, sin, vctx, ctx

    def video_block(self, i, x, e, cos, sin, vctx):
        """Video block i of the prefill: (its output, its K/V stacked [2, B, N0, H, hd])."""
        blk = self.video.blocks[i]
        mods = blk.mods(e)
        q, k, v = blk.qkv(x, mods, cos, sin)
        kv = torch.stack([k, v])
        return blk.post(x, attend(q, k, v), mods, vctx), kv

    def action_denoise_enter(self, x_t, t):
        """action_denoise before its first block: (x, e, cos, sin)."""
        act = self.action
        x = act.action_encoder(x_t)
        _, e = self._time(act, t.unsqueeze(1).expand(-1, self.cfg.chunk))
        return x, e, self.rope_action_cos, self.rope_action_sin

    def action_block(self, i, x, e, cos, sin, video_kv, action_ctx):
        """Action block i of one denoising call, against the video K/V of layer i."""
        blk = self.action.blocks[i]
        mods = blk.mods(e)
        q, k, v = blk.qkv(x, mods, cos, sin)
        k_all = torch.cat([video_kv[i, 0], k], dim=1)
        v_all = torch.cat([video_kv[i, 1], v], dim=1)
        return blk.post(x, attend(q, k_all, v_all), mods, action_ctx)

    def forward_train(self, video_latents, t_video, actions_noisy, t_action, context, proprio):
        """Joint pass of both experts under the first-frame-causal mask (the co-training forward).

        video_latents [B, C, F, H, W] with frame 0 clean; t_video [B, F] per latent frame; actions_noisy [B, chunk, a];
        t_action [B]. Returns (video velocity [B, C, F, H, W], action velocity [B, chunk, a]).
        """
        cfg, vid, act = self.cfg, self.video, self.action
        ctx = self.context_tokens(context, proprio)
        xv = self._patchify(video_latents)
        xa = act.action_encoder(actions_noisy)
        tv = t_video.repeat_interleave(cfg.tokens_per_frame, dim=1)
        tv_emb, ev = self._time(vid, tv)
        _, ea = self._time(act, t_action.unsqueeze(1).expand(-1, cfg.chunk))
        vctx, actx = vid.text_embedding(ctx), act.text_embedding(ctx)
        lv = xv.shape[1]

        def joint_block(vb, ab, xv, xa):
            mv, ma = vb.mods(ev), ab.mods(ea)
            qv, kv, vv = vb.qkv(xv, mv, self.rope_video_cos, self.rope_video_sin)
            qa, ka, va = ab.qkv(xa, ma, self.rope_action_cos, self.rope_action_sin)
            out = attend(torch.cat([qv, qa], 1), torch.cat([kv, ka], 1), torch.cat([vv, va], 1), self.train_mask)
            return vb.post(xv, out[:, :lv], mv, vctx), ab.post(xa, out[:, lv:], ma, actx)

        for vb, ab in zip(vid.blocks, act.blocks):
            xv, xa = runtime.block(joint_block, vb, ab, xv, xa)    # checkpointed under runtime.checkpoint_blocks()
        video_v = self._unpatchify(vid.head(xv, tv_emb), cfg.latent_frames)
        return video_v, act.head(act.norm_out(xa))
