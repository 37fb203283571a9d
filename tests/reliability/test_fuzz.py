"""Fuzzing (hypothesis): the format encoders / decoders beyond tests/test_formats_* (any shape, the whole float32
range, NaN / Inf anywhere, FP8 ties, random codes and scales into the decoders, per-token batch invariance), the plan
loader (random mutations of a real plan.json), and the loaders of checkpoints, calibration sets and artifacts (random
byte flips and truncations).

The properties: a bad input is the documented QwcError subclass, never another exception; a good input decodes
within the format's contract; a damaged file is an error or reads back exactly as before (never silently different
values), except where the file format carries no checksum (safetensors tensor data: see docs/reliability.md).

Example counts follow the hypothesis profile of tests/conftest.py ("ci" by default; HYPOTHESIS_PROFILE=long for the
long run); the slow loader properties run a fixed fraction of it."""
from __future__ import annotations

import copy
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from helpers import compile_tiny, tiny_checkpoint
from reliability_util import calib_file, fastwam_trajectory

from qwc.artifact import read_artifact
from qwc.errors import CalibrationError, CheckpointError, FormatError, PlanError, QwcError
from qwc.formats import activation, e2m1, fp8, nvfp4
from qwc.plan import QuantPlan
from qwc.plugins import registry

N = settings().max_examples            # the active profile's example count
SLOW = settings(max_examples=max(8, N // 3), suppress_health_check=[HealthCheck.too_slow,
                                                                    HealthCheck.function_scoped_fixture])
GOLDEN_PLAN = Path(__file__).resolve().parents[1] / "golden" / "fastwam_tiny" / "rtn-w4a4" / "plan.json"

# ------------------------------------------------------------------------------------------------------ formats

any_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True, allow_subnormal=True)
finite_f32 = st.floats(width=32, allow_nan=False, allow_infinity=False, allow_subnormal=True)
shapes = st.tuples(st.lists(st.integers(0, 3), max_size=2), st.sampled_from([0, 1, 8, 15, 16, 17, 32, 48]))


