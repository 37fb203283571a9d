"""Triton kernels vs the emulator's numerics (qwc.formats, backends/emulator/linear.py).

Without CUDA every kernel runs in Triton's CPU interpreter (TRITON_INTERPRET=1, set by qwc.backends.triton.kernels):
these tests run in CI on small shapes. With CUDA (and TRITON_INTERPRET unset) the same checks run compiled on the GPU,
plus the real block shapes and CUDA-graph capture (marked ``needs_cuda``).

What is asserted:
* activation quantizers: BIT-IDENTICAL packed codes, e4m3 block scales, per-token fp32 scales, FP8 data / scales,
  BF16 values and BF16 outlier columns (compared as bytes), the transformed quantizer input bitwise equal to the
  emulator's (for Hadamard sizes with a base factor m > 1: within 1e-6, with the kernel's codes equal to qwc's
  quantization of the kernel's own transformed input);
* GEMMs (every weight x activation format pair, outliers, bias, split-K) against the emulator's fp32 result, with
  bounds derived from what may differ (check_gemm). Both operands are decoded exactly (an E2M1 value times its E4M3
  block scale has <= 6 significant bits, fp8 / bf16 values <= 8), every product is exact in fp32, and only the fp32
  accumulation ORDER differs: per element |y - ref| <= 2 * K * 2**-24 * (|a| @ |w|) (the classical gamma_K bound, once
  for each of the two summation orders), a bound that a wrong scale or a lost block exceeds by orders of magnitude.
  The fp32 output's relative Frobenius error must in addition be <= GEMM_RTOL = 1e-5 (measured ~1e-7 up to K = 14336).
  The exception is Hopper's FP8 tensor-core MMA (W8A8 on sm_89+): it accumulates each 32-deep k-step with ~13-14
  significant bits before Triton promotes the partial sum to fp32 (max_num_imprecise_acc = 32; DeepSeek-V3 sec. 3.3.2
  describes the same limit), measured 7-9e-5 relative on an H100 at every block shape: FP8_MMA_RTOL = 2**-12 and per
  element 2**-10 * (|a| @ |w|). bf16 outputs add one bf16 rounding (2**-8 relative covers it with the rounding of
  ref's own neighbourhood). Outputs are NaN-poisoned before each run so an unwritten element fails; fresh random inputs
  for every check; split-K bitwise deterministic, its tile counters reset.
"""
import os

import pytest
import torch
import torch.nn.functional as F

from qwc.backends.triton import kernels as K
from qwc.backends.triton.kernels import GemmConfig, QWeight, Rotation, act_quant, qgemm
from qwc.backends.triton.kernels.act_quant import permuted_smooth
from qwc.formats import activation, bf16, e2m1, fp8, nvfp4
from qwc import hadamard
from qwc.lowering import padded, quantize_weight

CUDA = torch.cuda.is_available() and not K.INTERPRET
DEV = "cuda" if CUDA else "cpu"
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU (TRITON_INTERPRET unset)")
needs_interp = pytest.mark.skipif(not K.INTERPRET, reason="CPU-interpreter test (TRITON_INTERPRET=1)")
GEMM_RTOL = 1e-5
FP8_MMA_RTOL = 2.0 ** -12

_gen = torch.Generator().manual_seed(1234)


def rnd(*shape, scale=1.0):
    """Fresh random values (a new draw at every call), heavy-tailed per channel like real activations."""
    x = torch.randn(*shape, generator=_gen)
    if len(shape) == 2:
        x = x * torch.exp(torch.randn(shape[1], generator=_gen))
    return (x * scale).to(DEV)


# ----------------------------------------------------------------------------- references (the emulator's code path)

def ref_transform(x2, smooth, perm, rot):
    """EmulatedLinear.transform_input on the CPU."""
    x2 = x2.detach().cpu().float()
    if rot:
        x2 = hadamard.apply_hadamard(x2, x2.shape[1])
    if smooth is not None:
        x2 = x2 / smooth.cpu()
    if perm is not None:
        x2 = x2.index_select(-1, perm.cpu().long())
    return x2


def ref_nvfp4(main_padded):
    """Per-token NVFP4 exactly as qwc.formats.activation.nvfp4_rows: (packed, scale bytes, pts, codes, s8)."""
    pts = activation.nvfp4_row_scales(main_padded)
    s8, data = nvfp4._scale_and_data(main_padded, pts)
    codes = e2m1.encode(data.reshape(main_padded.shape))
    return e2m1.pack(codes), s8.view(torch.uint8), pts.reshape(-1), codes, s8


