"""Catalogue, result files of other commands: `qwc eval --json PATH` never overwrites a file qwc did not write nor
writes inside an input or an artifact, and says so before the (long) evaluation; `qwc compile --emit onnx` checks
the export folder before compiling."""
from __future__ import annotations

import json

import pytest

from helpers import compile_tiny
from reliability_util import FAST, assert_fails, assert_no_partial, cli, tree


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    return compile_tiny(tmp_path_factory.mktemp("res"), "fp16", calib_size=2).path


def _eval(art, path, *extra):
    return ["eval", art, "--benchmark", "push2d", "--task", "push_short", "--episodes", "1", "--seeds", "42",
            "--max-steps", "8", "--quiet", "--json", path, *extra]


def test_eval_json_refusals_come_before_any_work(art, tmp_path, capsys, monkeypatch):
    import qwc.evaluate as E

    def never(*a, **k):
        raise AssertionError("the evaluation ran although --json was refused")

    monkeypatch.setattr(E, "evaluate", never)
    mine = tmp_path / "notes.json"
    mine.write_text('{"my": "data"}')
    assert_fails(capsys, _eval(art, mine), f"{mine} exists and is not a 'qwc-eval' result qwc wrote")
    assert mine.read_text() == '{"my": "data"}'
    before = tree(art)
    assert_fails(capsys, _eval(art, art / "plan.json"), f"is (inside) the input {art}")
    assert_fails(capsys, _eval(art, tmp_path), "exists and is not a regular file")
    assert_fails(capsys, _eval(art, tmp_path / "no" / "r.json"), f"parent directory {tmp_path / 'no'} of")
    assert tree(art) == before


def test_eval_json_written_whole_and_replaced_when_its_own(art, tmp_path, capsys):
    out = tmp_path / "r.json"
    for _ in range(2):          # the second run replaces the first result
        code, err = cli(capsys, *_eval(art, out))
        assert code == 0, err
        data = json.loads(out.read_text())
        assert data["format"] == "qwc-eval" and data["task"] == "push_short"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]     # no temporary sibling


def test_compile_emit_onnx_checks_the_export_folder_first(art, tmp_path, capsys, monkeypatch):
    import qwc.compiler as C

    def never(*a, **k):
        raise AssertionError("compiled although the export folder was refused")

    monkeypatch.setattr(C, "_compile_into", never)
    out = tmp_path / "o"
    user = tmp_path / "o-onnx"
    user.mkdir()
    (user / "mine.onnx").write_bytes(b"my model")
    assert_fails(capsys, ["compile", *FAST, "--calib-size", "2", "--out", out, "--emit", "onnx"],
                 f"output directory {user} is not a qwc ONNX export qwc wrote")
    assert (user / "mine.onnx").read_bytes() == b"my model"
    assert_no_partial(out)
