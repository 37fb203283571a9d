"""`qwc explain`: the decisions behind a Linear / group / step, every figure read from plan.json (on the toy plugin
compiled with its own QuantWAMs recipe)."""
from __future__ import annotations

import importlib
import json
from pathlib import Path

import pytest

import qwc
import qwc.plugins
from qwc.cli import main
from qwc.explain import _g

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "qwc-toywam"


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(EXAMPLE))
    plugin = importlib.import_module("qwc_toywam.plugin")
    mp.setattr(qwc.plugins, "_REGISTRY", qwc.plugins.build_registry(extra_plugins=[(plugin, "qwc-toywam")]))
    out = tmp_path_factory.mktemp("explain")
    q = qwc.compile(arch="toywam", recipe="toywam-quantwams", out=out / "q", progress=False, calib_size=4)
    r = qwc.compile(arch="toywam", recipe="rtn-w4a4", out=out / "r", progress=False, calib_size=2)
    yield q, r
    mp.undo()


def _explain(capsys, *args):
    rc = main(["explain", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_a_linear_explained_with_the_plans_own_figures(art, capsys):
    q, _ = art
    plan = json.loads((q.path / "plan.json").read_text())
    fqn = "blocks.0.attn.out"
    lp = plan["layers"][fqn]
    rc, out, _ = _explain(capsys, q.path, fqn)
    assert rc == 0
    g = plan["groups"][lp["group"]]
    go = g["evidence"]["outliers"]
    ev = lp["evidence"]
    for needle in (f"group '{lp['group']}' ({g['coupling']}", "admissible because",
                   f"on the BF16 path {ev['outliers']['channels']}",
                   f"N* = {_g(go['n_star'])} against N_cal = {go['n_cal']}",
                   f"pooled {_g(go['curves']['recovered_topk_energy_pooled'][-1])}",
                   f"rank {ev['allocation']['rank']} of {plan['descriptors']['bit_allocation']['candidates']}",
                   f"proxy loss {_g(ev['gptq']['proxy_loss_gptq'])} against RTN {_g(ev['gptq']['proxy_loss_rtn'])}",
                   f"tr G = {_g(ev['saliency']['fisher_trace'])}",
                   f"weights {lp['w_format']} (gptq), activations {lp['a_format']}"):
        assert needle in out, (needle, out)
    why = "so it runs at fp8_e4m3" if ev["allocation"]["selected"] else "so it stays at nvfp4"
    assert why in out
    assert "stream action: 6 steps" in out or lp["stream"] != "action"


def test_group_step_overview_and_absent_decisions(art, capsys):
    q, r = art
    plan = json.loads((q.path / "plan.json").read_text())
    gid = next(i for i, g in plan["groups"].items() if g["coupling"] == "shared_value_pathway")
    rc, out, _ = _explain(capsys, q.path, "--group", gid)
    assert rc == 0 and "shared_value_pathway" in out and "value_pathways" in out and "screen: " in out
    sched = plan["schedules"]["action"]
    t = sched["protected_steps"][0]
    rc, out, _ = _explain(capsys, q.path, "--step", t)
    assert rc == 0 and f"step {t} of stream 'action': protected" in out
    assert f"its profile value {_g(sched['evidence']['S_syn'][t])}" in out
    rc, out, _ = _explain(capsys, q.path)
    assert rc == 0 and "toywam/tiny recipe toywam-quantwams" in out
    rc, out, _ = _explain(capsys, r.path, "blocks.1.ffn_video.0")
    assert rc == 0 and "outliers: none chosen" in out and "saliency: none" in out and "no GPTQ" in out


def test_unknown_names_are_errors_with_close_matches(art, capsys):
    q, _ = art
    rc, _, err = _explain(capsys, q.path, "blocks.0.atn.out")
    assert rc == 2 and "unknown Linear 'blocks.0.atn.out'" in err and "blocks.0.attn.out" in err
    rc, _, err = _explain(capsys, q.path, "--group", "blocks.0.ffn")
    assert rc == 2 and "unknown group" in err and "blocks.0.ffn.0" in err
    rc, _, err = _explain(capsys, q.path, "--step", 99)
    assert rc == 2 and "no stream of this plan has a step 99" in err
