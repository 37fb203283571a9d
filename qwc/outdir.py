"""Output directories qwc owns (artifacts, ONNX exports, reports): validated before any work, locked while written,
replaced only when verifiably qwc's, and recovered after an interrupted replacement.

A directory D is written to a temporary sibling ``.D.tmp-XXXXXXXX`` (holding the marker file ``.qwc-incomplete``
until it is complete), then renamed into place; an existing D is first moved aside to ``.D.old-XXXXXXXX`` and
deleted file by file after the rename. ``.D.lock`` (an flock, released by the kernel when the process dies) keeps a
second writer out. Every deletion goes through ``remove_owned``: only files a verified manifest lists (with their
sha256), the marker and, in an incomplete temporary, the names the format writes; never ``rmtree``.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .digest import manifest_digest, sha256_file
from .errors import ArtifactError

MARKER = ".qwc-incomplete"
_SUFFIX_LEN = len(".tmp-") + 8      # .NAME.tmp-XXXXXXXX / .NAME.old-XXXXXXXX
_MAX_ENTRIES = 100_000              # bound on the files a verification or a deletion walks


def notice(msg: str) -> None:
    """A line on stderr for what qwc did on its own (a recovery): never silent, never an error."""
    print(f"qwc: note: {msg}", file=sys.stderr)


@dataclass(frozen=True)
class Kind:
    """A kind of directory qwc writes: its manifest's file name and format, the names an incomplete temporary may hold,
    and what it is called in messages."""
    label: str
    manifest: str
    format: str
    layout: Callable[[str], bool]     # relative path -> may qwc have written it

    def verify(self, d: Path, require_complete: bool = True) -> dict[str, str]:
        """The {relative path: sha256} of the files of ``d`` if it is verifiably one qwc wrote: a regular directory,
        its manifest of this format and matching its own digest, every file listed and matching its sha256, no other
        file, no symlink (missing files allowed unless ``require_complete``). Raises ArtifactError saying why not."""
        mp = d / self.manifest
        if d.is_symlink() or not d.is_dir():
            raise ArtifactError(f"{d} is not a directory")
        if mp.is_symlink() or not mp.is_file():
            raise ArtifactError(f"{d} holds no {self.manifest}")
        try:
            man = json.loads(mp.read_text())
        except (OSError, ValueError, RecursionError) as exc:
            raise ArtifactError(f"{mp} is not valid JSON ({type(exc).__name__})") from None
        if not isinstance(man, dict) or man.get("format") != self.format:
            raise ArtifactError(f"{mp} is not a {self.format!r} manifest")
        files = man.get("files")
        if man.get("manifest_sha256") != manifest_digest(man) or not isinstance(files, dict):
            raise ArtifactError(f"{mp} does not match its manifest_sha256 (not written by this qwc, or changed)")
        for rel in files:
            if not isinstance(rel, str) or not is_plain_relative(rel):
                raise ArtifactError(f"{mp} lists {rel!r}, not a path inside the directory")
        present = walk_files(d)
        foreign = sorted(set(present) - set(files) - {self.manifest})
        if foreign:
            raise ArtifactError(f"{d} holds files its {self.manifest} does not list: {foreign[:5]}")
        for rel, digest in sorted(files.items()):
            p = d / rel
            if rel not in present:
                if require_complete:
                    raise ArtifactError(f"{d}: {rel} is missing")
                continue
            if sha256_file(p) != digest:
                raise ArtifactError(f"{d}: {rel} was changed since qwc wrote it (sha256 differs from the manifest)")
        return {rel: files[rel] for rel in files if rel in present}


def is_plain_relative(rel: str) -> bool:
    p = Path(rel)
    return bool(rel) and not p.is_absolute() and ".." not in p.parts and "\\" not in rel and rel == p.as_posix()


def walk_files(d: Path) -> set[str]:
    """Relative paths of the regular files under ``d``; ArtifactError on a symlink or a special file (nothing is
    followed out of ``d``), and past _MAX_ENTRIES entries."""
    out: set[str] = set()
    n = 0
    for root, dirs, names in os.walk(d, followlinks=False):
        for name in dirs + names:
            n += 1
            p = Path(root) / name
            if n > _MAX_ENTRIES:
                raise ArtifactError(f"{d} holds more than {_MAX_ENTRIES} entries")
            if p.is_symlink():
                raise ArtifactError(f"{d}: {p.relative_to(d)} is a symlink (refused: it can point outside)")
            if name in names:
                if not p.is_file():
                    raise ArtifactError(f"{d}: {p.relative_to(d)} is not a regular file")
                out.add(str(p.relative_to(d)))
    return out


def remove_owned(d: Path, files: set[str] | dict, manifest: str | None) -> list[str]:
    """Delete ``files`` (relative), then ``manifest`` last (so a half-deleted directory still verifies), then the
    marker and the directories left empty. Anything else stays; returns what stayed."""
    for rel in sorted(files):
        if rel != manifest:
            (d / rel).unlink(missing_ok=True)
    (d / MARKER).unlink(missing_ok=True)
    if manifest:
        (d / manifest).unlink(missing_ok=True)
    for root, dirs, _ in sorted(os.walk(d, topdown=False, followlinks=False), key=lambda t: -len(t[0])):
        for name in dirs:
            p = Path(root) / name
            if not p.is_symlink():
                try:
                    p.rmdir()
                except OSError:
                    pass
    try:
        d.rmdir()
        return []
    except OSError:
        return sorted(walk_files(d)) if d.is_dir() else []


def siblings(out: Path) -> dict[str, list[Path]]:
    """The temporary and moved-aside siblings of ``out`` by their exact names (``tmp`` / ``old``)."""
    pat = re.compile(rf"^\.{re.escape(out.name)}\.(tmp|old)-[0-9a-f]{{8}}$")
    found: dict[str, list[Path]] = {"tmp": [], "old": []}
    parent = out.parent if str(out.parent) else Path(".")
    try:
        entries = sorted(os.listdir(parent))
    except OSError:
        return found
    for name in entries:
        m = pat.match(name)
        if m:
            found[m.group(1)].append(parent / name)
    return found


def _discard(p: Path, kind: Kind) -> bool:
    """Remove a stranded sibling if it is verifiably qwc's: a complete one by its manifest, an incomplete temporary by
    its marker and names qwc writes, one holding no file at all. Returns whether it is gone."""
    try:
        files = kind.verify(p, require_complete=False)
        left = remove_owned(p, files, kind.manifest)
    except ArtifactError:
        try:
            present = walk_files(p)
        except ArtifactError:
            return False
        # no file at all (a deletion that got as far as the manifest) or an incomplete temporary of qwc's names
        if present and (MARKER not in present or not all(rel == MARKER or kind.layout(rel) for rel in present)):
            return False
        left = remove_owned(p, present, None)
    return not left


def recover(out: Path, kind: Kind) -> None:
    """After an interrupted replacement of ``out``: put back a moved-aside ``.out.old-*`` when ``out`` is missing
    (the newest, if several), delete the other verified ones and every stranded ``.out.tmp-*``; say so on stderr.
    A sibling that does not verify as qwc's is left alone, with a note. The caller holds the output lock."""
    sib = siblings(out)
    if not sib["tmp"] and not sib["old"]:
        return
    olds = []
    for p in sib["old"]:
        try:
            kind.verify(p)
            olds.append(p)
        except ArtifactError:
            pass
    if not out.exists() and not out.is_symlink() and olds:
        newest = max(olds, key=lambda p: (p / kind.manifest).stat().st_mtime_ns)
        os.rename(newest, out)
        olds.remove(newest)
        notice(f"restored {out} from {newest.name} (an earlier replacement of it was interrupted)")
    for p in sib["tmp"] + sib["old"]:
        if p == out or not p.exists():
            continue
        what = "temporary" if p in sib["tmp"] else "moved-aside"
        if _discard(p, kind):
            notice(f"removed the stranded {what} {kind.label} {p} (left by an interrupted qwc)")
        else:
            notice(f"left {p} alone: it is not verifiably a {kind.label} qwc wrote")


