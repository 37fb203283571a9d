"""Golden graphs and plans of the tiny Fast-WAM, each paired with a numeric bound against the FP model.

Regenerate on purpose with `pytest tests/test_golden.py --update-goldens` and review the diff.
"""
from pathlib import Path

import pytest

import qwc

from helpers import compile_tiny, fastwam, rel_err, tiny_checkpoint

GOLDEN = Path(__file__).parent / "golden" / "fastwam_tiny"
BOUNDS = {"fp16": 1e-6, "rtn-w4a4": 0.10}   # relative L2 error of one action chunk vs the FP model


@pytest.mark.parametrize("recipe", sorted(BOUNDS))
def test_golden(recipe, tmp_path, request):
    art = compile_tiny(tmp_path, recipe)
    files = ["plan.json"] + [f"graphs/{m}.txt" for m in ("video_prefill", "action_denoise")]
    for rel in files:
        got = (art.path / rel).read_text()
        ref = GOLDEN / recipe / rel
        if request.config.getoption("--update-goldens"):
            ref.parent.mkdir(parents=True, exist_ok=True)
            ref.write_text(got)
        assert ref.exists(), f"missing golden {ref}; run pytest --update-goldens"
        assert got == ref.read_text(), f"{rel} of {recipe} differs from {ref} (intended? --update-goldens)"
    p = fastwam()
    fp = p.load(str(tiny_checkpoint(tmp_path)), "tiny")
    obs = p.trajectory_obs(p.calibration_set(fp, 1, 11)[0])
    assert rel_err(p.policy(qwc.load(art.path), obs), p.policy(fp, obs)) <= BOUNDS[recipe]
