"""ONNX export of compiled artifacts, validated by real ONNX consumers (issue 10).

Tolerances asserted here (measured values in docs/onnx.md):
* the activation quantizers (FP8 per token, NVFP4 per-token two-level) are BIT-IDENTICAL to qwc.formats.activation
  on adversarial rows (exact ties of E2M1 / E4M3, zero rows, tiny and huge values), in the ReferenceEvaluator and,
  for FP8, in onnxruntime;
* each quantized Linear of an exported graph, fed the emulator's input of that layer (teacher forcing), reproduces
  its online transform (the rotation is a dense fp32 GEMM, as in the emulator) and, fed the emulator's transformed
  input, its quantized activations bit for bit and its output, each element within the worst-case fp32 rounding
  bound of its dot products (``_dot_bound``: holds for any summation order, i.e. any BLAS kernel on any CPU);
* end to end (whole graph vs emulator): FP32 / BF16 graphs rel <= 1e-5 and FP8 graphs rel <= 1e-3 (measured ~2e-7
  for both); NVFP4 graphs rel <= 2e-2 (measured 1e-7 .. 4e-4: an fp32-rounding difference upstream, e.g. in the
  attention softmax, can move a value across an E2M1 / E4M3 rounding boundary, which then changes that element by
  one grid step; nothing in the quantizers themselves differs).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto as TP  # noqa: E402
from onnx import helper  # noqa: E402
from onnx.reference import ReferenceEvaluator  # noqa: E402

import qwc  # noqa: E402
from qwc.artifact import read_artifact, write_artifact  # noqa: E402
from qwc.backends.emulator.linear import EmulatedLinear  # noqa: E402
from qwc.formats import activation  # noqa: E402
from qwc.lowering import decode_layer, lower_layer  # noqa: E402
from qwc.onnx import (ExportError, compare_with_emulator, convert_graph_module, emit_activation_quant,  # noqa: E402
                      export_onnx, graph_for, layer_taps, read_manifest, register_cli)
from qwc.onnx.builder import _Builder  # noqa: E402
from qwc.pipeline import LayerWeights  # noqa: E402
from qwc.plan import LayerPlan, QuantPlan  # noqa: E402
from qwc.plugins import registry  # noqa: E402
from qwc.runtime import step_context  # noqa: E402

from helpers import compile_tiny, fastwam  # noqa: E402

TOL_FP = 1e-5       # fp32 / bf16 graphs, whole graph
TOL_FP8 = 1e-3      # FP8 graphs, whole graph
TOL_NVFP4 = 2e-2    # NVFP4 graphs, whole graph (see the module docstring)
U32 = 2.0 ** -24    # the unit roundoff of fp32 (round to nearest)


def _gamma(n: int) -> float:
    """Higham's gamma_n = n u / (1 - n u): a sum of n fp32 products, accumulated in ANY order and blocking, with or
    without FMA, differs from the exact sum by at most gamma_n * sum |terms| (Accuracy and Stability of Numerical
    Algorithms, 2nd ed., section 3.1). Two BLAS (torch's vs numpy's, AVX2 vs AVX-512 kernels) differ by at most twice
    that; a relative bound like 1e-6 does not hold when the terms cancel."""
    return n * U32 / (1 - n * U32)


def _dot_bound(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise bound on |one fp32 evaluation of a @ b - another| (n terms per dot product): 2 gamma_n |a| |b|,
    computed in float64."""
    return 2 * _gamma(n) * (np.abs(a.astype(np.float64)) @ np.abs(b.astype(np.float64)))


def _assert_within(got: np.ndarray, ref: np.ndarray, bound: np.ndarray, what: str) -> None:
    err = np.abs(got.astype(np.float64) - ref.astype(np.float64))
    worst = np.unravel_index(np.argmax(err - bound), err.shape)
    assert (err <= bound).all(), (f"{what}: |diff| {err[worst]:.3g} above its fp32 rounding bound "
                                  f"{bound[worst]:.3g} at {tuple(int(i) for i in worst)}")


def _edit_plan(art, out: Path, edit) -> qwc.artifact.Artifact:
    """A copy of ``art`` with its plan changed by ``edit(plan)`` (weights untouched)."""
    files = {rel: (art.path / rel).read_bytes() for rel in art.manifest["files"]}
    plan = QuantPlan.from_json(files["plan.json"].decode())
    edit(plan)
    files["plan.json"] = plan.to_json().encode()
    man = {k: v for k, v in art.manifest.items()
           if k not in ("format", "schema_version", "qwc_version", "files", "manifest_sha256")}
    return read_artifact(write_artifact(out, files, man))


