"""Catalogue, loader consistency: a well-sealed artifact (hashes recomputed, so the integrity checks pass) whose tensors
or plan disagree with each other or with the arch is refused by `qwc.load` before any model is built, naming the
tensor / Linear / field; the bytes hashed are the bytes used; unknown keyword arguments are refused."""
from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

import qwc
from helpers import compile_tiny
from reliability_util import assert_fails, reseal

from qwc.artifact import read_artifact
from qwc.errors import ArtifactError, QwcError

FQN = "mot.mixtures.action.blocks.1.ffn.0"      # a Linear with a bias (64 -> 128 in the tiny Fast-WAM)


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    # reorder: the layers carry a stored permutation (perm) beside the NVFP4 codes and scales
    return compile_tiny(tmp_path_factory.mktemp("loader"), "rtn-w4a4", calib_size=2,
                        pipeline="assign_formats{w=nvfp4,a=nvfp4},reorder{fraction=0.0625}")


@pytest.fixture
def copy(art, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(art.path, d)
    return d


def _edit_tensors(d, fn):
    w = d / "weights.safetensors"
    t = st_load(w.read_bytes())
    fn(t)
    w.write_bytes(st_save(t))
    reseal(d)


def _edit_plan(d, fn):
    p = json.loads((d / "plan.json").read_text())
    fn(p)
    (d / "plan.json").write_text(json.dumps(p, indent=1, sort_keys=True))
    reseal(d)


def _load_fails(d, needle, exc=ArtifactError):
    with pytest.raises(exc) as info:
        qwc.load(d)
    assert needle in str(info.value), str(info.value)


def _dup_perm(t):
    p = t[f"{FQN}.perm"].clone()
    p[1] = p[0]
    t[f"{FQN}.perm"] = p


def _range_perm(t):
    p = t[f"{FQN}.perm"].clone()
    p[0] = 10 ** 6
    t[f"{FQN}.perm"] = p


def _scale(value):
    def f(t):
        s = t[f"{FQN}.weight_global_scale"].clone()
        s.fill_(value)
        t[f"{FQN}.weight_global_scale"] = s
    return f


@pytest.mark.parametrize("case, fn, needle", [
    ("bias of the wrong shape (would broadcast)", lambda t: t.__setitem__(f"{FQN}.bias", t[f"{FQN}.bias"][:1].clone()),
     f"{FQN}.bias (Linear {FQN}) has shape (1,), expected (128,)"),
    ("int64 weight of a model tensor", lambda t: t.__setitem__("proprio_encoder.weight",
                                                               t["proprio_encoder.weight"].round().long()),
     "proprio_encoder.weight has dtype torch.int64, expected torch.float32 (never cast on load)"),
    ("perm with a duplicate index", _dup_perm, f"{FQN}.perm (Linear {FQN}) is not a permutation of [0, 64): "
                                               f"0 index(es) out of range, 1 repeated"),
    ("perm out of range", _range_perm, "is not a permutation of [0, 64): 1 index(es) out of range, 0 repeated"),
    ("NaN scale", _scale(float("nan")), f"{FQN}.weight_global_scale (Linear {FQN}) holds NaN or Inf"),
    ("Inf scale", _scale(float("inf")), f"{FQN}.weight_global_scale (Linear {FQN}) holds NaN or Inf"),
    ("zero scale", _scale(0.0), f"{FQN}.weight_global_scale (Linear {FQN}): scales must be positive"),
    ("negative scale", _scale(-1.0), "scales must be positive, found -1"),
])
def test_tensors_that_do_not_match_the_plan(copy, case, fn, needle):
    _edit_tensors(copy, fn)
    assert read_artifact(copy)      # well-sealed: the check under test is the loader's
    _load_fails(copy, needle)


@pytest.mark.parametrize("case, fn, needle", [
    ("unknown Linear in the bypass list", lambda p: p["bypass"].append("mot.nowhere"),
     "plan bypass list names Linears the fastwam/tiny model does not have: ['mot.nowhere']"),
    ("a Linear dropped from the bypass list", lambda p: p["bypass"].remove("proprio_encoder"),
     "Linears neither planned nor in the bypass list (they would run unchecked): ['proprio_encoder']"),
    ("bogus mode", lambda p: p["layers"][FQN].__setitem__("modes", ["teleport"]),
     f"plan layer {FQN}: modes ['teleport'] are not modes of fastwam"),
    ("mode of another stream", lambda p: p["layers"][FQN].__setitem__("modes", ["video_prefill"]),
     f"plan layer {FQN}: stream 'action' / modes ['video_prefill'] differ from the arch's declaration"),
    ("bogus stream", lambda p: p["layers"][FQN].__setitem__("stream", "audio"),
     f"plan layer {FQN}: stream 'audio'"),
    ("schedule of an undeclared stream", lambda p: p["schedules"].__setitem__(
        "audio", {"stream": "audio", "steps": 3, "protected_steps": [], "protected_format": None, "method": "none",
                  "evidence": {}}), "plan schedule 'audio' is not a stream of fastwam"),
    ("10^8 schedule steps", lambda p: p["schedules"]["action"].__setitem__("steps", 10 ** 8),
     "plan schedule 'action' has 100000000 steps, the fastwam/tiny sampler runs 10"),
])
def test_plans_that_do_not_match_the_arch(copy, case, fn, needle):
    _edit_plan(copy, fn)
    _load_fails(copy, needle)


def test_plan_naming_another_config_is_refused_before_building_it(copy, monkeypatch):
    """`config: full` (a 6B-parameter Fast-WAM) in plan and manifest: refused on a meta-device build, no real model is
    ever built (arch.build is called only with device='meta')."""
    _edit_plan(copy, lambda p: p.__setitem__("config", "full"))
    reseal(copy, lambda m: m.__setitem__("config", "full"))
    from qwc.plugins import registry
    plugin = registry().arch("fastwam")
    devices = []
    real_build = type(plugin).build
    monkeypatch.setattr(type(plugin), "build", lambda self, config, device="cpu", seed=0:
                        devices.append((config, str(device))) or real_build(self, config, device, seed))
    _load_fails(copy, "plan layer mot.mixtures.action.blocks.0.cross_attn.k (64->128) does not match the model's "
                      "Linear (1024->3072)")
    assert devices == [("full", "meta")], devices


def test_plan_and_manifest_disagree_on_the_config(copy, capsys):
    _edit_plan(copy, lambda p: p.__setitem__("config", "full"))
    assert_fails(capsys, ["inspect", copy], "manifest config 'tiny' differs from plan.json's 'full'")


def test_plan_without_descriptors(copy, capsys):
    """`qwc inspect` printed from the descriptors and raised a KeyError on a plan without them."""
    _edit_plan(copy, lambda p: p.pop("descriptors"))
    assert_fails(capsys, ["inspect", copy], "plan.json descriptors lack linears, avg_weight_bits_by_count")
    with pytest.raises(ArtifactError, match="descriptors lack"):
        qwc.load(copy)


def test_manifest_schema_version_zero(copy, capsys):
    reseal(copy, lambda m: m.__setitem__("schema_version", 0))
    assert_fails(capsys, ["inspect", copy], "schema_version 0 is not readable by this qwc (1): below the first "
                                            "schema version 1")


def test_safetensors_header_claiming_more_bytes_than_the_file(copy):
    w = copy / "weights.safetensors"
    b = w.read_bytes()
    n = int.from_bytes(b[:8], "little")
    header = json.loads(b[8:8 + n])
    key = sorted(k for k in header if k != "__metadata__")[-1]
    start, end = header[key]["data_offsets"]
    header[key]["data_offsets"] = [start, end + 10 ** 6]
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    w.write_bytes(len(h).to_bytes(8, "little") + h + b[8 + n:])
    reseal(copy)
    _load_fails(copy, "weights.safetensors cannot be parsed")


def test_the_bytes_hashed_are_the_bytes_used(copy):
    """Swapping a file between the hash check and its use cannot feed unverified bytes: plan.json and the graphs are
    read once (the bytes hashed are the bytes parsed); weights.safetensors is hashed again on the read it is parsed
    from, against the manifest that was verified."""
    art = read_artifact(copy)
    w = copy / "weights.safetensors"
    t = st_load(w.read_bytes())
    t[f"{FQN}.bias"] = torch.full_like(t[f"{FQN}.bias"], 7.0)
    w.write_bytes(st_save(t))                 # swapped on disk, the manifest left as verified
    with pytest.raises(ArtifactError, match="file weights.safetensors changed after the artifact was read"):
        qwc.load(art)
    (copy / "graphs" / "action_denoise.txt").write_text("swapped")
    assert art.graph("action_denoise") != "swapped" and art.plan.layers[FQN].fqn == FQN


def test_an_unknown_keyword_is_refused(art):
    with pytest.raises(QwcError, match=r"backend 'emulator' takes no keyword argument\(s\) 'bogus_kw'"):
        qwc.load(art.path, bogus_kw=1)
