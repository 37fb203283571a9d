"""ToyWAM: a small "imagine, then act" World Action Model with one shared transformer backbone.

One stack of blocks serves two streams. Every block has one self-attention (``attn.qkv``, ``attn.out``) that both
streams share, and two modality FFNs: ``ffn_video`` for video tokens and ``ffn_action`` for action tokens (a
mixture-of-transformers with shared attention *and a shared residual stream*: both kinds of token live in the same
``dim``-wide residual basis, which the shared attention reads channel by channel).

A policy call (``ToyWAMPlugin.policy``) runs two loops of flow-matching Euler steps:

1. video: denoise the next latent frame given the observed one. Sequence ``[observed frame (t = 0), future frame (t)]``
   under a frame-causal mask (observed tokens attend observed tokens only; future tokens attend both). After the
   Euler steps one more call at t = 0 on the clean prediction returns the per-block K/V of all video tokens.
2. action: denoise the action chunk. Only action tokens run through the blocks; each block's attention reads the
   cached video K/V plus the action tokens' own K/V.

The two network calls are the execution modes ``video_denoise`` and ``action_denoise``: plain methods with static
shapes (all sizes come from the config), no data-dependent control flow, so torch.fx traces each one.

``forward_train`` is the teacher-forced co-training forward: ``[observed, noisy future, clean future, noisy actions]``
in one sequence; the clean future copy plays the role of the predicted frame the actions see at deployment, so the
training forward and the two deployment modes compute the same function of their inputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class ToyWAMConfig:
    dim: int = 64
    heads: int = 4
    layers: int = 2
    ffn_video: int = 128
    ffn_action: int = 64
    channels: int = 8        # latent channels of a video frame
    height: int = 4          # latent frame height (one token per latent pixel)
    width: int = 4
    chunk: int = 8           # actions per chunk
    action_dim: int = 2
    proprio_dim: int = 4
    freq_dim: int = 32       # sinusoidal timestep features
    video_steps: int = 4     # Euler steps of the video loop (+ 1 call at t = 0 that returns the K/V)
    action_steps: int = 6
    video_shift: float = 3.0
    action_shift: float = 1.0
    eps: float = 1e-6

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    @property
    def frame_tokens(self) -> int:
        return self.height * self.width

    @property
    def video_tokens(self) -> int:
        return 2 * self.frame_tokens   # observed frame + future frame


def sinusoidal(t: torch.Tensor, freqs: torch.Tensor) -> torch.Tensor:
    """t [...] in [0, 1000] -> [..., 2 * len(freqs)]."""
    args = t.float().unsqueeze(-1) * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Attention(nn.Module):
    """Fused q/k/v projection with per-head RMSNorm on q and k; the output projection reads the head-concatenated
    attention output."""

    def __init__(self, dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm_q = RMSNorm(dim // heads, eps)
        self.norm_k = RMSNorm(dim // heads, eps)


def attend(q, k, v, mask=None):
    """[B, L, H, hd] tensors -> [B, Lq, H, hd]; ``mask`` [Lq, Lk] bool, True = may attend."""
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=mask)
    return out.transpose(1, 2)


def _ffn(dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))


class ToyBlock(nn.Module):
    def __init__(self, cfg: ToyWAMConfig):
        super().__init__()
        d = cfg.dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.attn = Attention(d, cfg.heads, cfg.eps)
        self.norm2 = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.ffn_video = _ffn(d, cfg.ffn_video)
        self.ffn_action = _ffn(d, cfg.ffn_action)
        self.modulation = nn.Parameter(torch.randn(1, 6, d) / d ** 0.5)

    def mods(self, e: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """e [B, L, 6, D] per-token conditioning -> six [B, L, D] tensors (shift, scale, gate for attn and FFN)."""
        return (self.modulation.unsqueeze(0) + e).unbind(dim=2)

    def qkv(self, x, mods):
        a = self.attn
        h = self.norm1(x) * (1 + mods[1]) + mods[0]
        q, k, v = a.qkv(h).unflatten(-1, (3, a.heads, -1)).unbind(dim=2)
        return a.norm_q(q), a.norm_k(k), v

    def attn_residual(self, x, attn_out, mods):
        return x + self.attn.out(attn_out.flatten(-2)) * mods[2]

    def ffn_residual(self, x, mods, expert: nn.Module):
        """Both experts read the same modulated residual ``norm2(x) * (1 + scale) + shift`` (a per-channel affine
        map of the shared residual stream: coordinate-preserving)."""
        h = self.norm2(x) * (1 + mods[4]) + mods[3]
        return x + expert(h) * mods[5]


class ToyWAM(nn.Module):
    def __init__(self, cfg: ToyWAMConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.video_in = nn.Linear(cfg.channels, d)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.proprio_in = nn.Linear(cfg.proprio_dim, d)
        self.pos_video = nn.Parameter(torch.randn(1, cfg.video_tokens, d) * 0.02)
        self.pos_action = nn.Parameter(torch.randn(1, cfg.chunk, d) * 0.02)
        self.time_embedding = nn.Sequential(nn.Linear(cfg.freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.blocks = nn.ModuleList(ToyBlock(cfg) for _ in range(cfg.layers))
        self.norm_out = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.video_out = nn.Linear(d, cfg.channels)
        self.action_out = nn.Linear(d, cfg.action_dim)
        self.reset_buffers()

    def reset_buffers(self) -> None:
        """(Re)create the non-persistent buffers (after ``to_empty``, e.g. when a checkpoint is loaded from meta)."""
        cfg = self.cfg
        dev = self.pos_video.device
        half = cfg.freq_dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32, device=dev) * (-math.log(10000.0) / half))
        self.register_buffer("freqs", freqs, persistent=False)
        n = cfg.frame_tokens
        video = torch.ones(2 * n, 2 * n, dtype=torch.bool, device=dev)
        video[:n, n:] = False                       # observed tokens never see the future frame
        self.register_buffer("video_mask", video, persistent=False)
        self.register_buffer("train_mask", self._train_mask(dev), persistent=False)

    def _train_mask(self, dev) -> torch.Tensor:
        """[observed | noisy future | clean future | actions] -> who may attend to whom (True = may)."""
        n, a = self.cfg.frame_tokens, self.cfg.chunk
        o, nf, cf, ac = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n), slice(3 * n, 3 * n + a)
        m = torch.zeros(3 * n + a, 3 * n + a, dtype=torch.bool, device=dev)
        m[o, o] = True
        m[nf, o] = m[nf, nf] = True
        m[cf, o] = m[cf, cf] = True
        m[ac, o] = m[ac, cf] = m[ac, ac] = True
        return m

    # --- helpers -------------------------------------------------------------------------------------------------
    def _cond(self, t_tok: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Per-token timestep t_tok [B, L] and proprio [B, p] -> adaLN conditioning [B, L, 6, D]."""
        c = self.time_embedding(sinusoidal(t_tok, self.freqs)) + self.proprio_in(proprio).unsqueeze(1)
        return self.time_projection(c).unflatten(-1, (6, -1))

    @staticmethod
    def _tokens(latent: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] -> [B, H*W, C]."""
        return latent.flatten(2).transpose(1, 2)

    def _frame(self, tokens: torch.Tensor) -> torch.Tensor:
        """[B, H*W, C] -> [B, C, H, W]."""
        return tokens.transpose(1, 2).unflatten(2, (self.cfg.height, self.cfg.width))

    # --- execution modes -----------------------------------------------------------------------------------------
    def video_denoise(self, future, t, frame, proprio):
        """One video-stream call: noisy future latent frame [B, C, H, W] at timestep t [B], observed frame
        [B, C, H, W] (t = 0), proprio [B, p] -> (velocity [B, C, H, W],
        per-block K/V [layers, 2, B, 2HW, heads, head_dim])."""
        n = self.cfg.frame_tokens
        x = self.video_in(torch.cat([self._tokens(frame), self._tokens(future)], dim=1)) + self.pos_video
        t_tok = torch.cat([torch.zeros_like(t).unsqueeze(1).expand(-1, n), t.unsqueeze(1).expand(-1, n)], dim=1)
        e = self._cond(t_tok, proprio)
        kvs = []
        for blk in self.blocks:
            mods = blk.mods(e)
            q, k, v = blk.qkv(x, mods)
            kvs.append(torch.stack([k, v]))
            x = blk.attn_residual(x, attend(q, k, v, self.video_mask), mods)
            x = blk.ffn_residual(x, mods, blk.ffn_video)
        velocity = self._frame(self.video_out(self.norm_out(x[:, n:])))
        return velocity, torch.stack(kvs)

    def action_denoise(self, x_t, t, video_kv, proprio):
        """One action-stream call: noisy chunk x_t [B, chunk, a] at timestep t [B] against the video K/V of the t = 0
        video call -> velocity [B, chunk, a]."""
        x = self.action_in(x_t) + self.pos_action
        e = self._cond(t.unsqueeze(1).expand(-1, self.cfg.chunk), proprio)
        for i, blk in enumerate(self.blocks):
            mods = blk.mods(e)
            q, k, v = blk.qkv(x, mods)
            out = attend(q, torch.cat([video_kv[i, 0], k], dim=1), torch.cat([video_kv[i, 1], v], dim=1))
            x = blk.attn_residual(x, out, mods)
            x = blk.ffn_residual(x, mods, blk.ffn_action)
        return self.action_out(self.norm_out(x))

    def forward_train(self, frame, future_noisy, t_video, future_clean, actions_noisy, t_action, proprio):
        """Teacher-forced joint forward. frame / future_noisy / future_clean [B, C, H, W], actions_noisy [B, chunk, a],
        t_video / t_action [B]. Returns (video velocity [B, C, H, W], action velocity [B, chunk, a])."""
        n, chunk = self.cfg.frame_tokens, self.cfg.chunk
        lv = 3 * n
        pos_v = torch.cat([self.pos_video, self.pos_video[:, n:]], dim=1)   # the clean copy sits where the future is
        xv = self.video_in(torch.cat([self._tokens(frame), self._tokens(future_noisy), self._tokens(future_clean)],
                                     dim=1)) + pos_v
        xa = self.action_in(actions_noisy) + self.pos_action
        x = torch.cat([xv, xa], dim=1)
        zero = torch.zeros_like(t_video).unsqueeze(1).expand(-1, n)
        t_tok = torch.cat([zero, t_video.unsqueeze(1).expand(-1, n), zero, t_action.unsqueeze(1).expand(-1, chunk)],
                          dim=1)
        e = self._cond(t_tok, proprio)
        for blk in self.blocks:
            mods = blk.mods(e)
            q, k, v = blk.qkv(x, mods)
            x = blk.attn_residual(x, attend(q, k, v, self.train_mask), mods)
            x = torch.cat([blk.ffn_residual(x[:, :lv], [m[:, :lv] for m in mods], blk.ffn_video),
                           blk.ffn_residual(x[:, lv:], [m[:, lv:] for m in mods], blk.ffn_action)], dim=1)
        h = self.norm_out(x)
        return self._frame(self.video_out(h[:, n:2 * n])), self.action_out(h[:, lv:])