def _protect_step(plan, step=3, fmt="fp8_e4m3"):
    s = plan.schedules["action"]
    s.protected_steps, s.protected_format, s.method = [step], fmt, "synthetic"
    for lp in plan.layers.values():
        if lp.stream == "action":
            lp.a_format_protected = fmt


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("onnx")
    arts = {r: compile_tiny(tmp, r) for r in ("fp16", "rtn-w8a8", "rtn-w4a4")}
    recipes = registry().names("recipe")
    if "sbc-w4a4" in recipes:             # rotation + smoothing + BF16 outliers
        arts["sbc-w4a4"] = compile_tiny(tmp, "sbc-w4a4", calib_size=3)
    if "quantwams-synthetic" in recipes:  # the default recipe's pipeline (GPTQ, FP8/NVFP4 mix, a protected step)
        arts["quantwams-synthetic"] = compile_tiny(tmp, "quantwams-synthetic", calib_size=3)
    arts["sched"] = _edit_plan(arts["rtn-w4a4"], tmp / "sched", _protect_step)
    outs = {}
    for name, art in arts.items():
        out = tmp / f"{name}-onnx"
        export_onnx(art.path, out=out)
        outs[name] = out
    return arts, outs


def _kind(man, fname):
    g = next(g for e in man["modes"].values() for f, g in e["graphs"].items() if f == fname)
    return "nvfp4" if g["float4e2m1"] else "fp8" if g["float8e4m3fn"] else "fp"


# --- structure --------------------------------------------------------------------------------------------------

def test_every_mode_exported_and_full_checked(exported):
    arts, outs = exported
    p = fastwam()
    modes = {m.name: m for m in p.modes(p.build("tiny"))}
    for name, out in outs.items():
        man = read_manifest(out)
        assert set(man["modes"]) == set(modes), name
        for mname, e in man["modes"].items():
            assert e["stream"] == modes[mname].stream
            assert sorted(map(int, e["schedule"])) == list(range(e["steps"]))
            for fname in e["graphs"]:
                path = out / fname
                onnx.checker.check_model(str(path), full_check=True)
                m = onnx.load(str(path))
                assert m.opset_import[0].version == 23
                inits = {t.name for t in m.graph.initializer}
                assert {io["name"] for io in e["inputs"]} == {i.name for i in m.graph.input}
                # initializers are named by the artifact's FQN keys
                taps = layer_taps(m)
                plan = arts[name].plan
                assert set(taps) == {f for f, lp in plan.layers.items() if mname in lp.modes}
                for fqn, t in taps.items():
                    w = plan.layers[fqn].w_format
                    key = {"nvfp4": "weight_packed", "fp8_e4m3": "weight_fp8"}.get(w, "weight")
                    assert f"{fqn}.{key}" in inits


def test_quantized_layers_are_explicit_qdq(exported):
    """No quantized layer is exported dequantized: every NVFP4 / FP8 weight is a FLOAT4E2M1 / FLOAT8E4M3FN
    initializer feeding a DequantizeLinear, and every quantized activation goes through a QuantizeLinear."""
    arts, outs = exported
    for name in ("rtn-w8a8", "rtn-w4a4"):
        m = onnx.load(str(outs[name] / "action_denoise.onnx"))
        types = {t.name: t.data_type for t in m.graph.initializer}
        q_outs = {n.output[0]: n for n in m.graph.node if n.op_type == "QuantizeLinear"}
        dq_ins = {n.input[0] for n in m.graph.node if n.op_type == "DequantizeLinear"}
        by_out = {o: n for n in m.graph.node for o in n.output}
        for fqn, t in layer_taps(m).items():
            lp = arts[name].plan.layers[fqn]
            wkey, wtype = ((f"{fqn}.weight_packed", TP.FLOAT4E2M1) if lp.w_format == "nvfp4"
                           else (f"{fqn}.weight_fp8", TP.FLOAT8E4M3FN))
            assert types[wkey] == wtype and wkey in dq_ins
            dq = by_out[t["quantized"]]
            assert dq.op_type == "DequantizeLinear" and dq.input[0] in q_outs
            q_type = {a.name: a.i for a in q_outs[dq.input[0]].attribute}.get("output_dtype")
            assert q_type == (TP.FLOAT4E2M1 if lp.a_format == "nvfp4" else TP.FLOAT8E4M3FN)
            if lp.w_format == "nvfp4":   # two-level scale: DQ(e4m3 block scales, fp32 global) feeds the FP4 DQ
                wdq = next(n for n in m.graph.node if n.op_type == "DequantizeLinear" and n.input[0] == wkey)
                sdq = by_out[wdq.input[1]]
                assert sdq.op_type == "DequantizeLinear" and types[sdq.input[0]] == TP.FLOAT8E4M3FN
                assert sdq.input[1] == f"{fqn}.weight_global_scale"
                assert {a.name: a.i for a in wdq.attribute}["block_size"] == 16