@given(shapes.flatmap(lambda s: hnp.arrays(np.float32, (*s[0], s[1]), elements=any_f32)))
def test_nvfp4_total_on_any_shape_and_value(a):
    """FormatError exactly when K is 0 / not a multiple of 16 or a value is NaN / Inf; otherwise codes and scales
    of the documented shapes that decode to finite values no larger than the block's amax allows."""
    x = torch.from_numpy(a)
    bad = x.shape[-1] == 0 or x.shape[-1] % 16 != 0 or not bool(torch.isfinite(x).all())
    try:
        q = nvfp4.quantize(x, name="fuzz")
    except FormatError:
        assert bad
        return
    assert not bad
    assert q.packed.shape == (*x.shape[:-1], x.shape[-1] // 2) and q.scales.shape == (*x.shape[:-1], x.shape[-1] // 16)
    dq = q.dequantize()
    assert dq.shape == x.shape and bool(torch.isfinite(dq).all())
    assert torch.equal(nvfp4.quantize_dequantize(x).view(torch.int32), dq.view(torch.int32))
    if x.numel():
        assert float(dq.abs().max()) <= float(x.abs().max()) * (1 + 2 ** -3) + 1e-30


@given(shapes.flatmap(lambda s: hnp.arrays(np.float32, (*s[0], s[1]), elements=any_f32)),
       st.sampled_from(["nvfp4", "fp8_e4m3", "bf16", "int8", "fp32"]))
def test_activation_quantizers_total(a, fmt):
    x = torch.from_numpy(a)
    finite = bool(torch.isfinite(x).all())
    try:
        y = activation.fake_quant(x, fmt, name="act")
    except FormatError:
        assert fmt != "fp32" and (not finite or x.shape[-1] == 0 or (fmt == "nvfp4" and x.shape[-1] % 16))
        return
    assert y.shape == x.shape
    if fmt == "bf16":   # the IEEE cast, as the hardware does it: beyond bf16's max (~3.39e38) it rounds to inf
        assert torch.equal(y, x.to(torch.bfloat16).float())
    elif finite:
        assert bool(torch.isfinite(y).all())


@given(st.integers(1, 6).flatmap(lambda t: hnp.arrays(np.float32, (t, 32), elements=finite_f32)),
       st.sampled_from(["nvfp4", "fp8_e4m3", "int8"]))
def test_per_token_quantizers_are_batch_invariant(a, fmt):
    """Episodes batched together never change each other's numerics: each row quantizes as if alone."""
    x = torch.from_numpy(a)
    y = activation.fake_quant(x, fmt)
    for i in range(x.shape[0]):
        assert torch.equal(activation.fake_quant(x[i:i + 1], fmt).view(torch.int32), y[i:i + 1].view(torch.int32))


E4M3 = torch.arange(256, dtype=torch.uint8).view(torch.float8_e4m3fn).float()
E4M3_POS = sorted(set(v for v in E4M3.tolist() if math.isfinite(v) and v >= 0))


@given(st.integers(0, len(E4M3_POS) - 2), st.booleans(), st.sampled_from([2.0 ** k for k in range(-8, 9)]))
def test_fp8_ties_round_to_nearest_even_like_torch(i, neg, scale):
    """Exact midpoints between adjacent E4M3 values (the hardest rounding inputs) under a power-of-two scale."""
    mid = (E4M3_POS[i] + E4M3_POS[i + 1]) / 2 * (-1 if neg else 1)
    x = torch.tensor([[mid * scale]], dtype=torch.float32)
    assume(float(x[0, 0]) == mid * scale)   # representable in fp32
    q = fp8.quantize(x, scale=torch.tensor(scale))
    ref = (x / scale).to(torch.float8_e4m3fn)
    assert torch.equal(q.data.view(torch.uint8), ref.view(torch.uint8))


@given(st.integers(1, 3), st.integers(1, 4).map(lambda b: 16 * b), st.data())
def test_nvfp4_decoder_is_total_on_random_codes_and_scales(rows, k, data):
    """Any packed codes with any finite non-negative E4M3 scales decode to finite values on the E2M1 grid times the
    block scale; malformed shapes / dtypes are FormatErrors."""
    packed = torch.tensor(data.draw(st.lists(st.integers(0, 255), min_size=rows * k // 2, max_size=rows * k // 2)),
                          dtype=torch.uint8).reshape(rows, k // 2)
    finite_codes = [c for c in range(128) if c != 0x7F]
    scales = torch.tensor(data.draw(st.lists(st.sampled_from(finite_codes), min_size=rows * k // 16,
                                             max_size=rows * k // 16)), dtype=torch.uint8)
    scales = scales.reshape(rows, k // 16).view(torch.float8_e4m3fn)
    pts = data.draw(st.floats(2.0 ** -100, 1e30))
    out = nvfp4.dequantize(packed, scales, pts)
    assert out.shape == (rows, k) and bool(torch.isfinite(out).all())
    grid = e2m1.decode(e2m1.unpack(packed)) * (torch.tensor(pts, dtype=torch.float32) *
                                               scales.float()).repeat_interleave(16, -1)
    assert torch.equal(out, grid)
    with pytest.raises(FormatError):
        nvfp4.dequantize(packed[:, :-1], scales, pts)
    with pytest.raises(FormatError):
        nvfp4.dequantize(packed, scales.view(torch.uint8), pts)


@given(hnp.arrays(np.uint8, st.tuples(st.integers(0, 3), st.integers(0, 9)), elements=st.integers(0, 15)))
def test_e2m1_pack_unpack_round_trip(a):
    codes = torch.from_numpy(a)
    if codes.shape[-1] % 2:
        with pytest.raises(FormatError, match="even"):
            e2m1.pack(codes)
        return
    assert torch.equal(e2m1.unpack(e2m1.pack(codes)), codes)


@given(hnp.arrays(np.float32, st.tuples(st.integers(1, 3), st.just(32)), elements=finite_f32))
def test_full_float32_range(a):
    """Up to float32 max and down to subnormals (tests/test_formats_* stop at 1e5 / 1e6): finite in, finite out,
    sign kept, zeros kept."""
    x = torch.from_numpy(a)
    for y in (nvfp4.quantize_dequantize(x), fp8.quantize_dequantize(x), activation.fake_quant(x, "nvfp4")):
        assert bool(torch.isfinite(y).all())
        assert bool(((y == 0) | (torch.sign(y) == torch.sign(x))).all())
        assert bool((y[x == 0] == 0).all())


# ------------------------------------------------------------------------------------------------------ plan.json

BASE_TEXT = GOLDEN_PLAN.read_text()
BASE = json.loads(BASE_TEXT)


def _paths(v, prefix=()):
    yield prefix
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _paths(x, prefix + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from _paths(x, prefix + (i,))


PATHS = list(_paths(BASE))
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8) | st.sampled_from(["nvfp4", "fp8_e4m3", "fp32", "hadamard", "video", "action"]),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3), max_leaves=6)


def _mutate(d, path, op, value, key):
    if not path:
        return value if op == "replace" else d
    parent = d
    for p in path[:-1]:
        parent = parent[p]
    last = path[-1]
    if op == "replace":
        parent[last] = value
    elif op == "delete":
        del parent[last]
    elif op == "insert":
        target = parent[last]
        if isinstance(target, dict):
            target[key] = value
        elif isinstance(target, list):
            target.append(value)
        else:
            parent[last] = [target, value]
    elif op == "wrap":
        parent[last] = [parent[last]]
    elif op == "stringify":
        parent[last] = json.dumps(parent[last])
    return d


def _accept_or_plan_error(text):
    try:
        plan = QuantPlan.from_json(text)
    except PlanError:
        return None
    again = QuantPlan.from_json(plan.to_json())   # whatever loads, saves and reloads to the same plan
    assert again.to_dict() == plan.to_dict()
    return plan


@given(st.sampled_from(PATHS), st.sampled_from(["replace", "delete", "insert", "wrap", "stringify"]), json_values,
       st.text(max_size=6))
def test_plan_loader_on_structural_mutations(path, op, value, key):
    d = _mutate(copy.deepcopy(BASE), path, op, value, key)
    _accept_or_plan_error(json.dumps(d))


@given(st.lists(st.tuples(st.integers(0, len(BASE_TEXT.encode()) - 1), st.integers(1, 255)), min_size=1,
                max_size=4), st.one_of(st.none(), st.integers(0, len(BASE_TEXT.encode()))))
def test_plan_loader_on_byte_mutations(flips, cut):
    b = bytearray(BASE_TEXT.encode())
    for pos, x in flips:
        b[pos] ^= x
    _accept_or_plan_error(bytes(b[:cut] if cut is not None else b))


# ------------------------------------------------------------------------------------------------ checkpoint loaders

def _damage(raw: bytes, flips, cut) -> bytes:
    b = bytearray(raw)
    for pos, x in flips:
        b[pos % len(b)] ^= x
    return bytes(b[:cut]) if cut is not None else bytes(b)


def _damages(n, hot=()):
    """Byte flips (anywhere, or inside the ``hot`` ranges: headers, directories) and / or a truncation."""
    pos = st.one_of(st.integers(0, n - 1), *[st.integers(a, b - 1) for a, b in hot])
    return st.tuples(st.lists(st.tuples(pos, st.integers(1, 255)), max_size=3), st.one_of(st.none(), st.integers(0, n)))


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz_fw")
    path = tiny_checkpoint(tmp)
    p = registry().arch("fastwam")
    return tmp, path.read_bytes(), p, {k: v.clone() for k, v in p.load(str(path)).state_dict().items()}


FW_SIZE = 3_420_500   # about; the strategy wraps positions modulo the real size


@SLOW
@given(_damages(FW_SIZE, hot=[(0, 30_000), (FW_SIZE - 12_000, FW_SIZE)]))
def test_fastwam_loader_on_damaged_files(fw, damage):
    tmp, raw, plugin, ref = fw
    flips, cut = damage
    assume(flips or cut is not None)
    bad = tmp / "damaged.pt"
    bad.write_bytes(_damage(raw, flips, None if cut is None else min(cut, len(raw))))
    try:
        model = plugin.load(str(bad))
    except CheckpointError:
        return
    sd = model.state_dict()   # success only when nothing that matters changed (zip padding, say)
    assert set(sd) == set(ref) and all(torch.equal(sd[k], ref[k]) for k in ref)


@pytest.fixture(scope="module")
def lb(tmp_path_factory):
    from qwc.arch_plugins.lingbot_va import checkpoint as LB
    tmp = tmp_path_factory.mktemp("fuzz_lb")
    p = registry().arch("lingbot_va")
    LB.save(p.build("tiny", seed=0), str(tmp / "good"))
    f = tmp / "good" / "transformer" / LB.SINGLE
    raw = f.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    spans = {k: (8 + n + v["data_offsets"][0], 8 + n + v["data_offsets"][1]) for k, v in header.items()
             if k != "__metadata__"}
    return tmp, f, raw, 8 + n, spans, p, {k: v.clone() for k, v in p.load(str(tmp / "good")).state_dict().items()}


@SLOW
@given(_damages(3_200_000, hot=[(0, 8_300)]))
def test_lingbot_loader_on_damaged_safetensors(lb, damage):
    """Header bytes and truncations: an error, or (a change JSON ignores) the same weights. Tensor bytes: safetensors
    has no checksum, so a flip there loads; the property is that only the tensors holding the flipped bytes differ
    (the loader reads exactly what is stored, never misaligned or re-interpreted data)."""
    import shutil
    tmp, f, raw, data_start, spans, plugin, ref = lb
    flips, cut = damage
    assume(flips or cut is not None)
    net: dict[int, int] = {}
    for p, x in flips:                      # flips of one byte combine (two equal ones cancel)
        net[p % len(raw)] = net.get(p % len(raw), 0) ^ x
    flips = [(p, x) for p, x in sorted(net.items()) if x]
    cut = None if cut is None else min(cut, len(raw))
    d = tmp / "damaged"
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(tmp / "good", d)
    (d / "transformer" / f.name).write_bytes(_damage(raw, flips, cut))
    try:
        model = plugin.load(str(d))
    except CheckpointError:
        return
    assert cut is None or cut == len(raw)
    sd = model.state_dict()
    changed = {k for k in ref if not torch.equal(sd[k], ref[k])}
    touched = {k for k, (a, b) in spans.items() for p, _ in flips if a <= p < b}
    assert all(p >= data_start for p, _ in flips) or not changed, "a header change loaded different weights"
    assert changed <= touched


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz_cal")
    path = calib_file(tmp / "cal.pt", [fastwam_trajectory(0, points=1), fastwam_trajectory(1, points=1)])
    from qwc.calib_source import load_torch as _load_calibration
    return tmp, path.read_bytes(), _load_calibration(path)


@SLOW
@given(_damages(300_000, hot=[(0, 3_000)]))
def test_calibration_loader_on_damaged_files(cal, damage):
    from qwc.calib_source import load_torch as _load_calibration
    tmp, raw, ref = cal
    flips, cut = damage
    assume(flips or cut is not None)
    bad = tmp / "damaged.pt"
    bad.write_bytes(_damage(raw, flips, None if cut is None else min(cut, len(raw))))
    try:
        got = _load_calibration(bad)
    except CalibrationError:
        return
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) if isinstance(b[k], torch.Tensor) else a[k] == b[k] for k in b)


@pytest.fixture(scope="module")
def calset(tmp_path_factory):
    """A two-episode calibration set on disk (qwc.calibset) sharded into one file, its bytes and its data."""
    from qwc.calibset import read
    from qwc.calibset_write import write
    tmp = tmp_path_factory.mktemp("fuzz_calset")
    p = registry().arch("fastwam")
    model = p.build("tiny", device="meta")
    src = write(tmp / "src", [fastwam_trajectory(0, points=1), fastwam_trajectory(1, points=1)], "fastwam", "tiny",
                p.calibration_schema(model), episodes_per_file=2)
    raw = {f.name: f.read_bytes() for f in src.iterdir()}
    return tmp, raw, p, model, [dict(t) for t in read(src, p, model)]


@SLOW
@given(st.data())
def test_calibration_set_reader_on_damaged_files(calset, data):
    """A flipped byte or a truncation in calibration.json (checksums as written) or in the episodes' file (its sha256
    in calibration.json updated, so the safetensors parser and the shape checks see the damage): a CalibrationError,
    or a set whose every tensor has the schema's dtype and shape and finite values (identical to the original where
    calibration.json was damaged: its checksums still hold)."""
    import shutil

    from qwc.calibset import read
    from qwc.digest import sha256_bytes
    tmp, raw, plugin, model, ref = calset
    name = data.draw(st.sampled_from(sorted(raw)))
    b = raw[name]
    hot = [(0, 200)] if name.endswith(".safetensors") else [(0, len(b))]
    flips, cut = data.draw(_damages(len(b), hot=hot))
    assume(flips or cut is not None)
    d = tmp / "damaged"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    files = dict(raw, **{name: _damage(b, flips, None if cut is None else min(cut, len(b)))})
    if name.endswith(".safetensors"):
        h = json.loads(files["calibration.json"])
        h["files"][name] = sha256_bytes(files[name])
        files["calibration.json"] = json.dumps(h).encode()
    for n, content in files.items():
        (d / n).write_bytes(content)
    try:
        got = [dict(t) for t in read(d, plugin, model)]
    except CalibrationError:
        return
    schema = plugin.calibration_schema(model)
    for t in got:
        for k, v in t.items():
            if isinstance(v, torch.Tensor):
                assert v.dtype == schema[k].dtype and v.dim() == len(schema[k].shape)
                assert bool(torch.isfinite(v).all())
    if name == "calibration.json":
        assert len(got) == len(ref)
        for a, r in zip(got, ref):
            assert a.keys() == r.keys()
            assert all(torch.equal(a[k], r[k]) if isinstance(r[k], torch.Tensor) else a[k] == r[k] for k in r)


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    a = compile_tiny(tmp_path_factory.mktemp("fuzz_art"), "fp16", calib_size=2)
    files = ["manifest.json"] + sorted(a.manifest["files"])
    return a.path, {r: (a.path / r).read_bytes() for r in files}, a.manifest, a.plan.to_dict()


@SLOW
@given(st.data())
def test_artifact_reader_on_damaged_files(art, data):
    """A flipped byte or a truncation in any file of an artifact: an error, or (a manifest change that JSON ignores,
    such as whitespace) exactly the same artifact."""
    path, raw, manifest, plan = art
    rel = data.draw(st.sampled_from(sorted(raw)))
    b = raw[rel]
    damaged = _damage(b, data.draw(st.lists(st.tuples(st.integers(0, len(b) - 1), st.integers(1, 255)),
                                            min_size=0, max_size=2)),
                      data.draw(st.one_of(st.none(), st.integers(0, len(b) - 1))))
    assume(damaged != b)
    try:
        (path / rel).write_bytes(damaged)
        try:
            a = read_artifact(path)
        except QwcError:
            return
        assert rel == "manifest.json", f"a changed {rel} was accepted"
        assert a.manifest == manifest and a.plan.to_dict() == plan
    finally:
        (path / rel).write_bytes(b)