def check_nvfp4_act(q, main_padded):
    packed, sb, pts, codes, s8 = ref_nvfp4(main_padded)
    assert torch.equal(q.rowscale.cpu(), pts), "per-token scales differ"
    if q.data is not None:
        assert torch.equal(q.scales.cpu(), sb), f"block scales differ at {(q.scales.cpu() != sb).nonzero()[:5].tolist()}"
        assert torch.equal(q.data.cpu(), packed), f"codes differ at {(q.data.cpu() != packed).nonzero()[:5].tolist()}"
    if q.grid is not None:
        T, KP = main_padded.shape
        g = (e2m1.decode(codes).reshape(T, KP // 16, 16) * s8.float().unsqueeze(-1)).reshape(T, KP)
        assert torch.equal(q.grid.cpu().float(), g)
        # and the emulator's dequantized activation is grid * pts (up to the order of the two fp32 products)
        fq = activation.fake_quant(main_padded, "nvfp4")
        torch.testing.assert_close(g * pts[:, None], fq, rtol=2e-7, atol=0)


def run_act(x, fmt, km, smooth=None, perm=None, rot=False, **kw):
    R = Rotation.build(x.shape[1], DEV) if rot else None
    return act_quant(x, fmt, km=km, smooth=smooth, perm=perm, rotation=R, debug=True, **kw)


ACT_CASES = [
    # T, K, k_out, rotation, smoothing, permutation
    (5, 96, 0, False, False, False),
    (7, 200, 8, False, True, True),     # K - k = 192; perm + smooth + outliers
    (4, 136, 6, False, True, True),     # K - k = 130: main padded to 144 (last block partly zero)
    (3, 256, 16, True, True, True),     # power-of-two Hadamard: bitwise the emulator's FWHT
    (3, 192, 0, True, False, False),    # 192 = 12 * 16: dense base factor
]


@pytest.mark.parametrize("T,Kd,k,rot,sm,pm", ACT_CASES)
def test_act_quant_bit_identical(T, Kd, k, rot, sm, pm):
    x = rnd(T, Kd)
    smooth = (torch.rand(Kd, generator=_gen) + 0.5).to(DEV) if sm else None
    perm = torch.randperm(Kd, generator=_gen).to(torch.int32).to(DEV) if pm else None
    km = Kd - k
    xt = ref_transform(x, smooth, perm, rot)
    main = F.pad(xt[:, :km], (0, padded(km) - km))
    pow2 = (Kd & (Kd - 1)) == 0
    # the smoothing vector pre-permuted as TritonLinear passes it (with a rotation the rotation kernel smooths)
    sp = permuted_smooth(smooth, perm) if (sm and pm) else None
    q = run_act(x, "nvfp4", km, smooth, perm, rot, write_grid=True, smooth_perm=sp)
    if rot and not pow2:
        torch.testing.assert_close(q.debug.cpu(), main, rtol=1e-6, atol=1e-6)
        main = q.debug.cpu()          # the quantizer must still be exact on the kernel's own rotated input
    else:
        assert torch.equal(q.debug.cpu(), main), "transformed quantizer input differs from the emulator's"
    check_nvfp4_act(q, main)
    if k:
        assert torch.equal(q.outliers.cpu().view(torch.int16), xt[:, km:].to(torch.bfloat16).view(torch.int16))
    # FP8 per token
    q8 = run_act(x, "fp8_e4m3", km, smooth, perm, rot)
    src = q8.debug.cpu()[:, :km] if (rot and not pow2) else xt[:, :km]
    r8 = fp8.quantize(src, axis=-1)
    assert torch.equal(q8.data.cpu(), r8.data.view(torch.uint8))
    assert torch.equal(q8.rowscale.cpu(), r8.scale.reshape(-1))
    # BF16
    qb = run_act(x, "bf16", km, smooth, perm, rot)
    assert torch.equal(qb.data.cpu().view(torch.int16), src.to(torch.bfloat16).view(torch.int16))


def test_act_quant_row_and_chunked_kernels_agree():
    """The one-pass row kernel (the default) and the 2-D chunked kernel (an explicit chunk; rows wider than
    act_quant.MAX_ROW) write the same bytes: codes, block scales, grid values, per-token scales, outliers, FP8, BF16."""
    T, Kd, k = 6, 200, 8
    x = rnd(T, Kd)
    smooth = (torch.rand(Kd, generator=_gen) + 0.5).to(DEV)
    perm = torch.randperm(Kd, generator=_gen).to(torch.int32).to(DEV)
    for fmt in ("nvfp4", "fp8_e4m3", "bf16"):
        a = act_quant(x, fmt, km=Kd - k, smooth=smooth, perm=perm, write_grid=fmt == "nvfp4")
        b = act_quant(x, fmt, km=Kd - k, smooth=smooth, perm=perm, write_grid=fmt == "nvfp4", chunk=64)
        for f in ("data", "scales", "rowscale", "grid", "outliers"):
            ta, tb = getattr(a, f), getattr(b, f)
            assert (ta is None) == (tb is None), f
            if ta is not None:
                assert torch.equal(ta.cpu().view(torch.uint8), tb.cpu().view(torch.uint8)), (fmt, f)


@pytest.mark.parametrize("T,Kd,k,rot,chunk", [
    (5, 200, 8, False, 64),      # NC = 4: the source-order amax pass; outliers inside the last main chunk
    (4, 136, 6, False, 32),      # ragged: K - k = 130, main padded to 144; a chunk with outlier columns only
    (3, 256, 16, True, 64),      # online Hadamard before the split kernel (the rotation kernel smooths)
    (3, 96, 0, False, None),     # split_tiles' default (NC = 1: the amax of the values held)
])
@pytest.mark.parametrize("kern", ["split", "split2"])
def test_act_quant_split_kernel_bit_identical(T, Kd, k, rot, chunk, kern):
    """The v5 split kernel (grid T x NC column chunks) writes the emulator's bytes: NVFP4 codes / block scales / grid /
    per-token scales, FP8, BF16, outliers; with smoothing, permutation, outliers, ragged K and the online Hadamard.
    split2: the row amax from _row_amax_kernel (a first launch) instead of each program's own pass."""
    x = rnd(T, Kd)
    smooth = (torch.rand(Kd, generator=_gen) + 0.5).to(DEV)
    perm = torch.randperm(Kd, generator=_gen).to(torch.int32).to(DEV)
    km = Kd - k
    xt = ref_transform(x, smooth, perm, rot)
    main = F.pad(xt[:, :km], (0, padded(km) - km))
    kw = dict(kernel=kern, chunk=chunk)
    q = run_act(x, "nvfp4", km, smooth, perm, rot, write_grid=True, **kw)
    assert torch.equal(q.debug.cpu(), main), "transformed quantizer input differs from the emulator's"
    check_nvfp4_act(q, main)
    if k:
        assert torch.equal(q.outliers.cpu().view(torch.int16), xt[:, km:].to(torch.bfloat16).view(torch.int16))
    q8 = run_act(x, "fp8_e4m3", km, smooth, perm, rot, **kw)
    r8 = fp8.quantize(xt[:, :km], axis=-1)
    assert torch.equal(q8.data.cpu(), r8.data.view(torch.uint8))
    assert torch.equal(q8.rowscale.cpu(), r8.scale.reshape(-1))
    qb = run_act(x, "bf16", km, smooth, perm, rot, **kw)
    assert torch.equal(qb.data.cpu().view(torch.int16), xt[:, :km].to(torch.bfloat16).view(torch.int16))


def test_act_quant_edge_rows():
    """All-zero rows (pts 1.0, scale byte 0x08), tiny rows (pts clamped at 2**-120), -0, exact E2M1 ties, saturation."""
    Kd = 64
    x = rnd(6, Kd)
    x[0] = 0.0
    x[1] = -0.0
    x[2] = x[2] * 1e-38
    # ties: values at midpoints of the e2m1 grid once scaled (amax 6 -> block scale exactly representable)
    x[3] = torch.tensor([0.25, 0.75, 1.25, 1.75, 2.5, 3.5, 5.0, 6.0] * 8, device=DEV)
    x[3, 1::3] *= -1
    x[4, :16] = 0.0
    x[4, 16] = -0.0
    x[5] = x[5] * 3e4
    main = x.cpu().float()
    q = run_act(x, "nvfp4", Kd, write_grid=True)
    check_nvfp4_act(q, main)
    assert float(q.rowscale[0]) == 1.0 and int(q.scales[0, 0]) == 0x08
    q8 = run_act(x, "fp8_e4m3", Kd)
    r8 = fp8.quantize(main, axis=-1)
    assert torch.equal(q8.data.cpu(), r8.data.view(torch.uint8)) and torch.equal(q8.rowscale.cpu(), r8.scale.reshape(-1))


# ----------------------------------------------------------------------------- GEMMs

def make_weight(fmt, N, Kd, k, bias=True):
    W = torch.randn(N, Kd, generator=_gen) * 0.05
    km = Kd - k
    parts = quantize_weight(W[:, :km], fmt, "layer")
    if k:
        parts["weight_outlier"] = W[:, km:].to(torch.bfloat16)
    if bias:
        parts["bias"] = torch.randn(N, generator=_gen)
    if fmt == "nvfp4":
        main = nvfp4.dequantize(parts["weight_packed"], parts["weight_scale"], parts["weight_global_scale"])
    elif fmt == "fp8_e4m3":
        main = parts["weight_fp8"].float() * parts["weight_scale"]
    else:
        main = parts["weight"].float()
    return QWeight.from_artifact(fmt, parts, km, DEV), main, parts


class Ref:
    """The emulator's fp32 result, the magnitude |a| @ |w| + |x_o| @ |w_o| (+ |bias|) that bounds its rounding, K, and
    whether the kernel that runs uses the FP8 tensor-core MMA (reduced-precision internal accumulation)."""

    def __init__(self, y, mag, K, fp8_mma):
        self.y, self.mag, self.K, self.fp8_mma = y, mag, K, fp8_mma


def fp8_mma_used(w_fmt, a_fmt):
    return CUDA and w_fmt == a_fmt == "fp8_e4m3" and torch.cuda.get_device_capability() >= (8, 9)


def ref_gemm(x, w_fmt, a_fmt, main, parts, k):
    """The emulator's forward (EmulatedLinear.forward without transforms): fp32."""
    x = x.cpu().float()
    km = x.shape[1] - k
    m = x[:, :km]
    if main.shape[1] != km:
        m = F.pad(m, (0, main.shape[1] - km))
    a = activation.fake_quant(m, a_fmt)
    y = a @ main.T
    mag = a.abs() @ main.abs().T
    if k:
        xo = bf16.quantize_dequantize(x[:, km:])
        wo = parts["weight_outlier"].float()
        y = y + xo @ wo.T
        mag = mag + xo.abs() @ wo.abs().T
    if "bias" in parts:
        y = y + parts["bias"]
        mag = mag + parts["bias"].abs()
    return Ref(y, mag, x.shape[1], fp8_mma_used(w_fmt, a_fmt))


def check_gemm(y, r: Ref):
    """y within the bounds derived in the module docstring of the emulator's r.y; returns the relative error."""
    assert torch.isfinite(y).all(), "unwritten (NaN-poisoned) or non-finite outputs"
    is_bf16 = y.dtype == torch.bfloat16
    y = y.cpu().float()
    ref = r.y
    err = ((y - ref).norm() / ref.norm()).item()
    rtol = FP8_MMA_RTOL if r.fp8_mma else GEMM_RTOL
    if is_bf16:
        rtol += 2.0 ** -8
    assert err <= rtol, f"relative error {err:.2e} > {rtol:.2e}"
    el = 2.0 ** -10 if r.fp8_mma else 2 * r.K * 2.0 ** -24     # per element, relative to |a| @ |w|
    lim = r.mag * el + (ref.abs() * 2.0 ** -8 if is_bf16 else 0.0) + 1e-30
    dev = (y - ref).abs()
    bad = dev > lim
    assert not bad.any(), (f"error beyond the accumulation bound at {bad.nonzero()[:5].tolist()}: worst "
                           f"{(dev / (r.mag + 1e-30)).max():.2e} x |a|@|w| (bound {el:.1e}); rel. Frobenius {err:.2e}")
    return err


def poisoned(T, N, dtype):
    return torch.full((T, N), float("nan"), dtype=dtype, device=DEV)


GEMM_CASES = [
    # w, a, T, N, K, k, config (None: the heuristic)
    ("nvfp4", "nvfp4", 5, 64, 96, 0, None),
    ("nvfp4", "nvfp4", 9, 70, 200, 8, GemmConfig(32, 16, 64, split_k=2)),
    ("nvfp4", "nvfp4", 9, 70, 200, 8, GemmConfig(32, 16, 64, split_k=3, use_grid=True)),
    ("fp8_e4m3", "fp8_e4m3", 6, 48, 160, 16, GemmConfig(16, 16, 32, split_k=3)),
    ("nvfp4", "fp8_e4m3", 6, 48, 160, 16, None),
    ("nvfp4", "bf16", 6, 48, 160, 16, None),
    ("fp8_e4m3", "nvfp4", 6, 48, 170, 10, None),
    ("bf16", "nvfp4", 6, 48, 160, 0, None),
]


@pytest.mark.parametrize("wf,af,T,N,Kd,k,cfg", GEMM_CASES)
def test_gemm_matches_emulator(wf, af, T, N, Kd, k, cfg):
    qw, main, parts = make_weight(wf, N, Kd, k)
    for out_dtype in (torch.float32, torch.bfloat16):
        x = rnd(T, Kd)                                      # fresh input for every check
        q = act_quant(x, af, km=Kd - k, write_grid=bool(cfg and cfg.use_grid), write_packed=not (cfg and cfg.use_grid))
        y = qgemm(q, qw, out_dtype=out_dtype, config=cfg, out=poisoned(T, N, out_dtype))
        check_gemm(y, ref_gemm(x, wf, af, main, parts, k))


SWAP_CASES = [
    # T, N, K, k, config: the v5 swap kernel (NVFP4 weight x the activation's fp16 grid), TMA and cp.async operand
    (5, 64, 96, 0, GemmConfig(64, 16, 32, split_k=1, kernel="swap", tma=True)),
    (9, 130, 232, 8, GemmConfig(64, 16, 64, split_k=2, kernel="swap", tma=True)),    # N, T masked; K tail tile
    (9, 130, 232, 8, GemmConfig(128, 16, 64, split_k=3, kernel="swap", tma=False)),
    (20, 64, 200, 8, GemmConfig(64, 32, 32, split_k=2, kernel="swap")),               # tma: Triton's default
    (40, 64, 96, 0, GemmConfig(64, 16, 32, split_k=1, kernel="swap", tma=True)),      # 3 token tiles
    # the swizzled weight copy: K 200 - 8 -> 192 (96 bytes a row, padded to 128), a tail tile; and BK 256
    (9, 130, 200, 8, GemmConfig(64, 16, 128, split_k=1, kernel="swap", tma=True, swz=True)),
    (6, 64, 600, 16, GemmConfig(64, 16, 256, split_k=2, kernel="swap", tma=False, swz=True)),
]


@pytest.mark.parametrize("T,N,Kd,k,cfg", SWAP_CASES)
def test_swap_gemm_matches_emulator(T, N, Kd, k, cfg):
    qw, main, parts = make_weight("nvfp4", N, Kd, k)
    for out_dtype in (torch.float32, torch.bfloat16):
        x = rnd(T, Kd)
        q = act_quant(x, "nvfp4", km=Kd - k, write_grid=True, write_packed=False)
        y = qgemm(q, qw, out_dtype=out_dtype, config=cfg, out=poisoned(T, N, out_dtype))
        check_gemm(y, ref_gemm(x, "nvfp4", "nvfp4", main, parts, k))


def test_swizzle_packed_layout():
    """Byte 16q + j of every 64-byte group holds original byte 4j + q; zero padding to 128 bytes a row."""
    d = torch.randint(0, 256, (3, 100), dtype=torch.uint8, generator=_gen)
    s = K.swizzle_packed(d)
    assert s.shape == (3, 128)
    pad = torch.zeros(3, 128, dtype=torch.uint8)
    pad[:, :100] = d
    for g in range(2):
        for q in range(4):
            for j in range(16):
                assert torch.equal(s[:, 64 * g + 16 * q + j], pad[:, 64 * g + 4 * j + q])


def test_swap_gemm_rejects_other_operands():
    qw, _, _ = make_weight("nvfp4", 64, 96, 0)
    cfg = GemmConfig(64, 16, 32, kernel="swap")
    with pytest.raises(ValueError, match="fp16 grid"):
        qgemm(act_quant(rnd(4, 96), "nvfp4", km=96), qw, config=cfg)
    with pytest.raises(ValueError, match="NVFP4 weight and activation"):
        qgemm(act_quant(rnd(4, 96), "fp8_e4m3", km=96), qw, config=cfg)
    with pytest.raises(ValueError, match="unknown GemmConfig.kernel"):
        qgemm(act_quant(rnd(4, 96), "nvfp4", km=96), qw, config=GemmConfig(64, 16, 32, kernel="nope"))


def test_bench_gemm_smoke(tmp_path):
    """benchmarks/bench_gemm.py --smoke: every method / kernel path on tiny shapes, errors vs the emulator in range."""
    import importlib.util
    import json
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "bench_gemm.py")
    spec = importlib.util.spec_from_file_location("bench_gemm", path)
    bg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bg)
    if CUDA:
        pytest.skip("the smoke mode is the CPU-interpreter run")
    res = bg.main(["--smoke", "--out", str(tmp_path)])
    data = json.load(open(tmp_path / "gemm.json"))
    assert len(data["results"]) == len(res) == 2
    for r in res:
        rows = [v for k, v in r["rows"].items() if k.startswith("swap")]
        assert rows and all(v["ok"] and v["rel_err"] < 1e-5 for v in rows), r
    assert (tmp_path / "gemm.md").read_text().count("| swap") >= 6 and "swz1" in (tmp_path / "gemm.md").read_text()