def test_schedule_manifest_one_graph_per_configuration(exported):
    arts, outs = exported
    out = outs["sched"]
    man = read_manifest(out)
    e = man["modes"]["action_denoise"]
    assert set(e["graphs"]) == {"action_denoise.onnx", "action_denoise.protected.onnx"}
    assert e["graphs"]["action_denoise.protected.onnx"]["steps"] == [3]
    assert e["graphs"]["action_denoise.onnx"]["steps"] == [0, 1, 2, 4, 5, 6, 7, 8, 9]
    assert graph_for(out, "action_denoise", 3).name == "action_denoise.protected.onnx"
    assert graph_for(out, "action_denoise", 4).name == "action_denoise.onnx"
    assert graph_for(out, "video_prefill", 0).name == "video_prefill.onnx"
    assert {(r["mode"], r["step"]) for r in man["schedule"]} == \
        {("video_prefill", 0)} | {("action_denoise", t) for t in range(10)}
    prot = onnx.load(str(out / "action_denoise.protected.onnx"))
    assert {t["a_format"] for t in layer_taps(prot).values()} == {"fp8_e4m3"}
    assert {t["a_format"] for t in layer_taps(onnx.load(str(out / "action_denoise.onnx"))).values()} == {"nvfp4"}
    with pytest.raises(ExportError, match="no step 10"):
        graph_for(out, "action_denoise", 10)


# --- numerics: whole graphs ---------------------------------------------------------------------------------------

def test_runtimes_match_emulator(exported):
    """ReferenceEvaluator runs every graph; onnxruntime (CPU) runs the FP32 / BF16 / FP8 graphs; both match the
    emulator. NVFP4 graphs on onnxruntime: its known NOT_IMPLEMENTED for FLOAT4E2M1, or (a later onnxruntime) a
    match."""
    arts, outs = exported
    seen = set()
    for name, out in outs.items():
        man = read_manifest(out)
        for r in compare_with_emulator(arts[name].path, out, runtime=("reference", "onnxruntime")):
            kind = _kind(man, r["graph"])
            seen.add((kind, r["runtime"], r["status"] == "ok"))
            if kind == "nvfp4" and r["runtime"] == "onnxruntime" and r["status"] != "ok":
                assert "NOT_IMPLEMENTED" in r["status"] and "DequantizeLinear" in r["status"], r
                continue
            assert r["status"] == "ok", (name, r)
            assert r["rel"] <= {"fp": TOL_FP, "fp8": TOL_FP8, "nvfp4": TOL_NVFP4}[kind], (name, r)
    assert {("fp", "onnxruntime", True), ("fp8", "onnxruntime", True), ("nvfp4", "reference", True),
            ("fp8", "reference", True), ("fp", "reference", True)} <= seen


def _capture_layer_inputs(art, mode):
    model = qwc.load(art)
    p = registry().arch(art.plan.arch)
    spec = next(m for m in p.modes(model) if m.name == mode)
    caps = {}

    def hook(mod, inp, out):
        caps.setdefault(mod.fqn, (inp[0].detach().clone(), out.detach().clone()))
    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, EmulatedLinear)]
    inputs = p.example_inputs(model, mode, seed=1)
    with torch.no_grad(), step_context(mode, spec.stream, 0):
        getattr(model, spec.method)(*inputs)
    for h in hooks:
        h.remove()
    return model, caps


