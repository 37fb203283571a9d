"""Artifact directories: written to a temporary sibling and renamed into place; verified file by file on load.

Layout: manifest.json (format, schema_version, qwc version, arch/config, recipe and pipeline, backend, compile
device, sha256 of the checkpoint, of the calibration set and of every file), plan.json, weights.safetensors,
graphs/<mode>.txt.
"""
from __future__ import annotations

import contextlib
import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from .digest import manifest_digest, sha256_bytes, sha256_file
from .errors import ArtifactError
from .outdir import (ALL_KINDS, ARTIFACT, MARKER, OutputLock, is_plain_relative, publish, recover,
                     remove_owned, siblings, validate_output, walk_files)
from .plan import SCHEMA_VERSION, QuantPlan
from .version import __version__

FORMAT_NAME = "qwc-artifact"
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"
MIN_SCHEMA_VERSION = 1      # the first schema; 0 (or below) was never written
# plan.descriptors entries every compile writes (qwc.compiler.descriptors) and `qwc inspect` / `qwc compile` print
REQUIRED_DESCRIPTORS = ("linears", "avg_weight_bits_by_count", "avg_activation_bits_by_count",
                        "avg_weight_bits_by_params_incl_outliers", "candidate_params", "weight_bytes_quantized",
                        "weight_bytes_bf16")


def weights_bytes(tensors: dict[str, torch.Tensor]) -> bytes:
    return st_save({k: tensors[k].contiguous() for k in sorted(tensors)}, metadata={"format": FORMAT_NAME})


def check_output(out: Path, force: bool, inputs=()) -> Path:
    """Refuse an output path qwc must not write (``qwc.outdir.validate_output``: a name too long, a missing or
    unwritable parent, inside or holding an input of the run, inside a directory qwc wrote, an existing non-directory,
    an existing directory without ``force`` or that is no qwc artifact); returns the parent. ``claimed_output`` makes
    these checks (and takes the lock) for every writer; this is the check alone."""
    return validate_output(Path(out), ARTIFACT, force=force, inputs=inputs, all_kinds=ALL_KINDS)


@contextlib.contextmanager
def claimed_output(out: Path, force: bool, inputs=(), kind=ARTIFACT, **kw):
    """Validate ``out``, lock it (a concurrent writer fails at once), recover what an interrupted replacement left,
    validate again (a recovered directory now exists), and hold the lock for the ``with`` body."""
    out = Path(out)
    lock = OutputLock(out, kind.label)
    if lock.held_here():        # nested (compile -> write_artifact): the outer claim validated and recovered
        with lock:
            yield out
        return
    # the path's own checks first (no lock file is created for a bad path); the existing directory under the lock
    validate_output(out, kind, force=force, inputs=inputs, all_kinds=ALL_KINDS, check_existing=False, **kw)
    with lock:
        recover(out, kind)
        validate_output(out, kind, force=force, inputs=inputs, all_kinds=ALL_KINDS, **kw)
        yield out


def write_artifact(out: str | Path, files: dict[str, bytes], manifest: dict, force: bool = False,
                   inputs=()) -> Path:
    """Write ``files`` (relative path -> bytes, or a streamed file: an object whose ``write_to(f)`` writes it to the
    open file ``f`` and returns its sha256, e.g. qwc.spool.StreamedSafetensors) plus manifest.json atomically into
    ``out``.

    Everything goes to a temporary sibling first (with the marker ``.qwc-incomplete`` until complete); an existing
    ``out`` (only with ``force``, and only a qwc artifact) is moved aside, the new directory renamed into place and the
    old one deleted file by file. Any failure (an OSError such as a read-only parent or a full disk, or an interrupt)
    removes the temporary directory and leaves a previous artifact where it was.
    """
    out = Path(out)
    with claimed_output(out, force, inputs):
        parent = out.parent if str(out.parent) else Path(".")
        tmp = parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
        written: set[str] = set()
        try:
            tmp.mkdir()
            with open(tmp / MARKER, "wb"):
                pass
            digests = {}
            for rel in sorted(files):
                if not is_plain_relative(rel) or not ARTIFACT.layout(rel):
                    raise ArtifactError(f"artifact file name {rel!r} is not part of the artifact layout")
                p = tmp / rel
                p.parent.mkdir(parents=True, exist_ok=True)
                written.add(rel)
                data = files[rel]
                with open(p, "wb") as f:
                    if isinstance(data, (bytes, bytearray)):
                        f.write(data)
                        digests[rel] = sha256_bytes(data)
                    else:           # a streamed file (qwc.spool): written in bounded chunks, hashed as written
                        digests[rel] = data.write_to(f)
                    f.flush()
                    os.fsync(f.fileno())
            man = dict(manifest, format=FORMAT_NAME, schema_version=SCHEMA_VERSION, qwc_version=__version__,
                       files=digests)
            man["manifest_sha256"] = manifest_digest(man)
            written.add(MANIFEST)
            with open(tmp / MANIFEST, "w") as f:
                json.dump(man, f, indent=1, sort_keys=True)
                f.write("\n")
                f.flush()
                os.fsync(f.fileno())
            publish(tmp, out, ARTIFACT)
        except BaseException as exc:  # includes KeyboardInterrupt: never leave a partial artifact behind
            if tmp.is_dir() and not tmp.is_symlink():
                remove_owned(tmp, written, MANIFEST)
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
    # the bytes of the small listed files exactly as read_artifact hashed them; weights.safetensors is not held (it
    # can be gigabytes) but hashed again on every read, so the bytes used are always bytes that were verified
    blobs: dict[str, bytes] = field(default_factory=dict, repr=False)

    def _blob(self, rel: str) -> bytes:
        if rel in self.blobs:
            return self.blobs[rel]
        data = (self.path / rel).read_bytes()
        if sha256_bytes(data) != self.manifest.get("files", {}).get(rel):
            raise ArtifactError(f"artifact {self.path}: file {rel} changed after the artifact was read (its sha256 "
                                f"no longer matches the manifest)")
        return data

    def tensors(self) -> dict[str, torch.Tensor]:
        try:
            return st_load(self._blob(WEIGHTS))
        except (SafetensorError, ValueError, OverflowError) as exc:   # e.g. a header claiming more bytes than held
            raise ArtifactError(f"artifact {self.path}: weights.safetensors cannot be parsed: {exc}") from None

    def graph(self, mode: str) -> str:
        return self._blob(f"graphs/{mode}.txt").decode()


