"""Catalogue, extreme values and calibration schemas.

Extreme weights: a checkpoint row that dominates its Linear (1e30 beside rows of ~0.1) makes NVFP4's per-tensor scale
flush every other row to exactly 0, and a layer of 3e38 overflows float32 when applied; both are compile-time errors
naming the Linear and the row (qwc.extremes defines flush and overflow). Calibration data is checked against the
arch's declared schema (ArchPlugin.calibration_schema) before any pass, whatever the recipe: fp16 calibrates nothing
and used to record wrong-shaped data in the manifest."""
from __future__ import annotations

import pytest
import torch

from reliability_util import FAST, assert_fails, assert_no_partial, calib_file, cli, fastwam_trajectory

from qwc.extremes import find_bad
from qwc.plugins import registry

FQN = "mot.mixtures.action.blocks.0.ffn.0"


def _checkpoint(tmp_path, name, edit):
    p = registry().arch("fastwam")
    m = p.build("tiny", seed=0)
    with torch.no_grad():
        edit(m.get_submodule(FQN).weight)
    path = tmp_path / name
    p.save(m, path)
    return path


def test_a_dominating_row_that_flushes_the_others_to_zero(tmp_path, capsys):
    ck = _checkpoint(tmp_path, "row.pt", lambda w: w[3].fill_(1e30))
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--quiet", "--checkpoint", ck, "--pipeline", "assign_formats{w=nvfp4,a=nvfp4}",
                          "--calib-size", "2", "--out", out],
                 f"{FQN}: weight format nvfp4: row 0, columns [0, 16) (largest |value| ", "quantize to all zeros: "
                 "the tensor's largest |value| 1e+30 leaves no scale for them")
    assert_no_partial(out)
    # at full precision the row is carried exactly, but the model's forward overflows: refused as the checkpoint's
    # fault (the plugin contract's non-finite output checks, deferred past the extreme-value check)
    assert_fails(capsys, ["compile", *FAST, "--checkpoint", ck, "--calib-size", "2", "--out", tmp_path / "fp"],
                 "outputs are NaN or Inf on the plugin's example inputs", "weights overflow float32")
    assert_no_partial(tmp_path / "fp")


def test_a_layer_that_overflows_when_applied(tmp_path, capsys):
    ck = _checkpoint(tmp_path, "huge.pt", lambda w: w.fill_(3e38))
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", *FAST, "--checkpoint", ck, "--calib-size", "2", "--out", out],
                 f"{FQN}: weight format fp32: row 0 (largest |value| 3e+38) overflows float32 when applied")
    assert_no_partial(out)


def test_the_definitions_of_flush_and_overflow():
    src = torch.tensor([[1.0, 0.0, 0.0, 5.0], [0.0, 0.0, 0.0, 0.0], [2.0, 3.0, 1e-9, 0.0]])
    assert find_bad(src, src, 2) is None
    assert find_bad(src, src * torch.tensor([1.0, 1.0, 0.0, 1.0]), 2) == ("flush", 2, (2, 4))   # 1e-9 -> [0, 0]
    assert find_bad(src, src * torch.tensor([1.0, 1.0, 0.0, 1.0]), None) is None    # per-row: row 2 keeps 2, 3
    assert find_bad(src, torch.zeros(3, 4).index_fill(1, torch.tensor([3]), 5.0), 2) == ("flush", 0, (0, 2))
    assert find_bad(src, torch.zeros(3, 4), None) == ("flush", 0, (0, 4))    # row 1 (all zero) never flushes
    huge = src.clone()
    huge[2] = 3e38
    assert find_bad(src, huge, 2) == ("overflow", 2, None)                          # |values| sum to inf
    assert find_bad(src, src.index_fill(1, torch.tensor([1]), float("nan")), 2) == ("overflow", 0, None)
    # a wider decode (NVFP4's zero-padded last block) is compared on the source's columns
    assert find_bad(src[:, :3], torch.nn.functional.pad(src[:, :3], (0, 13)), 16) is None