def _transform_bound(mod, x2: torch.Tensor) -> np.ndarray:
    """Elementwise bound on |ONNX - emulator| of the online transform ((x H) / s)[:, perm] of EmulatedLinear ``mod``
    fed the same x2. Each side computes fl(fl(x H) / s) with the same fp32 H (dense up to DENSE_MAX_N, the path of
    every size tested here): fl(x H) is within gamma_K |x| |H| of x H and the Div adds one rounding, so each side is
    within gamma_{K+1} (|x| |H|) / s of (x H) / s and the two within twice that; the Gather is exact. Without a
    rotation the Div and Gather are correctly rounded on both sides: bound 0."""
    from qwc import hadamard
    lp = mod.lp
    if not lp.rotation:
        return np.zeros((x2.shape[0], lp.in_features))
    K = lp.in_features
    assert K <= hadamard.DENSE_MAX_N, "the bound is derived for the dense rotation GEMM"
    H = hadamard._rotation_matrix_cached(K, lp.rotation == "hadamard_blockdiag").numpy()
    bound = _dot_bound(K + 1, x2.numpy(), H)
    if mod.smooth is not None:
        bound = bound / mod.smooth.double().numpy()
    if mod.perm is not None:
        bound = bound[:, mod.perm.numpy()]
    return bound


def _rounding_spread(x: np.ndarray, delta: np.ndarray, cast) -> np.ndarray:
    """max |cast(a) - cast(b)| over fp32 a, b within ``delta`` of ``x``: rounding is monotone, so it is
    cast(hi) - cast(lo) of the interval's ends widened outward to fp32 (0 where no rounding boundary lies inside)."""
    lo = np.nextafter((x - delta).astype(np.float32), np.float32(-np.inf))
    hi = np.nextafter((x + delta).astype(np.float32), np.float32(np.inf))
    c = lambda v: cast(torch.from_numpy(v)).double().numpy()  # noqa: E731
    return c(hi) - c(lo)


def _layer_end_to_end_bound(mod, x2: torch.Tensor) -> np.ndarray:
    """Elementwise bound on |ONNX - emulator| of a whole EmulatedLinear with fp32 or bf16 activations fed the same
    x2: the transform's bound, carried through the (monotone, elementwise) activation rounding and the BF16 outlier
    cast, then through the output dot products, plus their own fp32 rounding in any order."""
    lp = mod.lp
    xt = mod.transform_input(x2).double().numpy()
    dt = _transform_bound(mod, x2)
    to_bf16 = lambda v: v.bfloat16().float()  # noqa: E731
    cast = {"fp32": lambda v: v, "bf16": to_bf16}[lp.a_format]
    main, dmain = xt[:, :mod.k_main], dt[:, :mod.k_main]
    dq = _rounding_spread(main, dmain, cast) if lp.a_format == "bf16" else dmain
    grow = 1 + 2.0 ** -8        # bf16 rounding can grow a magnitude by its unit roundoff
    pad = ((0, 0), (0, mod.k_pad - mod.k_main))
    q, dq = np.pad((np.abs(main) + dmain) * grow, pad), np.pad(dq, pad)   # |q| of either side, and their spread
    terms = [(q, dq, mod.weight_main.numpy())]
    if mod.k_out:
        xo, dxo = xt[:, mod.k_main:], dt[:, mod.k_main:]
        do = _rounding_spread(xo, dxo, to_bf16)
        terms.append(((np.abs(xo) + dxo) * grow, do, mod.weight_outlier.numpy()))
    n = sum(a.shape[1] for a, _, _ in terms) + (mod.bias is not None)
    bound = sum(d @ np.abs(w.T.astype(np.float64)) + _dot_bound(n, a, w.T) for a, d, w in terms)
    if mod.bias is not None:
        bound = bound + 2 * _gamma(n) * np.abs(mod.bias.double().numpy())
    return bound


