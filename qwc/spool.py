"""The lowered tensors of a compile, spooled to disk as they are made, and weights.safetensors streamed from them.

``TensorSpool`` appends each tensor's bytes to an anonymous temporary file (``tempfile.TemporaryFile``: unlinked at
once, so nothing is left behind, even by a killed compile) in the directory the artifact is written to, and keeps
only (dtype, shape, offset) per name. It is a read-only Mapping: ``spool[name]`` reads that one tensor back
(``os.pread`` into a fresh buffer, no memory mapping: nothing stays resident once the caller drops it). So the lowered
tensors of a model never sit in memory together, nor their serialised bytes.

``spool.safetensors(metadata)`` is weights.safetensors as a streamed file (``write_to(f)`` writes it and returns its
sha256): the header of ``safetensors.torch.save`` (its tensor order, taken from safetensors itself on empty
placeholders of each name and dtype, so the order is the library's; its JSON layout and padding), then each tensor's
bytes copied from the spool in bounded chunks. The bytes equal ``safetensors.torch.save(tensors, metadata)``'s
(tests/test_spool.py).
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import struct
import tempfile
from collections.abc import Mapping

import torch
from safetensors.torch import save as st_save

from .errors import ArtifactError

CHUNK = 64 << 20          # bytes copied at a time from the spool into the weights file


def _raw(t: torch.Tensor):
    """The bytes of a contiguous CPU tensor as a buffer (no copy)."""
    n = t.numel() * t.element_size()
    return (ctypes.c_ubyte * n).from_address(t.data_ptr()) if n else b""


class TensorSpool(Mapping):
    def __init__(self, directory: str | os.PathLike | None = None):
        self._f = tempfile.TemporaryFile(dir=directory)
        self._fd = self._f.fileno()
        self._meta: dict[str, tuple[torch.dtype, tuple[int, ...], int, int]] = {}
        self._end = 0

    # --- writing --------------------------------------------------------------------------------------------------
    def add(self, name: str, t: torch.Tensor) -> None:
        """Append ``t`` (any device; copied to the CPU, contiguous) under ``name``; a name is written once."""
        if name in self._meta:
            raise ArtifactError(f"lowered tensor {name} was produced twice")
        c = t.detach().to("cpu").contiguous()
        n = c.numel() * c.element_size()
        view = memoryview(_raw(c)).cast("B") if n else b""
        done = 0
        while done < n:        # os.pwrite may write less than asked
            done += os.pwrite(self._fd, view[done:], self._end + done)
        self._meta[name] = (c.dtype, tuple(c.shape), self._end, n)
        self._end += n

    def update(self, tensors: dict[str, torch.Tensor]) -> None:
        for k, v in tensors.items():
            self.add(k, v)

    @property
    def nbytes(self) -> int:
        return self._end

    # --- reading (Mapping) ----------------------------------------------------------------------------------------
    def __getitem__(self, name: str) -> torch.Tensor:
        dtype, shape, off, n = self._meta[name]
        if n == 0:
            return torch.empty(shape, dtype=dtype)
        buf = bytearray(n)
        view, done = memoryview(buf), 0
        while done < n:
            got = os.preadv(self._fd, [view[done:]], off + done)
            if got <= 0:
                raise ArtifactError(f"the spool of lowered tensors ended inside {name}")
            done += got
        return torch.frombuffer(buf, dtype=torch.uint8).view(dtype).reshape(shape)

    def __iter__(self):
        return iter(self._meta)

    def __len__(self) -> int:
        return len(self._meta)

    def __contains__(self, name) -> bool:
        return name in self._meta

    def spec(self, name: str) -> tuple[torch.dtype, tuple[int, ...]]:
        """(dtype, shape) of ``name``, without reading it."""
        dtype, shape, _, _ = self._meta[name]
        return dtype, shape

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- weights.safetensors --------------------------------------------------------------------------------------
    def safetensors(self, metadata: dict[str, str] | None = None) -> "StreamedSafetensors":
        return StreamedSafetensors(self, metadata)


class StreamedSafetensors:
    """weights.safetensors of a spool, written on demand (qwc.artifact.write_artifact calls ``write_to``)."""

    def __init__(self, spool: TensorSpool, metadata: dict[str, str] | None):
        self.spool, self.metadata = spool, metadata

    def header(self) -> tuple[bytes, list[str]]:
        """(the 8-byte length + JSON header, the tensor names in data order) as safetensors.torch.save lays them."""
        names = list(self.spool)
        placeholders = {k: torch.empty(0, dtype=self.spool.spec(k)[0]) for k in names}
        ref = st_save(placeholders, metadata=self.metadata)       # the library's order and dtype names
        (n,) = struct.unpack("<Q", ref[:8])
        ref_head = json.loads(ref[8:8 + n])
        order = [k for k in ref_head if k != "__metadata__"]
        head, off = {}, 0
        if "__metadata__" in ref_head:
            head["__metadata__"] = ref_head["__metadata__"]
        for k in order:
            dtype, shape = self.spool.spec(k)
            size = self.spool._meta[k][3]
            head[k] = {"dtype": ref_head[k]["dtype"], "shape": list(shape), "data_offsets": [off, off + size]}
            off += size
        text = json.dumps(head, separators=(",", ":"), ensure_ascii=False).encode()
        text += b" " * (-(8 + len(text)) % 8)
        return struct.pack("<Q", len(text)) + text, order

    def write_to(self, f) -> str:
        """Write the file to the binary file object ``f``; returns the sha256 of what was written."""
        h = hashlib.sha256()
        head, order = self.header()
        f.write(head)
        h.update(head)
        for k in order:
            _, _, off, n = self.spool._meta[k]
            done = 0
            while done < n:
                chunk = os.pread(self.spool._fd, min(CHUNK, n - done), off + done)
                if not chunk:
                    raise ArtifactError(f"the spool of lowered tensors ended inside {k}")
                f.write(chunk)
                h.update(chunk)
                done += len(chunk)
        return h.hexdigest()

    def tobytes(self) -> bytes:
        """The whole file in memory (small artifacts and tests)."""
        import io
        b = io.BytesIO()
        self.write_to(b)
        return b.getvalue()