def test_splitk_deterministic_and_counters_reset():
    qw, main, parts = make_weight("nvfp4", 40, 256, 16)
    x = rnd(7, 256)
    q = act_quant(x, "nvfp4", km=240)
    cfg = GemmConfig(16, 16, 32, split_k=4)
    y1 = qgemm(q, qw, config=cfg, out=poisoned(7, 40, torch.float32))
    y2 = qgemm(q, qw, config=cfg, out=poisoned(7, 40, torch.float32))
    assert torch.equal(y1, y2)
    assert int(K._scratch(y1.device, 0).cnt.abs().sum()) == 0
    check_gemm(y1, ref_gemm(x, "nvfp4", "nvfp4", main, parts, 16))


def test_interpreter_is_on_without_cuda():
    if not torch.cuda.is_available():
        assert K.INTERPRET and os.environ.get("TRITON_INTERPRET") == "1"


def test_native_blackwell_selection():
    """The tl.dot_scaled path is chosen only on sm_100 / sm_120 (never here: it is untested)."""
    from qwc.backends.triton.kernels.native_blackwell import native_supported
    assert not native_supported(torch.device("cpu"))
    if CUDA:
        major = torch.cuda.get_device_capability()[0]
        assert native_supported(torch.device("cuda")) == (major in (10, 12))