def _check_layer_taps(m, fqn, t, mod, x2, y, ext=None):
    """One quantized Linear of model ``m`` against its EmulatedLinear ``mod`` on input x2 (emulator output y): the
    online transform (rotation / smoothing / permutation), and, fed the emulator's transformed input, the quantized
    activations bit for bit and the layer output. Where a GEMM is involved, each element must lie within the
    worst-case fp32 rounding bound of its dot product for any summation order (``_dot_bound``); everything else
    (Div, Gather, the quantizers) is an exact IEEE op and must match bit for bit."""
    ext = ext or onnx.utils.Extractor(onnx.shape_inference.infer_shapes(m))
    lp = mod.lp
    xt = mod.transform_input(x2)
    if t["transformed"] != t["input"]:
        sub = ext.extract_model([t["input"]], [t["transformed"]])
        (got_t,) = ReferenceEvaluator(sub).run(None, {t["input"]: x2.numpy()})
        _assert_within(got_t, xt.numpy(), _transform_bound(mod, x2), f"{fqn} transformed input")
    sub = ext.extract_model([t["transformed"]], [t["quantized"], t["output"]])
    q, got = ReferenceEvaluator(sub).run(None, {t["transformed"]: xt.numpy()})
    main = torch.nn.functional.pad(xt[:, :mod.k_main], (0, mod.k_pad - mod.k_main))
    q_ref = activation.fake_quant(main, lp.a_format).numpy()
    assert np.array_equal(q.view(np.uint32), q_ref.view(np.uint32)), fqn
    # the output: one dot product over [quantized main | bf16 outliers | 1] . [W_main | W_outlier | bias] per
    # element, summed in any order on each side (the decoded weights are elementwise IEEE products: identical)
    terms = [(q_ref, mod.weight_main.numpy())]
    if mod.k_out:
        xo = xt[:, mod.k_main:].bfloat16().float().numpy()
        terms.append((xo, mod.weight_outlier.numpy()))
    if mod.bias is not None:
        terms.append((np.ones((q_ref.shape[0], 1), np.float32), mod.bias.numpy()[:, None]))
    n = sum(a.shape[1] for a, _ in terms)
    bound = sum(_dot_bound(n, a, w.T) for a, w in terms)
    _assert_within(got, y.reshape(-1, lp.out_features).numpy(), bound, f"{fqn} output")


@pytest.mark.parametrize("name", ["rtn-w4a4", "sbc-w4a4", "quantwams-synthetic"])
def test_each_layer_teacher_forced_is_exact(exported, name):
    """Every quantized Linear of the exported graph, cut out of the file and fed the emulator's input of that layer:
    the online transform matches to fp32 rounding, the quantized activations are bit-identical and the output matches
    to fp32 GEMM rounding."""
    arts, outs = exported
    if name not in arts:
        pytest.skip(f"recipe {name} is not registered")
    art = arts[name]
    model, caps = _capture_layer_inputs(art, "action_denoise")
    full = onnx.load(str(outs[name] / "action_denoise.onnx"))
    ext = onnx.utils.Extractor(onnx.shape_inference.infer_shapes(full))
    taps = layer_taps(full)
    assert taps
    for fqn, t in taps.items():
        x, y = caps[fqn]
        mod = model.get_submodule(fqn)
        _check_layer_taps(full, fqn, t, mod, x.reshape(-1, mod.in_features).float(), y, ext)


# --- numerics: the quantizers on adversarial rows -----------------------------------------------------------------

def _adversarial(K=64):
    g = torch.Generator().manual_seed(0)
    rows = [torch.randn(K, generator=g) * 3, torch.randn(K, generator=g) * 1e-3, torch.zeros(K), -torch.zeros(K)]
    r = torch.zeros(K)      # NVFP4: row amax 10.5 -> pts = 2^-8 exactly; block amax 1.5 -> s8 = 64, recip = 4
    r[0] = 10.5
    ties = torch.tensor([0.0625, 0.1875, 0.3125, 0.4375, 0.625, 0.875, 1.25, 1.5])  # data 0.25, 0.75, ... 5, 6
    r[16:24], r[24:32] = ties, -ties
    r[32], r[33] = 0.02490234375, 0.01     # block scale exactly 1.0625: an E4M3 tie (-> 1.0)
    rows.append(r)
    f = torch.zeros(K)      # FP8: row amax 28 -> scale 1/16: E4M3 ties (normal and subnormal)
    f[0], f[1], f[2], f[3], f[4] = 28.0, 1.0625 / 16, -1.1875 / 16, 2.0 ** -10 / 16, 3 * 2.0 ** -10 / 16
    rows.append(f)
    rows += [torch.full((K,), 1e-36) * torch.sign(torch.randn(K, generator=g)),   # pts clamped at 2^-120
             torch.full((K,), 1e-40), torch.randn(K, generator=g) * 1e30, torch.eye(K)[5] * -7.0]
    return torch.stack(rows)


