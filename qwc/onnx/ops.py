"""fx node -> ONNX op converters: the tables of elementwise functions / methods and the handlers of every other
supported call_function / call_method target (``_HANDLERS``), used by ``converter._Converter``."""
from __future__ import annotations

import math
import operator
from typing import Any

import torch
import torch.fx as fx
import torch.nn.functional as F

from .builder import _elem_type

# the handlers' first argument: a qwc.onnx.converter._Converter (not imported here: the converter imports this module)
_Converter = Any


_BINARY = {operator.add: "Add", torch.add: "Add", "add": "Add", "__add__": "Add", "__radd__": "Add",
           operator.sub: "Sub", torch.sub: "Sub", "sub": "Sub", "__sub__": "Sub", "__rsub__": "RSub",
           operator.mul: "Mul", torch.mul: "Mul", "mul": "Mul", "__mul__": "Mul", "__rmul__": "Mul",
           operator.truediv: "Div", torch.div: "Div", torch.true_divide: "Div", "div": "Div", "truediv": "Div",
           "__truediv__": "Div", "__rtruediv__": "RDiv",
           torch.maximum: "Max", "maximum": "Max", torch.minimum: "Min", "minimum": "Min",
           operator.eq: "Equal", torch.eq: "Equal", "eq": "Equal", operator.lt: "Less", torch.lt: "Less", "lt": "Less",
           operator.gt: "Greater", torch.gt: "Greater", "gt": "Greater", operator.le: "LessOrEqual",
           "le": "LessOrEqual", operator.ge: "GreaterOrEqual", "ge": "GreaterOrEqual",
           operator.and_: "And", torch.logical_and: "And", operator.or_: "Or", torch.logical_or: "Or"}
_UNARY = {torch.exp: "Exp", "exp": "Exp", torch.cos: "Cos", "cos": "Cos", torch.sin: "Sin", "sin": "Sin",
          torch.tanh: "Tanh", "tanh": "Tanh", torch.sigmoid: "Sigmoid", "sigmoid": "Sigmoid", torch.sqrt: "Sqrt",
          "sqrt": "Sqrt", torch.abs: "Abs", "abs": "Abs", operator.neg: "Neg", torch.neg: "Neg", "neg": "Neg",
          torch.erf: "Erf", "erf": "Erf", torch.log: "Log", "log": "Log", torch.relu: "Relu", F.relu: "Relu",
          "relu": "Relu", torch.reciprocal: "Reciprocal", "reciprocal": "Reciprocal",
          torch.logical_not: "Not", operator.invert: "Not"}
_ALIAS_METHODS = {"contiguous", "clone", "detach", "cpu", "cuda"}
_CAST_METHODS = {"float": torch.float32, "double": torch.float64, "half": torch.float16, "bfloat16": torch.bfloat16,
                 "long": torch.int64, "int": torch.int32, "bool": torch.bool}
