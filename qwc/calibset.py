"""The on-disk calibration set (docs/calibration.md): a folder with ``calibration.json`` and safetensors files of
episodes, one per file or sharded, that a user writes from their own recordings (no pickle, no qwc needed to write it).

``calibration.json``::

    {"format": "qwc-calibration", "version": 1, "arch": "fastwam", "config": "tiny",
     "fields": {"video": {"dtype": "float32", "shape": ["P", 48, 3, 16, 16]}, ..., "seed": {"kind": "int"}},
     "num_episodes": 2,
     "files": {"episode-00000.safetensors": "<sha256 of the file>", ...},
     "episodes": [{"id": 0, "file": "episode-00000.safetensors", "seed": 7}, ...]}

A file holds the tensors of its episodes under ``"<id>/<field>"``; an episode entry holds its ``id``, its ``file`` and
its int / str fields. ``read`` validates all of it against the compiled arch's declared input schema
(ArchPlugin.calibration_schema) before any pass runs: header (format, version, arch, config, fields against the
schema: names, kinds, dtypes, shapes), file names (plain relative paths inside the folder), every file's safetensors
header (truncated, extra bytes, key set, dtypes, shapes against the header and the schema, symbols bound per
episode), then one file at a time its sha256 and every tensor's values (NaN / Inf). The returned ``CalibrationSet`` is a
sequence of trajectory dicts that reads each episode from its file when indexed: memory holds one episode at a time
beyond what the compile keeps. Every error is a CalibrationError naming the set, the file, the episode and the field,
with the expected shape. Writing: qwc.calibset_write."""
from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from .digest import sha256_file
from .errors import CalibrationError
from .schema import describe_shape, shape_matches

FORMAT = "qwc-calibration"
VERSION = 1
HEADER = "calibration.json"
MAX_HEADER_BYTES = 64 << 20          # calibration.json
MAX_ST_HEADER_BYTES = 100 << 20      # a safetensors file's JSON header (safetensors' own limit)
MAX_EPISODES = 1_000_000
DTYPES = {"float64": torch.float64, "float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16,
          "int64": torch.int64, "int32": torch.int32, "int16": torch.int16, "int8": torch.int8, "uint8": torch.uint8,
          "bool": torch.bool}
ST_DTYPES = {"F64": "float64", "F32": "float32", "F16": "float16", "BF16": "bfloat16", "I64": "int64", "I32": "int32",
             "I16": "int16", "I8": "int8", "U8": "uint8", "BOOL": "bool"}
SCALAR_KINDS = {"int": int, "str": str}
ENTRY_KEYS = ("id", "file")


def dtype_name(dtype: torch.dtype) -> str:
    for name, d in DTYPES.items():
        if d == dtype:
            return name
    raise CalibrationError(f"dtype {dtype} cannot be stored in a calibration set (stored: {', '.join(DTYPES)})")


def header_path(path) -> Path:
    """The calibration.json of a set given as its folder or as the header file itself."""
    p = Path(path)
    return p / HEADER if p.is_dir() else p


def is_calibration_set(path) -> bool:
    return header_path(path).name == HEADER and header_path(path).is_file()


# ------------------------------------------------------------------------------------------------------------ reading
def read(path, plugin, model) -> "CalibrationSet":
    """The validated set at ``path`` (its folder or its calibration.json) for ``plugin``'s ``model`` (see the module
    docstring). Raises CalibrationError before anything is loaded into the compile."""
    hp = header_path(path)
    where = f"calibration set {hp.parent}"
    header = _read_header(hp, where)
    schema = plugin.calibration_schema(model)
    fields = _check_header(header, where, plugin.name, str(model.qwc_config), schema)
    folder = hp.parent
    files = _check_files(header, folder, where)
    episodes = _check_episodes(header, fields, files, where, schema)
    by_file: dict[str, list[dict]] = {}
    for e in episodes:
        by_file.setdefault(e["file"], []).append(e)
    for name in sorted(files):      # the safetensors headers first (names, dtypes, shapes: no data read) ...
        entries = _read_st_header(folder / name, f"{where}: file {name}")
        _check_file_tensors(entries, by_file[name], fields, schema, f"{where}: file {name}")
    stamps = {}
    for name in sorted(files):      # ... then one file at a time: its sha256, then its values
        fp = folder / name
        st0 = os.stat(fp)
        if sha256_file(fp) != files[name]:
            raise CalibrationError(f"{where}: file {name}: sha256 differs from calibration.json's (the file was "
                                   f"changed or damaged after the set was written)")
        _check_values(fp, by_file[name], fields, f"{where}: file {name}")
        st1 = os.stat(fp)
        if (st0.st_size, st0.st_mtime_ns, st0.st_ino) != (st1.st_size, st1.st_mtime_ns, st1.st_ino):
            raise CalibrationError(f"{where}: file {name} changed while it was being validated")
        stamps[name] = (st1.st_size, st1.st_mtime_ns, st1.st_ino)
    return CalibrationSet(folder, header, fields, episodes, stamps)