def _quantizer_model(fmt, T, K, opset):
    b = _Builder(opset)
    y = emit_activation_quant(b, "x", fmt, T, K, "test")
    b.nodes.append(helper.make_node("Identity", [y], ["y"]))
    g = helper.make_graph(b.nodes, "q", [helper.make_tensor_value_info("x", TP.FLOAT, [T, K])],
                          [helper.make_tensor_value_info("y", TP.FLOAT, [T, K])], list(b.inits.values()))
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = helper.find_min_ir_version_for([helper.make_opsetid("", opset)])
    onnx.checker.check_model(m, full_check=True)
    return m


@pytest.mark.parametrize("fmt,opset,runtimes", [("fp8_e4m3", 19, ("reference", "onnxruntime")),
                                                ("fp8_e4m3", 23, ("reference", "onnxruntime")),
                                                ("nvfp4", 23, ("reference",)), ("bf16", 23, ("reference",
                                                                                            "onnxruntime"))])
def test_activation_quantizer_bit_exact(fmt, opset, runtimes):
    x = _adversarial()
    ref = activation.fake_quant(x, fmt).numpy()
    m = _quantizer_model(fmt, *x.shape, opset)
    for rt in runtimes:
        if rt == "reference":
            got = ReferenceEvaluator(m).run(None, {"x": x.numpy()})[0]
        else:
            got = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(
                None, {"x": x.numpy()})[0]
        assert np.array_equal(got.view(np.uint32), ref.view(np.uint32)), (fmt, rt, np.argwhere(got != ref)[:5])


# --- one hand-made layer with every online transform -------------------------------------------------------------

class _Wrap(nn.Module):
    def __init__(self, lin):
        super().__init__()
        self.lin = lin

    def forward(self, x):
        return self.lin(x)


def _layer(K, N, w, a, k_out, rotation, seed=0):
    lp = LayerPlan(fqn="lin", stream="s", in_features=K, out_features=N, modes=["m"], w_format=w, a_format=a,
                   rotation=rotation, smoothing=True, outlier_channels=k_out, permuted=True)
    plan = QuantPlan(arch="fastwam", config="tiny", recipe="test", pipeline=[], layers={"lin": lp})
    g = torch.Generator().manual_seed(seed)
    lw = LayerWeights(weight=torch.randn(N, K, generator=g) / math.sqrt(K), bias=torch.randn(N, generator=g),
                      smooth=torch.rand(K, generator=g) + 0.5, perm=torch.randperm(K, generator=g))
    tensors = lower_layer(lp, lw)
    return _Wrap(EmulatedLinear(lp, plan, decode_layer(lp, tensors))), tensors


