"""Golden graphs and plans of the tiny Fast-WAM and LingBot-VA, each paired with a numeric bound against the FP model.

Regenerate on purpose with `pytest tests/test_golden.py --update-goldens` and review the diff.
"""
from pathlib import Path

import pytest

import qwc
from qwc.plugins import registry

from helpers import compile_tiny, rel_err, tiny_checkpoint
from qwc.benchmark import calibration_for

GOLDEN = Path(__file__).parent / "golden"
# relative L2 error of one policy call's action chunk vs the FP model (seeded random tiny models)
BOUNDS = {("fastwam", "fp16"): 1e-6, ("fastwam", "rtn-w4a4"): 0.10,
          ("lingbot_va", "fp16"): 1e-6, ("lingbot_va", "rtn-w4a4"): 0.15}


@pytest.mark.parametrize("arch, recipe", sorted(BOUNDS))
def test_golden(arch, recipe, tmp_path, golden_plan, golden_graph):
    art = compile_tiny(tmp_path, recipe, arch=arch, calib_size=2)
    p = registry().arch(arch)
    fp = p.load(str(tiny_checkpoint(tmp_path, arch=arch)), "tiny")
    golden_plan(art, GOLDEN / f"{arch}_tiny" / recipe)     # the fixtures of qwc's pytest plugin (qwc.testing)
    golden_graph(art, GOLDEN / f"{arch}_tiny" / recipe, modes=[m.name for m in p.modes(fp)])
    obs = p.trajectory_obs(calibration_for(p, fp, 1, 11)[0])
    assert rel_err(p.policy(qwc.load(art.path), obs), p.policy(fp, obs)) <= BOUNDS[(arch, recipe)]
