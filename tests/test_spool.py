"""qwc.spool: lowered tensors spooled to an anonymous file and weights.safetensors streamed from it, byte for byte
what safetensors.torch.save writes."""
from __future__ import annotations

import hashlib
import io

import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from qwc.artifact import FORMAT_NAME, read_artifact, write_artifact
from qwc.errors import ArtifactError
from qwc.spool import TensorSpool


def _bytes(t: torch.Tensor) -> torch.Tensor:
    return t.reshape(-1).view(torch.uint8)


def _mixed() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    t = {
        "b.weight_packed": torch.randint(0, 255, (7, 8), generator=g, dtype=torch.uint8),
        "b.weight_scale": torch.rand(7, 1, generator=g).to(torch.float8_e4m3fn),
        "b.weight_global_scale": torch.tensor(0.25),
        "a.weight": torch.randn(3, 5, generator=g).to(torch.bfloat16),
        "a.perm": torch.randperm(5, generator=g),
        "a.bias": torch.randn(3, generator=g),
        "c.empty": torch.zeros(0, 4),
        "c.int8": torch.randint(-128, 127, (2, 3), generator=g, dtype=torch.int8),
        "c.half": torch.randn(4, generator=g).half(),
        "z": torch.randn(2, 2, generator=g).double(),
    }
    t.update({f"m.{i}.w": torch.randn(i + 1, generator=g) for i in range(12)})
    return t


def test_streamed_bytes_equal_safetensors_save(tmp_path):
    tensors = _mixed()
    with TensorSpool(tmp_path) as sp:
        for k in reversed(list(tensors)):    # spool order is not the file's order
            sp.add(k, tensors[k])
        for meta in ({"format": FORMAT_NAME}, None):
            streamed = sp.safetensors(meta)
            f = io.BytesIO()
            digest = streamed.write_to(f)
            want = st_save({k: tensors[k] for k in sorted(tensors)}, metadata=meta)
            assert f.getvalue() == want and digest == hashlib.sha256(want).hexdigest()
        for k, v in tensors.items():        # read back: same dtype, shape, bytes
            r = sp[k]
            assert r.dtype == v.dtype and r.shape == v.shape
            assert torch.equal(_bytes(r), _bytes(v))
        assert set(sp) == set(tensors) and len(sp) == len(tensors) and sp.spec("a.weight")[0] == torch.bfloat16
        with pytest.raises(ArtifactError, match="produced twice"):
            sp.add("a.bias", tensors["a.bias"])
    assert list(tmp_path.iterdir()) == []        # an anonymous file: nothing left in the directory


def test_write_artifact_streams_a_spooled_file(tmp_path):
    tensors = _mixed()
    with TensorSpool(tmp_path) as sp:
        sp.update(tensors)
        from qwc.plan import QuantPlan
        plan = QuantPlan(arch="fastwam", config="tiny", recipe="x", pipeline=[], seed=0)
        plan.descriptors = {k: 0 for k in ("linears", "avg_weight_bits_by_count", "avg_activation_bits_by_count",
                                           "avg_weight_bits_by_params_incl_outliers", "candidate_params",
                                           "weight_bytes_quantized", "weight_bytes_bf16")}
        out = tmp_path / "art"
        write_artifact(out, {"plan.json": plan.to_json().encode(),
                             "weights.safetensors": sp.safetensors({"format": FORMAT_NAME})},
                       {"arch": "fastwam", "config": "tiny"})
    art = read_artifact(out)      # every file's sha256 checked against the manifest
    got = art.tensors()
    assert set(got) == set(tensors) and all(torch.equal(_bytes(got[k]), _bytes(tensors[k])) for k in tensors)


def test_compiled_weights_are_safetensors_save_bytes(tmp_path):
    """A real compile's weights.safetensors is exactly what safetensors.torch.save writes for its tensors."""
    import qwc
    art = qwc.compile(config="tiny", recipe="rtn-w4a4", calib_size=2, out=tmp_path / "a", progress=False, threads=1)
    data = (art.path / "weights.safetensors").read_bytes()
    tensors = st_load(data)
    assert st_save({k: tensors[k] for k in sorted(tensors)}, metadata={"format": FORMAT_NAME}) == data
    assert [p.name for p in tmp_path.iterdir()] == ["a"]      # no spool or temporary file left beside it
