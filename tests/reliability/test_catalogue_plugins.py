"""Catalogue, plugins: two plugins registering one name, a plugin that raises at import (or in a hook, or fails
pluggy's validation), and an arch whose group declarations are not coordinate-admissible. Broken plugins are reported
with their package and the rest still load; a duplicate or an inadmissible group is an error naming both sides."""
from __future__ import annotations

import importlib.metadata as md
import json
import types

import pytest

import qwc.plugins
from reliability_util import assert_fails, assert_no_partial, cli_out

from qwc.arch import GroupDecl
from qwc.arch_plugins.fastwam.plugin import FastWAMPlugin
from qwc.errors import PluginError
from qwc.plugins import build_registry, hookimpl


class FakeEP:
    """An entry point of group "qwc" from a third-party distribution."""
    group = "qwc"

    def __init__(self, name, dist, load):
        self.name, self.value, self.dist, self._load = name, f"{name}_mod:plugin", types.SimpleNamespace(name=dist), load

    def load(self):
        return self._load()


def _module(name, **hooks):
    mod = types.SimpleNamespace(__name__=name)
    for k, v in hooks.items():
        setattr(mod, k, hookimpl(v))
    return mod


@pytest.fixture
def with_eps(monkeypatch):
    """Install extra entry points and make the CLI rebuild its registry from them."""
    real = md.entry_points

    def install(*eps):
        monkeypatch.setattr(md, "entry_points", lambda group=None: list(real(group=group)) + list(eps))
        monkeypatch.setattr(qwc.plugins, "_REGISTRY", None)
    return install


def test_two_plugins_register_one_name(with_eps, capsys):
    with_eps(FakeEP("evil", "evil-pkg", lambda: _module("evil_mod", qwc_archs=lambda: [FastWAMPlugin()])))
    with pytest.raises(PluginError, match=r"duplicate arch name 'fastwam': registered by package 'evil-pkg' "
                                          r"\(evil_mod:plugin\) and by package 'qwc'"):
        build_registry()
    assert_fails(capsys, ["plugins"], "duplicate arch name 'fastwam'", "'qwc'", "'evil-pkg'")


def _broken_import():
    raise ImportError("No module named 'cuda_magic'")


@pytest.mark.parametrize("case", ["import", "hook", "validation"])
def test_a_broken_plugin_is_reported_and_the_rest_load(with_eps, capsys, tmp_path, case):
    if case == "import":
        ep = FakeEP("broken", "broken-pkg", _broken_import)
        error = "ImportError: No module named 'cuda_magic'"
    elif case == "hook":
        ep = FakeEP("broken", "broken-pkg", lambda: _module("broken_mod", qwc_archs=lambda: 1 / 0))
        error = "qwc_archs() raised ZeroDivisionError"
    else:  # a hookimpl whose signature the hookspec does not have
        ep = FakeEP("broken", "broken-pkg", lambda: _module("broken_mod", qwc_archs=lambda device: []))
        error = "PluginValidationError"
    with_eps(ep)
    code, out, err = cli_out(capsys, "plugins", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert [(f["package"], f["entry_point"]) for f in data["failures"]] == [("broken-pkg", "broken")]
    assert error in data["failures"][0]["error"]
    assert {"fastwam", "lingbot_va"} <= {a["name"] for a in data["archs"]}       # the rest still load
    assert "assign_formats" in {p["name"] for p in data["passes"]}
    code, out, _ = cli_out(capsys, "plugins")
    assert code == 0 and "failed to load:" in out and "broken-pkg" in out
    # asking for what the broken plugin would have provided names it
    out_dir = tmp_path / "out"
    assert_fails(capsys, ["compile", "--arch", "cuda_magic", "--out", out_dir, "--quiet"],
                 "unknown arch 'cuda_magic'", "plugins that failed to load: broken-pkg")
    assert_no_partial(out_dir)


def test_a_plugin_object_without_a_name():
    nameless = _module("nameless_mod", qwc_backends=lambda: [object()])
    with pytest.raises(PluginError, match="backend <object object at .*> from package 'nameless-pkg'.* has no name"):
        build_registry(extra_plugins=[(nameless, "nameless-pkg")])


# ------------------------------------------------------------------------------------------ admissibility

V, A = "video_prefill", "action_denoise"


def _without(groups, *fqns):
    return [g for g in groups if not set(g.fqns) & set(fqns)]


def _bad_groups(case):
    def groups(self, model, exchangeable_depth=False):
        gs = FastWAMPlugin.groups(self, model, exchangeable_depth)
        b = "mot.mixtures.video.blocks"
        if case == "mixed dims":
            f = (f"{b}.0.ffn.0", f"{b}.0.ffn.2")
            return _without(gs, *f) + [GroupDecl("odd", ((f[0], V), (f[1], V)), "shared_value_pathway")]
        if case == "across depth":
            f = (f"{b}.0.ffn.0", f"{b}.1.ffn.0")
            return _without(gs, *f) + [GroupDecl("odd", ((f[0], V), (f[1], V)), "same_role_across_depth")]
        if case == "no shared basis":
            f = (f"{b}.0.self_attn.q", f"{b}.0.cross_attn.q")
            return _without(gs, *f) + [GroupDecl("odd", ((f[0], V), (f[1], V)), "shared_value_pathway")]
        if case == "two groups":
            return gs + [GroupDecl("odd", ((f"{b}.1.ffn.2", V),), "single")]
        raise KeyError(case)
    return groups


@pytest.mark.parametrize("case, needle", [
    ("mixed dims", "group 'odd' mixes input dims: mot.mixtures.video.blocks.0.ffn.0 (in 128), "
                   "mot.mixtures.video.blocks.0.ffn.2 (in 256)"),
    ("across depth", "group 'odd' pools across depth over roles [('video', 'ffn.0')]; it needs one role of one "
                     "stream and the explicit exchangeable_depth option"),
    ("no shared basis", "group 'odd': members do not read one declared coordinate system "
                        "(mot.mixtures.video.blocks.0.self_attn.q -> None"),
    ("two groups", "context (mot.mixtures.video.blocks.1.ffn.2, video_prefill) is in two groups: "
                   "'video.blocks.1.ffn.2' and 'odd'"),
])
def test_a_group_declaration_that_is_not_coordinate_admissible(monkeypatch, capsys, tmp_path, case, needle):
    cls = type("BadGroups", (FastWAMPlugin,), {"name": "fastwam-badgroups",
                                                "groups": _bad_groups(case)})
    mod = _module("badgroups_mod", qwc_archs=lambda: [cls()])
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", build_registry(extra_plugins=[(mod, "badgroups-pkg")]))
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--arch", "fastwam-badgroups", "--config", "tiny", "--recipe", "fp16",
                          "--calib-size", "2", "--quiet", "--out", out], needle)
    assert_no_partial(out)
