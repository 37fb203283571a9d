"""qwc.executor and the commands that fan out through it: results gathered in submission order, a failing unit
retried once and then reported with its error; on Ray (local, 2 CPUs, one instance for the module): a killed worker
retried, an unreachable --ray-address refused at once, and a paper-table slice and a sharded `qwc eval` giving the
same JSON as the serial runs."""
import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest

import qwc
from qwc.errors import QwcError
from qwc.plugins import registry
from qwc.executor import LocalExecutor, check_reachable, make_executor

ROOT = Path(__file__).resolve().parents[1]
CKPT = Path(registry().benchmark("push2d").bundled_checkpoint("fastwam", "tiny"))
TIMING = ("wall_s", "compile_s")       # the only fields that may differ between two runs of a unit


def _square_or_fail(x):
    if x == 3:
        raise ValueError("three is refused")
    return x * x


def test_local_executor_order_retry_and_reported_failure(capsys):
    calls = []

    def flaky(x):                       # fails on its first attempt only
        calls.append(x)
        if x == 1 and calls.count(1) == 1:
            raise RuntimeError("transient")
        return _square_or_fail(x)
    outs = LocalExecutor(1).map(flaky, [(i,) for i in range(5)], labels=[f"u{i}" for i in range(5)])
    assert [o.value for o in outs] == [0, 1, 4, None, 16]                 # submission order, the failure kept
    assert [o.attempts for o in outs] == [1, 2, 1, 2, 1]                  # retried once, never more
    assert not outs[3].ok and "ValueError: three is refused" in outs[3].error and outs[3].label == "u3"
    err = capsys.readouterr().err
    assert "u1: attempt 1 failed (RuntimeError: transient); retrying" in err
    assert "[units: 4 done, 1 failed, 0 remaining (0 running)" in err     # the live count reaches the end


def test_executor_choices_are_checked():
    with pytest.raises(QwcError, match="--executor must be one of local, ray"):
        make_executor("dask")
    with pytest.raises(QwcError, match="--ray-address is for --executor ray"):
        make_executor("local", address="127.0.0.1:6379")
    with pytest.raises(QwcError, match="--workers must be a positive integer"):
        LocalExecutor(0)


def test_unreachable_ray_address_fails_at_once():
    t0 = time.monotonic()
    with pytest.raises(QwcError, match=r"no Ray head reachable at 127\.0\.0\.1:9"):
        check_reachable("127.0.0.1:9")
    with pytest.raises(QwcError, match="expected HOST:PORT"):
        check_reachable("somehost")
    assert time.monotonic() - t0 < 10


# --------------------------------------------------------------------------------------------------------------------
# Ray: one local instance (2 CPUs) shared by the tests below
# --------------------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ray_ex():
    ray = pytest.importorskip("ray")
    from qwc.executor import RayExecutor
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])     # workers cannot import this test module
    ex = RayExecutor(num_cpus=2, pythonpath=[str(ROOT / "benchmarks"), str(ROOT)])
    yield ex
    ex._owns = True                 # the fixture started it: stop it
    ex.close()


def test_ray_retries_a_killed_worker_and_keeps_order(ray_ex, tmp_path):
    marker = tmp_path / "killed"

    def die_once(x, marker=str(marker)):
        if x == 2 and not os.path.exists(marker):
            open(marker, "w").close()
            os.kill(os.getpid(), signal.SIGKILL)        # the worker dies mid-unit
        return x + 100
    outs = ray_ex.map(die_once, [(i,) for i in range(4)], progress=False)
    assert marker.exists()
    assert [o.value for o in outs] == [100, 101, 102, 103]
    assert [o.attempts for o in outs] == [1, 1, 2, 1]
    outs = ray_ex.map(_square_or_fail, [(3,), (2,)], progress=False)
    assert not outs[0].ok and outs[0].attempts == 2 and "three is refused" in outs[0].error and outs[1].value == 4


def test_unreachable_ray_address_cli(capsys):
    pytest.importorskip("ray")
    from qwc.cli import main
    t0 = time.monotonic()
    assert main(["eval", str(CKPT), "--episodes", "4", "--executor", "ray", "--ray-address", "127.0.0.1:9"]) == 2
    assert "no Ray head reachable at 127.0.0.1:9" in capsys.readouterr().err
    assert time.monotonic() - t0 < 15


def _strip(d):
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k not in TIMING}
    return d


def test_paper_table_slice_through_ray_matches_serial(ray_ex, tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import paper_tables
    monkeypatch.chdir(tmp_path)
    args = ["--episodes", "1", "--seeds", "42,43", "--archs", "fastwam", "--recipes", "fp16", "--calib-size", "4",
            "--open-loop-trajectories", "2"]
    for ex in ("local", "ray"):
        assert paper_tables.main(args + ["--executor", ex, "--results", f"res_{ex}", "--workdir", f"w_{ex}",
                                         "--out", f"{ex}.md"]) == 0
    files = sorted(p.name for p in (tmp_path / "res_local").glob("*.json"))
    assert len(files) == 2 and files == sorted(p.name for p in (tmp_path / "res_ray").glob("*.json"))
    for f in files:
        a, b = (json.loads((tmp_path / d / f).read_text()) for d in ("res_local", "res_ray"))
        assert _strip(a) == _strip(b), f
    # resumption: the stored units are not run again
    assert paper_tables.main(args + ["--executor", "ray", "--results", "res_ray", "--workdir", "w_ray",
                                     "--out", "again.md"]) == 0
    assert (tmp_path / "again.md").read_text().split("\n", 8)[8:] == (tmp_path / "ray.md").read_text().split("\n", 8)[8:]


def test_sharded_eval_through_ray_matches_one_batch(ray_ex, tmp_path):
    from qwc.cli import main
    base = ["eval", str(CKPT), "--task", "push_short", "--episodes", "6", "--seeds", "42,43", "--max-steps", "48",
            "--quiet"]
    assert main(base + ["--json", str(tmp_path / "serial.json")]) == 0
    assert main(base + ["--json", str(tmp_path / "local4.json"), "--episode-batch", "4"]) == 0
    assert main(base + ["--json", str(tmp_path / "ray4.json"), "--episode-batch", "4", "--executor", "ray"]) == 0
    serial = _strip(json.loads((tmp_path / "serial.json").read_text()))
    assert len(serial["per_seed"]) == 2 and len(serial["per_seed"][0]["outcomes"]) == 6
    for f in ("local4.json", "ray4.json"):
        assert _strip(json.loads((tmp_path / f).read_text())) == serial, f
    with pytest.raises(QwcError, match="--episode-batch must be 4 or more"):
        from qwc.eval_shards import shards
        shards(6, 2)