# ----------------------------------------------------------------------------- GPU only: real shapes, graphs

BLOCK_SHAPES = [  # T, N, K (Fast-WAM video / action, LingBot-VA)
    (98, 3072, 3072), (98, 14336, 3072), (98, 3072, 14336), (294, 3072, 3072), (32, 3072, 1024), (32, 1024, 4096),
    (128, 3072, 3072),
]


@needs_cuda
@pytest.mark.parametrize("T,N,Kd", BLOCK_SHAPES)
@pytest.mark.parametrize("wf,af", [("nvfp4", "nvfp4"), ("fp8_e4m3", "fp8_e4m3")])
def test_gpu_block_shapes(T, N, Kd, wf, af):
    k = 32
    qw, main, parts = make_weight(wf, N, Kd, k)
    x = rnd(T, Kd).to(torch.bfloat16)
    smooth = (torch.rand(Kd, generator=_gen) + 0.5).to(DEV)
    perm = torch.randperm(Kd, generator=_gen).to(torch.int32).to(DEV)
    km = Kd - k
    xt = ref_transform(x, smooth, perm, False)
    cfg = K.default_config(T, N, padded(km) if wf == "nvfp4" else km, wf, af, torch.device(DEV))
    q = act_quant(x, af, km=km, smooth=smooth, perm=perm, write_grid=cfg.use_grid, write_packed=True, debug=True)
    assert torch.equal(q.debug.cpu()[:, :km], xt[:, :km])
    if af == "nvfp4":
        check_nvfp4_act(q, F.pad(xt[:, :km], (0, padded(km) - km)))
    else:
        r8 = fp8.quantize(xt[:, :km], axis=-1)
        assert torch.equal(q.data.cpu(), r8.data.view(torch.uint8))
    for dt in (torch.float32, torch.bfloat16):
        y = qgemm(q, qw, out_dtype=dt, config=cfg, out=poisoned(T, N, dt))
        check_gemm(y, ref_gemm(xt, wf, af, main, parts, k))


