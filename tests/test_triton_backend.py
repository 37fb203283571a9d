"""TritonBackend / TritonLinear against the emulator backend.

CPU (CI): everything runs in Triton's interpreter (TRITON_INTERPRET=1, set by qwc.backends.triton.kernels when no CUDA
exists). With CUDA the layer-level checks run on the GPU as well (the module is loaded onto the device).
"""
import pytest
import torch

from qwc import runtime
from qwc.backends.emulator.linear import EmulatedLinear
from qwc.backends.triton import TritonBackend, TritonLinear
from qwc.backends.triton import kernels as K
from qwc.errors import CapabilityError, QwcError
from qwc.lowering import decode_layer, lower_layer, padded
from qwc.pipeline import LayerWeights
from qwc.plan import LayerPlan, QuantPlan, StreamSchedule

CUDA = torch.cuda.is_available() and not K.INTERPRET
DEV = "cuda" if CUDA else "cpu"
RTOL = 1e-5     # layer level: only the fp32 accumulation order differs from the emulator
# ... except W8A8 on the FP8 tensor cores (sm_89+): they accumulate each 32-deep k-step with ~13-14 significant bits
# before the fp32 promotion (tests/test_triton_kernels.py derives and measures it: 7-9e-5 on an H100)
FP8_MMA_RTOL = 2.0 ** -12


def rtol_for(w_fmt, a_fmt):
    fp8_mma = CUDA and w_fmt == a_fmt == "fp8_e4m3" and torch.cuda.get_device_capability() >= (8, 9)
    return FP8_MMA_RTOL if fp8_mma else RTOL

_gen = torch.Generator().manual_seed(99)


def make_plan(layers, protected=(0,)):
    plan = QuantPlan(arch="fastwam", config="tiny", recipe="test", pipeline=[])
    for lp in layers:
        plan.layers[lp.fqn] = lp
    plan.schedules["action"] = StreamSchedule(stream="action", steps=4, protected_steps=list(protected),
                                              protected_format="fp8_e4m3")
    plan.validate()
    return plan


def make_layer(fqn, K_in=256, N=48, k=16, w="nvfp4", a="nvfp4", prot="fp8_e4m3", rot=True, smooth=True, perm=True):
    lp = LayerPlan(fqn=fqn, stream="action", in_features=K_in, out_features=N, modes=["action_denoise"],
                   w_format=w, a_format=a, a_format_protected=prot, rotation="hadamard" if rot else None,
                   smoothing=smooth, outlier_channels=k, permuted=perm)
    W = torch.randn(N, K_in, generator=_gen) * 0.05
    lw = LayerWeights(W, torch.randn(N, generator=_gen),
                      smooth=(torch.rand(K_in, generator=_gen) + 0.5) if smooth else None,
                      perm=torch.randperm(K_in, generator=_gen) if perm else None)
    tensors = lower_layer(lp, lw)
    return lp, tensors


def parts_of(lp, tensors):
    return {key.rsplit(".", 1)[1]: t for key, t in tensors.items() if key.startswith(lp.fqn + ".")}


def rel(a, b):
    return ((a.float().cpu() - b.float().cpu()).norm() / b.float().cpu().norm()).item()


@pytest.mark.parametrize("w,a,prot,rot,k", [
    ("nvfp4", "nvfp4", "fp8_e4m3", True, 16),      # every feature: rotation, smoothing, permutation, outliers, schedule
    ("nvfp4", "nvfp4", "bf16", False, 0),
    ("fp8_e4m3", "fp8_e4m3", "nvfp4", True, 16),   # (the emulator cannot pad fp8 weights for nvfp4: k = 16)
])
def test_layer_matches_emulator_per_step(w, a, prot, rot, k):
    lp, tensors = make_layer("blk.q", w=w, a=a, prot=prot, rot=rot, k=k)
    plan = make_plan([lp])
    emu = EmulatedLinear(lp, plan, decode_layer(lp, tensors))
    tri = TritonLinear(lp, plan, parts_of(lp, tensors), DEV)
    assert tri.describe().startswith("TritonLinear 256->48")
    for step in (0, 1, 2):                      # step 0 is protected: the schedule switches the activation format
        x = torch.randn(2, 3, 256, generator=_gen)
        with runtime.step_context("action_denoise", "action", step):
            ref = emu(x)
            y = tri(x.to(DEV))
        assert y.shape == ref.shape and y.dtype == x.dtype
        assert torch.isfinite(y).all()
        a_step = prot if step == 0 else a          # make_plan protects step 0
        assert rel(y, ref) <= rtol_for(w, a_step), (step, rel(y, ref))
    with pytest.raises(QwcError, match="outside a step context"):
        tri(torch.randn(3, 256).to(DEV))


