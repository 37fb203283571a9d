"""The manifest records the arch plugin (package, version, model-source hash); loading an artifact whose plugin changed
warns naming what changed, strict loading refuses, and an uninstalled arch names the package that provides it."""
from __future__ import annotations

import importlib
import shutil
import sys
import warnings
from pathlib import Path

import pytest

import qwc
import qwc.plugins
import qwc.provenance
from qwc.cli import main
from qwc.errors import PluginError
from qwc.provenance import PluginChangedWarning, plugin_provenance

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "qwc-toywam"


@pytest.fixture
def toy_copy(tmp_path, monkeypatch):
    """The example plugin imported from a scratch copy (so its source can be edited), registered as qwc-toywam."""
    src = tmp_path / "src"
    shutil.copytree(EXAMPLE / "qwc_toywam", src / "qwc_toywam", ignore=shutil.ignore_patterns("__pycache__"))
    saved = {k: v for k, v in sys.modules.items() if k == "qwc_toywam" or k.startswith("qwc_toywam.")}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(src))
    try:
        plugin = importlib.import_module("qwc_toywam.plugin")
        monkeypatch.setattr(qwc.plugins, "_REGISTRY",
                            qwc.plugins.build_registry(extra_plugins=[(plugin, "qwc-toywam")]))
        yield src / "qwc_toywam"
    finally:
        sys.path.remove(str(src))
        for k in [k for k in sys.modules if k == "qwc_toywam" or k.startswith("qwc_toywam.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def test_manifest_records_the_plugin_and_a_change_is_named(toy_copy, tmp_path, monkeypatch, capsys):
    art = qwc.compile(arch="toywam", recipe="rtn-w4a4", out=tmp_path / "a", progress=False, calib_size=2)
    rec = art.manifest["arch_plugin"]
    assert rec == plugin_provenance("toywam")
    assert rec["package"] == "qwc-toywam" and rec["module"] == "qwc_toywam.plugin"
    assert rec["source_files"] == 4 and len(rec["source_sha256"]) == 64     # __init__, model, passes, plugin
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        qwc.load(art.path, strict=True)                                      # unchanged: loads, no warning

    with open(toy_copy / "model.py", "a") as f:
        f.write("\n# the model code changed after the compile\n")
    with pytest.warns(PluginChangedWarning, match=r"arch 'toywam' changed .*model source \(qwc_toywam\.plugin"):
        qwc.load(art.path)
    with pytest.raises(PluginError, match=r"model source .*strict: refusing to load"):
        qwc.load(art.path, strict=True)
    assert main(["export-onnx", str(art.path), "--strict", "--out", str(tmp_path / "onnx")]) == 2
    assert "strict: refusing" in capsys.readouterr().err and not (tmp_path / "onnx").exists()

    real = qwc.provenance.md.version
    monkeypatch.setattr(qwc.provenance.md, "version", lambda d: "9.9" if d == "qwc-toywam" else real(d))
    with pytest.warns(PluginChangedWarning, match=rf"version {rec['version']} -> 9.9"):
        qwc.load(art.path)


def test_unknown_arch_names_the_package_that_provides_it(toy_copy, tmp_path, monkeypatch):
    art = qwc.compile(arch="toywam", recipe="rtn-w4a4", out=tmp_path / "a", progress=False, calib_size=2)
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", qwc.plugins.build_registry())
    if "toywam" in qwc.plugins.registry().names("arch"):
        pytest.skip("qwc-toywam is installed in this environment")
    with pytest.raises(PluginError, match=r"unknown arch 'toywam' .*from package 'qwc-toywam' version .* "
                                          r"\(qwc_toywam\.plugin\); install that package"):
        qwc.load(art.path)
