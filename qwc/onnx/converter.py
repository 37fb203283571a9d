"""Converting one traced fx.GraphModule into an onnx.ModelProto: the node-by-node converter (placeholders,
attributes, outputs, modules, indexing; other targets dispatched to ``ops``) and ``convert_graph_module``."""
from __future__ import annotations

import json
import math
import operator
from typing import Any

import torch
import torch.fx as fx
from torch import nn

from .builder import MIN_OPSET, _Builder, _elem_type, _qwc_version
from .errors import ExportError, _onnx
from .ops import _BINARY, _COMPARE, _HANDLERS, _UNARY
from .quant import emit_emulated_linear
from .recorder import TSpec, _Recorder


class _Converter:
    def __init__(self, gm: fx.GraphModule, rec: _Recorder, b: _Builder, tensors: dict, formats: dict,
                 where: str, param_names: dict):
        self.gm, self.rec, self.b, self.tensors, self.formats = gm, rec, b, tensors, formats
        self.where = where
        self.env: dict[fx.Node, Any] = {}
        self.param_names = param_names     # storage data_ptr -> FQN (parameters and buffers of the model)
        self.inputs: list = []
        self.outputs: list = []
        self.baked: dict = {}

    # --- helpers ----------------------------------------------------------------------------------------------
    def fail(self, n: fx.Node, why: str):
        tgt = n.target if isinstance(n.target, str) else getattr(n.target, "__name__", str(n.target))
        mod = (getattr(n.target, "__module__", "") or "") if not isinstance(n.target, str) else ""
        mod = mod.replace("torch._C._nn", "torch.nn.functional")
        raise ExportError(f"{self.where}: node %{n.name} ({n.op} {mod + '.' if mod else ''}{tgt}) cannot be "
                          f"exported to ONNX: {why}")

    def spec(self, a) -> TSpec:
        s = self.rec.spec[a]
        if not isinstance(s, TSpec):
            raise ExportError(f"{self.where}: %{a.name} is not a tensor")
        return s

    def is_tensor(self, a) -> bool:
        return isinstance(a, fx.Node) and isinstance(self.rec.spec.get(a), TSpec)

    def val(self, a):
        """The ONNX name (or list of names / Python value) of an fx argument."""
        if isinstance(a, fx.Node):
            v = self.env[a]
            if isinstance(v, _Lazy):
                v = self.env[a] = v.materialize(self.b)
            if isinstance(v, list) and any(isinstance(x, _Lazy) for x in v):
                v = self.env[a] = [x.materialize(self.b) if isinstance(x, _Lazy) else x for x in v]
            return v
        if isinstance(a, (list, tuple)):
            return type(a)(self.val(x) for x in a)
        return a

    def pyval(self, a):
        """A Python value of an fx argument (constants recorded while tracing)."""
        if isinstance(a, fx.Node):
            if a not in self.rec.const or isinstance(self.rec.const[a], torch.Tensor):
                raise ExportError(f"{self.where}: %{a.name} is used as a Python value but depends on the inputs")
            return self.rec.const[a]
        if isinstance(a, (list, tuple)):
            return type(a)(self.pyval(x) for x in a)
        if isinstance(a, dict):
            return {k: self.pyval(x) for k, x in a.items()}
        return a

    def tensor(self, a, dtype: torch.dtype | None = None) -> str:
        """ONNX name of a tensor argument (a Python number becomes a constant of ``dtype``), cast to ``dtype``."""
        if isinstance(a, fx.Node) and self.is_tensor(a):
            name = self.val(a)
            if dtype is not None and self.spec(a).dtype != dtype:
                name = self.b.op("Cast", [name], to=_elem_type(dtype))
            return name
        v = self.pyval(a)
        if isinstance(v, torch.Tensor):
            return self.b.init(self.b.uniq_init(f"const.{getattr(a, 'name', 'tensor')}"), v.to(dtype or v.dtype))
        if isinstance(v, (bool, int, float)):
            return self.b.const(v, dtype or (torch.float32 if isinstance(v, float) else torch.int64))
        raise ExportError(f"{self.where}: expected a tensor or a number, got {v!r}")

    def out_spec(self, n) -> TSpec:
        return self.spec(n)

    # --- main loop --------------------------------------------------------------------------------------------
    def run(self):
        for n in self.gm.graph.nodes:
            self.b.scope = n.name
            if n.op == "placeholder":
                self._placeholder(n)
            elif n.op == "get_attr":
                self._get_attr(n)
            elif n.op == "output":
                self._output(n)
            elif n in self.rec.const:
                v = self.rec.const[n]
                if isinstance(v, torch.Tensor):
                    self.env[n] = _Lazy(f"const.{n.name}", v)
                elif isinstance(v, (tuple, list)) and any(isinstance(x, torch.Tensor) for x in v):
                    self.env[n] = [_Lazy(f"const.{n.name}.{i}", x) if isinstance(x, torch.Tensor) else x
                                   for i, x in enumerate(v)]
                else:
                    self.env[n] = v
            else:
                out = self._convert(n)
                self.env[n] = out
                s = self.rec.spec[n]
                if isinstance(out, str) and isinstance(s, TSpec):
                    self.b.value_info.setdefault(out, s)

    def _placeholder(self, n):
        if n in self.rec.const:
            self.env[n] = self.rec.const[n]
            self.baked[n.name] = repr(self.rec.const[n])
            return
        s = self.rec.spec[n]
        if not isinstance(s, TSpec):
            raise ExportError(f"{self.where}: input {n.name!r} is a {type(s).__name__} of tensors; qwc exports "
                              f"tensor inputs only")
        name = self.b.uniq(n.name)
        self.inputs.append((name, s))
        self.env[n] = name

    def _get_attr(self, n):
        obj = self.gm
        for part in n.target.split("."):
            obj = getattr(obj, part)
        if not isinstance(obj, torch.Tensor):
            self.fail(n, f"attribute of type {type(obj).__name__} is not a tensor")
        name = n.target if not n.target.startswith("_tensor_constant") else self._constant_name(n.target, obj)
        self.env[n] = _Lazy(name, obj.detach(), exact_name=True)

    def _constant_name(self, target, t):
        """A traced tensor constant: name it after the model buffer whose storage it views, when there is one."""
        ptr = t.untyped_storage().data_ptr() if t.numel() else None
        fqn = self.param_names.get(ptr)
        return f"{fqn}[{target}]" if fqn else f"const.{target}"

    def _output(self, n):
        leaves = []

        def walk(a):
            if isinstance(a, (list, tuple)):
                for x in a:
                    walk(x)
            elif isinstance(a, dict):
                for k in sorted(a):
                    walk(a[k])
            elif isinstance(a, fx.Node):
                if not self.is_tensor(a):
                    if isinstance(self.rec.spec.get(a), (list, tuple)):
                        for i, x in enumerate(self.val(a)):
                            leaves.append((x, self.rec.spec[a][i]))
                        return
                    self.fail(n, f"output %{a.name} is not a tensor")
                leaves.append((self.val(a), self.spec(a)))
            elif a is not None:
                self.fail(n, f"output {a!r} is not a tensor")
        walk(n.args[0])
        for i, (name, s) in enumerate(leaves):
            out = self.b.uniq(f"output_{i}")
            self.b.nodes.append(_onnx().helper.make_node("Identity", [name], [out], name=out))
            self.outputs.append((out, s))

    # --- dispatch ---------------------------------------------------------------------------------------------
    def _convert(self, n):
        if n.op == "call_module":
            return self._module(n, self.gm.get_submodule(n.target))
        key = n.target
        if n.op == "call_function" and key is operator.getitem:
            return self._getitem(n)
        if key in _BINARY:
            return self._binary(n, _BINARY[key])
        if key in _UNARY:
            s = self.out_spec(n)
            return self.b.op(_UNARY[key], [self.tensor(n.args[0], s.dtype if _UNARY[key] != "Not" else None)])
        h = _HANDLERS.get(key)
        if h is None:
            name = key if isinstance(key, str) else getattr(key, "__name__", str(key))
            self.fail(n, f"no ONNX converter for {'method' if n.op == 'call_method' else 'function'} {name!r}")
        return h(self, n)

    def _binary(self, n, op):
        a, c = n.args[0], n.args[1] if len(n.args) > 1 else n.kwargs.get("other")
        if n.kwargs.get("alpha", 1) != 1 or n.kwargs.get("rounding_mode") is not None:
            self.fail(n, f"unsupported keyword arguments {dict(n.kwargs)}")
        if op in ("RSub", "RDiv"):
            a, c, op = c, a, op[1:]
        s = self.out_spec(n)
        if op in _COMPARE:
            dt = None
            for x in (a, c):
                if self.is_tensor(x):
                    dt = self.spec(x).dtype if dt is None else torch.promote_types(dt, self.spec(x).dtype)
            dt = torch.bool if op in ("And", "Or") else dt
            return self.b.op(op, [self.tensor(a, dt), self.tensor(c, dt)])
        return self.b.op(op, [self.tensor(a, s.dtype), self.tensor(c, s.dtype)])

    def arg(self, n, i, name, default=None):
        if len(n.args) > i:
            return n.args[i]
        return n.kwargs.get(name, default)

    # --- modules ----------------------------------------------------------------------------------------------
    def _module(self, n, mod):
        from onnx import TensorProto as TP
        fqn = n.target
        b = self.b
        b.scope = fqn
        from qwc.backends.emulator.linear import EmulatedLinear
        lp = getattr(mod, "lp", None)
        if isinstance(mod, (nn.Linear, EmulatedLinear)):
            xs = self.spec(n.args[0])
            K = xs.shape[-1]
            T = math.prod(xs.shape[:-1])
            x2 = b.op("Reshape", [self.tensor(n.args[0]), b.ints([T, K])])
            if xs.dtype != torch.float32:
                x2 = b.op("Cast", [x2], to=TP.FLOAT)
            who = f"{self.where}: layer {fqn}"
            if isinstance(mod, nn.Linear):
                ins = [x2, b.init(f"{fqn}.weight", mod.weight.detach().float())]
                if mod.bias is not None:
                    ins.append(b.init(f"{fqn}.bias", mod.bias.detach().float()))
                y = b.op("Gemm", ins, transB=1)
                N = mod.out_features
            else:
                y = emit_emulated_linear(b, x2, lp, self.formats.get(fqn, lp.a_format), self.tensors, T, who)
                N = lp.out_features
            y = b.op("Reshape", [y, b.ints(list(xs.shape[:-1]) + [N])])
            if xs.dtype != torch.float32:
                y = b.op("Cast", [y], to=_elem_type(xs.dtype))
            return y
        if getattr(mod, "_qwc_leaf", False):
            self.fail(n, f"backend module {type(mod).__name__} at {fqn} is not an emulator Linear; export the "
                         f"artifact (the exporter rebuilds the emulator model itself)")
        if isinstance(mod, (nn.Dropout, nn.Identity)):
            return self.val(n.args[0])
        if isinstance(mod, nn.LayerNorm):
            return self._layer_norm(n.args[0], mod.normalized_shape, mod.weight, mod.bias, mod.eps, fqn)
        if isinstance(mod, nn.GELU):
            return self._gelu(n.args[0], mod.approximate)
        if isinstance(mod, nn.SiLU):
            x = self.tensor(n.args[0])
            return b.op("Mul", [x, b.op("Sigmoid", [x])])
        if isinstance(mod, (nn.ReLU, nn.Sigmoid, nn.Tanh)):
            return b.op({nn.ReLU: "Relu", nn.Sigmoid: "Sigmoid", nn.Tanh: "Tanh"}[type(mod)],
                        [self.tensor(n.args[0])])
        if isinstance(mod, nn.Embedding):   # token / position embeddings of a vision-language backbone
            if mod.max_norm is not None:
                self.fail(n, f"nn.Embedding with max_norm (renormalises its weight in place) at {fqn}")
            w = b.init(f"{fqn}.weight", mod.weight.detach())
            return b.op("Gather", [w, self.tensor(n.args[0], torch.int64)], axis=0)
        if isinstance(mod, (nn.Conv1d, nn.Conv2d, nn.Conv3d)):
            if mod.padding_mode != "zeros" or isinstance(mod.padding, str) and mod.padding != "valid":
                self.fail(n, f"convolution padding {mod.padding!r} / mode {mod.padding_mode!r}")
            pads = [0] * len(mod.kernel_size) if isinstance(mod.padding, str) else list(mod.padding)
            ins = [self.tensor(n.args[0]), b.init(f"{fqn}.weight", mod.weight.detach())]
            if mod.bias is not None:
                ins.append(b.init(f"{fqn}.bias", mod.bias.detach()))
            return b.op("Conv", ins, kernel_shape=list(mod.kernel_size), strides=list(mod.stride),
                        pads=pads + pads, dilations=list(mod.dilation), group=mod.groups)
        self.fail(n, f"no ONNX converter for module type {type(mod).__name__} (at {fqn})")

    def _layer_norm(self, x, normalized_shape, weight, bias, eps, fqn=None):
        b = self.b
        s = self.spec(x)
        nd = len(normalized_shape)
        shape = list(s.shape[-nd:])

        def param(p, what, fill):
            if isinstance(p, fx.Node):
                return self.tensor(p, s.dtype)
            if p is None:   # no affine parameter: one shared constant per shape
                tag = str(s.dtype).replace("torch.", "")
                return b.init(f"qwc.{'ones' if fill else 'zeros'}.{tag}.{list(shape)}".replace(" ", ""),
                              torch.full(shape, float(fill), dtype=s.dtype))
            return b.init(f"{fqn}.{what}", p.detach().to(s.dtype))
        ins = [self.tensor(x), param(weight, "weight", 1)]
        if bias is not None:
            ins.append(param(bias, "bias", 0))
        return b.op("LayerNormalization", ins, axis=-nd, epsilon=float(eps))

    def _gelu(self, x, approximate):
        b = self.b
        xn = self.tensor(x)
        if approximate not in ("none", "tanh"):
            raise ExportError(f"{self.where}: GELU approximate={approximate!r}")
        if b.opset >= 20:
            return b.op("Gelu", [xn], approximate=approximate)
        if approximate == "none":
            inner = b.op("Erf", [b.op("Mul", [xn, b.const(1 / math.sqrt(2))])])
        else:
            x3 = b.op("Mul", [b.op("Mul", [xn, xn]), xn])
            inner = b.op("Tanh", [b.op("Mul", [b.const(math.sqrt(2 / math.pi)),
                                               b.op("Add", [xn, b.op("Mul", [b.const(0.044715), x3])])])])
        return b.op("Mul", [b.op("Mul", [xn, b.const(0.5)]), b.op("Add", [inner, b.const(1.0)])])

    # --- indexing ---------------------------------------------------------------------------------------------
    def _getitem(self, n):
        src, idx = n.args
        if isinstance(src, fx.Node) and not self.is_tensor(src):
            seq = self.val(src)
            i = self.pyval(idx)
            if isinstance(seq, (list, tuple)):
                return seq[i]
            self.fail(n, f"indexing a {type(seq).__name__}")
        s = self.spec(src)
        items = list(idx) if isinstance(idx, (tuple, list)) and not isinstance(idx, fx.Node) else [idx]
        items = [it if isinstance(it, fx.Node) and self.is_tensor(it) else self.pyval(it) for it in items]
        if len(items) == 1 and isinstance(items[0], tuple):
            items = list(items[0])
        if any(isinstance(it, (fx.Node, torch.Tensor, list)) for it in items):
            tensor_items = [k for k, it in enumerate(items) if isinstance(it, (fx.Node, torch.Tensor, list))]
            if len(tensor_items) != 1:
                self.fail(n, "advanced indexing with more than one index tensor")
        n_spec = sum(1 for it in items if it is not None and it is not Ellipsis)
        if Ellipsis in items:
            k = items.index(Ellipsis)
            items = items[:k] + [slice(None)] * (len(s.shape) - n_spec) + items[k + 1:]
        else:
            items = items + [slice(None)] * (len(s.shape) - n_spec)
        b = self.b
        x = self.tensor(src)
        kinds = [("t" if isinstance(it, (fx.Node, torch.Tensor, list)) else "i" if isinstance(it, int) and
                  not isinstance(it, bool) else "s") for it in items if it is not None]
        adv = [k for k, kind in enumerate(kinds) if kind != "s"]
        if "t" in kinds and adv and adv[-1] - adv[0] + 1 != len(adv):
            # numpy rules move the indexed dims to the front when advanced indices are split by a slice
            self.fail(n, "a tensor index and an integer index separated by a slice")
        starts, ends, axes, steps, squeeze, unsq, gathers = [], [], [], [], [], [], []
        dim = out = 0
        for it in items:
            if it is None:
                unsq.append(out)
                out += 1
                continue
            size = s.shape[dim]
            if isinstance(it, bool):
                self.fail(n, "boolean index")
            if isinstance(it, int):
                i = it + size if it < 0 else it
                starts.append(i), ends.append(i + 1), axes.append(dim), steps.append(1)
                squeeze.append(dim)
            elif isinstance(it, slice):
                st, en, sp = it.indices(size)
                if (st, en, sp) != (0, size, 1):
                    if sp < 0 and en < 0:
                        en = -(2 ** 62)
                    starts.append(st), ends.append(en), axes.append(dim), steps.append(sp)
                out += 1
            else:
                rank = len(self.spec(it).shape) if isinstance(it, fx.Node) else torch.as_tensor(it).dim()
                gathers.append((dim, out, it))
                out += rank
            dim += 1
        if starts:
            x = b.op("Slice", [x, b.ints(starts), b.ints(ends), b.ints(axes), b.ints(steps)])
        for d, o, it in gathers:   # Gather: x.shape[:d] + index.shape + x.shape[d+1:], torch's single-index rule
            ishape = self.spec(it).shape if isinstance(it, fx.Node) else tuple(torch.as_tensor(it).shape)
            if (self.spec(it).dtype if isinstance(it, fx.Node) else torch.as_tensor(it).dtype) == torch.bool:
                self.fail(n, "boolean mask index (data-dependent output shape)")
            ind = self.tensor(it, torch.int64) if isinstance(it, fx.Node) else \
                b.init(b.uniq_init(f"const.{n.name}.index"), torch.as_tensor(it, dtype=torch.int64))
            x = b.op("Gather", [x, ind], axis=d)
            squeeze = [q + len(ishape) - 1 if q > d else q for q in squeeze]   # dims after d moved
        if squeeze:
            x = b.op("Squeeze", [x, b.ints(squeeze)])
        if unsq:
            x = b.op("Unsqueeze", [x, b.ints(unsq)])
        return x


