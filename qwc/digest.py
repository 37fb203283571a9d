"""sha256 of bytes, of a file, and of a manifest's canonical JSON: shared by the artifact writer (qwc.artifact) and the
output-directory checks (qwc.outdir), which import each other's nothing."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_digest(man: dict) -> str:
    """sha256 of the manifest's canonical JSON without its own ``manifest_sha256`` field: the manifest's integrity."""
    body = {k: v for k, v in man.items() if k != "manifest_sha256"}
    return sha256_bytes(json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode())