class OutputLock:
    """An exclusive, non-blocking lock on an output path: flock on ``.NAME.lock`` (the kernel releases it when the
    process dies, so a lock is never stale), re-entrant within a process, the file removed on release."""
    _held: dict[str, list] = {}

    def __init__(self, out: Path, what: str = "output"):
        self.out = Path(out)
        parent = self.out.parent if str(self.out.parent) else Path(".")
        self.path = parent / f".{self.out.name}.lock"
        self.key = str(self.path.resolve())
        self.what = what

    def held_here(self) -> bool:
        return self.key in self._held

    def acquire(self, blocking_error: bool = True) -> bool:
        held = self._held.get(self.key)
        if held:
            held[1] += 1
            return True
        for _ in range(3):    # the file can be unlinked by its holder between our open and flock: retry, bounded
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as exc:
                raise ArtifactError(f"cannot lock {self.what} {self.out}: {exc.strerror or exc} ({self.path})") \
                    from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise ArtifactError(f"cannot lock {self.what} {self.out}: {exc.strerror}") from None
                if not blocking_error:
                    return False
                raise ArtifactError(f"{self.what} {self.out} is being written by another qwc process (lock "
                                    f"{self.path} is held); wait for it or choose another --out") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path, follow_symlinks=False).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                self._held[self.key] = [fd, 1]
                return True
            os.close(fd)
        raise ArtifactError(f"cannot lock {self.what} {self.out}: {self.path} keeps being replaced")

    def release(self) -> None:
        held = self._held.get(self.key)
        if not held:
            return
        held[1] -= 1
        if held[1] == 0:
            del self._held[self.key]
            try:
                self.path.unlink()        # while still holding the flock: a waiter re-checks the inode
            except FileNotFoundError:
                pass
            os.close(held[0])

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()


