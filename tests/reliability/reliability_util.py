"""Shared helpers of the reliability catalogue (tests/reliability): run the CLI, assert that nothing partial was left
behind, hash artifact trees, re-seal a doctored artifact so that a check behind the hashes is reached, and build tiny
calibration files."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from qwc.artifact import manifest_digest, sha256_file
from qwc.cli import main
from qwc.plugins import registry

# the recipe and calibration size of the catalogue's compiles: cheap, and enough to reach every check
FAST = ["--quiet", "--recipe", "fp16"]


def cli(capsys, *args) -> tuple[int, str]:
    """Run `qwc ARGS` in-process; returns (exit code, stderr)."""
    rc, _, err = cli_out(capsys, *args)
    return rc, err


def cli_out(capsys, *args) -> tuple[int, str, str]:
    """Run `qwc ARGS` in-process; returns (exit code, stdout, stderr)."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def assert_fails(capsys, args, *needles, rc=2):
    """The CLI exits with ``rc`` and its one-line error names every needle."""
    code, err = cli(capsys, *args)
    assert code == rc, f"exit {code}, stderr: {err}"
    if rc == 2:
        assert err.startswith("qwc: error: ") and err.count("\n") == 1, err
    for n in needles:
        assert n in err, f"{n!r} not in {err!r}"
    return err


def leftovers(out: Path) -> list[str]:
    """Temporary or moved-aside siblings of an output directory (``.NAME.tmp-*``, ``.NAME.old-*``)."""
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def assert_no_partial(out: Path) -> None:
    assert not out.exists(), f"{out} was created"
    assert leftovers(out) == [], leftovers(out)


def tree(d: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under d."""
    return {str(p.relative_to(d)): sha256_file(p) for p in sorted(d.rglob("*")) if p.is_file()}


def reseal(d: Path, manifest_edit=None) -> None:
    """Recompute the manifest's file hashes and its own digest after a deliberate edit (optionally editing the
    manifest dict first), so that the reader gets past the integrity checks to the check under test."""
    mp = d / "manifest.json"
    man = json.loads(mp.read_text())
    for rel in man["files"]:
        if (d / rel).is_file():
            man["files"][rel] = sha256_file(d / rel)
    if manifest_edit:
        manifest_edit(man)
    man["manifest_sha256"] = manifest_digest(man)
    mp.write_text(json.dumps(man, indent=1, sort_keys=True) + "\n")


def tiny_cfg():
    return registry().arch("fastwam").configs["tiny"]


def fastwam_trajectory(i: int, cfg=None, points: int = 2) -> dict:
    """A seeded Gaussian calibration trajectory with the tiny Fast-WAM's shapes (no initial-state seed: it is no
    push2d episode)."""
    cfg = cfg or tiny_cfg()
    g = torch.Generator().manual_seed(1000 + i)
    return {"id": i,
            "video": torch.randn(points, cfg.latent_channels, cfg.latent_frames, cfg.latent_h, cfg.latent_w,
                                 generator=g),
            "actions": torch.randn(points, cfg.chunk, cfg.action_size, generator=g).clamp(-3, 3),
            "context": torch.randn(points, cfg.text_len, cfg.text_dim, generator=g),
            "proprio": torch.randn(points, cfg.proprio_dim, generator=g)}


def calib_file(path: Path, trajectories: list) -> Path:
    torch.save(trajectories, path)
    return path


def digest_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()