class CalibrationSet(Sequence):
    """The episodes of a validated set as trajectory dicts ({"id", int / str fields, tensors}), each read from its
    file when indexed (a file changed since validation is refused)."""

    def __init__(self, folder: Path, header: dict, fields: dict, episodes: list[dict], stamps: dict):
        self.folder, self.header, self.fields, self.episodes, self._stamps = folder, header, fields, episodes, stamps

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        e = self.episodes[i]
        fp = self.folder / e["file"]
        st = os.stat(fp)
        if (st.st_size, st.st_mtime_ns, st.st_ino) != self._stamps[e["file"]]:
            raise CalibrationError(f"calibration set {self.folder}: file {e['file']} changed after it was validated")
        from safetensors import safe_open
        traj = {k: v for k, v in e.items() if k != "file"}
        with safe_open(str(fp), framework="pt") as f:
            for name, spec in self.fields.items():
                if spec["kind"] == "tensor" and f"{e['id']}/{name}" in f.keys():
                    traj[name] = f.get_tensor(f"{e['id']}/{name}")
        return traj

    def __repr__(self) -> str:
        return f"CalibrationSet({str(self.folder)!r}, {len(self)} episodes)"


def _read_header(hp: Path, where: str) -> dict:
    if not hp.is_file():
        raise CalibrationError(f"{where}: no {HEADER} (a calibration set is a folder holding {HEADER} and its "
                               f"episode files: docs/calibration.md)")
    if hp.stat().st_size > MAX_HEADER_BYTES:
        raise CalibrationError(f"{where}: {HEADER} is {hp.stat().st_size} bytes, above {MAX_HEADER_BYTES}")
    try:
        header = json.loads(hp.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise CalibrationError(f"{where}: {HEADER} is not valid JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(header, dict):
        raise CalibrationError(f"{where}: {HEADER} must hold a JSON object")
    return header


def _check_header(header: dict, where: str, arch: str, config: str, schema) -> dict:
    """The declared fields, normalised to {name: {"kind", "dtype", "shape"}}, checked against the arch's schema."""
    known = {"format", "version", "arch", "config", "fields", "num_episodes", "files", "episodes", "meta"}
    extra = sorted(set(header) - known)
    missing = sorted(k for k in known - {"meta"} if k not in header)
    if header.get("format") != FORMAT:
        raise CalibrationError(f"{where}: {HEADER} 'format' is {header.get('format')!r}, expected {FORMAT!r}")
    if header.get("version") != VERSION:
        raise CalibrationError(f"{where}: {HEADER} 'version' is {header.get('version')!r}; this qwc reads version "
                               f"{VERSION}")
    if missing or extra:
        raise CalibrationError(f"{where}: {HEADER} keys missing {missing}, unexpected {extra} (keys: "
                               f"{', '.join(sorted(known))})")
    if (header["arch"], header["config"]) != (arch, config):
        raise CalibrationError(f"{where}: written for {header['arch']}/{header['config']} ({HEADER} 'arch' / "
                               f"'config'), this compile is {arch}/{config}")
    decl = header["fields"]
    if not isinstance(decl, dict) or not decl:
        raise CalibrationError(f"{where}: {HEADER} 'fields' must be a non-empty object of field -> spec")
    fields = {}
    for name, spec in decl.items():
        fields[name] = _field_spec(name, spec, f"{where}: {HEADER} field {name!r}")
    if "id" in fields:
        raise CalibrationError(f"{where}: {HEADER} field 'id' is the episode entries' own key: do not declare it")
    if schema is None:
        return fields
    want = {k: f for k, f in schema.items() if k != "id"}
    missing = sorted(k for k, f in want.items() if f.required and k not in fields)
    extra = sorted(set(fields) - set(want))
    if missing or extra:
        raise CalibrationError(f"{where}: {HEADER} 'fields' missing {missing}, unexpected {extra} (the {arch}/{config} "
                               f"schema: {', '.join(f'{k}: {f.describe()}' for k, f in sorted(want.items()))})")
    for name, spec in fields.items():
        f = want[name]
        who = f"{where}: {HEADER} field {name!r}"
        if spec["kind"] != f.kind:
            raise CalibrationError(f"{who} is declared {spec['kind']}, the {arch}/{config} schema expects "
                                   f"{f.describe()}")
        if f.kind != "tensor":
            continue
        if DTYPES[spec["dtype"]] != f.dtype:
            raise CalibrationError(f"{who} is declared {spec['dtype']}, the {arch}/{config} schema expects "
                                   f"{f.describe()}")
        if not _compatible(spec["shape"], f.shape):
            raise CalibrationError(f"{who} is declared with shape {describe_shape(spec['shape'])}, the "
                                   f"{arch}/{config} schema expects {describe_shape(f.shape)}")
    return fields


def _field_spec(name: str, spec, who: str) -> dict:
    if not isinstance(name, str) or not name or "/" in name:
        raise CalibrationError(f"{who}: a field name is a non-empty string without '/'")
    if not isinstance(spec, dict):
        raise CalibrationError(f"{who}: expected an object such as {{\"dtype\": \"float32\", \"shape\": [\"P\", 4]}} "
                               f"or {{\"kind\": \"int\"}}")
    kind = spec.get("kind", "tensor")
    if kind in SCALAR_KINDS:
        if set(spec) - {"kind"}:
            raise CalibrationError(f"{who}: an {kind} field takes only 'kind', got {sorted(spec)}")
        return {"kind": kind}
    if kind != "tensor" or set(spec) - {"kind", "dtype", "shape"}:
        raise CalibrationError(f"{who}: kind must be tensor, int or str, with 'dtype' and 'shape' for a tensor; got "
                               f"{json.dumps(spec)[:120]}")
    if spec.get("dtype") not in DTYPES:
        raise CalibrationError(f"{who}: dtype {spec.get('dtype')!r} is not one of {', '.join(DTYPES)}")
    shape = spec.get("shape")
    if not isinstance(shape, list) or not all(_dim_ok(d) for d in shape):
        raise CalibrationError(f"{who}: shape must be a list of positive ints and symbols (\"P\", \"k*4\"), got "
                               f"{shape!r}")
    return {"kind": "tensor", "dtype": spec["dtype"], "shape": tuple(shape)}


def _dim_ok(d) -> bool:
    if isinstance(d, bool):
        return False
    if isinstance(d, int):
        return d >= 1
    if not isinstance(d, str):
        return False
    sym, star, mult = d.partition("*")
    return sym.isidentifier() and (not star or (mult.isdigit() and int(mult) >= 1))


def _compatible(declared: tuple, expected: tuple) -> bool:
    """A header shape may narrow the schema's symbols to sizes, never change a fixed size or the rank."""
    if len(declared) != len(expected):
        return False
    for d, e in zip(declared, expected):
        if isinstance(e, int) and d != e:
            return False
        if isinstance(e, str) and isinstance(d, int):
            m = int(e.partition("*")[2] or 1)
            if d % m:
                return False
    return True


def _plain_name(name) -> bool:
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name or name.startswith("/"):
        return False
    return all(part not in ("", ".", "..") for part in name.split("/"))


def _check_files(header: dict, folder: Path, where: str) -> dict[str, str]:
    files = header["files"]
    if not isinstance(files, dict) or not files:
        raise CalibrationError(f"{where}: {HEADER} 'files' must be a non-empty object of file name -> sha256")
    real = os.path.realpath(folder)
    for name, digest in files.items():
        if not _plain_name(name):
            raise CalibrationError(f"{where}: {HEADER} file name {name!r} is not a plain relative path inside the "
                                   f"set's folder")
        target = os.path.realpath(folder / name)
        if os.path.commonpath([real, target]) != real:
            raise CalibrationError(f"{where}: file {name} resolves to {target}, outside the set's folder (refused)")
        if not os.path.isfile(target):
            raise CalibrationError(f"{where}: file {name} (listed in {HEADER}) is missing or not a regular file")
        if not (isinstance(digest, str) and len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)):
            raise CalibrationError(f"{where}: {HEADER} sha256 of {name} is not 64 lowercase hex digits: {digest!r}")
    return files


def _check_episodes(header: dict, fields: dict, files: dict, where: str, schema) -> list[dict]:
    eps, n = header["episodes"], header["num_episodes"]
    if not isinstance(eps, list) or not eps:
        raise CalibrationError(f"{where}: {HEADER} 'episodes' must be a non-empty list (the calibration set is empty)")
    if len(eps) > MAX_EPISODES:
        raise CalibrationError(f"{where}: {len(eps)} episodes, above {MAX_EPISODES}")
    if not isinstance(n, int) or isinstance(n, bool) or n != len(eps):
        raise CalibrationError(f"{where}: {HEADER} 'num_episodes' is {n!r}, its 'episodes' list holds {len(eps)}")
    scalars = {k: s["kind"] for k, s in fields.items() if s["kind"] != "tensor"}
    seen: dict[int, int] = {}
    for i, e in enumerate(eps):
        who = f"{where}: {HEADER} episode #{i}"
        if not isinstance(e, dict):
            raise CalibrationError(f"{who} is not an object")
        tid = e.get("id")
        if not isinstance(tid, int) or isinstance(tid, bool):
            raise CalibrationError(f"{who}: 'id' must be an integer, got {tid!r}")
        if tid in seen:
            raise CalibrationError(f"{who}: id {tid} repeats episode #{seen[tid]}")
        seen[tid] = i
        who = f"{where}: {HEADER} episode {tid}"
        if e.get("file") not in files:
            raise CalibrationError(f"{who}: 'file' {e.get('file')!r} is not listed in 'files'")
        extra = sorted(set(e) - set(ENTRY_KEYS) - set(scalars))
        missing = sorted(k for k in scalars if k not in e and (schema is None or schema[k].required))
        if extra or missing:
            raise CalibrationError(f"{who}: keys missing {missing}, unexpected {extra} (an entry holds id, file and "
                                   f"the int / str fields {sorted(scalars)}; tensors live in its file)")
        for k, kind in scalars.items():
            if k not in e:
                continue
            v = e[k]
            if not isinstance(v, SCALAR_KINDS[kind]) or isinstance(v, bool):
                raise CalibrationError(f"{who}: field {k!r} is {v!r:.60}, expected {kind}")
            if schema is not None and schema[k].value is not None and v != schema[k].value:
                raise CalibrationError(f"{who}: field {k!r} is {v!r:.60}, expected {schema[k].describe()}")
    unused = sorted(set(files) - {e["file"] for e in eps})
    if unused:
        raise CalibrationError(f"{where}: file(s) {unused[:3]} listed in 'files' hold no episode")
    return eps


def _read_st_header(fp: Path, where: str) -> dict[str, tuple[str, tuple, tuple]]:
    """{key: (dtype name, shape, (begin, end))} of a safetensors file, checked for a truncated or padded file."""
    size = fp.stat().st_size
    with open(fp, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise CalibrationError(f"{where}: {size} bytes, not a safetensors file (truncated?)")
        n = int.from_bytes(head, "little")
        if n > MAX_ST_HEADER_BYTES or 8 + n > size:
            raise CalibrationError(f"{where}: its safetensors header claims {n} bytes, the file holds {size} "
                                   f"(truncated or not a safetensors file)")
        try:
            meta = json.loads(f.read(n))
        except (ValueError, RecursionError) as exc:
            raise CalibrationError(f"{where}: its safetensors header is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise CalibrationError(f"{where}: its safetensors header is not an object")
    meta.pop("__metadata__", None)
    out, spans = {}, []
    for key, t in meta.items():
        if not (isinstance(t, dict) and t.get("dtype") in ST_DTYPES and isinstance(t.get("shape"), list)
                and isinstance(t.get("data_offsets"), list) and len(t["data_offsets"]) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0
                        for x in t["shape"] + t["data_offsets"])):
            raise CalibrationError(f"{where}: tensor {key!r} has an invalid safetensors entry {json.dumps(t)[:120]} "
                                   f"(stored dtypes: {', '.join(ST_DTYPES)})")
        dt = ST_DTYPES[t["dtype"]]
        b, e = t["data_offsets"]
        if e - b != math.prod(t["shape"]) * DTYPES[dt].itemsize:
            raise CalibrationError(f"{where}: tensor {key!r} spans {e - b} bytes, its {dt} shape {t['shape']} needs "
                                   f"{math.prod(t['shape']) * DTYPES[dt].itemsize}")
        out[key] = (dt, tuple(t["shape"]), (b, e))
        spans.append((b, e))
    spans.sort()
    at = 0
    for b, e in spans:
        if b != at:
            raise CalibrationError(f"{where}: its tensors' data overlap or leave gaps (offset {b}, expected {at})")
        at = e
    if 8 + n + at != size:
        raise CalibrationError(f"{where}: the safetensors header accounts for {8 + n + at} bytes, the file holds "
                               f"{size} ({'truncated' if size < 8 + n + at else 'trailing bytes'})")
    return out


def _check_file_tensors(entries: dict, episodes: list[dict], fields: dict, schema, where: str) -> None:
    tensors = {k: s for k, s in fields.items() if s["kind"] == "tensor"}
    want = set()
    for e in episodes:
        want |= {f"{e['id']}/{k}" for k in tensors}
    optional = {f"{e['id']}/{k}" for e in episodes for k in tensors
                if schema is not None and not schema[k].required}
    missing = sorted(want - optional - set(entries))
    extra = sorted(set(entries) - want)
    if missing or extra:
        raise CalibrationError(f"{where}: tensors missing {missing[:4]}, unexpected {extra[:4]} (a file holds "
                               f"'<id>/<field>' for each of its episodes and tensor fields {sorted(tensors)})")
    for e in episodes:
        bound_h: dict[str, int] = {}       # the header's symbols, bound per episode
        bound_s: dict[str, int] = {}       # the schema's
        for k in sorted(tensors):
            key = f"{e['id']}/{k}"
            if key not in entries:
                continue
            dt, shape, _ = entries[key]
            spec = tensors[k]
            who = f"{where}: episode {e['id']}: field {k!r}"
            if dt != spec["dtype"] or len(shape) != len(spec["shape"]):
                raise CalibrationError(f"{who} is {dt} of shape {shape}, expected {spec['dtype']} of shape "
                                       f"{describe_shape(spec['shape'])}")
            axis = shape_matches(spec["shape"], shape, bound_h)
            if axis is not None:
                raise CalibrationError(f"{who} has shape {shape}, expected {describe_shape(spec['shape'])} "
                                       f"({HEADER}; dim {axis} is {shape[axis]}{_bound(bound_h)})")
            if schema is not None:
                axis = shape_matches(schema[k].shape, shape, bound_s)
                if axis is not None:
                    raise CalibrationError(f"{who} has shape {shape}, expected {describe_shape(schema[k].shape)} (the "
                                           f"arch's schema; dim {axis} is {shape[axis]}{_bound(bound_s)})")


def _bound(bound: dict) -> str:
    return "; bound so far: " + ", ".join(f"{s}={n}" for s, n in sorted(bound.items())) if bound else ""


def _check_values(fp: Path, episodes: list[dict], fields: dict, where: str) -> None:
    from safetensors import safe_open
    with safe_open(str(fp), framework="pt") as f:
        names = set(f.keys())
        for e in episodes:
            for k, spec in fields.items():
                key = f"{e['id']}/{k}"
                if spec["kind"] != "tensor" or key not in names:
                    continue
                t = f.get_tensor(key)
                if t.is_floating_point() and not torch.isfinite(t).all():
                    raise CalibrationError(f"{where}: episode {e['id']}: field {k!r} holds NaN or Inf")
