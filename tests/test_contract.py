"""The arch-plugin contract (qwc.contract): `qwc check`, qwc.testing.check_arch_plugin and the pre-compile check.

Every plugin mistake of issue 26 is made in-process on the example plugin examples/qwc-toywam (a subclass or a patched
hook): `qwc check` reports it naming the hook (exit 1), and `qwc compile --recipe rtn-w4a4` refuses it (exit 2)
before any pass runs, leaving no output.
"""
from __future__ import annotations

import importlib
import json
import types
from pathlib import Path

import pytest

import qwc
import qwc.plugins
from qwc.arch import ArchPlugin, GroupDecl, LinearSpec
from qwc.cli import main
from qwc.contract import ContractError, check_contract
from qwc.plugins import build_registry, hookimpl
from qwc.testing import check_arch_plugin

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "qwc-toywam"


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    return importlib.import_module("qwc_toywam.plugin")


def _register(monkeypatch, *plugins):
    mod = types.SimpleNamespace(__name__="broken_mod", qwc_archs=hookimpl(lambda: list(plugins)))
    reg = build_registry(extra_plugins=[(mod, "broken-pkg")])
    monkeypatch.setattr(qwc.plugins, "_REGISTRY", reg)
    return reg


def _variant(toy, name, **attrs):
    return type(f"Toy_{name}", (toy.ToyWAMPlugin,), {"name": f"toy-{name}", **attrs})()


def _bad_group(self, model, exchangeable_depth=False):
    gs = self.__class__.__mro__[1].groups(self, model, exchangeable_depth)
    if exchangeable_depth:
        return gs
    V, A = "video_denoise", "action_denoise"   # the two down-projections: different hidden widths
    gs = [g for g in gs if g.id not in ("blocks.0.ffn_video.2", "blocks.0.ffn_action.2")]
    return gs + [GroupDecl("down", (("blocks.0.ffn_video.2", V), ("blocks.0.ffn_action.2", A)),
                           "shared_value_pathway")]


def _misspelled(self, model):
    specs = self.__class__.__mro__[1].candidate_linears(self, model)
    return [LinearSpec("blocks.1.atn.qkv", *[getattr(s, f) for f in ("stream", "in_features", "out_features",
                                                                          "modes", "depth", "role")])
            if s.fqn == "blocks.1.attn.qkv" else s for s in specs]


def _extra_mode(self, model):
    specs = self.__class__.__mro__[1].candidate_linears(self, model)
    return [LinearSpec(s.fqn, s.stream, s.in_features, s.out_features, ("video_denoise", "action_denoise"), s.depth,
                       s.role) if s.fqn == "blocks.0.ffn_video.0" else s for s in specs]


def _extra_mode_groups(self, model, exchangeable_depth=False):
    """Groups that stay admissible for _extra_mode: the mistake is the mode list, not the groups."""
    gs = self.__class__.__mro__[1].groups(self, model, exchangeable_depth)
    out = []
    for g in gs:
        if "blocks.0.ffn_video.0" in g.fqns:
            g = GroupDecl(g.id, g.members + (("blocks.0.ffn_video.0", "action_denoise"),), g.coupling,
                          g.exchangeable_depth)
        out.append(g)
    return out


def _block_short(self, model):
    return self.__class__.__mro__[1].blocks(self, model)[:-1]      # the last block's Linears belong to no block


def _stray_call(self, model, batch=1, seed=0):
    from qwc.arch import StepCall
    calls = self.__class__.__mro__[1].control_step_calls(self, model, batch, seed)
    return calls + [StepCall("action_denoise", "video", 0, "action_denoise", calls[-1].args)]   # wrong stream


# (variant name, attributes, hook the violation names, a needle of its message)
MISTAKES = [
    ("badgroup", {"groups": _bad_group}, "groups", "group 'down' mixes input dims"),
    ("misspelled", {"candidate_linears": _misspelled}, "candidate_linears",
     "'blocks.1.atn.qkv' is not a submodule of ToyWAM (close matches: blocks.1.attn.qkv"),
    ("wrongmode", {"candidate_linears": _extra_mode, "groups": _extra_mode_groups}, "candidate_linears",
     "'blocks.0.ffn_video.0' is declared for mode 'action_denoise' but never runs in it"),
    ("noobs", {"trajectory_obs": ArchPlugin.trajectory_obs}, "trajectory_obs", "is not implemented"),
    ("steps", {"streams": lambda self, m: {"video": m.cfg.video_steps + 1, "action": 4}}, "streams",
     "declares 4 steps for stream 'action', but one policy call ran steps 0..5 (6 steps)"),
    ("nopaths", {"value_pathways": ArchPlugin.value_pathways}, "value_pathways",
     "is not implemented, but the shared_value_pathway groups 'blocks.0.ffn.0'"),
    ("lossterms", {"loss_weights": {"world": 0.5, "action": 1.0}}, "loss_weights",
     "term 'world' is not a stream of streams() (video, action)"),
    ("nocontext", {"policy": lambda self, model, obs, seed=42: model.action_denoise(
        *self.example_inputs(model, "action_denoise"))}, "policy",
     "a call of mode 'action_denoise' (ToyWAM.action_denoise) ran outside a step context"),
    ("noblock", {"blocks": _block_short}, "blocks", "candidate Linears belong to no block, e.g. ['blocks.1."),
]


