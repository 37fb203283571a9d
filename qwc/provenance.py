"""Which arch plugin compiled an artifact: its package, version and a hash of its model source, recorded in the
manifest (``arch_plugin``) and compared with the installed plugin when the artifact is loaded.

An artifact compiled before the plugin's model code changed would otherwise load and run with the new code; a change
is a PluginChangedWarning naming what changed, or a PluginError with ``strict`` (``qwc.load(..., strict=True)``,
``--strict`` on the command line).
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
import importlib.metadata as md
import sys
import warnings
from pathlib import Path

from .errors import PluginError


class PluginChangedWarning(UserWarning):
    """The installed arch plugin is not the one an artifact was compiled with."""


_strict: contextvars.ContextVar[bool] = contextvars.ContextVar("qwc_strict_load", default=False)


@contextlib.contextmanager
def strict_loading(strict: bool):
    """Make loads in this context strict by default (the CLI's --strict)."""
    token = _strict.set(bool(strict))
    try:
        yield
    finally:
        _strict.reset(token)


def source_files(plugin) -> list[Path]:
    """The model source of an arch plugin: every .py file of the package that defines its class (the module's
    own file where the module is top-level), sorted."""
    mod = sys.modules.get(type(plugin).__module__)
    file = getattr(mod, "__file__", None)
    if not file:
        return []
    file = Path(file).resolve()
    if getattr(mod, "__package__", None) and file.parent.joinpath("__init__.py").is_file():
        return sorted(p for p in file.parent.rglob("*.py") if "__pycache__" not in p.parts)
    return [file]


def source_sha256(files: list[Path]) -> str:
    h = hashlib.sha256()
    root = files[0].parent if files else Path(".")
    for f in files:
        h.update(str(f.relative_to(root) if f.is_relative_to(root) else f.name).encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).hexdigest().encode())
    return h.hexdigest()


def plugin_provenance(name: str, reg=None) -> dict:
    """{package, version, module, source_sha256, source_files} of the registered arch ``name``."""
    from .plugins import registry
    reg = reg or registry()
    entry = reg.entries["arch"].get(name)
    if entry is None:
        reg.arch(name)   # raises the registry's "unknown arch" error
    try:
        version = md.version(entry.package)
    except (md.PackageNotFoundError, ValueError):
        version = None
    files = source_files(entry.obj)
    return {"package": entry.package, "version": version, "module": type(entry.obj).__module__,
            "source_sha256": source_sha256(files), "source_files": len(files)}


def arch_for_artifact(manifest: dict, strict: bool | None = None, reg=None):
    """The installed ArchPlugin an artifact's manifest names. Unknown: a PluginError saying which package provides
    it. Changed since the compile (package, version or model source): a PluginChangedWarning naming what changed, or
    a PluginError when ``strict`` (default: the CLI's --strict)."""
    from .plugins import registry
    reg = reg or registry()
    strict = _strict.get() if strict is None else strict
    name = manifest.get("arch")
    rec = manifest.get("arch_plugin") if isinstance(manifest.get("arch_plugin"), dict) else None
    if name not in reg.entries["arch"]:
        known = ", ".join(reg.names("arch")) or "none"
        if rec:
            raise PluginError(f"unknown arch {name!r} (known: {known}): the artifact was compiled with it from "
                              f"package {rec.get('package')!r} version {rec.get('version')} ({rec.get('module')}); "
                              f"install that package")
        reg.arch(name)
    plugin = reg.arch(name)
    if rec is None:   # compiled before qwc recorded the plugin: nothing to compare
        return plugin
    now = plugin_provenance(name, reg)
    changed = []
    if now["package"] != rec.get("package"):
        changed.append(f"package {rec.get('package')!r} -> {now['package']!r}")
    if now["version"] != rec.get("version"):
        changed.append(f"version {rec.get('version')} -> {now['version']}")
    if now["source_sha256"] != rec.get("source_sha256"):
        changed.append(f"model source ({now['module']}: sha256 {str(rec.get('source_sha256'))[:12]} -> "
                       f"{now['source_sha256'][:12]})")
    if changed:
        msg = (f"arch {name!r} changed since this artifact was compiled: {'; '.join(changed)}; the artifact's plan "
               f"and weights were made for the old code")
        if strict:
            raise PluginError(msg + " (strict: refusing to load)")
        warnings.warn(msg + " (strict loading refuses this)", PluginChangedWarning, stacklevel=3)
    return plugin