_RESHAPE_METHODS = {"reshape", "view", "flatten", "unflatten", "unsqueeze", "squeeze", "view_as", "reshape_as"}
_RESHAPE_FUNCS = {torch.reshape, torch.flatten, torch.unflatten, torch.unsqueeze, torch.squeeze}
_COMPARE = {"Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "And", "Or"}


def _h_reshape(c: _Converter, n):
    return c.b.op("Reshape", [c.tensor(n.args[0]), c.b.ints(c.out_spec(n).shape)])


def _h_transpose(c: _Converter, n):
    r = len(c.spec(n.args[0]).shape)
    d0, d1 = c.pyval(c.arg(n, 1, "dim0")) % r, c.pyval(c.arg(n, 2, "dim1")) % r
    perm = list(range(r))
    perm[d0], perm[d1] = perm[d1], perm[d0]
    return c.b.op("Transpose", [c.tensor(n.args[0])], perm=perm)


def _h_permute(c: _Converter, n):
    r = len(c.spec(n.args[0]).shape)
    dims = c.pyval(list(n.args[1:]) if len(n.args) > 2 else (n.args[1] if len(n.args) > 1 else n.kwargs["dims"]))
    dims = list(dims) if isinstance(dims, (list, tuple)) else [dims]
    return c.b.op("Transpose", [c.tensor(n.args[0])], perm=[d % r for d in dims])


def _h_expand(c: _Converter, n):
    return c.b.op("Expand", [c.tensor(n.args[0]), c.b.ints(c.out_spec(n).shape)])


def _h_repeat(c: _Converter, n):
    s_in, s_out = c.spec(n.args[0]), c.out_spec(n)
    x = c.tensor(n.args[0])
    if len(s_out.shape) > len(s_in.shape):
        x = c.b.op("Reshape", [x, c.b.ints((1,) * (len(s_out.shape) - len(s_in.shape)) + s_in.shape)])
    reps = c.pyval(list(n.args[1:]) if len(n.args) > 2 else n.args[1])
    return c.b.op("Tile", [x, c.b.ints(list(reps))])


def _h_repeat_interleave(c: _Converter, n):
    reps = c.arg(n, 1, "repeats")
    if isinstance(reps, fx.Node) and c.is_tensor(reps):
        c.fail(n, "tensor repeats")
    reps = c.pyval(reps)
    dim = c.pyval(c.arg(n, 2, "dim"))
    s = c.spec(n.args[0])
    if dim is None:
        c.fail(n, "repeat_interleave without dim")
    dim %= len(s.shape)
    x = c.b.op("Unsqueeze", [c.tensor(n.args[0]), c.b.ints([dim + 1])])
    shape = list(s.shape[:dim + 1]) + [int(reps)] + list(s.shape[dim + 1:])
    x = c.b.op("Expand", [x, c.b.ints(shape)])
    return c.b.op("Reshape", [x, c.b.ints(c.out_spec(n).shape)])


def _h_cast(c: _Converter, n):
    s_in, s_out = c.spec(n.args[0]), c.out_spec(n)
    x = c.tensor(n.args[0])
    if s_in.dtype == s_out.dtype:
        return x
    return c.b.op("Cast", [x], to=_elem_type(s_out.dtype))


def _h_alias(c: _Converter, n):
    return c.tensor(n.args[0])


def _h_cat(c: _Converter, n):
    s = c.out_spec(n)
    dim = c.pyval(c.arg(n, 1, "dim", 0)) % len(s.shape)
    ins = [c.tensor(x, s.dtype) for x in n.args[0] if not (c.is_tensor(x) and 0 in c.spec(x).shape)]
    return c.b.op("Concat", ins, axis=dim) if len(ins) > 1 else c.b.op("Identity", ins)


def _h_stack(c: _Converter, n):
    s = c.out_spec(n)
    dim = c.pyval(c.arg(n, 1, "dim", 0)) % len(s.shape)
    ins = [c.b.op("Unsqueeze", [c.tensor(x, s.dtype), c.b.ints([dim])]) for x in n.args[0]]
    return c.b.op("Concat", ins, axis=dim) if len(ins) > 1 else ins[0]


def _split_outputs(c: _Converter, n, dim, sizes, squeeze):
    x = c.tensor(n.args[0])
    outs = c.b.op("Split", [x, c.b.ints(sizes)], n_out=len(sizes), axis=dim) if len(sizes) > 1 else [x]
    if squeeze:
        outs = [c.b.op("Squeeze", [o, c.b.ints([dim])]) for o in outs]
    return list(outs)


def _h_unbind(c: _Converter, n):
    s = c.spec(n.args[0])
    dim = c.pyval(c.arg(n, 1, "dim", 0)) % len(s.shape)
    return _split_outputs(c, n, dim, [1] * s.shape[dim], True)


def _h_split(c: _Converter, n):
    s = c.spec(n.args[0])
    dim = c.pyval(c.arg(n, 2, "dim", 0)) % len(s.shape)
    return _split_outputs(c, n, dim, [o.shape[dim] for o in c.rec.spec[n]], False)


def _h_chunk(c: _Converter, n):
    s = c.spec(n.args[0])
    dim = c.pyval(c.arg(n, 2, "dim", 0)) % len(s.shape)
    return _split_outputs(c, n, dim, [o.shape[dim] for o in c.rec.spec[n]], False)


def _reduce(op):
    def h(c: _Converter, n):
        s = c.spec(n.args[0])
        dim = c.pyval(c.arg(n, 1, "dim"))
        keep = bool(c.pyval(c.arg(n, 2, "keepdim", False)))
        if n.kwargs.get("dtype") is not None:
            c.fail(n, "reduction with dtype=")
        dims = list(range(len(s.shape))) if dim is None else ([dim] if isinstance(dim, int) else list(dim))
        x = c.tensor(n.args[0], c.out_spec(n).dtype)
        return c.b.op(op, [x, c.b.ints([d % len(s.shape) for d in dims])], keepdims=int(keep))
    return h


def _h_pow(c: _Converter, n):
    s = c.out_spec(n)
    base, e = n.args[0], n.args[1]
    if not (isinstance(e, fx.Node) and c.is_tensor(e)):
        ev = c.pyval(e)
        x = c.tensor(base, s.dtype)
        if ev == 2:
            return c.b.op("Mul", [x, x])     # torch computes x**2 as x*x
        if ev == 0.5:
            return c.b.op("Sqrt", [x])
        if ev == 1:
            return c.b.op("Identity", [x])
        return c.b.op("Pow", [x, c.b.const(float(ev), s.dtype)])
    return c.b.op("Pow", [c.tensor(base, s.dtype), c.tensor(e, s.dtype)])


def _h_rsqrt(c: _Converter, n):
    return c.b.op("Reciprocal", [c.b.op("Sqrt", [c.tensor(n.args[0], c.out_spec(n).dtype)])])


def _h_softmax(c: _Converter, n):
    s = c.out_spec(n)
    dim = c.pyval(c.arg(n, 1, "dim"))
    return c.b.op("Softmax", [c.tensor(n.args[0], s.dtype)], axis=dim % len(s.shape))


def _h_silu(c: _Converter, n):
    x = c.tensor(n.args[0])
    return c.b.op("Mul", [x, c.b.op("Sigmoid", [x])])


def _h_gelu(c: _Converter, n):
    return c._gelu(n.args[0], c.pyval(c.arg(n, 1, "approximate", "none")))


def _h_layer_norm(c: _Converter, n):
    shape = c.pyval(c.arg(n, 1, "normalized_shape"))
    w, bias = c.arg(n, 2, "weight"), c.arg(n, 3, "bias")
    eps = c.pyval(c.arg(n, 4, "eps", 1e-5))
    return c._layer_norm(n.args[0], shape, w, bias, eps)


def _h_linear(c: _Converter, n):
    s = c.out_spec(n)
    x, w, bias = n.args[0], c.arg(n, 1, "weight"), c.arg(n, 2, "bias")
    y = c.b.op("MatMul", [c.tensor(x, s.dtype), c.b.op("Transpose", [c.tensor(w, s.dtype)], perm=[1, 0])])
    return c.b.op("Add", [y, c.tensor(bias, s.dtype)]) if bias is not None else y


def _h_matmul(c: _Converter, n):
    s = c.out_spec(n)
    return c.b.op("MatMul", [c.tensor(n.args[0], s.dtype), c.tensor(n.args[1], s.dtype)])


def _h_where(c: _Converter, n):
    s = c.out_spec(n)
    return c.b.op("Where", [c.tensor(n.args[0], torch.bool), c.tensor(n.args[1], s.dtype),
                            c.tensor(n.args[2], s.dtype)])


def _h_masked_fill(c: _Converter, n):
    s = c.out_spec(n)
    return c.b.op("Where", [c.tensor(c.arg(n, 1, "mask"), torch.bool), c.tensor(c.arg(n, 2, "value"), s.dtype),
                            c.tensor(n.args[0], s.dtype)])


def _h_clamp(c: _Converter, n):
    s = c.out_spec(n)
    lo, hi = c.arg(n, 1, "min"), c.arg(n, 2, "max")
    x = c.tensor(n.args[0], s.dtype)
    if lo is not None:
        x = c.b.op("Max", [x, c.tensor(lo, s.dtype)])
    if hi is not None:
        x = c.b.op("Min", [x, c.tensor(hi, s.dtype)])
    return x


def _h_sdpa(c: _Converter, n):
    b = c.b
    q, k, v = n.args[0], c.arg(n, 1, "key"), c.arg(n, 2, "value")
    mask = c.arg(n, 3, "attn_mask")
    if c.pyval(c.arg(n, 4, "dropout_p", 0.0)) != 0.0:
        c.fail(n, "dropout_p != 0")
    causal = bool(c.pyval(c.arg(n, 5, "is_causal", False)))
    scale = c.pyval(c.arg(n, 6, "scale"))
    if n.kwargs.get("enable_gqa"):
        c.fail(n, "enable_gqa")
    sq, sk = c.spec(q), c.spec(k)
    dt = c.out_spec(n).dtype
    r = len(sk.shape)
    E = sq.shape[-1]
    scale = 1.0 / math.sqrt(E) if scale is None else float(scale)
    kt = b.op("Transpose", [c.tensor(k, dt)], perm=list(range(r - 2)) + [r - 1, r - 2])
    s = b.op("Mul", [b.op("MatMul", [c.tensor(q, dt), kt]), b.const(scale, dt)])
    L, S = sq.shape[-2], sk.shape[-2]
    if causal:
        s = b.op("Where", [b.init(b.uniq_init(f"const.{n.name}.causal"),
                                  torch.ones(L, S, dtype=torch.bool).tril()), s, b.const(float("-inf"), dt)])
    if mask is not None:
        if c.spec(mask).dtype == torch.bool:
            s = b.op("Where", [c.tensor(mask), s, b.const(float("-inf"), dt)])
        else:
            s = b.op("Add", [s, c.tensor(mask, dt)])
    p = b.op("Softmax", [s], axis=-1)
    return b.op("MatMul", [p, c.tensor(v, dt)])


def _h_embedding(c: _Converter, n):
    if c.arg(n, 3, "max_norm") is not None:
        c.fail(n, "F.embedding with max_norm (renormalises the weight in place)")
    return c.b.op("Gather", [c.tensor(c.arg(n, 1, "weight")), c.tensor(n.args[0], torch.int64)], axis=0)


def _h_index_select(c: _Converter, n):
    r = len(c.spec(n.args[0]).shape)
    dim = c.pyval(c.arg(n, 1, "dim")) % r
    return c.b.op("Gather", [c.tensor(n.args[0]), c.tensor(c.arg(n, 2, "index"), torch.int64)], axis=dim)


def _h_gather(c: _Converter, n):
    if c.arg(n, 3, "sparse_grad", False):
        c.fail(n, "gather with sparse_grad")
    r = len(c.spec(n.args[0]).shape)
    dim = c.pyval(c.arg(n, 1, "dim")) % r
    return c.b.op("GatherElements", [c.tensor(n.args[0]), c.tensor(c.arg(n, 2, "index"), torch.int64)], axis=dim)


def _h_size(c: _Converter, n):   # only reached for non-constant (never: sizes are static)
    c.fail(n, "dynamic size")


_HANDLERS: dict = {}
for _k in _RESHAPE_METHODS | _RESHAPE_FUNCS:
    _HANDLERS[_k] = _h_reshape
for _k in ("transpose", torch.transpose, "swapaxes"):
    _HANDLERS[_k] = _h_transpose
_HANDLERS.update({
    "permute": _h_permute, torch.permute: _h_permute, "expand": _h_expand, "expand_as": _h_expand,
    "repeat": _h_repeat, "repeat_interleave": _h_repeat_interleave, torch.repeat_interleave: _h_repeat_interleave,
    "to": _h_cast, "type": _h_cast, "type_as": _h_cast,
    torch.cat: _h_cat, torch.concat: _h_cat, torch.stack: _h_stack, torch.unbind: _h_unbind, "unbind": _h_unbind,
    torch.split: _h_split, "split": _h_split, torch.chunk: _h_chunk, "chunk": _h_chunk,
    "mean": _reduce("ReduceMean"), torch.mean: _reduce("ReduceMean"), "sum": _reduce("ReduceSum"),
    torch.sum: _reduce("ReduceSum"), "amax": _reduce("ReduceMax"), torch.amax: _reduce("ReduceMax"),
    "amin": _reduce("ReduceMin"), torch.amin: _reduce("ReduceMin"),
    "pow": _h_pow, torch.pow: _h_pow, operator.pow: _h_pow, "rsqrt": _h_rsqrt, torch.rsqrt: _h_rsqrt,
    "softmax": _h_softmax, torch.softmax: _h_softmax, F.softmax: _h_softmax,
    F.silu: _h_silu, F.gelu: _h_gelu, F.layer_norm: _h_layer_norm, F.linear: _h_linear,
    torch.matmul: _h_matmul, "matmul": _h_matmul, torch.bmm: _h_matmul, torch.mm: _h_matmul, operator.matmul: _h_matmul,
    torch.where: _h_where, "masked_fill": _h_masked_fill, torch.clamp: _h_clamp, "clamp": _h_clamp,
    torch.clip: _h_clamp, "clip": _h_clamp, F.scaled_dot_product_attention: _h_sdpa,
    "size": _h_size,
    F.embedding: _h_embedding, torch.index_select: _h_index_select, "index_select": _h_index_select,
    torch.gather: _h_gather, "gather": _h_gather,
})
for _k, _dt in _CAST_METHODS.items():
    _HANDLERS[_k] = _h_cast
for _k in _ALIAS_METHODS:
    _HANDLERS[_k] = _h_alias
