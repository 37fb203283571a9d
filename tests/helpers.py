"""Shared test helpers: small compiled artifacts on the seeded tiny Fast-WAM."""
from __future__ import annotations

from pathlib import Path

import torch

import qwc
from qwc.plugins import registry


def fastwam():
    return registry().arch("fastwam")


def tiny_checkpoint(tmp: Path, seed: int = 0, arch: str = "fastwam") -> Path:
    """A seeded random tiny model written in the arch's released checkpoint layout (exercises the real loader)."""
    p = registry().arch(arch)
    path = tmp / (f"fastwam_tiny_seed{seed}.pt" if arch == "fastwam" else f"{arch}_tiny_seed{seed}")
    if not path.exists():
        p.save(p.build("tiny", seed=seed), path)
    return path


def compile_tiny(tmp: Path, recipe: str, name: str | None = None, arch: str = "fastwam", **kw):
    ckpt = tiny_checkpoint(tmp, arch=arch)
    return qwc.compile(arch=arch, config="tiny", checkpoint=str(ckpt), recipe=recipe,
                       out=tmp / (name or recipe), progress=False, calib_size=kw.pop("calib_size", 4), **kw)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())
