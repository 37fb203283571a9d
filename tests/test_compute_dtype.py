"""Issue 23, no fp32 copy of the model: a bf16 checkpoint compiles in its storage dtype (qwc.compute casts one
Linear's weight per call), with the artifact of the model cast whole to fp32, and the memory estimate describes it."""
from __future__ import annotations

import importlib.util
import weakref
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

import qwc
import qwc.compiler
from qwc.compute import fp32_forwards, storage_linears
from qwc.errors import QwcError
from qwc.plugins import registry

ROOT = Path(__file__).resolve().parents[1]
CKPT = {"fastwam": "fastwam_tiny_bf16.pt", "lingbot_va": "lingbot_tiny_bf16"}


@pytest.fixture(scope="module")
def bf16_checkpoints(tmp_path_factory):
    spec = importlib.util.spec_from_file_location("make_synthetic_checkpoint",
                                                  ROOT / "scripts" / "make_synthetic_checkpoint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = tmp_path_factory.mktemp("bf16")
    threads = torch.get_num_threads()
    try:
        for arch, name in CKPT.items():
            mod.make(arch, "tiny", str(d / name))
    finally:
        torch.set_num_threads(threads)
    return {arch: str(d / name) for arch, name in CKPT.items()}


class WeightCopies(TorchDispatchMode):
    """The peak bytes alive at once (by storage) of the fp32 copies cast from bf16 tensors shaped like one of
    ``shapes`` (the Linear weights): every fp32 copy of a bf16 weight, whoever makes it."""

    def __init__(self, shapes):
        super().__init__()
        self.shapes, self.alive, self.peak, self.refs = set(shapes), 0, 0, {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        src = args[0] if args else None
        if not (isinstance(src, torch.Tensor) and src.dtype == torch.bfloat16 and tuple(src.shape) in self.shapes):
            return out
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor) and t.dtype == torch.float32 and tuple(t.shape) in self.shapes:
                key = t.untyped_storage().data_ptr()
                if key not in self.refs:
                    self.refs[key] = 0
                    self.alive += t.untyped_storage().nbytes()
                    self.peak = max(self.peak, self.alive)
                self.refs[key] += 1
                weakref.finalize(t, self._release, key, t.untyped_storage().nbytes())
        return out

    def _release(self, key, nbytes):
        self.refs[key] -= 1
        if self.refs[key] == 0:
            del self.refs[key]
            self.alive -= nbytes


def _files(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


@pytest.mark.parametrize("arch", ["fastwam", "lingbot_va"])
def test_bf16_checkpoint_compiles_without_an_fp32_model(arch, bf16_checkpoints, tmp_path, monkeypatch):
    """rtn-w4a4 of a bf16 checkpoint: never more than a few Linears' fp32 weights alive (the old path held the
    whole model in fp32), and the artifact is byte for byte the one of the model cast whole to fp32 first."""
    plugin = registry().arch(arch)
    meta = plugin.build("tiny", device="meta")
    lin = [m.weight for m in meta.modules() if isinstance(m, torch.nn.Linear)]
    shapes = {tuple(w.shape) for w in lin}
    total = sum(4 * w.numel() for w in lin)
    largest = max(4 * w.numel() for w in lin)
    widest = max(4 * s.in_features * s.out_features for s in plugin.candidate_linears(meta))
    kw = dict(arch=arch, config="tiny", checkpoint=bf16_checkpoints[arch], recipe="rtn-w4a4", calib_size=2,
              progress=False, threads=1, device="cpu")
    seen = []
    init_state = qwc.compiler.init_state

    def spy(arch_, model, *a, **k):     # what the passes get: the model and the layer weights
        st = init_state(arch_, model, *a, **k)
        held = [m.weight for m in model.modules() if isinstance(m, torch.nn.Linear)]
        seen.append((sum(4 * w.numel() for w in held if w.dtype == torch.float32),
                     sum(4 * lw.weight.numel() for lw in st.weights.values() if lw.weight.dtype == torch.float32)))
        return st
    monkeypatch.setattr(qwc.compiler, "init_state", spy)
    with WeightCopies(shapes) as new:
        art = qwc.compile(out=tmp_path / "new", **kw)
    load = plugin.load

    def load_fp32(*a, **k):      # the path before issue 23: the model cast whole to fp32 after loading
        return load(*a, **k).float()
    monkeypatch.setattr(plugin, "load", load_fp32)
    qwc.compile(out=tmp_path / "old", **kw)
    assert seen[1][0] == total and seen[1][1] > total / 2       # the old path: an fp32 model and fp32 layer weights
    assert seen[0] == (0, 0)                    # no fp32 Linear weight in the model or the passes' layer weights
    assert 0 < new.peak <= 2 * largest          # fp32 copies: one Linear at a time (a call's, the lowering's)
    assert _files(tmp_path / "new") == _files(tmp_path / "old")
    # the estimate describes this compile: the model as held (bf16 Linear weights, the rest fp32), no working
    # copies (assign_formats keeps the weights), one Linear's fp32 copy per call, the lowering's transients above
    # the measured fp32 weight copies
    parts = art.manifest["memory_estimate"]["parts"]
    loaded = fp32_forwards(load(bf16_checkpoints[arch], "tiny"))
    assert storage_linears(loaded) and all(m.weight.dtype == torch.bfloat16 for m in loaded.modules()
                                           if isinstance(m, torch.nn.Linear))
    assert parts["model"] == sum(t.numel() * t.element_size() for t in [*loaded.parameters(), *loaded.buffers()])
    assert parts["working"] == 0 and parts["compute"] == largest and parts["lowering"] >= new.peak
    assert parts["graphs"] == widest           # traced on the meta device, one Linear decoded at a time
    assert art.manifest["compilation"]["graphs_traced_on"] == "meta"


def test_fp32_forwards_equal_the_fp32_model_and_leave_fp32_models_alone():
    p = registry().arch("fastwam")
    torch.manual_seed(0)
    fp = p.build("tiny", seed=0)
    assert fp32_forwards(fp) is fp and storage_linears(fp) == []
    half = p.build("tiny", seed=0).to(torch.bfloat16)
    ref = p.build("tiny", seed=0).to(torch.bfloat16).float()      # the bf16 values, cast whole
    fp32_forwards(half)
    lin = [m for m in half.modules() if isinstance(m, torch.nn.Linear)]
    assert lin and all(m.weight.dtype == torch.bfloat16 and m.bias is None or m.bias.dtype == torch.float32
                       for m in lin)
    assert all(t.dtype == torch.float32 for n, t in half.named_parameters() if not n.endswith("weight")
               or not isinstance(half.get_submodule(n.rsplit(".", 1)[0]), torch.nn.Linear))
    x = torch.randn(3, lin[0].in_features)
    name = next(n for n, m in half.named_modules() if m is lin[0])
    assert torch.equal(lin[0](x), ref.get_submodule(name)(x))


def test_a_linear_subclass_in_bf16_is_refused():
    class Odd(torch.nn.Linear):
        def forward(self, x):
            return super().forward(x) * 2

    m = torch.nn.Sequential(torch.nn.LayerNorm(4), Odd(4, 4)).to(torch.bfloat16)
    with pytest.raises(QwcError, match="Odd"):
        fp32_forwards(m)
