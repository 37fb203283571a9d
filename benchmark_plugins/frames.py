"""The exact space-to-depth "VAE" of the built-in benchmarks' Fast-WAM adapters (push2d, Meta-World): 64x64 uint8
frames <-> [48, F, 16, 16] latents, bit-exactly invertible; and the device a model's tensors are on.

Frames: uint8 ``[B, 64, 64, 3]`` (or ``[B, F, 64, 64, 3]``) -> latent ``[B, 48, F, 16, 16]`` by an exact, invertible
4x4 space-to-depth (``pixel_unshuffle``), scaled affinely to [-1, 1] (``x / 127.5 - 1``). Channel ``c * 16 + 4 * i + j``
of latent pixel ``(r, s)`` is colour ``c`` of image pixel ``(4 r + i, 4 s + j)``.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

IMG = 64
SPACE_TO_DEPTH = 4
LATENT_CHANNELS = 3 * SPACE_TO_DEPTH ** 2      # 48
LATENT_HW = IMG // SPACE_TO_DEPTH             # 16


def encode_frames(frames) -> torch.Tensor:
    """uint8 frames [B, 64, 64, 3] or [B, F, 64, 64, 3] -> float32 latents [B, 48, F, 16, 16] in [-1, 1]."""
    x = frames if isinstance(frames, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(frames))
    if x.dtype != torch.uint8:
        raise TypeError(f"encode_frames expects uint8 frames, got {x.dtype}")
    if x.ndim == 4:
        x = x.unsqueeze(1)
    if x.ndim != 5 or tuple(x.shape[2:]) != (IMG, IMG, 3):
        raise ValueError(f"encode_frames expects [B, (F,) {IMG}, {IMG}, 3], got {tuple(x.shape)}")
    b, f = x.shape[:2]
    x = x.permute(0, 1, 4, 2, 3).reshape(b * f, 3, IMG, IMG).float() / 127.5 - 1.0
    x = F.pixel_unshuffle(x, SPACE_TO_DEPTH)                                    # [B*F, 48, 16, 16]
    return x.reshape(b, f, LATENT_CHANNELS, LATENT_HW, LATENT_HW).permute(0, 2, 1, 3, 4).contiguous()


def decode_latents(latents: torch.Tensor) -> np.ndarray:
    """Inverse of :func:`encode_frames`: [B, 48, F, 16, 16] -> uint8 [B, F, 64, 64, 3] (rounded, clamped)."""
    z = torch.as_tensor(latents).detach().float().cpu()
    b, c, f, h, w = z.shape
    x = z.permute(0, 2, 1, 3, 4).reshape(b * f, c, h, w)
    x = F.pixel_shuffle(x, SPACE_TO_DEPTH)                                      # [B*F, 3, 64, 64]
    x = ((x + 1.0) * 127.5).round().clamp(0, 255).to(torch.uint8)
    return x.reshape(b, f, 3, h * SPACE_TO_DEPTH, w * SPACE_TO_DEPTH).permute(0, 1, 3, 4, 2).numpy()


def model_device(model) -> torch.device:
    for p in model.parameters():
        return p.device
    for b in model.buffers():
        return b.device
    return torch.device("cpu")
