"""The push2d training scripts end to end on the CPU, at a few steps: data, the shared loop of qwc.benchmark_plugins.training
(EMA, evaluations, DAgger, the best checkpoint on disk), the released checkpoint layout and the metadata JSON."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from qwc.benchmark_plugins import training as T
from qwc.benchmark_plugins.push2d.roles import TRAIN_SEED_BASE as P2_BASE
from qwc.plugins import registry

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _script(name):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fastwam_script_trains_with_dagger_and_writes_released_layout(tmp_path, capsys):
    mod = _script("train_fastwam_push2d")
    out = tmp_path / "fw.pt"
    mod.main(["--config", "tiny", "--threads", "1", "--steps", "6", "--batch", "4", "--warmup", "2",
              "--demos-short", "2", "--demos-long", "2", "--evals", "2", "--val-episodes", "1",
              "--dagger-rounds", "1", "--dagger-episodes", "1", "--no-progress", "--out", str(out)])
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["steps"] == 6 and meta["arch"] == "fastwam"
    assert [e["step"] for e in meta["validation"]["history"]] == [3, 6]     # every 3 steps, and after the last
    assert meta["best_step"] in (3, 6)
    rounds = meta["data"]["dagger"]["rounds"]
    assert len(rounds) == 1 and rounds[0]["step"] == 3 and rounds[0]["push_long"]["examples"] > 0
    assert meta["data"]["examples"] == rounds[0]["examples_now"]
    assert set(meta["final_losses"]) == {"video", "action", "total"}
    assert all(torch.isfinite(torch.tensor(v)) for v in meta["final_losses"].values())
    assert meta["loss_history"][0]["step"] == 0 and "grad_norm" in meta["loss_history"][0]
    plugin = registry().arch("fastwam")
    model = plugin.load(str(out))                       # the released layout, through the strict loader
    best = [e for e in meta["validation"]["history"] if e["step"] == meta["best_step"]]
    assert best and meta["validation"]["best"]["push_short"]["success"] == best[-1]["push_short"]
    assert sum(p.numel() for p in model.parameters()) == meta["parameters"]
    assert meta["matmul_precision"] == "highest"        # a CPU run ignores the default TF32 request


def test_fastwam_continuation_evaluates_its_init_and_drives_dagger_before_training(tmp_path):
    mod = _script("train_fastwam_push2d")
    plugin = registry().arch("fastwam")
    init = tmp_path / "init.pt"
    plugin.save(plugin.build("tiny", seed=3), str(init))
    out = tmp_path / "fw.pt"
    mod.main(["--config", "tiny", "--threads", "1", "--steps", "4", "--batch", "4", "--warmup", "1",
              "--demos-short", "1", "--demos-long", "1", "--evals", "1", "--val-episodes", "1", "--init", str(init),
              "--dagger-before", "1", "--dagger-rounds", "1", "--dagger-episodes", "1",
              "--dagger-offset", str(mod.DAGGER_OFFSET + 10_000), "--no-progress", "--out", str(out)])
    meta = json.loads(out.with_suffix(".json").read_text())
    assert [e["step"] for e in meta["validation"]["history"]] == [0, 4]       # the init itself, then the end
    rounds = meta["data"]["dagger"]["rounds"]
    assert [r["step"] for r in rounds] == [0, 2]                                 # one before training, one during it
    assert rounds[0]["push_short"]["seeds"][0] == mod.DAGGER_OFFSET + 10_000     # seeds from the offset on
    assert rounds[1]["push_short"]["seeds"][0] > rounds[0]["push_long"]["seeds"][0]
    assert meta["data"]["dagger"]["before_training"] == 1
    with pytest.raises(SystemExit, match="--dagger-before needs --init"):
        mod.main(["--dagger-before", "1", "--out", str(tmp_path / "x.pt")])
    with pytest.raises(SystemExit, match="--dagger-offset"):
        mod.main(["--dagger-offset", "5", "--out", str(tmp_path / "x.pt")])
    assert not (tmp_path / "x.pt").exists()


def test_lingbot_script_trains_and_carries_lineage(tmp_path):
    mod = _script("train_lingbot_push2d")
    first = tmp_path / "lb1"
    common = ["--threads", "1", "--steps", "4", "--batch", "2", "--warmup", "1", "--demos-short", "2",
              "--demos-long", "2", "--evals", "1", "--val-episodes", "1", "--no-progress"]
    mod.main(common + ["--out", str(first)])
    meta1 = json.loads((tmp_path / "lb1.json").read_text())
    assert meta1["steps"] == 4 and len(meta1["lineage"]) == 1 and meta1["lineage"][0]["init"] is None
    assert [e["step"] for e in meta1["validation"]["history"]] == [4]
    second = tmp_path / "lb2"
    mod.main(common + ["--init", str(first), "--out", str(second), "--history-dropout", "0.5"])
    meta2 = json.loads((tmp_path / "lb2.json").read_text())
    assert [s["init"] for s in meta2["lineage"]] == [None, str(first)]     # the --init folder's lineage carried on
    assert meta2["args"]["history_dropout"] == 0.5
    registry().arch("lingbot_va").load(str(second))


def test_lingbot_script_dagger_round_adds_model_driven_sequences(tmp_path):
    mod = _script("train_lingbot_push2d")
    out = tmp_path / "lb"
    mod.main(["--threads", "1", "--steps", "4", "--batch", "2", "--warmup", "1", "--demos-short", "1",
              "--demos-long", "1", "--evals", "1", "--val-episodes", "1", "--no-progress", "--dagger-rounds", "1",
              "--dagger-episodes", "2", "--dagger-driven", "0.5", "--out", str(out)])
    meta = json.loads((tmp_path / "lb.json").read_text())
    dg = meta["data"]["dagger"]
    assert len(dg["rounds"]) == 1 and dg["rounds"][0]["step"] == 2 and dg["driven_chunk_frac"] == 0.5
    r = dg["rounds"][0]
    assert r["push_short"]["seeds"] == [mod.DAGGER_OFFSET + P2_BASE, mod.DAGGER_OFFSET + P2_BASE + 1]
    assert r["push_long"]["seeds"][0] == mod.DAGGER_OFFSET + P2_BASE + 2
    demo = meta["data"]["demos"]
    for task in ("push_short", "push_long"):      # the round's sequences are in the sampler beside the demos'
        assert r[task]["sequences"] > 0 and r[task]["scored_chunks"] > 0
        assert meta["data"]["sequences"][task] == demo[task]["sequences"] + r[task]["sequences"]
    late = tmp_path / "late"
    mod.main(["--threads", "1", "--steps", "8", "--batch", "2", "--warmup", "1", "--demos-short", "1",
              "--demos-long", "1", "--evals", "1", "--val-episodes", "1", "--no-progress", "--dagger-rounds", "1",
              "--dagger-episodes", "1", "--dagger-from", "0.5", "--out", str(late)])
    rounds = json.loads((tmp_path / "late.json").read_text())["data"]["dagger"]["rounds"]
    assert [x["step"] for x in rounds] == [6]          # halfway through the second half
    with pytest.raises(SystemExit, match="--dagger-from"):
        mod.main(["--dagger-from", "1.0", "--out", str(tmp_path / "x")])


def test_metaworld_script_trains(tmp_path):
    pytest.importorskip("metaworld")
    mod = _script("train_fastwam_metaworld")
    out = tmp_path / "mw.pt"
    mod.main(["--steps", "4", "--batch", "2", "--warmup", "1", "--demos", "1", "--demo-max-steps", "20", "--evals", "2",
              "--val-episodes", "1", "--val-max-steps", "10", "--out", str(out)])
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["steps"] == 4 and [e["step"] for e in meta["validation"]["history"]] == [2, 4]
    assert meta["validation"]["best"]["step"] == meta["best_step"] == 4      # a later equal score wins
    registry().arch("fastwam").load(str(out))


def test_train_loop_budget_evals_time_limit_and_best():
    """The loop's bookkeeping without a model: --budget-minutes sets the step count from the calibration steps, --evals
    spaces the evaluations, evaluation and extra time are not training time, the best score is kept."""
    clock = [0.0]
    loop = T.TrainLoop(steps=1000, budget_minutes=1.0, evals=4, calibrate_steps=10, timer=lambda: clock[0])
    scores = {}
    seen = []
    while loop.running():
        clock[0] += 0.5                                 # 0.5 s a step -> 120 steps in the minute
        loop.step_done({"total": 1.0, "video": 0.5, "action": 0.5}, grad_norm=1.0, lr=1e-3)
        if loop.eval_due():
            with loop.timed("eval"):
                clock[0] += 100.0                       # evaluations do not count against the budget
                seen.append(loop.step)
                loop.offer(loop.step, key=scores.setdefault(loop.step, -abs(loop.step - 60)), state={"s": loop.step})
    assert loop.steps == 120 and loop.step == 120
    assert seen == [30, 60, 90]                         # the final evaluation is the caller's, after the loop
    assert loop.best["step"] == 60 and loop.best["state"] == {"s": 60}
    assert loop.timing()["eval"] == pytest.approx(300.0) and loop.timing()["train"] == pytest.approx(60.0)
    limited = T.TrainLoop(steps=1000, time_limit_minutes=0.1, timer=lambda: clock[0])
    while limited.running():
        clock[0] += 1.0
        limited.step_done({"total": 1.0}, grad_norm=0.0, lr=0.0)
    assert limited.step == 7 and limited.stopped_by_time      # stops once more than 6 s of training have passed


def test_cuda_matmul_precision_leaves_cpu_runs_in_full_fp32():
    before = torch.get_float32_matmul_precision()
    assert T.cuda_matmul_precision(torch.device("cpu"), "high") == "highest"
    assert torch.get_float32_matmul_precision() == before
    with pytest.raises(ValueError, match="'tf32'"):
        T.cuda_matmul_precision(torch.device("cpu"), "tf32")


@pytest.mark.parametrize("script", sorted(p.name for p in (Path(__file__).parents[1] / "scripts").glob("*.sh")))
def test_device_shell_scripts_parse(script):
    # the GPU chains run only on a lent device: a syntax error there costs a device session, so bash checks them here
    import subprocess
    path = Path(__file__).parents[1] / "scripts" / script
    r = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
