"""Writing a calibration set (the format of qwc.calibset, docs/calibration.md) from trajectory dicts: what `qwc calib
export` runs. A user's own script needs none of this (examples/calibration/write_calib.py)."""
from __future__ import annotations

import json
import os
import uuid
from collections.abc import Sequence
from pathlib import Path

import torch

from .calibset import FORMAT, HEADER, VERSION, dtype_name
from .digest import sha256_bytes
from .errors import CalibrationError


def check_output(out) -> Path:
    """``out`` may receive a new set: it does not exist (or is an empty folder) and its parent is writable."""
    out = Path(out)
    if out.exists() and not (out.is_dir() and not out.is_symlink() and not any(out.iterdir())):
        raise CalibrationError(f"output {out} exists (a calibration set is written to a new or empty folder)")
    if not out.parent.is_dir() or not os.access(out.parent, os.W_OK | os.X_OK):
        raise CalibrationError(f"output {out}: its parent folder does not exist or is not writable")
    return out


def write(out, trajectories, arch: str, config: str, schema=None, episodes_per_file: int = 1,
          meta: dict | None = None) -> Path:
    """Write ``trajectories`` (dicts: "id", int / str fields, tensors) as a calibration set folder ``out`` (which
    must not exist, or be an empty folder), ``episodes_per_file`` episodes per safetensors file. The declared shapes
    are ``schema``'s (the arch's calibration_schema) where given, else each field's size per axis where every
    episode agrees and a symbol per field and axis where they differ. Written to a temporary sibling and renamed
    into place: no partial set is left behind."""
    from safetensors.torch import save as st_save
    out = check_output(out)
    if not isinstance(episodes_per_file, int) or isinstance(episodes_per_file, bool) or episodes_per_file < 1:
        raise CalibrationError(f"episodes_per_file must be a positive integer, got {episodes_per_file!r}")
    trajectories = list(trajectories) if not isinstance(trajectories, Sequence) else trajectories
    if not len(trajectories):
        raise CalibrationError("no trajectories to write (the calibration set would be empty)")
    fields = _infer_fields(trajectories, schema)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        files, episodes = {}, []
        width = max(5, len(str(len(trajectories) - 1)))
        for start in range(0, len(trajectories), episodes_per_file):
            group = [trajectories[i] for i in range(start, min(start + episodes_per_file, len(trajectories)))]
            name = (f"episode-{start:0{width}d}.safetensors" if episodes_per_file == 1
                    else f"shard-{start // episodes_per_file:0{width}d}.safetensors")
            tensors = {}
            for t in group:
                entry = {"id": int(t["id"]), "file": name}
                for k, spec in fields.items():
                    if k not in t:
                        continue
                    if spec["kind"] == "tensor":
                        tensors[f"{t['id']}/{k}"] = t[k].detach().cpu().contiguous().clone()  # no shared storage
                    else:
                        entry[k] = t[k]
                episodes.append(entry)
            data = st_save(tensors)
            (tmp / name).write_bytes(data)
            files[name] = sha256_bytes(data)
        header = {"format": FORMAT, "version": VERSION, "arch": arch, "config": config,
                  "fields": {k: ({"dtype": s["dtype"], "shape": list(s["shape"])} if s["kind"] == "tensor"
                                 else {"kind": s["kind"]}) for k, s in fields.items()},
                  "num_episodes": len(episodes), "files": files, "episodes": episodes}
        if meta:
            header["meta"] = meta
        (tmp / HEADER).write_text(dump_header(header))
        if out.is_dir():
            out.rmdir()         # the empty folder checked above
        os.rename(tmp, out)
    except BaseException:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
        raise
    return out


def dump_header(header: dict) -> str:
    """calibration.json as qwc writes it: one line per field, file and episode (any JSON layout reads the same)."""
    def block(value, open_, close):
        items = value.items() if isinstance(value, dict) else enumerate(value)
        rows = [(f"{json.dumps(k)}: " if isinstance(value, dict) else "") + json.dumps(v) for k, v in items]
        return open_ + "\n" + ",\n".join("  " + r for r in rows) + "\n " + close
    parts = []
    for k, v in header.items():
        text = (block(v, "{", "}") if k in ("fields", "files") else block(v, "[", "]") if k == "episodes"
                else json.dumps(v))
        parts.append(f" {json.dumps(k)}: {text}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def _infer_fields(trajectories, schema) -> dict:
    fields: dict[str, dict] = {}
    shapes: dict[str, set] = {}
    for t in trajectories:
        for k, v in t.items():
            if k == "id":
                continue
            if isinstance(v, torch.Tensor):
                spec = {"kind": "tensor", "dtype": dtype_name(v.dtype), "shape": None}
                shapes.setdefault(k, set()).add(tuple(v.shape))
            elif isinstance(v, (int, str)) and not isinstance(v, bool):
                spec = {"kind": "int" if isinstance(v, int) else "str"}
            else:
                raise CalibrationError(f"trajectory {t.get('id')}: field {k!r} is a {type(v).__name__}; a "
                                       f"calibration set stores tensors, ints and strs")
            old = fields.setdefault(k, spec)
            if old["kind"] != spec["kind"] or old.get("dtype") != spec.get("dtype"):
                raise CalibrationError(f"trajectory {t.get('id')}: field {k!r} changes kind or dtype between "
                                       f"trajectories")
    for k, spec in fields.items():
        if spec["kind"] != "tensor":
            continue
        if schema is not None and k in schema:
            spec["shape"] = tuple(schema[k].shape)
            continue
        ranks = {len(s) for s in shapes[k]}
        if len(ranks) != 1:
            raise CalibrationError(f"field {k!r} changes rank between trajectories: {sorted(shapes[k])[:3]}")
        spec["shape"] = tuple(sizes.pop() if len(sizes) == 1 else f"{k}_{axis}"
                              for axis, sizes in enumerate(map(set, zip(*shapes[k]))))
    return fields
