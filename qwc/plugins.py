"""Plugin system: pluggy hookspecs, entry-point discovery (group "qwc") and the name registries.

Built-in archs, passes, backends, recipes and benchmarks are registered through the same entry points as third-party ones
(pyproject.toml). A duplicate name is an error naming both packages; a plugin that fails at import is recorded with
its package and reported by `qwc plugins`, and the rest still load.
"""
from __future__ import annotations

import importlib.metadata as md
from dataclasses import dataclass, field
from typing import Any

import pluggy

from .errors import PluginError

GROUP = "qwc"
hookspec = pluggy.HookspecMarker(GROUP)
hookimpl = pluggy.HookimplMarker(GROUP)

KINDS = ("arch", "pass", "backend", "recipe", "benchmark")
PLURAL = {"arch": "archs", "pass": "passes", "backend": "backends", "recipe": "recipes",
          "benchmark": "benchmarks"}   # `qwc plugins --json` keys


class Hooks:
    @hookspec
    def qwc_archs(self) -> list:
        """Return ArchPlugin instances."""

    @hookspec
    def qwc_passes(self) -> list:
        """Return Pass classes (frozen dataclasses with a ``name``)."""

    @hookspec
    def qwc_backends(self) -> list:
        """Return Backend instances."""

    @hookspec
    def qwc_recipes(self) -> list:
        """Return Recipe instances."""

    @hookspec
    def qwc_benchmarks(self) -> list:
        """Return Benchmark instances (qwc.benchmark.Benchmark)."""


_HOOK_OF_KIND = {"arch": "qwc_archs", "pass": "qwc_passes", "backend": "qwc_backends", "recipe": "qwc_recipes",
                 "benchmark": "qwc_benchmarks"}


@dataclass
class Entry:
    kind: str
    name: str
    obj: Any
    package: str
    module: str


@dataclass
class Registry:
    entries: dict[str, dict[str, Entry]] = field(default_factory=lambda: {k: {} for k in KINDS})
    failures: list[dict] = field(default_factory=list)   # plugins that raised at import

    def add(self, kind: str, obj: Any, package: str, module: str) -> None:
        name = getattr(obj, "name", None)
        if not isinstance(name, str) or not name:
            raise PluginError(f"{kind} {obj!r} from package {package!r} ({module}) has no name")
        table = self.entries[kind]
        if name in table:
            prev = table[name]
            raise PluginError(f"duplicate {kind} name {name!r}: registered by package {prev.package!r} ({prev.module}) "
                              f"and by package {package!r} ({module})")
        table[name] = Entry(kind, name, obj, package, module)

    def get(self, kind: str, name: str):
        table = self.entries[kind]
        if name not in table:
            known = ", ".join(sorted(table)) or "none"
            hint = ""
            broken = [f["package"] for f in self.failures]
            if broken:
                hint = f"; plugins that failed to load: {', '.join(broken)}"
            raise PluginError(f"unknown {kind} {name!r} (known: {known}){hint}")
        return table[name].obj

    def names(self, kind: str) -> list[str]:
        return sorted(self.entries[kind])

    def arch(self, name: str):
        return self.get("arch", name)

    def pass_(self, name: str):
        return self.get("pass", name)

    def backend(self, name: str):
        return self.get("backend", name)

    def recipe(self, name: str):
        return self.get("recipe", name)

    def benchmark(self, name: str):
        return self.get("benchmark", name)

    def benchmarks_for(self, arch: str, config: str | None) -> list:
        """The registered benchmarks that declare (arch, config) supported, in name order."""
        return [e.obj for _, e in sorted(self.entries["benchmark"].items()) if e.obj.supports_pair(arch, config)]

    def as_json(self) -> dict:
        out = {PLURAL[k]: [{"name": e.name, "package": e.package, "module": e.module}
                           for _, e in sorted(self.entries[k].items())] for k in KINDS}
        for row in out["recipes"]:     # a recipe's pipeline is what it runs: show it with the name
            row["pipeline"] = getattr(self.entries["recipe"][row["name"]].obj, "pipeline", None)
        for row in out["benchmarks"]:  # a benchmark's tasks and the (arch, configs) it supports
            b = self.entries["benchmark"][row["name"]].obj
            row["tasks"] = list(getattr(b, "tasks", ()))
            row["supports"] = {a: list(c) for a, c in sorted(getattr(b, "supports", {}).items())}
        out["failures"] = list(self.failures)
        return out


def _collect(pm: pluggy.PluginManager, reg: Registry, plugin: Any, package: str, module: str,
             entry_point: str = "") -> None:
    for kind, hook in _HOOK_OF_KIND.items():
        impl = getattr(plugin, hook, None)
        if impl is None:
            continue
        try:
            objs = list(impl() or [])
        except Exception as exc:  # a hook that raises is reported like a plugin that raises at import
            reg.failures.append({"package": package, "entry_point": entry_point or module, "module": module,
                                 "error": f"{hook}() raised {type(exc).__name__}: {exc}"})
            continue
        for obj in objs:
            reg.add(kind, obj, package, module)


def build_registry(extra_plugins: list[tuple[Any, str]] | None = None) -> Registry:
    """Discover every entry point of group "qwc" and register what each provides.

    ``extra_plugins``: (module-or-object, package name) pairs registered as if they were entry points (tests).
    """
    pm = pluggy.PluginManager(GROUP)
    pm.add_hookspecs(Hooks)
    reg = Registry()
    eps = sorted(md.entry_points(group=GROUP), key=lambda e: (e.dist.name if e.dist else "", e.name))
    loaded: list[tuple[Any, str, str, str]] = []
    for ep in eps:
        package = ep.dist.name if ep.dist else "?"
        try:
            plugin = ep.load()
        except Exception as exc:  # a broken third-party plugin must not take the others down
            reg.failures.append({"package": package, "entry_point": ep.name, "module": ep.value,
                                 "error": f"{type(exc).__name__}: {exc}"})
            continue
        loaded.append((plugin, package, ep.value, ep.name))
    for plugin, package in extra_plugins or []:
        name = getattr(plugin, "__name__", repr(plugin))
        loaded.append((plugin, package, name, name))
    for plugin, package, module, ep_name in loaded:
        try:
            pm.register(plugin, name=f"{package}:{module}")
        except Exception as exc:  # e.g. pluggy's validation of a hookimpl against the hookspecs
            reg.failures.append({"package": package, "entry_point": ep_name, "module": module,
                                 "error": f"{type(exc).__name__}: {exc}"})
            continue
        _collect(pm, reg, plugin, package, module, ep_name)
    return reg


_REGISTRY: Registry | None = None


def registry(refresh: bool = False) -> Registry:
    global _REGISTRY
    if _REGISTRY is None or refresh:
        _REGISTRY = build_registry()
    return _REGISTRY