def test_the_toy_plugin_and_the_builtins_hold_the_contract(toy):
    assert check_arch_plugin(toy.ToyWAMPlugin(), "tiny").ok
    for name in ("fastwam", "lingbot_va"):
        rep = check_arch_plugin(name, "tiny")
        assert rep.ok and {"policy", "loss", "snapshot/restore", "mode membership", "blocks"} <= set(rep.checked), \
            rep.text()
        # lingbot_va overrides control_step_calls (its calls run); fastwam keeps the default (not checked)
        assert ("control_step_calls" in rep.checked) == (name == "lingbot_va"), rep.text()


@pytest.mark.parametrize("name, attrs, hook, needle", MISTAKES, ids=[m[0] for m in MISTAKES])
def test_each_plugin_mistake_is_reported_and_refused_before_any_pass(toy, monkeypatch, tmp_path, capsys, name,
                                                                     attrs, hook, needle):
    plugin = _variant(toy, name, **attrs)
    _register(monkeypatch, plugin)
    with pytest.raises(ContractError) as exc:
        check_arch_plugin(plugin, "tiny")
    assert any(v.hook == hook and needle in v.message for v in exc.value.report.violations), exc.value.report.text()

    assert main(["check", "--arch", plugin.name]) == 1
    out = capsys.readouterr().out
    assert f"{hook}: " in out and needle in out, out

    import qwc.compiler
    def no_pass(self, state):
        raise AssertionError("a pass ran on a plugin that violates the contract")
    monkeypatch.setattr(qwc.compiler.PassManager, "run", no_pass)
    dest = tmp_path / "out"
    assert main(["compile", "--arch", plugin.name, "--recipe", "rtn-w4a4", "--calib-size", "2", "--quiet",
                 "--out", str(dest)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("qwc: error: ") and "violates the plugin contract" in err and needle in err, err
    assert not dest.exists() and not list(tmp_path.iterdir())


def test_every_violation_is_reported_at_once(toy):
    plugin = _variant(toy, "many", groups=_bad_group, trajectory_obs=ArchPlugin.trajectory_obs,
                      value_pathways=ArchPlugin.value_pathways)
    rep = check_contract(plugin, plugin.build("tiny"))
    assert {"groups", "trajectory_obs", "value_pathways"} <= {v.hook for v in rep.violations}, rep.text()
    assert any("policy" in n for n in rep.not_checked)   # said, not silently skipped


def test_static_checks_in_qwc_archs(toy, monkeypatch, capsys):
    _register(monkeypatch, _variant(toy, "misspelled", candidate_linears=_misspelled), _variant(toy, "badgroup",
                                                                                               groups=_bad_group))
    assert main(["archs", "toy-misspelled"]) == 1
    assert "candidate_linears: 'blocks.1.atn.qkv' is not a submodule" in capsys.readouterr().out
    assert main(["archs", "toy-badgroup"]) == 1
    assert "groups: group 'down' mixes input dims" in capsys.readouterr().out
    assert main(["archs", "fastwam"]) == 0 and "arch: fastwam" in capsys.readouterr().out


def test_snapshot_that_aliases_the_state_is_reported(toy):
    plugin = _variant(toy, "alias", snapshot=lambda self, state: state, restore=lambda self, snap: snap)
    rep = check_contract(plugin, plugin.build("tiny"))
    assert [v.hook for v in rep.violations] == ["restore", "snapshot"], rep.text()
    assert "shares" in rep.violations[0].message


def test_check_exit_codes_and_json(monkeypatch, capsys, toy):
    assert main(["check", "--arch", "nope"]) == 2
    assert "unknown arch 'nope'" in capsys.readouterr().err
    assert main(["check", "--arch", "fastwam", "--config", "nope"]) == 2
    _register(monkeypatch, _variant(toy, "steps", streams=MISTAKES[4][1]["streams"]))
    assert main(["check", "--arch", "toy-steps", "--json"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert not data["ok"] and data["violations"][0]["hook"] == "streams"


def test_stream_names_are_the_plugins_own(toy, monkeypatch, tmp_path):
    """A ToyWAM whose streams are called 'imagine' and 'act': loss terms, schedules and saliency evidence carry those
    names, and a recipe with saliency and a step schedule compiles it."""
    rename = {"video": "imagine", "action": "act"}
    real = toy.step_context
    monkeypatch.setattr(toy, "step_context", lambda mode, stream, step: real(mode, rename[stream], step))
    base = toy.ToyWAMPlugin

    class Renamed(base):
        name = "toy-renamed"
        loss_weights = {"imagine": 0.5, "act": 1.0}

        def modes(self, model):
            return [type(m)(m.name, m.method, rename[m.stream], m.calls_per_policy_step)
                    for m in base.modes(self, model)]

        def streams(self, model):
            return {rename[k]: v for k, v in base.streams(self, model).items()}

        def schedule_defaults(self, model):
            return {"act": 1}

        def candidate_linears(self, model):
            return [LinearSpec(s.fqn, rename.get(s.stream, s.stream), s.in_features, s.out_features, s.modes,
                               s.depth, s.role) for s in base.candidate_linears(self, model)]

        def loss(self, model, batch, generator=None):
            out = base().loss(model, batch, generator)    # the toy's own terms, renamed
            return {"imagine": out["video"], "act": out["action"], "total": out["total"]}

    plugin = Renamed()
    _register(monkeypatch, plugin)
    assert check_arch_plugin(plugin, "tiny").ok
    art = qwc.compile(arch="toy-renamed", recipe="toywam-mixed", pipeline="assign_formats{w=nvfp4,a=nvfp4},"
                      "saliency,schedule{method=synthetic}", out=tmp_path / "a", progress=False, calib_size=2)
    assert set(art.plan.schedules) == {"imagine", "act"} and art.plan.schedules["act"].protected_steps
    ev = art.plan.layers["blocks.0.attn.qkv"].evidence["saliency"]
    assert ev["lambda_imagine"] == 0.5 and ev["fisher_trace_act"] > 0 and "lambda_video" not in ev


def test_qwc_compile_shows_its_signature():
    import inspect
    params = inspect.signature(qwc.compile).parameters
    assert {"arch", "recipe", "calib", "out", "seed"} <= set(params) and "args" not in params
    assert "strict" in inspect.signature(qwc.load).parameters


def test_a_context_that_never_runs_is_a_calibration_error_even_past_the_contract(toy, monkeypatch, tmp_path):
    """Defence in depth behind the pre-compile check: the calibration names the (Linear, mode) context that never ran
    (sbc-w4a4 met a raw KeyError in passes/outliers.py before)."""
    import qwc.compiler
    from qwc.errors import CalibrationError
    plugin = _variant(toy, "wrongmode2", candidate_linears=_extra_mode, groups=_extra_mode_groups)
    _register(monkeypatch, plugin)
    monkeypatch.setattr(qwc.compiler, "require_contract", lambda *a, **k: None)
    with pytest.raises(CalibrationError, match=r"never ran during calibration, e\.g\. \[\('blocks\.0\.ffn_video\.0', "
                                                r"'action_denoise'\)\]"):
        qwc.compile(arch=plugin.name, recipe="sbc-w4a4", out=tmp_path / "o", progress=False, calib_size=2)
    assert not (tmp_path / "o").exists()


def test_calibration_schema_and_step_calls_are_checked(toy):
    """calibration_schema: the plugin's own calibration_set against it (the compile's check); control_step_calls
    (`qwc check` only, not the compile's contract check): a call of a mode in the wrong stream and a call that raises
    are reported against the hook."""
    from qwc.arch import CalibField
    base = toy.ToyWAMPlugin

    def schema(self, model):
        return {**base.calibration_schema(self, model), "proprio": CalibField(shape=("P", 99))}
    rep = check_contract(_variant(toy, "schema", calibration_schema=schema), base().build("tiny"))
    assert [v.hook for v in rep.violations] == ["calibration_schema"], rep.text()
    assert "calibration_set(n=2, seed=0) does not match it" in rep.violations[0].message
    assert "field 'proprio' has shape (" in rep.violations[0].message

    rep = check_contract(_variant(toy, "straycall", control_step_calls=_stray_call), base().build("tiny"))
    assert [v.hook for v in rep.violations] == ["control_step_calls"], rep.text()
    assert ("(mode 'action_denoise', stream 'video', method 'action_denoise') is not a declared mode's (mode "
            "'action_denoise' runs 'action_denoise' in stream 'action')") in rep.violations[0].message

    def raising(self, model, batch=1, seed=0):
        from qwc.arch import StepCall
        return [StepCall("action_denoise", "action", 0, "action_denoise", ())]    # no arguments: the call raises
    rep = check_contract(_variant(toy, "nocallargs", control_step_calls=raising), base().build("tiny"))
    assert [v.hook for v in rep.violations] == ["control_step_calls"], rep.text()
    assert "when call #0 ('action_denoise' step 0) ran: " in rep.violations[0].message
    assert {"blocks", "calibration_schema"} <= set(check_contract(base(), base().build("tiny")).checked)
