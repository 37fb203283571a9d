import importlib.metadata as md
import json
import types

import pytest

from qwc.cli import main
from qwc.errors import PluginError
from qwc.plugins import build_registry, hookimpl


def test_builtins_registered_through_entry_points():
    reg = build_registry()
    for kind, name in [("arch", "fastwam"), ("backend", "emulator"), ("recipe", "rtn-w4a4"), ("recipe", "fp16"),
                       ("pass", "assign_formats")]:
        assert name in reg.names(kind)
        assert reg.entries[kind][name].package == "qwc"


def _plugin(**hooks):
    mod = types.SimpleNamespace(__name__="fake_plugin")
    for k, v in hooks.items():
        setattr(mod, k, hookimpl(v))
    return mod


def test_duplicate_name_is_an_error():
    from qwc.arch_plugins.fastwam.plugin import FastWAMPlugin
    dup = _plugin(qwc_archs=lambda: [FastWAMPlugin()])
    with pytest.raises(PluginError, match="duplicate arch name 'fastwam'.*'qwc'.*'evil-pkg'"):
        build_registry(extra_plugins=[(dup, "evil-pkg")])


def test_broken_plugin_is_reported_and_the_rest_load(monkeypatch, capsys):
    real = md.entry_points

    class BrokenEP:
        name, value, group = "broken", "broken_mod:x", "qwc"
        dist = types.SimpleNamespace(name="broken-pkg")

        def load(self):
            raise ImportError("boom at import")

    monkeypatch.setattr(md, "entry_points", lambda group=None: list(real(group=group)) + [BrokenEP()])
    reg = build_registry()
    assert "fastwam" in reg.names("arch")
    assert reg.failures[0]["package"] == "broken-pkg" and "boom at import" in reg.failures[0]["error"]
    with pytest.raises(PluginError, match="unknown arch 'zzz'.*failed to load: broken-pkg"):
        reg.arch("zzz")
    import qwc.plugins
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", reg)
    assert main(["plugins", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["failures"][0]["package"] == "broken-pkg"
    assert {"name": "fastwam", "package": "qwc", "module": "qwc.arch_plugins.fastwam.plugin"} in data["archs"]
