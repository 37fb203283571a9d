"""Rendering push2d states to 64x64 RGB images (vectorised, anti-aliased, patch-based)."""

from __future__ import annotations

import numpy as np

from .tasks import IMG, R_AGENT, R_PUCK

# Colours (RGB uint8). The table has a coordinate gradient printed on it (red grows with x, blue with y, both
# within a light band): a real tabletop has landmarks, and without them a model whose video side is translation-
# equivariant (Fast-WAM: Conv3d patches + RoPE, which never enters the attention *values*) cannot read where a puck
# is from the token that shows it.
_BG = np.array([220, 234, 220], np.float32)      # colour at the table centre
_BG_GRAD = np.array([60.0, 0.0, 60.0], np.float32)  # colour change from x (y) = 0 to 1, red (blue) channel
_AGENT_COL = np.array([35, 35, 40], np.float32)
_PUCK_COLS = np.array([[214, 48, 40], [40, 86, 214]], np.float32)
_GOAL_COLS = np.array([[246, 178, 170], [170, 192, 246]], np.float32)

_PAD = 3


def _blend_disks(canvas: np.ndarray, centers: np.ndarray, radius: float, color: np.ndarray) -> None:
    """Alpha-blend one disk per image into canvas [B, S, S, 3] uint8 (in place).

    Coverage of each pixel = clip(r - d + 0.5, 0, 1), d = distance (pixels) from the pixel centre
    to the disk centre: sub-pixel accurate anti-aliasing. Only a small patch around each disk is
    touched (flat gather / scatter), so the cost is independent of the image size.
    """
    B, S = canvas.shape[0], canvas.shape[1]
    rpx = radius * IMG
    P = int(np.ceil(2 * rpx + 3))
    cx = centers[:, 0] * IMG + _PAD
    cy = centers[:, 1] * IMG + _PAD
    x0 = np.clip(np.floor(cx - rpx - 1).astype(np.int64), 0, S - P)
    y0 = np.clip(np.floor(cy - rpx - 1).astype(np.int64), 0, S - P)
    ar = np.arange(P)
    dx = (x0[:, None] + ar + 0.5 - cx[:, None]).astype(np.float32)     # [B, P]
    dy = (y0[:, None] + ar + 0.5 - cy[:, None]).astype(np.float32)
    dist = np.sqrt(dy[:, :, None] * dy[:, :, None] + dx[:, None, :] * dx[:, None, :])  # [B, P, P]
    alpha = np.clip(np.float32(rpx + 0.5) - dist, 0.0, 1.0).reshape(B, 1, P * P)
    base = (np.arange(B) * S + y0) * S + x0                              # [B] top-left pixel
    off = np.arange(3)[:, None] + (((ar * S)[:, None] + ar[None, :]) * 3).reshape(1, -1)  # [3, P*P]
    idx = ((base * 3)[:, None, None] + off[None]).reshape(-1)            # byte indices
    flat = canvas.reshape(-1)
    patch = flat[idx].astype(np.float32).reshape(B, 3, P * P)
    patch += alpha * (color.astype(np.float32)[None, :, None] - patch)
    patch += 0.5
    flat[idx] = patch.reshape(-1).astype(np.uint8)


def _background() -> np.ndarray:
    """The padded background canvas [S, S, 3] uint8: _BG at the centre plus the printed coordinate gradient."""
    S = IMG + 2 * _PAD
    u = (np.arange(S, dtype=np.float32) - _PAD + 0.5) / IMG            # table coordinate of each pixel centre
    bg = np.broadcast_to(_BG, (S, S, 3)).copy()
    bg[:, :, 0] += _BG_GRAD[0] * (u[None, :] - 0.5)                    # x -> columns
    bg[:, :, 2] += _BG_GRAD[2] * (u[:, None] - 0.5)                    # y -> rows
    return np.clip(np.round(bg), 0, 255).astype(np.uint8)


_BG_TILE = _background()


def render(agent: np.ndarray, pucks: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Render [B, 64, 64, 3] uint8 images: goals (tinted), then pucks, then the agent."""
    B, K = pucks.shape[:2]
    S = IMG + 2 * _PAD
    canvas = np.empty((B, S, S, 3), np.uint8)
    canvas[:] = _BG_TILE
    for k in range(K):
        _blend_disks(canvas, goals[:, k], R_PUCK, _GOAL_COLS[k])
    for k in range(K):
        _blend_disks(canvas, pucks[:, k], R_PUCK, _PUCK_COLS[k])
    _blend_disks(canvas, agent, R_AGENT, _AGENT_COL)
    return np.ascontiguousarray(canvas[:, _PAD:_PAD + IMG, _PAD:_PAD + IMG])
