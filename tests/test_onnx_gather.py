"""ONNX export of embeddings and the gather / indexing forms of a vision-language backbone, run in onnxruntime against
PyTorch; and a failed export leaves no output directory behind."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from qwc.onnx import ExportError, convert_graph_module, export_onnx  # noqa: E402


class TinyVLM(nn.Module):
    """Token + position embeddings, a vision-token scatter by index, the last valid token per sequence."""

    def __init__(self, vocab=50, dim=16, seq=6):
        super().__init__()
        self.tok = nn.Embedding(vocab, dim, padding_idx=0)
        self.pos = nn.Embedding(seq, dim)
        self.head = nn.Linear(dim, dim)
        self.mix = nn.Parameter(torch.randn(vocab, dim))
        self.register_buffer("positions", torch.arange(seq))

    def forward(self, ids, image, patch_idx, last, rows):
        x = self.tok(ids) + self.pos(self.positions)                 # [B, L, D]: nn.Embedding, int64 and buffer ids
        x = x + F.embedding(ids, self.mix)                           # the functional form
        patches = image[:, patch_idx]                                # [B, P, Q, D]: a rank-2 tensor index
        x = x + patches.mean(dim=(1, 2)).unsqueeze(1)
        sel = torch.gather(x, 1, last.unsqueeze(-1).unsqueeze(-1).expand(-1, -1, x.shape[-1]))   # [B, 1, D]
        picked = x.index_select(0, rows)                              # [R, L, D]
        return self.head(sel).squeeze(1), picked[:, 0, 1:], x[0, last], image[:, patch_idx, 3]


def _run(model, args, tmp_path):
    gm = torch.fx.symbolic_trace(model)
    proto, _ = convert_graph_module(gm, args, opset=19, name="vlm")
    path = tmp_path / "vlm.onnx"
    path.write_bytes(proto.SerializeToString())
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args)}
    return sess.run(None, feeds)


def test_embedding_and_gather_forms_match_torch_in_onnxruntime(tmp_path):
    torch.manual_seed(0)
    model = TinyVLM().eval()
    g = torch.Generator().manual_seed(1)
    ids = torch.randint(0, 50, (3, 6), generator=g)
    ids[:, -1] = 0                                                   # padding tokens
    image = torch.randn(3, 10, 16, generator=g)
    patch_idx = torch.tensor([[0, 3, 9], [2, 2, -1]])               # repeats and a negative index
    last = torch.tensor([5, 2, 0])
    rows = torch.tensor([2, 0])
    args = (ids, image, patch_idx, last, rows)
    with torch.no_grad():
        ref = model(*args)
    got = _run(model, args, tmp_path)
    assert len(got) == len(ref)
    for r, o in zip(ref, got):
        assert o.shape == tuple(r.shape)
        np.testing.assert_allclose(o, r.numpy(), rtol=1e-5, atol=1e-6)
    # other inputs through the same graph: the indices are graph inputs, not constants folded at export
    args2 = (torch.randint(0, 50, (3, 6), generator=g), torch.randn(3, 10, 16, generator=g),
             torch.tensor([[1, 1, 1], [4, 5, 6]]), torch.tensor([0, 0, 5]), torch.tensor([1, 1]))
    sess_out = _run(model, args2, tmp_path)
    with torch.no_grad():
        for r, o in zip(model(*args2), sess_out):
            np.testing.assert_allclose(o, r.numpy(), rtol=1e-5, atol=1e-6)


def test_unexpressible_indexing_is_a_named_error():
    class MaxNorm(nn.Module):
        def __init__(self):
            super().__init__()
            self.e = nn.Embedding(5, 4, max_norm=1.0)

        def forward(self, i):
            return self.e(i)

    class Split(nn.Module):
        def forward(self, x, i):
            return x[:, i, :, 0]      # numpy moves the indexed dims to the front here

    with pytest.raises(ExportError, match=r"nn.Embedding with max_norm .* at e"):
        convert_graph_module(torch.fx.symbolic_trace(MaxNorm()), (torch.tensor([1, 2]),))
    with pytest.raises(ExportError, match="a tensor index and an integer index separated by a slice"):
        convert_graph_module(torch.fx.symbolic_trace(Split()), (torch.randn(2, 3, 4, 5), torch.tensor([0, 2])))


def test_a_failed_export_leaves_nothing_behind(tmp_path, monkeypatch):
    from helpers import compile_tiny
    import qwc.onnx.export as ex
    art = compile_tiny(tmp_path, "fp16", arch="fastwam", calib_size=2)

    def boom(*a, **k):
        raise ExportError("no ONNX converter for this node (injected)")
    monkeypatch.setattr(ex, "convert_graph_module", boom)
    out = tmp_path / "art-onnx"
    with pytest.raises(ExportError, match="injected"):
        export_onnx(art.path, out=out)
    assert not out.exists()
    with pytest.raises(ExportError, match="injected"):
        export_onnx(art.path)       # the default DIR-onnx next to the artifact
    assert not (art.path.parent / f"{art.path.name}-onnx").exists()