@needs_cuda
@pytest.mark.parametrize("Kd", [1024, 4096, 3072, 14336])
def test_gpu_hadamard_act_quant(Kd):
    x = rnd(33, Kd).to(torch.bfloat16)
    q = run_act(x, "nvfp4", Kd, rot=True, write_grid=True)
    xt = ref_transform(x, None, None, True)
    if (Kd & (Kd - 1)) == 0:
        assert torch.equal(q.debug.cpu(), xt)
        check_nvfp4_act(q, xt)
    else:
        torch.testing.assert_close(q.debug.cpu(), xt, rtol=1e-6, atol=1e-6)
        check_nvfp4_act(q, q.debug.cpu())


@needs_cuda
def test_gpu_cuda_graph_capture():
    T, N, Kd, k = 98, 3072, 3072, 32
    qw, main, parts = make_weight("nvfp4", N, Kd, k)
    cfg = K.default_config(T, N, padded(Kd - k), "nvfp4", "nvfp4", torch.device(DEV))
    x = rnd(T, Kd).to(torch.bfloat16)

    def f(inp):
        q = act_quant(inp, "nvfp4", km=Kd - k, write_grid=cfg.use_grid, write_packed=not cfg.use_grid)
        return qgemm(q, qw, out_dtype=torch.bfloat16, config=cfg)

    f(x)
    torch.cuda.synchronize()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        y = f(x)
    for _ in range(3):
        x.copy_(rnd(T, Kd).to(torch.bfloat16))
        y.fill_(float("nan"))
        g.replay()
        torch.cuda.synchronize()
        assert torch.equal(y, f(x))
        check_gemm(y, ref_gemm(x, "nvfp4", "nvfp4", main, parts, k))


