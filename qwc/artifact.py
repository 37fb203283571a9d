"""Artifact directories: written to a temporary sibling and renamed into place; verified file by file on load.

Layout: manifest.json (format, schema_version, qwc version, arch/config, recipe and pipeline, backend, compile
device, sha256 of the checkpoint, of the calibration set and of every file), plan.json, weights.safetensors,
graphs/<mode>.txt.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from . import __version__
from .errors import ArtifactError
from .plan import SCHEMA_VERSION, QuantPlan

FORMAT_NAME = "qwc-artifact"
MANIFEST = "manifest.json"


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_bytes(tensors: dict[str, torch.Tensor]) -> bytes:
    return st_save({k: tensors[k].contiguous() for k in sorted(tensors)}, metadata={"format": FORMAT_NAME})


def manifest_digest(man: dict) -> str:
    """sha256 of the manifest's canonical JSON without its own ``manifest_sha256`` field: the manifest's integrity."""
    body = {k: v for k, v in man.items() if k != "manifest_sha256"}
    return sha256_bytes(json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode())


def check_output(out: Path, force: bool) -> Path:
    """Refuse an output path that exists (unless ``force``; never a non-directory) or has no parent; returns the
    parent. Called before a compile does any work, and again when writing."""
    if out.exists() and not force:
        raise ArtifactError(f"output directory {out} exists (pass --force to replace it)")
    if out.exists() and not out.is_dir():
        raise ArtifactError(f"output path {out} exists and is not a directory; refusing to replace it")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ArtifactError(f"parent directory {parent} of the output does not exist")
    return parent


def write_artifact(out: str | Path, files: dict[str, bytes], manifest: dict, force: bool = False) -> Path:
    """Write ``files`` (relative path -> bytes) plus manifest.json atomically into ``out``.

    Everything goes to a temporary sibling first; an existing ``out`` (only with ``force``) is moved aside, the new
    directory renamed into place and the old one deleted. Any failure (an OSError such as a read-only parent or a full
    disk, or an interrupt) removes the temporary directory and leaves a previous artifact where it was.
    """
    out = Path(out)
    parent = check_output(out, force)
    tmp = parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    old = None
    try:
        tmp.mkdir()
        digests = {}
        for rel in sorted(files):
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            with open(p, "wb") as f:
                f.write(files[rel])
                f.flush()
                os.fsync(f.fileno())
            digests[rel] = sha256_bytes(files[rel])
        man = dict(manifest, format=FORMAT_NAME, schema_version=SCHEMA_VERSION, qwc_version=__version__,
                   files=digests)
        man["manifest_sha256"] = manifest_digest(man)
        with open(tmp / MANIFEST, "w") as f:
            json.dump(man, f, indent=1, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        if out.exists():
            old = parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            try:
                os.rename(tmp, out)
            except BaseException:
                os.rename(old, out)   # put the previous artifact back where it was
                old = None
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException as exc:  # includes KeyboardInterrupt: never leave a partial artifact behind
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise ArtifactError(f"cannot write artifact {out}: {exc.strerror or exc} "
                                f"({type(exc).__name__}{f' errno {exc.errno}' if exc.errno else ''}); "
                                f"nothing was written") from exc
        raise
    return out


@dataclass
class Artifact:
    path: Path
    manifest: dict
    plan: QuantPlan

    def tensors(self) -> dict[str, torch.Tensor]:
        return st_load((self.path / "weights.safetensors").read_bytes())

    def graph(self, mode: str) -> str:
        return (self.path / "graphs" / f"{mode}.txt").read_text()

    def load(self, backend: str = "emulator", **kw):
        from .compiler import load
        return load(self, backend=backend, **kw)


def read_artifact(path: str | Path) -> Artifact:
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise ArtifactError(f"{path} is not a qwc artifact: {MANIFEST} is missing")
    try:
        man = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ArtifactError(f"{mpath}: not valid JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT_NAME:
        raise ArtifactError(f"{mpath}: format is {man.get('format') if isinstance(man, dict) else man!r}, "
                            f"expected {FORMAT_NAME!r}")
    ver = man.get("schema_version")
    if not isinstance(ver, int) or ver > SCHEMA_VERSION:
        raise ArtifactError(f"{mpath}: schema_version {ver!r} is not readable by this qwc ({SCHEMA_VERSION})")
    if man.get("manifest_sha256") != manifest_digest(man):
        raise ArtifactError(f"{mpath}: the manifest does not match its manifest_sha256 (changed or corrupt)")
    files = man.get("files")
    if not isinstance(files, dict) or "plan.json" not in files or "weights.safetensors" not in files:
        raise ArtifactError(f"{mpath}: the file list must name plan.json and weights.safetensors")
    for rel, digest in sorted(files.items()):
        if not isinstance(rel, str) or Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise ArtifactError(f"{mpath}: file entry {rel!r} is not a path inside the artifact")
        p = path / rel
        if not p.is_file():
            raise ArtifactError(f"artifact {path}: file {rel} is missing")
        if sha256_file(p) != digest:
            raise ArtifactError(f"artifact {path}: file {rel} does not match its sha256 in the manifest "
                                f"(changed or corrupt)")
    listed = set(files) | {MANIFEST}
    extra = sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file()
                   and str(p.relative_to(path)) not in listed)
    if extra:
        raise ArtifactError(f"artifact {path}: files not in the manifest: {extra}")
    plan = QuantPlan.from_json((path / "plan.json").read_bytes())
    return Artifact(path, man, plan)