def test_layer_bf16_io_and_packed_storage():
    lp, tensors = make_layer("blk.o", prot=None, rot=False)
    plan = make_plan([lp])
    tri = TritonLinear(lp, plan, parts_of(lp, tensors), DEV).to(torch.bfloat16)
    # 4-bit weights stay 4-bit: [N, Kp/2] bytes + e4m3 scales; model.to(dtype) leaves every buffer's dtype alone
    assert tri.weight_packed.dtype == torch.uint8 and tri.weight_packed.shape == (48, padded(240) // 2)
    assert tri.weight_scale_bits.shape == (48, padded(240) // 16)
    assert tri.colscale.dtype == torch.float32 and tri.smooth.dtype == torch.float32 and tri.perm.dtype == torch.int32
    emu = EmulatedLinear(lp, plan, decode_layer(lp, tensors))
    x = torch.randn(5, 256, generator=_gen).to(torch.bfloat16)
    y = tri(x.to(DEV))
    ref = emu(x.float())
    assert y.dtype == torch.bfloat16
    assert ((y.float().cpu() - ref).abs() <= ref.abs() * 2.0 ** -8 + 1e-30).all()


def test_check_names_the_layer():
    be = TritonBackend()
    lp, _ = make_layer("mot.blocks.3.ffn.0", a="int8", prot=None)
    with pytest.raises(CapabilityError, match=r"mot\.blocks\.3\.ffn\.0"):
        be.check(make_plan([lp]))
    lp, _ = make_layer("mot.blocks.4.q", a="fp32", prot=None)
    with pytest.raises(CapabilityError, match=r"mot\.blocks\.4\.q.*'nvfp4' with activation format 'fp32'"):
        be.check(make_plan([lp]))
    lp, _ = make_layer("mot.blocks.5.k", a="nvfp4", prot="int4_g128")
    with pytest.raises(CapabilityError, match=r"mot\.blocks\.5\.k"):
        be.check(make_plan([lp]))
    lp, _ = make_layer("mot.blocks.6.v", prot=None)
    lp.low_rank = 8
    with pytest.raises(CapabilityError, match=r"mot\.blocks\.6\.v.*low-rank"):
        be.check(make_plan([lp]))
    lp, _ = make_layer("ok", rot=True)
    be.check(make_plan([lp]))


def test_plugin_registers_backend():
    from qwc.backends.triton import plugin
    from qwc.plugins import build_registry
    reg = build_registry(extra_plugins=[(plugin, "qwc-triton-test")])
    assert "triton" in reg.names("backend")
    assert isinstance(reg.backend("triton"), TritonBackend)


@pytest.fixture(scope="module")
def tiny_artifact(tmp_path_factory):
    import qwc.compiler as c
    out = tmp_path_factory.mktemp("art") / "tiny"
    return c.compile(arch="fastwam", config="tiny", recipe="rtn-w4a4", out=out, progress=False, calib_size=2)


def test_load_artifact_matches_emulator(tiny_artifact):
    from qwc.plugins import registry
    art = tiny_artifact
    emu = registry().backend("emulator").load(art)
    tri = TritonBackend().load(art, device=DEV)
    n_tri = sum(isinstance(m, TritonLinear) for m in tri.modules())
    assert n_tri == len(art.plan.layers)
    arch = registry().arch(art.plan.arch)
    latent, context, proprio = arch.example_inputs(emu, "video_prefill")
    with torch.no_grad(), runtime.step_context("video_prefill", "video", 0):
        ref = emu.video_prefill(latent, context, proprio)
        out = tri.video_prefill(latent.to(DEV), context.to(DEV), proprio.to(DEV))
    flat_r = [t for t in torch.utils._pytree.tree_leaves(ref) if isinstance(t, torch.Tensor)]
    flat_o = [t for t in torch.utils._pytree.tree_leaves(out) if isinstance(t, torch.Tensor)]
    assert len(flat_r) == len(flat_o)
    # Quantized layers are chained: a ~1e-7 difference in one GEMM can move a value across a rounding boundary of the
    # next layer's quantizer, so whole-model outputs are compared at 1e-3 (measured on the CPU: ~2e-7).
    errs = [rel(o, r) for o, r in zip(flat_o, flat_r) if r.float().norm() > 0]
    print("model-level relative errors", errs)
    assert max(errs) < 1e-3, errs


def test_swizzled_codes_replace_the_stored_ones_and_match_the_emulator():
    """A Linear whose activations are always NVFP4 keeps its packed codes in the swap kernel's swizzled order instead
    of the stored one (CUDA does it at load; here explicitly, in the interpreter): the same bytes reordered, no second
    copy, the emulator's result through GemmConfig(kernel="swap", swz=True), a clear refusal of any other kernel, and
    the stored layout back when the module leaves the GPU."""
    lp, tensors = make_layer("blk.k", K_in=512, N=64, k=16, prot=None, rot=False)
    plan = make_plan([lp])
    emu = EmulatedLinear(lp, plan, decode_layer(lp, tensors))
    tri = TritonLinear(lp, plan, parts_of(lp, tensors), "cpu" if not CUDA else DEV)
    stored = parts_of(lp, tensors)["weight_packed"]
    if not tri.swizzled:
        tri.swizzle_codes()
    assert tri.swizzled and tri.weight_packed.shape == (64, K.swz_rows(padded(496)))      # 248 -> 256 bytes a row
    assert torch.equal(K.unswizzle_packed(tri.weight_packed.cpu(), stored.shape[1]), stored)
    assert not torch.equal(tri.weight_packed.cpu()[:, :stored.shape[1]], stored)
    x = torch.randn(20, 512, generator=_gen)
    tri.gemm_config = K.swap_config(20, 64, padded(496))
    y = tri(x.to(tri.weight_packed.device))
    assert tri.qweight().swz is None or tri.qweight().swz.data_ptr() == tri.weight_packed.data_ptr()   # one copy
    assert rel(y, emu(x)) <= RTOL
    tri.gemm_config = K.GemmConfig(BN=64, BT=32, BK=128)
    with pytest.raises(ValueError, match="swizzled codes"):
        tri(x.to(tri.weight_packed.device))
    back = tri.to("cpu")
    assert not back.swizzled and torch.equal(back.weight_packed, stored)