@needs_cuda
@pytest.mark.parametrize("T", [32, 98])
def test_gpu_config_variants(T):
    """Every tile / orientation / decoder variant the benchmark may pick computes the emulator's function; the
    inline-PTX nibble decoder is bitwise the portable one."""
    N, Kd, k = 3072, 3072, 32
    qw, main, parts = make_weight("nvfp4", N, Kd, k)
    x = rnd(T, Kd).to(torch.bfloat16)
    ref = ref_gemm(x, "nvfp4", "nvfp4", main, parts, k)
    h = K.default_config(T, N, padded(Kd - k), "nvfp4", "nvfp4", torch.device(DEV))
    base = dict(BN=h.BN, BT=h.BT, BK=h.BK, split_k=h.split_k, num_warps=h.num_warps, num_stages=h.num_stages,
                use_grid=h.use_grid)
    variants = [dict(), dict(fast=False), dict(fast=True), dict(split_k=1), dict(split_k=max(2, h.split_k * 2)),
                dict(use_grid=not h.use_grid), dict(swap=True, BT=32, BK=128, num_warps=4),
                dict(swap=False, BT=64, BK=128, num_warps=8)]
    q = act_quant(x, "nvfp4", km=Kd - k, write_packed=True, write_grid=True)
    outs = {}
    for v in variants:
        cfg = GemmConfig(**dict(base, **v))
        y = qgemm(q, qw, out_dtype=torch.float32, config=cfg, out=poisoned(T, N, torch.float32))
        check_gemm(y, ref)
        outs[tuple(sorted(v.items()))] = y
    assert torch.equal(outs[(("fast", False),)], outs[(("fast", True),)])


@needs_cuda
@pytest.mark.parametrize("T,N,Kd", [s for s in BLOCK_SHAPES if s[0] <= 128])
def test_gpu_swap_kernel_block_shapes(T, N, Kd):
    """The v5 swap kernel at the real shapes, TMA and cp.async activation loads, 64- to 256-row weight tiles, the
    natural and the swizzled weight copy, split-K filling one wave: the emulator's function within the fp32 bound."""
    k = 32
    qw, main, parts = make_weight("nvfp4", N, Kd, k)
    x = rnd(T, Kd).to(torch.bfloat16)
    ref = ref_gemm(x, "nvfp4", "nvfp4", main, parts, k)
    q = act_quant(x, "nvfp4", km=Kd - k, write_grid=True, write_packed=False)
    BT = max(16, 1 << (T - 1).bit_length())
    kq = padded(Kd - k)
    for BN, BK, warps, stages, tma, swz in ((64, 128, 4, 4, True, False), (128, 128, 8, 3, False, True),
                                            (256, 64, 8, 3, True, False), (64, 256, 4, 3, True, True)):
        cfg = GemmConfig(BN, BT, BK, split_k=K.auto_split(N, T, kq, BN, BT, BK, K.device_sms(torch.device(DEV))),
                         num_warps=warps, num_stages=stages, kernel="swap", tma=tma, swz=swz)
        for dt in (torch.float32, torch.bfloat16):
            y = qgemm(q, qw, out_dtype=dt, config=cfg, out=poisoned(T, N, dt))
            check_gemm(y, ref)


# ----------------------------------------------------------------------------- compile-only (no GPU needed)