@pytest.mark.parametrize("K,w,a,k_out,rotation,runtimes", [
    (64, "fp8_e4m3", "fp8_e4m3", 3, "hadamard", ("reference", "onnxruntime")),       # Sylvester 64
    (48, "fp8_e4m3", "fp8_e4m3", 5, "hadamard", ("reference", "onnxruntime")),       # 12 x 4: base-matrix MatMul
    (50, "fp8_e4m3", "bf16", 2, "hadamard_blockdiag", ("reference", "onnxruntime")),  # block-diagonal H_2
    (48, "nvfp4", "nvfp4", 5, "hadamard", ("reference",)),                           # padded 43 -> 48
    (64, "bf16", "nvfp4", 0, None, ("reference",)),
])
def test_transformed_layer_matches_emulator(K, w, a, k_out, rotation, runtimes):
    from qwc.graph import _Tracer
    mod, tensors = _layer(K, 24, w, a, k_out, rotation)
    gm = torch.fx.GraphModule(mod, _Tracer().trace(mod))
    x = torch.randn(2, 5, K, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = mod(x).numpy()
    m, _ = convert_graph_module(gm, (x,), opset=23, tensors=tensors)
    onnx.checker.check_model(m, full_check=True)
    (t,) = layer_taps(m).values()
    _check_layer_taps(m, "lin", t, mod.lin, x.reshape(-1, K), torch.from_numpy(ref))
    # fp32 / bf16 activations: each element within the derived bound; FP8 / NVFP4 (per-token scales): a relative
    # tolerance, as a rounding difference can move a value across a grid boundary (see the module docstring)
    bound = _layer_end_to_end_bound(mod.lin, x.reshape(-1, K)) if a in ("fp32", "bf16") else None
    tol = TOL_FP8 if a == "fp8_e4m3" else TOL_NVFP4
    for rt in runtimes:
        if rt == "reference":
            got = ReferenceEvaluator(m).run(None, {"x": x.numpy()})[0]
        else:
            got = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(
                None, {"x": x.numpy()})[0]
        assert got.shape == ref.shape
        if bound is not None:
            _assert_within(got.reshape(bound.shape), ref.reshape(bound.shape), bound, f"{rt} layer output")
        else:
            assert np.linalg.norm(got - ref) <= tol * np.linalg.norm(ref), (rt, np.abs(got - ref).max())


# --- errors ---------------------------------------------------------------------------------------------------------

def test_unexpressible_things_are_named_errors(exported, tmp_path):
    arts, _ = exported
    with pytest.raises(ExportError, match=r"layer mot\.mixtures\.\S+: NVFP4 \(FLOAT4E2M1\) needs ONNX opset 23"):
        export_onnx(arts["rtn-w4a4"].path, opset=21, out=tmp_path / "o21")
    with pytest.raises(ExportError, match="no mode 'joint'"):
        export_onnx(arts["fp16"].path, mode="joint", out=tmp_path / "x")
    with pytest.raises(ExportError, match="opset 18 is outside"):
        export_onnx(arts["fp16"].path, opset=18, out=tmp_path / "x")
    with pytest.raises(ExportError, match="inside the artifact"):
        export_onnx(arts["fp16"].path, out=arts["fp16"].path / "onnx")

    def int8(plan):
        plan.layers["mot.mixtures.video.blocks.1.ffn.2"].a_format = "int8"
    bad = _edit_plan(arts["rtn-w8a8"], tmp_path / "int8", int8)
    with pytest.raises(ExportError, match=r"layer mot\.mixtures\.video\.blocks\.1\.ffn\.2: activation format 'int8'"):
        export_onnx(bad.path, out=tmp_path / "o8")

    class Cum(nn.Module):
        def forward(self, x):
            return torch.cumsum(x, dim=0) + 1.0
    gm = torch.fx.symbolic_trace(Cum())
    with pytest.raises(ExportError, match=r"node %cumsum \(call_function torch\.cumsum\).*no ONNX converter"):
        convert_graph_module(gm, (torch.randn(3, 4),))


# --- CLI and external data ---------------------------------------------------------------------------------------

def test_cli_and_external_data(exported, tmp_path, capsys):
    arts, _ = exported
    parser = argparse.ArgumentParser(prog="qwc")
    register_cli(parser.add_subparsers(dest="cmd", required=True))
    out = tmp_path / "ext"
    args = parser.parse_args(["export-onnx", str(arts["rtn-w8a8"].path), "--mode", "video_prefill", "--out",
                              str(out), "--external-data", "--opset", "21"])
    assert args.fn(args) == 0
    assert "video_prefill.onnx" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["onnx_manifest.json", "video_prefill.onnx", "weights.bin"]
    man = json.loads((out / "onnx_manifest.json").read_text())
    assert man["external_data"] == "weights.bin" and man["opset"] == 21 and list(man["modes"]) == ["video_prefill"]
    m = onnx.load(str(out / "video_prefill.onnx"), load_external_data=False)
    ext = [t for t in m.graph.initializer if t.data_location == TP.EXTERNAL]
    assert ext and all(e.value == "weights.bin" for t in ext for e in t.external_data if e.key == "location")
    onnx.checker.check_model(str(out / "video_prefill.onnx"), full_check=True)
    for r in compare_with_emulator(arts["rtn-w8a8"].path, out, runtime=("reference", "onnxruntime")):
        assert r["status"] == "ok" and r["rel"] <= TOL_FP8, r
    # exporting again into the same directory replaces the previous export (inline weights now) ...
    export_onnx(arts["rtn-w8a8"].path, mode="action_denoise", out=out)
    assert sorted(p.name for p in out.iterdir()) == ["action_denoise.onnx", "onnx_manifest.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ext"]       # no temporary, old or lock sibling left
    # ... but never a directory holding a file the export did not write: refused, nothing touched
    (out / "notes.txt").write_text("kept")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(qwc.errors.QwcError, match=r"holds files its onnx_manifest.json does not list: \['notes.txt'\]"):
        export_onnx(arts["rtn-w8a8"].path, mode="video_prefill", out=out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