def recover_artifact(path: Path) -> None:
    """Restore or remove what an interrupted replacement of ``path`` left beside it (``qwc.outdir.recover``), when
    no other qwc is writing it (the lock is free) and the parent is writable; a read never waits."""
    sib = siblings(path)
    lock = OutputLock(path, ARTIFACT.label)     # a lock file a killed writer left is free: taken and removed here
    if not (sib["tmp"] or sib["old"] or lock.path.exists()) or not os.access(path.parent, os.W_OK | os.X_OK):
        return
    try:
        if not lock.acquire(blocking_error=False):
            return
    except ArtifactError:
        return
    try:
        recover(path, ARTIFACT)
    finally:
        lock.release()


def read_artifact(path: str | Path) -> Artifact:
    path = Path(path)
    recover_artifact(path)
    mpath = path / MANIFEST
    if mpath.is_symlink():
        raise ArtifactError(f"artifact {path}: {MANIFEST} is a symlink (refused: it can point outside)")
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
    if not isinstance(ver, int) or isinstance(ver, bool) or not MIN_SCHEMA_VERSION <= ver <= SCHEMA_VERSION:
        low = isinstance(ver, int) and ver < MIN_SCHEMA_VERSION
        raise ArtifactError(f"{mpath}: schema_version {ver!r} is not readable by this qwc ({SCHEMA_VERSION})"
                            + (f": below the first schema version {MIN_SCHEMA_VERSION}" if low else ""))
    if man.get("manifest_sha256") != manifest_digest(man):
        raise ArtifactError(f"{mpath}: the manifest does not match its manifest_sha256 (changed or corrupt)")
    files = man.get("files")
    if not isinstance(files, dict) or "plan.json" not in files or "weights.safetensors" not in files:
        raise ArtifactError(f"{mpath}: the file list must name plan.json and weights.safetensors")
    present = walk_files(path)      # refuses a symlink anywhere inside (a graphs folder, the weights, an extra entry)
    blobs = {}
    for rel, digest in sorted(files.items()):
        if not isinstance(rel, str) or not is_plain_relative(rel):
            raise ArtifactError(f"{mpath}: file entry {rel!r} is not a path inside the artifact")
        p = path / rel
        if rel not in present:
            raise ArtifactError(f"artifact {path}: file {rel} is missing")
        big = rel == WEIGHTS       # hashed streaming here, and hashed again when read (Artifact._blob)
        data = None if big else p.read_bytes()    # small files: read once, the bytes hashed are the bytes used
        if (sha256_file(p) if big else sha256_bytes(data)) != digest:
            raise ArtifactError(f"artifact {path}: file {rel} does not match its sha256 in the manifest "
                                f"(changed or corrupt)")
        if not big:
            blobs[rel] = data
    listed = set(files) | {MANIFEST}
    extra = sorted(present - listed)
    if extra:
        raise ArtifactError(f"artifact {path}: files not in the manifest: {extra}")
    plan = QuantPlan.from_json(blobs["plan.json"])
    missing = [k for k in REQUIRED_DESCRIPTORS if not isinstance(plan.descriptors.get(k), (int, float))
               or isinstance(plan.descriptors.get(k), bool)]
    if missing:
        raise ArtifactError(f"artifact {path}: plan.json descriptors lack {', '.join(missing)} (qwc compile always "
                            f"writes them)")
    for key in ("arch", "config"):
        if man.get(key) != getattr(plan, key):
            raise ArtifactError(f"artifact {path}: manifest {key} {man.get(key)!r} differs from plan.json's "
                                f"{getattr(plan, key)!r}")
    return Artifact(path, man, plan, blobs)