def _compile_sm90(kern, types, consts, num_warps, asm="ptx"):
    """Lower a kernel to sm_90a PTX with Triton's bundled CUDA backend, on any machine: catches code that the CPU
    interpreter accepts but the compiler rejects (e.g. non-constexpr shapes). Pointers, strides and k_per_split get
    the 16-divisibility that the JIT gives such arguments at a real launch (every one the host passes is). Returns the
    PTX (or, asm="ttgir", the TritonGPU IR) text."""
    import inspect
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource
    params = list(inspect.signature(kern.fn).parameters)
    sig = {p: ("constexpr" if p in consts else types.get(p, "i32")) for p in params}
    div16 = [p for p in params if p not in consts and (sig[p].startswith("*") or p.startswith("stride")
                                                       or p == "k_per_split")]
    try:
        src = ASTSource(kern, sig, constexprs={(params.index(k),): v for k, v in consts.items()},
                        attrs={(params.index(p),): [["tt.divisibility", 16]] for p in div16})
    except TypeError:   # a Triton without the attrs argument: compile without the hints
        global _NO_HINTS
        _NO_HINTS = True
        src = ASTSource(kern, sig, constexprs={(params.index(k),): v for k, v in consts.items()})
    return triton.compile(src, target=GPUTarget("cuda", 90, 32),
                          options={"num_warps": num_warps, "num_stages": 3}).asm[asm]


_NO_HINTS = False


def _main_loop_sync_loads(ttgir):
    """Synchronous global loads (tt.load) inside the kernel's first scf.for (the GEMM's main K loop)."""
    body = ttgir.split("scf.for", 1)[1].split("scf.yield", 1)[0]
    return body.count("tt.load ")


def _compile_in_subprocess(code):
    import subprocess
    import sys
    env = dict(os.environ, TRITON_INTERPRET="0", TRITON_DEFAULT_FP_FUSION="1")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_kernels_compile_for_sm90():
    """The GPU code paths (inline-PTX decoder, both MMA orientations, split-K epilogue, online Hadamard, FP8 MMA) lower
    to sm_90a PTX with wgmma. Compile-only: runs in CI without a GPU (skipped if Triton's CUDA backend is absent)."""
    pytest.importorskip("triton.backends.nvidia.compiler")
    code = f"""
import sys
sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})
from test_triton_kernels import _compile_sm90, _main_loop_sync_loads
from qwc.backends.triton.kernels.act_quant import _act_quant_kernel, _rotate_rows_kernel
from qwc.backends.triton.kernels.gemm_nvfp4 import _qgemm_kernel
from qwc.backends.triton.kernels.gemm_fp8 import _fp8_gemm_kernel
act_t = dict(x_ptr="*bf16", smooth_ptr="*fp32", perm_ptr="*i32", mm_ptr="*u8", q_ptr="*u8", sc_ptr="*u8", g_ptr="*fp16",
             rs_ptr="*fp32", xo_ptr="*bf16", dbg_ptr="*fp32")
for fmt in (0, 1, 2):
    base = dict(FMT=fmt, HAS_SMOOTH=True, HAS_PERM=True, HAS_OUT=True, WRITE_PACKED=True, WRITE_GRID=True,
                DEBUG=False, AMAX_BLOCK=2048, N_AMAX=2, CHUNK=1024, ROWS=1)
    ptx = _compile_sm90(_act_quant_kernel, act_t, base, 4)
    assert fmt == 2 or "div.rn.f32" in ptx
from qwc.backends.triton.kernels.act_quant import _act_row_kernel
row_t = {{k: v for k, v in act_t.items() if k != "mm_ptr"}}
ptx = _compile_sm90(_act_row_kernel, row_t, dict(FMT=0, HAS_SMOOTH=True, HAS_PERM=True, HAS_OUT=True,
                    WRITE_PACKED=True, WRITE_GRID=True, DEBUG=False, KB=1024, ROWS=1), 4)
assert "div.rn.f32" in ptx
from qwc.backends.triton.kernels.act_quant import _act_split_kernel, split_tiles
sp_t = dict(row_t, sp_ptr="*fp32", mm_ptr="*u8", amax_ptr="*fp32")
ch, nc, nw, ab = split_tiles(98, 3072, 3040)
assert nc > 1
ptx = _compile_sm90(_act_split_kernel, sp_t, dict(FMT=0, HAS_SMOOTH=True, HAS_PERM=True, HAS_OUT=True,
                    WRITE_PACKED=True, WRITE_GRID=True, DEBUG=False, CH=ch, NC=nc, AMAX_BLOCK=ab, N_AMAX=3072 // ab), nw)
assert "div.rn.f32" in ptx
ptx = _compile_sm90(_act_split_kernel, sp_t, dict(FMT=1, HAS_SMOOTH=True, HAS_PERM=True, HAS_OUT=True,
                    WRITE_PACKED=True, WRITE_GRID=False, DEBUG=False, CH=ch, NC=nc, AMAX_BLOCK=ab, N_AMAX=3072 // ab,
                    AMAX_IN=True), nw)
from qwc.backends.triton.kernels.act_quant import _row_amax_kernel
ptx = _compile_sm90(_row_amax_kernel, sp_t, dict(HAS_SMOOTH=True, HAS_PERM=True, AMAX_BLOCK=ab, N_AMAX=3072 // ab), 4)
assert "div.rn.f32" in ptx
rot_t = dict(x_ptr="*bf16", out_ptr="*fp32", hbt_ptr="*fp32", smooth_ptr="*fp32", inv_sqrt_n="fp32")
ptx = _compile_sm90(_rotate_rows_kernel, rot_t, dict(HM=12, M_PAD=16, P=256, LOGP=8, HAS_SMOOTH=True), 8)
assert "div.rn.f32" in ptx
g_t = dict(w_ptr="*u8", wsc_ptr="*u8", colscale_ptr="*fp32", asc_ptr="*u8", rowscale_ptr="*fp32", xo_ptr="*bf16",
           wo_ptr="*bf16", bias_ptr="*fp32", ws_ptr="*fp32", cnt_ptr="*i32", y_ptr="*bf16")
for a_fmt, swap, bt in ((3, False, 128), (0, True, 32)):
    c = dict(W_FMT=0, A_FMT=a_fmt, MMA_BF16=False, HAS_ROWSCALE=True, HAS_OUT=True, HAS_BIAS=True, OUT_KIND=1,
             SPLIT_K=2, EVEN_K=False, BN=128, BT=bt, BK=64 if not swap else 128, KO_BLOCK=32, DOT_F32=False,
             FAST=True, SWAP=swap)
    ptx = _compile_sm90(_qgemm_kernel, dict(g_t, a_ptr="*fp16" if a_fmt == 3 else "*u8"), c, 8 if not swap else 4)
    assert "wgmma.mma_async" in ptx and "cvt.rn.f16x2.e4m3x2" in ptx and "atom" in ptx
# every load of the main K loop (codes, block scales, activations) is an async copy of the software pipeline: none
# is awaited in the loop (a 1-2-byte scale load there, from rows of unknown alignment, stalled every K step)
c = dict(W_FMT=0, A_FMT=3, MMA_BF16=False, HAS_ROWSCALE=True, HAS_OUT=True, HAS_BIAS=False, OUT_KIND=1,
         SPLIT_K=2, EVEN_K=False, BN=64, BT=32, BK=256, KO_BLOCK=32, DOT_F32=False, FAST=True, SWAP=True)
ttgir = _compile_sm90(_qgemm_kernel, dict(g_t, a_ptr="*fp16"), c, 4, asm="ttgir")
import test_triton_kernels as tk
assert tk._NO_HINTS or _main_loop_sync_loads(ttgir) == 0, _main_loop_sync_loads(ttgir)
c = dict(HAS_OUT=True, HAS_BIAS=False, OUT_KIND=1, SPLIT_K=1, EVEN_K=True, BN=128, BT=32, BK=128, KO_BLOCK=32,
         DOT_F32=False, IMPRECISE=32)
ptx = _compile_sm90(_fp8_gemm_kernel, dict(g_t, a_ptr="*u8"), c, 4)
assert "e4m3" in ptx and "wgmma.mma_async" in ptx
print("ok")
"""
    assert "ok" in _compile_in_subprocess(code)


