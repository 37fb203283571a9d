"""qwc-toywam's own tests: qwc's plugin contract and golden plan/graphs (`pytest --update-goldens` rewrites them)."""
from pathlib import Path

import qwc
from qwc.plugins import registry
from qwc.testing import contract_test

GOLDEN = Path(__file__).parent / "golden" / "tiny-rtn-w4a4"
test_contract = contract_test("toywam", configs=["tiny"])   # every hook of the arch-plugin contract


def test_golden_plan_and_graphs(tmp_path, golden_plan, golden_graph):
    art = qwc.compile(arch="toywam", recipe="rtn-w4a4", out=tmp_path / "a", progress=False, calib_size=2)
    golden_plan(art, GOLDEN)
    golden_graph(art, GOLDEN)
    arch = registry().arch("toywam")   # each golden comes with a numeric bound against the FP model
    fp = arch.build("tiny", seed=art.manifest["checkpoint"]["seeded_random_init"])
    obs = arch.trajectory_obs(arch.calibration_set(fp, 1, 7)[0])
    q, ref = arch.policy(qwc.load(art.path), obs), arch.policy(fp, obs)
    assert 0.0 < float((q - ref).norm() / ref.norm()) < 0.25
