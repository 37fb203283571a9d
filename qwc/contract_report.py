"""The contract check's report: violations named by hook, and the guard that turns a hook's exception into one."""
from __future__ import annotations

import contextlib
import difflib
from dataclasses import dataclass, field

import torch

from .arch import ArchPlugin
from .errors import PluginError


@dataclass(frozen=True)
class Violation:
    hook: str        # the ArchPlugin hook (or attribute) at fault, e.g. "candidate_linears"
    message: str     # what is wrong, naming the offending value
    raised: str = ""   # the exception the hook raised, "Type: message" (empty for a wrong return value)
    numeric: bool = False   # a non-finite output: the weights may be at fault rather than the plugin

    def __str__(self) -> str:
        return f"{self.hook}: {self.message}"


@dataclass
class ContractReport:
    arch: str
    config: str
    violations: list[Violation] = field(default_factory=list)
    checked: list[str] = field(default_factory=list)       # the checks that ran, in order
    not_checked: list[str] = field(default_factory=list)   # checks that could not run, with the reason

    @property
    def ok(self) -> bool:
        return not self.violations

    def add(self, hook: str, message: str, raised: str = "", numeric: bool = False) -> None:
        v = Violation(hook, message, raised, numeric)
        if v not in self.violations:
            self.violations.append(v)

    def text(self) -> str:
        head = f"arch {self.arch!r} config {self.config!r}: "
        if self.ok:
            lines = [head + f"the plugin contract holds ({len(self.checked)} checks: {', '.join(self.checked)})"]
        else:
            lines = [head + f"{len(self.violations)} contract violation{'s' if len(self.violations) > 1 else ''}:"]
            lines += [f"  - {v}" for v in self.violations]
        lines += [f"  not checked: {n}" for n in self.not_checked]
        return "\n".join(lines)


class ContractError(PluginError):
    """An arch plugin that violates its contract; ``report`` holds every violation."""

    def __init__(self, report: ContractReport):
        self.report = report
        n = len(report.violations)
        super().__init__(f"arch {report.arch!r} config {report.config!r} violates the plugin contract "
                         f"({n} violation{'s' if n > 1 else ''}; `qwc check --arch {report.arch}` lists them): "
                         + "; ".join(str(v) for v in report.violations))


class _Check:
    """One check: an exception raised by a hook becomes a violation of that hook instead of stopping the run."""

    def __init__(self, report: ContractReport):
        self.report, self.failed = report, False

    @contextlib.contextmanager
    def hook(self, hook: str, what: str = ""):
        try:
            yield
        except NotImplementedError:
            self.failed = True
            self.report.add(hook, "is not implemented (required by the ArchPlugin contract)")
        except torch.OutOfMemoryError:
            raise
        except Exception as exc:   # a plugin's own bug, reported against the hook that raised it
            self.failed = True
            self.report.add(hook, f"raised {type(exc).__name__}{' ' + what if what else ''}: {exc}",
                            f"{type(exc).__name__}: {exc}")


def _overrides(plugin, name: str) -> bool:
    return getattr(type(plugin), name, None) is not getattr(ArchPlugin, name, None)


def _close(name: str, options) -> str:
    near = difflib.get_close_matches(name, list(options), n=3, cutoff=0.6)
    return f" (close matches: {', '.join(near)})" if near else ""