def test_swap_kernel_compiles_for_sm90():
    """The v5 swap kernel's structure on sm_90a (compile-only, TTGIR of the main K loop): every wgmma takes the decoded
    weight from REGISTERS (A in the dot-operand layout; no shared-memory store of the decoded tile), keeps one wgmma
    in flight (warp_group_dot_wait pendings >= 1), and loads the activation by TMA; no awaited global load in the
    loop."""
    pytest.importorskip("triton.backends.nvidia.compiler")
    code = f"""
import re, sys
sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})
from test_triton_kernels import _compile_sm90, _main_loop_sync_loads
import test_triton_kernels as tk
from qwc.backends.triton.kernels.gemm_swap import _qgemm_swap_kernel
t = dict(w_ptr="*u8", wsc_ptr="*u8", colscale_ptr="*fp32", a_ptr="*fp16", rowscale_ptr="*fp32", xo_ptr="*bf16",
         wo_ptr="*bf16", bias_ptr="*fp32", ws_ptr="*fp32", cnt_ptr="*i32", y_ptr="*bf16",
         a_desc="tensordesc<fp16[128, 128]>")
c = dict(HAS_OUT=True, HAS_BIAS=True, OUT_KIND=1, SPLIT_K=2, EVEN_K=False, BN=64, BT=128, BK=128, KO_BLOCK=32,
         DOT_F32=False, FAST=True, TMA=True, SWZ=False)
ttgir = _compile_sm90(_qgemm_swap_kernel, t, c, 4, asm="ttgir")
loop = ttgir.split("scf.for", 1)[1].split("scf.yield", 1)[0]
dots = re.findall(r"ttng.warp_group_dot [^:]*: ([^*]*) \\*", loop)
assert dots and all("dot_op<{{opIdx = 0" in d for d in dots), dots
assert "ttg.local_store" not in loop and "ttg.local_alloc" not in loop
waits = [int(p) for p in re.findall(r"warp_group_dot_wait.*?pendings = (\\d+)", loop)]
assert waits and min(waits) >= 1, waits
assert "tma" in loop, "activation tile not loaded by TMA"
assert tk._NO_HINTS or _main_loop_sync_loads(ttgir) == 0, _main_loop_sync_loads(ttgir)
# the swizzled weight copy: the packed codes come out of shared memory in 16-byte loads, not one byte at a time
ptx = _compile_sm90(_qgemm_swap_kernel, t, dict(c, SWZ=True, EVEN_K=True), 4)
assert "wgmma.mma_async" in ptx and "cvt.rn.f16x2.e4m3x2" in ptx
assert tk._NO_HINTS or "ld.shared.b8" not in ptx and "ld.shared.u8" not in ptx
print("ok")
"""
    assert "ok" in _compile_in_subprocess(code)
