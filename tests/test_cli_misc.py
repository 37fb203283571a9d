"""Small CLI contracts: `qwc plugins` shows recipe pipelines under JSON key "passes", `compile --help` names the real
default recipe, a closed stdout pipe (`qwc ... | head`) ends quietly."""
from __future__ import annotations

import io
import json
import os
import sys

from qwc.cli import build_parser, main


def test_plugins_lists_recipe_pipelines(capsys):
    assert main(["plugins", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert "passs" not in data and "assign_formats" in {p["name"] for p in data["passes"]}
    rtn = next(r for r in data["recipes"] if r["name"] == "rtn-w4a4")
    assert rtn["pipeline"] == "assign_formats{w=nvfp4,a=nvfp4}"
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "passes:" in out and "pipeline: assign_formats{w=nvfp4,a=nvfp4}" in out


def test_compile_help_names_the_default_recipe():
    from qwc.compiler import default_recipe
    from qwc.plugins import registry
    text = build_parser()._subparsers._group_actions[0].choices["compile"].format_help()
    reg = registry()
    assert default_recipe(reg, reg.arch("fastwam"), "tiny") == "quantwams" and "quantwams for an arch" in text
    assert default_recipe(reg, reg.arch("fastwam"), "full") == "quantwams-synthetic"
    assert "quantwams-synthetic for any other" in " ".join(text.split())


def test_closed_stdout_pipe_is_not_a_traceback(monkeypatch, capsys):
    r, w = os.pipe()
    os.close(r)                                   # the reader (`head`) has gone away
    out = io.TextIOWrapper(os.fdopen(w, "wb", buffering=0), write_through=True)
    monkeypatch.setattr(sys, "stdout", out)
    try:
        assert main(["plugins"]) == 141
    finally:
        monkeypatch.undo()
        out.close()
    assert "Traceback" not in capsys.readouterr().err
