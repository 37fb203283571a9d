"""The out-of-tree example plugin examples/qwc-toywam.

``test_install_compile_uninstall`` installs the package into the running environment with pip (from a scratch copy, so
the source tree stays clean), checks through fresh interpreters (entry points are read at start-up) that
`qwc plugins` lists it, that `qwc compile --arch toywam` works and that the artifact runs via qwc.load, that the
package's own test file (contract check and goldens through qwc's pytest plugin) and `qwc check` pass, then
uninstalls it and checks that it is gone. The pip calls need no network: setuptools (a dependency of torch) builds the
package without build isolation.

The other tests exercise the plugin contract in this process, importing the package from its source folder.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata as md
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "qwc-toywam"
DIST = "qwc-toywam"
QWC = Path(sys.executable).parent / ("qwc.exe" if os.name == "nt" else "qwc")
TIMEOUT = 180

RUN_ARTIFACT = r"""
import json, sys
import torch
import qwc
from qwc.plugins import registry

model = qwc.load(sys.argv[1])
art = model.qwc_artifact
arch = registry().arch(art.manifest["arch"])
fp = arch.build(art.manifest["config"], seed=art.manifest["checkpoint"]["seeded_random_init"])
obs = arch.trajectory_obs(arch.calibration_set(fp, 2, 123)[1])
q, ref = arch.policy(model, obs), arch.policy(fp, obs)
print(json.dumps({
    "arch": art.plan.arch, "recipe": art.manifest["recipe"], "shape": list(q.shape),
    "finite": bool(torch.isfinite(q).all()), "rel_err": float((q - ref).norm() / ref.norm()),
    "formats": sorted({(lp.w_format, lp.a_format) for lp in art.plan.layers.values()}),
    "layers": len(art.plan.layers), "emulated": type(model.blocks[0].attn.qkv).__name__,
    "graphs": sorted(p.name for p in (art.path / "graphs").iterdir()),
}))
"""


def _env() -> dict:
    env = dict(os.environ)
    env.update(PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1", PYTHONUNBUFFERED="1")
    return env


def _run(args, cwd, check=True) -> subprocess.CompletedProcess:
    p = subprocess.run([str(a) for a in args], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=TIMEOUT)
    if check and p.returncode != 0:
        pytest.fail(f"{' '.join(map(str, args))} exited {p.returncode}\n--- stdout\n{p.stdout}\n--- stderr\n{p.stderr}")
    return p


def _pip(*args, cwd) -> subprocess.CompletedProcess:
    return _run([sys.executable, "-m", "pip", *args], cwd=cwd)


def _offline_build_flags() -> list[str]:
    """Build without isolation (and without an index) when this environment can build the package itself."""
    if importlib.util.find_spec("setuptools") is None:
        return []
    major, minor = (int(x) for x in md.version("setuptools").split(".")[:2])
    return ["--no-build-isolation", "--no-index"] if (major, minor) >= (70, 1) else []


def _installed() -> md.Distribution | None:
    try:
        return md.distribution(DIST)
    except md.PackageNotFoundError:
        return None


@contextlib.contextmanager
def _env_lock():
    """Serialise concurrent runs of this test against one environment (they install and remove the same package)."""
    tag = hashlib.sha256(sys.prefix.encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir()) / f"qwc-toywam-test-{tag}.lock"
    try:
        import fcntl
    except ImportError:   # not POSIX: no lock
        yield
        return
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _plugins(cwd) -> dict:
    return json.loads(_run([QWC, "plugins", "--json"], cwd).stdout)


def _by_package(data: dict, package: str) -> dict:
    return {kind: sorted(e["name"] for e in data[kind] if e["package"] == package)
            for kind in ("archs", "passes", "backends", "recipes")}


def test_install_compile_uninstall(tmp_path):
    assert QWC.exists(), f"the qwc console script is not next to {sys.executable}"
    src = tmp_path / "src" / "qwc-toywam"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    flags = _offline_build_flags()
    with _env_lock():
        before = _installed()
        restore = None
        if before is not None:   # somebody's own install: put it back afterwards, the same way
            info = json.loads(before.read_text("direct_url.json") or "{}")
            url = urllib.parse.urlparse(info.get("url", ""))
            where = Path(urllib.request.url2pathname(url.path)) if url.scheme == "file" else EXAMPLE
            editable = info.get("dir_info", {}).get("editable", False)
            restore = [*flags, "--no-deps", *(["-e"] if editable else []), str(where if where.exists() else EXAMPLE)]
        try:
            if before is not None:
                _pip("uninstall", "-y", DIST, cwd=tmp_path)
            _pip("install", *flags, "--no-deps", str(src), cwd=tmp_path)

            data = _plugins(tmp_path)
            assert _by_package(data, DIST) == {"archs": ["toywam"], "passes": ["toywam_role_formats"], "backends": [],
                                                "recipes": ["toywam-mixed", "toywam-quantwams"]}, data
            assert {"name": "toywam", "package": DIST, "module": "qwc_toywam.plugin"} in data["archs"]
            assert not [f for f in data["failures"] if f["package"] == DIST], data["failures"]

            out = tmp_path / "toywam-rtn"
            p = _run([QWC, "compile", "--arch", "toywam", "--recipe", "rtn-w4a4", "--out", out, "--quiet"], tmp_path)
            assert "toywam/tiny recipe rtn-w4a4" in p.stdout, p.stdout
            assert (out / "plan.json").is_file() and (out / "manifest.json").is_file()

            script = tmp_path / "run_artifact.py"
            script.write_text(RUN_ARTIFACT)
            res = json.loads(_run([sys.executable, script, out], tmp_path).stdout.strip().splitlines()[-1])
            assert res["arch"] == "toywam" and res["recipe"] == "rtn-w4a4"
            assert res["layers"] == 12 and res["formats"] == [["nvfp4", "nvfp4"]]
            assert res["emulated"] == "EmulatedLinear"
            assert res["graphs"] == ["action_denoise.txt", "video_denoise.txt"]
            assert res["shape"] == [2, 8, 2] and res["finite"]
            assert 0.0 < res["rel_err"] < 0.25, res    # quantized (not the FP model), and close to it

            # the plugin's own test file (docs/plugins.md): qwc's pytest plugin (pytest11) gives the contract check
            # and the golden fixtures to an installed third-party package
            p = _run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_qwc_plugin.py"],
                     src)
            assert "2 passed" in p.stdout, p.stdout
            p = _run([QWC, "check", "--arch", "toywam"], tmp_path)
            assert "the plugin contract holds" in p.stdout, p.stdout

            _pip("uninstall", "-y", DIST, cwd=tmp_path)
            data = _plugins(tmp_path)
            assert _by_package(data, DIST) == {"archs": [], "passes": [], "backends": [], "recipes": []}, data
            assert "toywam" not in {e["name"] for e in data["archs"]}
            p = _run([QWC, "compile", "--arch", "toywam", "--out", tmp_path / "gone", "--quiet"], tmp_path, check=False)
            assert p.returncode != 0
            assert "unknown arch 'toywam'" in p.stderr, p.stderr
            assert not (tmp_path / "gone").exists()
        finally:
            if _installed() is not None:
                subprocess.run([sys.executable, "-m", "pip", "uninstall", "-y", DIST], env=_env(), cwd=tmp_path,
                               capture_output=True, timeout=TIMEOUT)
            if restore is not None:
                subprocess.run([sys.executable, "-m", "pip", "install", *restore], env=_env(), cwd=tmp_path,
                               capture_output=True, timeout=TIMEOUT)


# --- the plugin contract, in process ------------------------------------------------------------------------------

@pytest.fixture
def toywam(monkeypatch):
    """The example's plugin module imported from its source folder, and a registry that holds it (the installed one
    if the package happens to be installed, else registered as if through its entry point)."""
    monkeypatch.syspath_prepend(str(EXAMPLE))
    import importlib
    import qwc.plugins
    plugin = importlib.import_module("qwc_toywam.plugin")
    reg = qwc.plugins.build_registry()
    if "toywam" not in reg.names("arch"):
        reg = qwc.plugins.build_registry(extra_plugins=[(plugin, DIST)])
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", reg)
    return plugin


def test_groups_are_admissible_and_bad_groups_are_rejected(toywam):
    from qwc.arch import GroupDecl, validate_groups
    from qwc.errors import AdmissibilityError
    arch = toywam.ToyWAMPlugin()
    model = arch.build("tiny", device="meta")
    linears = {s.fqn: s for s in arch.candidate_linears(model)}
    paths = arch.value_pathways(model)
    for exch in (False, True):
        groups = arch.groups(model, exchangeable_depth=exch)
        validate_groups(groups, linears, paths)
        assert {g.coupling for g in groups} == ({"same_linear", "shared_value_pathway", "single"} if not exch else
                                                {"same_role_across_depth", "shared_value_pathway"})
    assert {m for f, s in linears.items() if f.endswith("attn.qkv") for m in s.modes} == set(toywam.MODES)

    def replace(groups, drop, new):
        return [g for g in groups if g.id not in drop] + [new]

    base = arch.groups(model)
    V, A = toywam.VIDEO, toywam.ACTION
    # the two down-projections read expert-private hidden spaces of different widths
    bad = GroupDecl("down", (("blocks.0.ffn_video.2", V), ("blocks.0.ffn_action.2", A)), "shared_value_pathway")
    with pytest.raises(AdmissibilityError, match="mixes input dims.*ffn_video.2.*ffn_action.2"):
        validate_groups(replace(base, {"blocks.0.ffn_video.2", "blocks.0.ffn_action.2"}, bad), linears, paths)
    # attn.out reads the attention output, not the residual the FFN up-projections read
    bad = GroupDecl("o+ffn", (("blocks.0.attn.out", V), ("blocks.0.ffn_video.0", V)), "shared_value_pathway")
    with pytest.raises(AdmissibilityError, match="do not read one declared coordinate system"):
        validate_groups(replace(base, {"blocks.0.attn.out", "blocks.0.ffn.0"}, bad), linears, paths)
    # pooling across depth needs the explicit option
    qkv = [g for g in base if g.id.endswith("attn.qkv")]
    bad = GroupDecl("self_attn.qkv", sum((g.members for g in qkv), ()), "same_role_across_depth")
    with pytest.raises(AdmissibilityError, match="needs one role of one stream and the explicit exchangeable_depth"):
        validate_groups(replace(base, {g.id for g in qkv}, bad), linears, paths)


def test_modes_trace_and_match_the_training_forward(toywam):
    from qwc.graph import linear_calls, trace_mode
    from qwc.runtime import step_context
    arch = toywam.ToyWAMPlugin()
    model = arch.build("tiny", seed=3)
    linears = {s.fqn: s for s in arch.candidate_linears(model)}
    for mode in arch.modes(model):
        gm = trace_mode(model, mode)
        calls = set(linear_calls(gm)) & set(linears)
        assert calls == {f for f, s in linears.items() if mode.name in s.modes}, mode.name
        args = arch.example_inputs(model, mode.name, batch=2)
        with torch.no_grad(), step_context(mode.name, mode.stream, 0):
            eager, traced = getattr(model, mode.method)(*args), gm(*args)
        for a, b in zip(*(x if isinstance(x, tuple) else (x,) for x in (eager, traced))):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    # deployment modes compute what the teacher-forced co-training forward computes
    cfg, g = model.cfg, torch.Generator().manual_seed(0)
    frame, future, xv = (torch.randn(2, cfg.channels, cfg.height, cfg.width, generator=g) for _ in range(3))
    xa, proprio = torch.randn(2, cfg.chunk, cfg.action_dim, generator=g), torch.randn(2, cfg.proprio_dim, generator=g)
    tv, ta = torch.tensor([700.0, 250.0]), torch.tensor([400.0, 900.0])
    with torch.no_grad():
        pv, pa = model.forward_train(frame, xv, tv, future, xa, ta, proprio)
        v, _ = model.video_denoise(xv, tv, frame, proprio)
        _, kv = model.video_denoise(future, torch.zeros(2), frame, proprio)
        a = model.action_denoise(xa, ta, kv, proprio)
    torch.testing.assert_close(pv, v, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(pa, a, rtol=1e-5, atol=1e-5)


def test_loss_and_calibration_set(toywam):
    arch = toywam.ToyWAMPlugin()
    model = arch.build("tiny")
    cal = arch.calibration_set(model, 3, seed=5)
    assert [t["id"] for t in cal] == [0, 1, 2]
    again = arch.calibration_set(model, 3, seed=5)
    assert all(torch.equal(a[k], b[k]) for a, b in zip(cal, again) for k in a if isinstance(a[k], torch.Tensor))
    assert not torch.equal(cal[0]["frame"], arch.calibration_set(model, 1, seed=6)[0]["frame"])
    losses = arch.loss(model, cal[0], generator=torch.Generator().manual_seed(1))
    lw = arch.loss_weights
    assert set(losses) == {"video", "action", "total"}
    torch.testing.assert_close(losses["total"], lw["video"] * losses["video"] + lw["action"] * losses["action"])
    losses["total"].backward()
    for fqn in ("blocks.0.ffn_action.0", "blocks.1.ffn_video.2", "blocks.1.attn.qkv"):
        assert model.get_submodule(fqn).weight.grad.abs().sum() > 0, fqn


def test_checkpoint_round_trip_and_strict_errors(toywam, tmp_path):
    from safetensors.torch import load_file, save_file
    from qwc.errors import CheckpointError
    arch = toywam.ToyWAMPlugin()
    model = arch.build("tiny", seed=11)
    path = tmp_path / "toywam.safetensors"
    arch.save(model, path)
    loaded = arch.load(path)
    assert loaded.qwc_config == "tiny"
    sd = model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in loaded.state_dict().items())
    obs = arch.trajectory_obs(arch.calibration_set(model, 1, 0)[0])
    assert torch.equal(arch.policy(model, obs), arch.policy(loaded, obs))

    meta = {"format": "qwc-toywam", "format_version": "1", "config": "tiny"}
    state = load_file(str(path))

    def bad(name, st, md=meta):
        p = tmp_path / name
        save_file(st, str(p), metadata=md)
        return p

    cases = [
        (bad("missing.safetensors", {k: v for k, v in state.items() if k != "blocks.1.attn.qkv.weight"}),
         "missing keys.*blocks.1.attn.qkv.weight"),
        (bad("extra.safetensors", {**state, "blocks.9.attn.qkv.weight": torch.zeros(1)}),
         "unexpected keys.*blocks.9.attn.qkv.weight"),
        (bad("shape.safetensors", {**state, "video_out.weight": torch.zeros(3, 3)}), "video_out.weight: shape"),
        (bad("dtype.safetensors", {**state, "video_out.bias": torch.zeros(8, dtype=torch.int32)}),
         "video_out.bias: dtype"),
        (bad("nan.safetensors", {**state, "pos_action": torch.full_like(state["pos_action"], float("nan"))}),
         "pos_action holds NaN"),
        (bad("foreign.safetensors", state, {"format": "something-else"}), "metadata format"),
    ]
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    cases += [(truncated, "cannot be read"), (tmp_path / "absent.safetensors", "no such file")]
    for p, msg in cases:
        with pytest.raises(CheckpointError, match=msg) as exc:
            arch.load(p)
        assert p.name in str(exc.value)
    with pytest.raises(CheckpointError, match="shape"):   # the full config's shapes are not the tiny checkpoint's
        arch.load(path, config="full")


def test_compile_from_checkpoint_with_the_plugins_own_recipe(toywam, tmp_path):
    import qwc
    arch = toywam.ToyWAMPlugin()
    model = arch.build("tiny", seed=2)
    ckpt = tmp_path / "toywam.safetensors"
    arch.save(model, ckpt)
    art = qwc.compile(arch="toywam", checkpoint=str(ckpt), recipe="toywam-mixed", out=tmp_path / "mixed",
                      progress=False, calib_size=4)
    assert art.manifest["checkpoint"]["sha256"] and art.plan.pipeline[-1].startswith("toywam_role_formats{")
    fmts = {f: (lp.w_format, lp.a_format) for f, lp in art.plan.layers.items()}
    assert {f for f, v in fmts.items() if v == ("fp8_e4m3", "fp8_e4m3")} == {"blocks.0.ffn_action.2",
                                                                             "blocks.1.ffn_action.2"}
    assert all(v == ("nvfp4", "nvfp4") for f, v in fmts.items() if not f.endswith("ffn_action.2"))
    q = qwc.load(art.path)
    obs = arch.trajectory_obs(arch.calibration_set(model, 1, 9)[0])
    ref, out = arch.policy(model, obs), arch.policy(q, obs)
    assert 0.0 < float((out - ref).norm() / ref.norm()) < 0.25