def _activation_checkpoint(tmp_path):
    """One channel of the action expert's text embedding output biased to 1e7: every context token reaching the action
    cross-attention k / v carries a channel 10^6 times its neighbours."""
    p = registry().arch("fastwam")
    m = p.build("tiny", seed=0)
    with torch.no_grad():
        m.get_submodule("mot.mixtures.action.text_embedding.2").bias[5] = 1e7
    path = tmp_path / "act.pt"
    p.save(m, path)
    return path


def test_calibration_activations_that_flush_under_the_final_plan(tmp_path, capsys):
    ck = _activation_checkpoint(tmp_path)
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", "--quiet", "--checkpoint", ck, "--calib-size", "2", "--out", out,
                          "--pipeline", "assign_formats{w=nvfp4,a=nvfp4},smooth{alpha=0}"],
                 "mot.mixtures.action.blocks.0.cross_attn.k: activation format nvfp4 on calibration trajectory 0 "
                 "(mode action_denoise, step 0): the token, columns [16, 32) (largest |value| ",
                 "quantize to all zeros: the token's largest |value| 1.25e+06 leaves no scale for them")
    assert_no_partial(out)
    # the same tokens with the dominating channel moved to the BF16 outlier path by a later decision: no error
    rc, err = cli(capsys, "compile", "--quiet", "--checkpoint", ck, "--calib-size", "2", "--out", tmp_path / "ok",
                  "--pipeline", "assign_formats{w=nvfp4,a=nvfp4},reorder{channels=1}")
    assert rc == 0, err


# ------------------------------------------------------------------------------------------ calibration schema

def _traj(i, **edits):
    t = fastwam_trajectory(i)
    for k, v in edits.items():
        if v is None:
            t.pop(k)
        else:
            t[k] = v(t[k]) if callable(v) else v
    return t


@pytest.mark.parametrize("edit, needle", [
    ({"context": lambda c: c[:, :7]}, "calibration trajectory 1: field 'context' has shape (2, 7, 64), expected "
                                      "(P, 8, 64) (dim 1 is 7; bound so far: P=2)"),
    ({"proprio": lambda p: p[:1]}, "field 'proprio' has shape (1, 4), expected (P, 4) (dim 0 is 1; bound so far: P=2)"),
    ({"video": lambda v: v.double()}, "field 'video' is torch.float64 of shape (2, 48, 3, 16, 16), expected "
                                      "torch.float32 of shape (P, 48, 3, 16, 16)"),
    ({"actions": lambda a: a[..., :1]}, "field 'actions' has shape (2, 16, 1), expected (P, 16, 2)"),
    ({"proprio": None}, "calibration trajectory 1: fields missing ['proprio'], unexpected []"),
    ({"extra": torch.zeros(1)}, "fields missing [], unexpected ['extra']"),
    ({"seed": "7"}, "field 'seed' is '7', expected int"),
])
def test_calibration_data_against_the_arch_schema_for_every_recipe(tmp_path, capsys, edit, needle):
    calib = calib_file(tmp_path / "cal.pt", [fastwam_trajectory(0), _traj(1, **edit)])
    out = tmp_path / "out"
    assert_fails(capsys, ["compile", *FAST, "--calib", calib, "--out", out], needle)
    assert_no_partial(out)


def test_lingbot_schema_binds_the_chunk_count(tmp_path):
    """LingBot-VA: video frames and actions are k chunks each, the same k; frame_chunk must be the config's."""
    from qwc.compiler import check_calibration_schema
    from qwc.errors import CalibrationError
    p = registry().arch("lingbot_va")
    m = p.build("tiny", device="meta")
    good = p.synthetic_calibration_set(m, 1, 0)
    check_calibration_schema(p, m, good)
    t = dict(good[0], actions=good[0]["actions"][:, :good[0]["action_tokens"]])     # one chunk of actions, k of video
    with pytest.raises(CalibrationError, match=r"field 'video' has shape \(2, 48, 4, 4, 4\), expected "
                                               r"\(P, 48, k\*2, 4, 4\) \(dim 2 is 4; bound so far: P=2, k=1\)"):
        check_calibration_schema(p, m, [t])
    with pytest.raises(CalibrationError, match=r"field 'frame_chunk' is 3, expected int == 2"):
        check_calibration_schema(p, m, [dict(good[0], frame_chunk=3)])
