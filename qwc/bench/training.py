"""The pieces of qwc's WAM training scripts that do not depend on the benchmark (scripts/train_fastwam_*.py).

AdamW with weight decay on matrices only (not on norms, modulations or biases), linear warmup then cosine decay to a
floor, one optimiser step with gradient clipping, and an EMA of the weights with the usual warm-started decay.
"""
from __future__ import annotations

import math

import torch

__all__ = ["make_optimizer", "warmup_cosine_lr", "optimizer_step", "ema_update"]


def make_optimizer(model, lr: float, weight_decay: float) -> torch.optim.AdamW:
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        (no_decay if p.ndim < 2 or "modulation" in n or "norm" in n else decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=(0.9, 0.99))


def warmup_cosine_lr(step: int, lr: float, warmup: int, steps: int, min_frac: float) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    q = (step - warmup) / max(steps - warmup, 1)
    return lr * (min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * min(q, 1.0))))


def optimizer_step(opt, model, loss: torch.Tensor, lr: float, clip: float) -> torch.Tensor:
    """Set the learning rate, backpropagate ``loss``, clip the gradient norm, step; returns the pre-clip norm."""
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()
    return gn


@torch.no_grad()
def ema_update(ema, model, decay: float, step: int) -> None:
    d = min(decay, (1 + step) / (10 + step))
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm, 1 - d)
