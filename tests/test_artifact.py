import json
import shutil

import pytest

import qwc
from qwc.artifact import read_artifact, write_artifact
from qwc.errors import ArtifactError, CapabilityError

from helpers import compile_tiny


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    return compile_tiny(tmp_path_factory.mktemp("art"), "rtn-w4a4")


def _copy(art, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(art.path, dst)
    return dst


@pytest.mark.parametrize("rel", ["plan.json", "weights.safetensors", "graphs/action_denoise.txt"])
def test_a_changed_byte_is_named(art, tmp_path, rel):
    d = _copy(art, tmp_path)
    b = bytearray((d / rel).read_bytes())
    b[len(b) // 2] ^= 0x01
    (d / rel).write_bytes(bytes(b))
    with pytest.raises(ArtifactError, match=f"file {rel} does not match its sha256"):
        qwc.load(d)


def test_missing_and_extra_files(art, tmp_path):
    d = _copy(art, tmp_path)
    (d / "graphs" / "video_prefill.txt").unlink()
    with pytest.raises(ArtifactError, match="graphs/video_prefill.txt is missing"):
        read_artifact(d)
    d2 = tmp_path / "c2"
    shutil.copytree(art.path, d2)
    (d2 / "stray.bin").write_bytes(b"x")
    with pytest.raises(ArtifactError, match="not in the manifest.*stray.bin"):
        read_artifact(d2)
    with pytest.raises(ArtifactError, match="manifest.json is missing"):
        read_artifact(tmp_path)


def test_capability_check_names_the_layer(art, tmp_path):
    from qwc.backend import Backend, Capabilities

    class NoInt(Backend):   # the emulator runs every format; a backend without the integer formats must refuse
        name = "noint"
        capabilities = Capabilities(w_formats=("fp32", "nvfp4"), a_formats=("fp32", "nvfp4"), devices=("cpu",))
    plan = read_artifact(art.path).plan
    fqn = sorted(plan.layers)[3]
    plan.layers[fqn].w_format = "int4_g128"
    with pytest.raises(CapabilityError, match=f"cannot run {fqn}: weight format 'int4_g128'"):
        NoInt().check(plan)


def test_write_is_atomic_under_interrupt(tmp_path, monkeypatch):
    out = tmp_path / "a"
    write_artifact(out, {"plan.json": b"{}", "weights.safetensors": b"1"}, {"v": 1})
    before = (out / "manifest.json").read_bytes()
    import qwc.artifact as A
    real_dump = json.dump

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(A.json, "dump", boom)
    with pytest.raises(KeyboardInterrupt):
        write_artifact(out, {"plan.json": b"{}", "weights.safetensors": b"2"}, {"v": 2}, force=True)
    monkeypatch.setattr(A.json, "dump", real_dump)
    assert (out / "manifest.json").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a"]


def test_manifest_records_hashes(art):
    m = art.manifest
    assert m["format"] == "qwc-artifact" and m["recipe"] == "rtn-w4a4"
    assert len(m["checkpoint"]["sha256"]) == 64 and len(m["calibration"]["sha256"]) == 64
    assert set(m["files"]) == {"plan.json", "weights.safetensors", "graphs/video_prefill.txt",
                               "graphs/action_denoise.txt"}