def _graph_name(rel: str) -> bool:
    return rel.startswith("graphs/") and rel.count("/") == 1 and rel.endswith(".txt")


ARTIFACT = Kind("qwc artifact", "manifest.json", "qwc-artifact",
                lambda rel: rel in ("manifest.json", "plan.json", "weights.safetensors") or _graph_name(rel))
ONNX_EXPORT = Kind("qwc ONNX export", "onnx_manifest.json", "qwc-onnx",
                   lambda rel: "/" not in rel and (rel.endswith(".onnx") or rel in ("weights.bin",
                                                                                    "onnx_manifest.json")))
REPORT = Kind("qwc report", "qwc_report.json", "qwc-report",
              lambda rel: "/" not in rel and (rel.endswith(".png") or rel == "qwc_report.json"))
ALL_KINDS = (ARTIFACT, ONNX_EXPORT, REPORT)


def publish(tmp: Path, out: Path, kind: Kind) -> None:
    """Rename the complete temporary ``tmp`` to ``out``. An existing ``out`` (verified again: qwc's, or an empty
    directory) is moved aside first and deleted file by file after; if the second rename fails it is put back."""
    (tmp / MARKER).unlink(missing_ok=True)
    if not out.exists():
        os.rename(tmp, out)
        return
    files = {} if out.is_dir() and not out.is_symlink() and not any(out.iterdir()) else \
        kind.verify(out, require_complete=False)
    parent = out.parent if str(out.parent) else Path(".")
    old = parent / f".{out.name}.old-{os.urandom(4).hex()}"
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)   # put the previous one back where it was
        raise
    left = remove_owned(old, files, kind.manifest if files else None)
    if left:
        notice(f"left {old}: it held files not listed in its manifest: {left[:5]}")


@contextlib.contextmanager
def staging(out: Path, kind: Kind, error=ArtifactError):
    """A temporary sibling of ``out`` (marked incomplete) to write into: yields (dir, set of names written), and on
    success publishes it over ``out``; on any failure, an interrupt included, removes what was written and raises
    (an OSError as ``error`` naming ``out``)."""
    parent = out.parent if str(out.parent) else Path(".")
    tmp = parent / f".{out.name}.tmp-{os.urandom(4).hex()}"
    written: set[str] = set()
    try:
        tmp.mkdir()
        (tmp / MARKER).touch()
        yield tmp, written
        publish(tmp, out, kind)
    except BaseException as exc:
        if tmp.is_dir() and not tmp.is_symlink():
            remove_owned(tmp, written, kind.manifest)
        if isinstance(exc, OSError):
            raise error(f"cannot write {kind.label} {out}: {exc.strerror or exc}; nothing was written") from exc
        raise


