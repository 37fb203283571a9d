"""Recording a traced graph on its example inputs: every node's static shape / dtype (``TSpec``) and the values of
the nodes that depend on Python constants only (folded into initializers by the converter)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.fx as fx


@dataclass(frozen=True)
class TSpec:
    """Shape and dtype of a tensor value seen while recording a graph."""
    shape: tuple
    dtype: torch.dtype


def _spec_of(v):
    if isinstance(v, torch.Tensor):
        return TSpec(tuple(v.shape), v.dtype)
    if isinstance(v, (tuple, list)) and any(isinstance(x, torch.Tensor) for x in v):
        return type(v)(_spec_of(x) for x in v)
    return v


def _has_tensor(v) -> bool:
    if isinstance(v, (torch.Tensor, TSpec)):
        return True
    if isinstance(v, (tuple, list)):
        return any(_has_tensor(x) for x in v)
    if isinstance(v, dict):
        return any(_has_tensor(x) for x in v.values())
    return False


# ops whose result depends only on the (static) shape / dtype of their tensor inputs
_SHAPE_ONLY_FUNCS = {torch.zeros_like, torch.ones_like, torch.full_like, torch.empty_like}
_SHAPE_ONLY_METHODS = {"new_zeros", "new_ones", "new_full", "new_empty", "size", "dim"}


class _Recorder(fx.Interpreter):
    """Runs the graph once on example inputs; keeps every node's spec, and the value of every node that is a
    Python value or a tensor computed from Python constants only ('const' origin: folded into an initializer)."""

    def __init__(self, gm):
        super().__init__(gm)
        self.spec: dict[fx.Node, Any] = {}
        self.const: dict[fx.Node, Any] = {}    # node -> value, for const-origin nodes

    def run_node(self, n):
        v = super().run_node(n)
        self.spec[n] = _spec_of(v)
        if n.op == "placeholder":
            if not _has_tensor(v):
                self.const[n] = v          # a defaulted non-tensor argument: baked into the graph
            return v
        if n.op in ("get_attr", "output"):
            return v
        if not _has_tensor(v):
            self.const[n] = v
            return v
        shape_only = (n.op == "call_function" and n.target in _SHAPE_ONLY_FUNCS) or \
                     (n.op == "call_method" and n.target in _SHAPE_ONLY_METHODS)
        if shape_only or (n.op in ("call_function", "call_method")
                          and all(a in self.const for a in n.all_input_nodes)):
            self.const[n] = v
        return v
