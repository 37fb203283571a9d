"""Trace each execution mode of a model to torch.fx with stable FQNs, and print deterministic graph text.

Linears (and backend modules that mark themselves ``_qwc_leaf``) stay leaf calls, so each appears as one
``call_module`` node named by its fully qualified name. A mode that fx cannot trace is an error naming the mode and
the reason, never a silent partial graph.
"""
from __future__ import annotations

import copy

import torch
import torch.fx as fx
from torch import nn

from .arch import ModeSpec
from .errors import PluginError


class _Tracer(fx.Tracer):
    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        if isinstance(m, nn.Linear) or getattr(m, "_qwc_leaf", False):
            return True
        return super().is_leaf_module(m, qualname)


def trace_mode(model: nn.Module, mode: ModeSpec) -> fx.GraphModule:
    """An fx.GraphModule of ``model.<mode.method>``; submodule names equal the model's own FQNs."""
    method = getattr(type(model), mode.method, None)
    if method is None:
        raise PluginError(f"mode {mode.name!r}: {type(model).__name__} has no method {mode.method!r}")
    root = copy.copy(model)  # shallow: shares parameters and submodules, so FQNs are unchanged
    root.__class__ = type(f"{type(model).__name__}_{mode.name}", (type(model),), {"forward": method})
    try:
        graph = _Tracer().trace(root)
    except Exception as exc:
        raise PluginError(f"mode {mode.name!r} of {type(model).__name__} cannot be traced by torch.fx: "
                          f"{type(exc).__name__}: {exc}") from exc
    return fx.GraphModule(root, graph, f"{type(model).__name__}_{mode.name}")


def linear_calls(gm: fx.GraphModule) -> list[str]:
    """FQNs of the leaf Linear-like modules the graph calls, in execution order (each once)."""
    seen: dict[str, None] = {}
    for n in gm.graph.nodes:
        if n.op == "call_module":
            mod = gm.get_submodule(n.target)
            if isinstance(mod, nn.Linear) or getattr(mod, "_qwc_leaf", False):
                seen.setdefault(n.target, None)
    return list(seen)


def _fmt(a) -> str:
    if isinstance(a, fx.Node):
        return "%" + a.name
    if isinstance(a, (list, tuple)):
        inner = ", ".join(_fmt(x) for x in a)
        return f"[{inner}]" if isinstance(a, list) else f"({inner}{',' if len(a) == 1 else ''})"
    if isinstance(a, dict):
        return "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in sorted(a.items())) + "}"
    if isinstance(a, slice):
        return f"{_fmt(a.start)}:{_fmt(a.stop)}:{_fmt(a.step)}"
    if isinstance(a, torch.dtype):
        return str(a)
    if isinstance(a, float):
        return repr(a)
    if callable(a):
        return getattr(a, "__qualname__", getattr(a, "__name__", repr(a)))
    return repr(a)


def _target(n: fx.Node, gm: fx.GraphModule) -> str:
    if n.op == "call_module":
        mod = gm.get_submodule(n.target)
        desc = mod.describe() if hasattr(mod, "describe") else type(mod).__name__
        return f"{n.target} <{desc}>"
    if n.op == "call_function":
        t = n.target
        mod = getattr(t, "__module__", "") or ""
        return f"{mod.replace('torch._C._nn', 'torch.nn.functional')}.{getattr(t, '__name__', str(t))}".lstrip(".")
    return str(n.target)


def graph_text(gm: fx.GraphModule) -> str:
    """Deterministic text of the graph: one line per node, no object addresses."""
    lines = []
    for n in gm.graph.nodes:
        args = ", ".join([_fmt(a) for a in n.args] + [f"{k}={_fmt(v)}" for k, v in sorted(n.kwargs.items())])
        lines.append(f"%{n.name} = {n.op}[{_target(n, gm)}]({args})")
    return "\n".join(lines) + "\n"
