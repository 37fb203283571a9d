"""Catalogue, artifacts: plan.json schema violations, a newer schema version, a changed byte or a missing file anywhere,
and a plan a backend cannot run. `qwc inspect` exits 2 naming the file / field; `qwc.load` raises the same error;
the artifact on disk is never modified by reading it."""
from __future__ import annotations

import json
import shutil
import types

import pytest

import qwc
from helpers import compile_tiny
from reliability_util import assert_fails, assert_no_partial, reseal, tree

from qwc.artifact import read_artifact
from qwc.backend import Backend, Capabilities
from qwc.errors import ArtifactError, CapabilityError, PlanError, QwcError
from qwc.plugins import build_registry, hookimpl


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    return compile_tiny(tmp_path_factory.mktemp("art"), "rtn-w4a4", calib_size=2)


@pytest.fixture
def copy(art, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(art.path, d)
    return d


def _inspect_fails(capsys, d, *needles, exc=QwcError):
    before = tree(d)
    assert_fails(capsys, ["inspect", d], *needles)
    with pytest.raises(exc):
        qwc.load(d)
    assert tree(d) == before


def _edit_plan(d, fn):
    p = json.loads((d / "plan.json").read_text())
    fn(p)
    (d / "plan.json").write_text(json.dumps(p, indent=1, sort_keys=True))
    reseal(d)


def _layer(p, i=0):
    return p["layers"][sorted(p["layers"])[i]]


# ------------------------------------------------------------------------------------------ plan.json schema

@pytest.mark.parametrize("case, fn, needle", [
    ("unknown top field", lambda p: p.__setitem__("speed", "fast"), "plan: unknown field(s) ['speed']"),
    ("unknown layer field", lambda p: _layer(p).__setitem__("bits", 3), "unknown field(s) ['bits']"),
    ("missing field", lambda p: _layer(p).pop("stream"), "missing field(s) ['stream']"),
    ("wrong type", lambda p: _layer(p).__setitem__("in_features", "128"), ".in_features: expected int, got str"),
    ("bool for int", lambda p: _layer(p).__setitem__("outlier_channels", True), ".outlier_channels: expected int"),
    ("unknown format", lambda p: _layer(p).__setitem__("w_format", "nvfp5"), ".w_format: unknown format 'nvfp5'"),
    ("outliers out of range", lambda p: _layer(p).__setitem__("outlier_channels", 10 ** 6),
     ".outlier_channels 1000000 outside [0, 64)"),
    ("dangling group", lambda p: _layer(p).__setitem__("group", "nowhere"), ".group 'nowhere' is not a group"),
    ("protected step >= T", lambda p: p["schedules"]["action"].__setitem__("protected_steps", [10]),
     "schedules['action'].protected_steps [10] must be distinct steps in [0, 10)"),
    ("non-finite evidence", lambda p: p["descriptors"].__setitem__("x", float("nan")), "descriptors.x: non-finite"),
    ("not an object", lambda p: p.__setitem__("layers", []), "plan.layers: expected an object, got list"),
])
def test_plan_schema_violation(copy, capsys, case, fn, needle):
    _edit_plan(copy, fn)
    _inspect_fails(capsys, copy, needle, exc=PlanError)


def test_plan_not_json_and_nested_too_deeply(copy, capsys):
    (copy / "plan.json").write_bytes(b"\xff\xfe{")
    reseal(copy)
    _inspect_fails(capsys, copy, "plan.json is not valid JSON", exc=PlanError)
    (copy / "plan.json").write_text("[" * 100_000 + "]" * 100_000)
    reseal(copy)
    _inspect_fails(capsys, copy, "plan.json is not valid JSON: RecursionError", exc=PlanError)


def test_newer_plan_schema_version(copy, capsys):
    _edit_plan(copy, lambda p: p.__setitem__("schema_version", 2))
    _inspect_fails(capsys, copy, "plan schema_version 2 is newer than this qwc (1); upgrade qwc", exc=PlanError)


def test_newer_manifest_schema_version(copy, capsys):
    reseal(copy, lambda m: m.__setitem__("schema_version", 2))
    _inspect_fails(capsys, copy, "schema_version 2 is not readable by this qwc (1)", exc=ArtifactError)


# ------------------------------------------------------------------------------------------ bytes and files

FILES = ["plan.json", "weights.safetensors", "graphs/video_prefill.txt", "graphs/action_denoise.txt"]


@pytest.mark.parametrize("rel", FILES)
@pytest.mark.parametrize("where", [0.0, 0.5, 1.0])
def test_a_changed_byte_in_any_file(copy, capsys, rel, where):
    f = copy / rel
    b = bytearray(f.read_bytes())
    b[min(int(where * len(b)), len(b) - 1)] ^= 0x04
    f.write_bytes(bytes(b))
    _inspect_fails(capsys, copy, f"file {rel} does not match its sha256", exc=ArtifactError)


@pytest.mark.parametrize("edit", ["recipe", "seed", "file hash"])
def test_a_changed_byte_in_the_manifest(copy, capsys, edit):
    """manifest.json carries its own digest, so a change to what it says (not only to the files it lists) is
    caught: before, a flipped recipe name or seed in the manifest loaded silently."""
    m = copy / "manifest.json"
    text = m.read_text()
    if edit == "recipe":
        text = text.replace('"recipe": "rtn-w4a4"', '"recipe": "rtn-w4a5"')
    elif edit == "seed":
        text = text.replace('"seed": 42', '"seed": 43')
    else:
        man = json.loads(text)
        h = man["files"]["plan.json"]
        text = text.replace(h, h[:-1] + ("0" if h[-1] != "0" else "1"))
    assert text != m.read_text()
    m.write_text(text)
    _inspect_fails(capsys, copy, "manifest.json: the manifest does not match its manifest_sha256", exc=ArtifactError)


@pytest.mark.parametrize("rel", FILES + ["manifest.json"])
def test_a_missing_file(copy, capsys, rel):
    (copy / rel).unlink()
    needle = "manifest.json is missing" if rel == "manifest.json" else f"file {rel} is missing"
    _inspect_fails(capsys, copy, needle, exc=ArtifactError)


def test_a_file_not_in_the_manifest_and_an_entry_outside_the_artifact(copy, capsys, tmp_path):
    (copy / "graphs" / "extra.txt").write_text("x")
    _inspect_fails(capsys, copy, "files not in the manifest: ['graphs/extra.txt']", exc=ArtifactError)
    (copy / "graphs" / "extra.txt").unlink()
    (tmp_path / "outside.txt").write_text("x")
    reseal(copy, lambda m: m["files"].__setitem__("../outside.txt", "0" * 64))
    _inspect_fails(capsys, copy, "file entry '../outside.txt' is not a path inside the artifact", exc=ArtifactError)


@pytest.mark.parametrize("case", ["packed weight", "bias", "extra tensor"])
def test_weights_that_do_not_match_the_plan(copy, capsys, case):
    """Consistent hashes, but weights.safetensors lacks a tensor the plan needs, lacks a planned Linear's bias (which
    used to load silently as a bias-free layer) or holds one nobody uses: the backend names it."""
    from safetensors.torch import load, save
    w = copy / "weights.safetensors"
    t = load(w.read_bytes())
    fqn = "mot.mixtures.action.blocks.1.ffn.0"
    if case == "extra tensor":
        t["mot.mixtures.action.blocks.1.ffn.7.weight"] = t[f"{fqn}.bias"].clone()
        needle = "holds tensors neither the plan nor the model has: ['mot.mixtures.action.blocks.1.ffn.7.weight']"
    else:
        key = f"{fqn}.weight_packed" if case == "packed weight" else f"{fqn}.bias"
        del t[key]
        needle = key
    w.write_bytes(save(t))
    reseal(copy)
    assert read_artifact(copy)  # the artifact itself is well-formed
    with pytest.raises(ArtifactError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        qwc.load(copy)


def test_not_an_artifact(tmp_path, capsys):
    assert_fails(capsys, ["inspect", tmp_path / "nowhere"], "is not a qwc artifact: manifest.json is missing")


# ------------------------------------------------------------------------------------------ capabilities

class Fp8OnlyBackend(Backend):
    """A backend whose kernels take FP8 weights and activations only."""
    name = "fp8-only"
    capabilities = Capabilities(w_formats=("fp8_e4m3", "fp32"), a_formats=("fp8_e4m3", "fp32"), devices=("cpu",))

    def load(self, artifact, **kwargs):  # pragma: no cover - check() refuses first
        raise AssertionError("load after a failed check")


def test_a_plan_the_backend_cannot_run(art, tmp_path, capsys, monkeypatch):
    plugin = types.SimpleNamespace(__name__="fp8_backend_plugin",
                                   qwc_backends=hookimpl(lambda: [Fp8OnlyBackend()]))
    import qwc.plugins
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", build_registry(extra_plugins=[(plugin, "fp8-kernels")]))
    first = next(iter(art.plan.layers))   # the plan's layer order (plan.json sorts its keys)
    # at load time
    with pytest.raises(CapabilityError, match=f"backend 'fp8-only' cannot run {first}: weight format 'nvfp4'"):
        qwc.load(art.path, backend="fp8-only")
    # at compile time: checked before anything is written
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--backend", "fp8-only", "--recipe", "rtn-w4a4", "--calib-size", "2", "--quiet",
                          "--out", out], "backend 'fp8-only' cannot run mot.mixtures.video.blocks.0.self_attn.q: "
                                         "weight format 'nvfp4' (supported: fp8_e4m3, fp32)")
    assert_no_partial(out)