def check_result_file(path, fmt: str, inputs=()) -> Path:
    """Refuse, before any work, a result file (``qwc eval --json PATH``) qwc must not write: a missing or unwritable
    parent, a name too long for its temporary sibling, an input of the run, a path inside a directory qwc wrote, a
    directory or symlink, and an existing file that is not an earlier result of this ``fmt`` (qwc never overwrites a
    file it did not write)."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not p.name or p.name in (".", ".."):
        raise ArtifactError(f"result path {str(p)!r} names no file")
    if not parent.is_dir():
        raise ArtifactError(f"parent directory {parent} of {p} does not exist")
    if len(p.name.encode()) + 1 + _SUFFIX_LEN > _name_max(parent):
        raise ArtifactError(f"result file name {p.name[:40]}... is too long for this file system")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ArtifactError(f"parent directory {parent} of {p} is not writable (Permission denied)")
    target = p.resolve()
    for inp in inputs:
        if inp is not None and (Path(inp).resolve() == target or Path(inp).resolve() in target.parents):
            raise ArtifactError(f"result file {p} is (inside) the input {inp} of this run; refusing to write there")
    owner = _owning_ancestor(target, ALL_KINDS)
    if owner:
        raise ArtifactError(f"result file {p} is inside the {owner[1].label} {owner[0]}; choose a path outside it")
    if p.is_symlink() or (p.exists() and not p.is_file()):
        raise ArtifactError(f"result path {p} exists and is not a regular file; refusing to replace it")
    if p.exists():
        try:
            ok = json.loads(p.read_text()).get("format") == fmt
        except (OSError, ValueError, AttributeError, RecursionError):
            ok = False
        if not ok:
            raise ArtifactError(f"{p} exists and is not a {fmt!r} result qwc wrote; qwc does not overwrite it: move "
                                f"it or choose another path")
    return p


def write_result_file(path: Path, text: str) -> None:
    """Write ``text`` to a temporary sibling and rename it over ``path`` (a reader never sees half a file)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    tmp = parent / f".{path.name}.tmp-{os.urandom(4).hex()}"
    try:
        with open(tmp, "x") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise ArtifactError(f"cannot write {path}: {exc.strerror or exc}") from exc
        raise


def _name_max(parent: Path) -> int:
    try:
        return os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def _owning_ancestor(p: Path, kinds: tuple[Kind, ...]) -> tuple[Path, Kind] | None:
    """The nearest ancestor of ``p`` (resolved) that is a qwc-written directory of one of ``kinds`` by its manifest."""
    for a in p.parents:
        for k in kinds:
            mp = a / k.manifest
            if mp.is_file():
                try:
                    fmt = json.loads(mp.read_text()).get("format")
                except (OSError, ValueError, AttributeError, RecursionError):
                    continue
                if fmt == k.format:
                    return a, k
    return None


def validate_output(out: Path, kind: Kind, *, force: bool, inputs=(), all_kinds: tuple[Kind, ...] = (),
                    replace_without_force: bool = False, check_existing: bool = True) -> Path:
    """Refuse, before any work, an output path that qwc must not write: a name too long for its temporary siblings,
    a missing or unwritable parent, a path that is, holds or lies inside an input of the run, a path inside a
    directory qwc wrote (an artifact, an export), an existing path that is not a directory, and an existing directory
    that is not verifiably a ``kind`` qwc wrote (or, without ``force``, any existing one unless
    ``replace_without_force``; an empty directory is always fine; skipped without ``check_existing``). Returns the
    parent."""
    out = Path(out)
    if not out.name or out.name in (".", ".."):
        raise ArtifactError(f"output path {str(out)!r} names no directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ArtifactError(f"parent directory {parent} of the output does not exist")
    limit = _name_max(parent)
    if len(out.name.encode()) + 1 + _SUFFIX_LEN > limit:
        raise ArtifactError(f"output name {out.name[:40]}... is {len(out.name.encode())} bytes: with qwc's temporary "
                            f"sibling (.NAME.tmp-XXXXXXXX) it exceeds this file system's {limit}-byte name limit")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ArtifactError(f"parent directory {parent} of the output is not writable (Permission denied)")
    target = out.resolve()
    for inp in inputs:
        if inp is None:
            continue
        ip = Path(inp).resolve()
        if ip == target or target in ip.parents:
            raise ArtifactError(f"output {out} contains the input {inp} of this run; refusing to write there")
        if ip in target.parents:
            raise ArtifactError(f"output {out} is inside the input {inp} of this run; refusing to write there")
    owner = _owning_ancestor(target, all_kinds or (kind,))
    if owner:
        raise ArtifactError(f"output {out} is inside the {owner[1].label} {owner[0]} (its files are verified on "
                            f"load); choose a path outside it")
    if out.is_symlink():
        raise ArtifactError(f"output path {out} is a symlink (to {os.path.realpath(out)}); qwc replaces only a real "
                            f"directory: pass the target path instead")
    if out.exists() and not out.is_dir():
        raise ArtifactError(f"output path {out} exists and is not a directory; refusing to replace it")
    if check_existing and out.is_dir() and any(out.iterdir()):
        if not force and not replace_without_force:
            raise ArtifactError(f"output directory {out} exists (pass --force to replace it)")
        try:
            kind.verify(out, require_complete=False)
        except ArtifactError as exc:
            raise ArtifactError(f"output directory {out} is not a {kind.label} qwc wrote ({exc}); qwc replaces only "
                                f"its own output: move or delete it yourself, or choose another --out") from None
    return parent
