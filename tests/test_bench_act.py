"""benchmarks/bench_act.py --smoke: every variant of the activation-quantizer benchmark runs in the CPU interpreter
and its bytes equal qwc's emulator quantizer (the same check that gates the GPU timings)."""
import json
import os
import subprocess
import sys

import pytest
import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the smoke mode is the CPU interpreter run")
def test_bench_act_smoke(tmp_path):
    env = dict(os.environ, TRITON_INTERPRET="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "bench_act.py"), "--smoke", "--out",
                        str(tmp_path)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "bench_act.json").read_text())
    assert res["failures"] == 0 and res["rows"]
    names = {row["variant"] for row in res["rows"]}
    assert {"row", "split", "row_noperm"} <= names
    assert all(row["bytes_equal"] for row in res["rows"])
    assert any(row["variant"].startswith("split") and row["programs"] > row["T"] for row in res["rows"])
    assert (tmp_path / "bench_act.md").exists()