class _Lazy:
    """A constant tensor that becomes an initializer the first time an op reads it."""

    def __init__(self, name, value, exact_name=False):
        self.name, self.value, self.exact = name, value, exact_name

    def materialize(self, b: _Builder) -> str:
        if self.exact and self.name in b.inits:
            return self.name
        return b.init(self.name if self.exact else b.uniq_init(self.name), self.value)


def _param_storage_names(model: nn.Module) -> dict:
    out = {}
    for name, t in list(model.named_buffers()) + list(model.named_parameters()):
        if t is not None and t.numel():
            out.setdefault(t.untyped_storage().data_ptr(), name)
    return out


def convert_graph_module(gm: fx.GraphModule, example_inputs: tuple, *, opset: int = 23, name: str = "graph",
                         tensors: dict | None = None, formats: dict | None = None, where: str | None = None,
                         param_names: dict | None = None):
    """Convert one traced fx.GraphModule (Linears and EmulatedLinears as leaves) into an onnx.ModelProto with static
    shapes taken from ``example_inputs``. ``formats`` maps an EmulatedLinear FQN to the activation format to emit
    (default: its plan's a_format); ``tensors`` are the artifact's stored tensors (weights.safetensors)."""
    onnx = _onnx()
    from onnx import helper
    if not MIN_OPSET <= opset <= onnx.defs.onnx_opset_version():
        raise ExportError(f"opset {opset} is outside what qwc's exporter emits ({MIN_OPSET}.."
                          f"{onnx.defs.onnx_opset_version()}, the installed onnx's newest)")
    where = where or f"graph {name!r}"
    rec = _Recorder(gm)
    with torch.no_grad():
        rec.run(*example_inputs)
    b = _Builder(opset)
    conv = _Converter(gm, rec, b, tensors or {}, formats or {}, where,
                      param_names if param_names is not None else _param_storage_names(gm))
    conv.run()
    io = {k for k, _ in conv.inputs} | {k for k, _ in conv.outputs}
    vi = [helper.make_tensor_value_info(k, _elem_type(s.dtype), list(s.shape)) for k, s in b.value_info.items()
          if k not in b.inits and k not in io]
    graph = helper.make_graph(
        b.nodes, name,
        [helper.make_tensor_value_info(k, _elem_type(s.dtype), list(s.shape)) for k, s in conv.inputs],
        [helper.make_tensor_value_info(k, _elem_type(s.dtype), list(s.shape)) for k, s in conv.outputs],
        initializer=list(b.inits.values()), value_info=vi)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="qwc",
                              producer_version=_qwc_version())
    model.ir_version = helper.find_min_ir_version_for([helper.make_opsetid("", opset)])
    model.doc_string = where
    helper.set_model_props(model, {"qwc.layers": json.dumps(b.taps, sort_keys=True)})
    return model, conv
