"""qwc.evaluate: protocol bookkeeping, determinism, the `qwc eval` subcommand, and a closed-loop smoke test of the
bundled push2d Fast-WAM checkpoint (fails if its success collapses)."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

import qwc
from qwc.benchmark_plugins import push2d as P
from qwc.benchmark_plugins.push2d.plugin import FASTWAM_CHECKPOINT
from qwc.evaluate import evaluate, format_table, register_cli
from qwc.plugins import registry

BUNDLED = FASTWAM_CHECKPOINT
META = BUNDLED.with_suffix(".json")


@pytest.fixture(scope="module")
def plugin():
    return registry().arch("fastwam")


@pytest.fixture(scope="module")
def random_tiny(plugin):
    return plugin.build("tiny", seed=0)


def test_evaluate_protocol_and_determinism(plugin, random_tiny):
    r1 = evaluate(random_tiny, plugin, "push_short", episodes=3, protocol_seeds=(42, 43), progress=False)
    r2 = evaluate(random_tiny, plugin, "push_short", episodes=3, protocol_seeds=(42, 43), progress=False)
    for k in ("success_mean", "success_std", "success_per_seed", "final_dist_mean", "per_seed", "protocol_seeds"):
        assert k in r1, k
    assert r1["protocol_seeds"] == [42, 43] and len(r1["per_seed"]) == 2
    assert [e["outcomes"] for e in r1["per_seed"]] == [e["outcomes"] for e in r2["per_seed"]]
    assert [e["final_dist"] for e in r1["per_seed"]] == [e["final_dist"] for e in r2["per_seed"]]
    sv = r1["success_per_seed"]
    assert r1["success_mean"] == pytest.approx(np.mean(sv))
    assert r1["success_std"] == pytest.approx(np.std(sv, ddof=1))            # sample std over protocol seeds
    assert r1["per_seed"][0]["episodes"] == 3 and r1["episodes_per_seed"] == 3
    # the test states are the protocol's: data_roles(seed).test prefixes (same for every compared method)
    assert P.data_roles(42, n_test=3).test == P.data_roles(42).test[:3]
    json.dumps(r1)                                                           # JSON-able
    assert "push_short" in format_table([r1])


def test_open_loop_error_vs_reference(plugin, random_tiny):
    other = plugin.build("tiny", seed=1)
    r = evaluate(random_tiny, plugin, "push_long", episodes=2, protocol_seeds=(42,), progress=False,
                 reference=random_tiny, open_loop_trajectories=2, max_steps=16)
    assert r["open_loop"]["rel_mse_mean"] == 0.0                             # a model against itself
    assert r["open_loop"]["noise_floor_rel_mse_mean"] > 0.0
    r2 = evaluate(other, plugin, "push_long", episodes=2, protocol_seeds=(42,), progress=False,
                  reference=random_tiny, open_loop_trajectories=2, max_steps=16)
    assert r2["open_loop"]["rel_mse_mean"] > 0.0


def test_cli_eval_on_checkpoint(tmp_path, plugin, random_tiny):
    ck = tmp_path / "m.pt"
    plugin.save(random_tiny, str(ck))
    p = argparse.ArgumentParser(prog="qwc")
    sub = p.add_subparsers(dest="cmd", required=True)
    register_cli(sub)
    out = tmp_path / "r.json"
    a = p.parse_args(["eval", str(ck), "--benchmark", "push2d", "--task", "push_short", "--episodes", "2",
                      "--seeds", "42,43", "--json", str(out), "--quiet", "--max-steps", "16"])
    assert a.fn(a) == 0
    data = json.loads(out.read_text())
    assert data["task"] == "push_short" and len(data["success_per_seed"]) == 2
    assert data["model"]["kind"] == "checkpoint"


def test_bundled_checkpoint_closed_loop_smoke(plugin):
    """CI's closed-loop smoke: 16 push_short episodes with the bundled FP model, plus its open-loop chunk error vs the
    scripted expert on held-out states. Thresholds come from what the checkpoint measured (its metadata JSON, see
    docs/push2d.md): success may not fall below 60% of the measured test success (minus 10 points for 16 episodes),
    the chunk error may not exceed twice the measured one (a collapsed or random model is far above: ~3.4), and the
    pushing progress may not fall below half the measured one."""
    assert BUNDLED.is_file(), f"bundled checkpoint {BUNDLED} is missing (scripts/train_fastwam_push2d.py writes it)"
    meta = json.loads(META.read_text())
    model = plugin.load(str(BUNDLED))
    assert model.qwc_config == meta["config"]
    r = evaluate(model, plugin, "push_short", episodes=16, protocol_seeds=(42,), progress=False)
    measured = meta["test"]["push_short"]
    print(f"\n[push2d smoke] bundled Fast-WAM push_short: success {r['success_mean']:.3f} over 16 episodes "
          f"(measured {measured['success_mean']:.3f} over {measured['episodes_per_seed']}x3), final dist "
          f"{r['final_dist_mean']:.4f}, chunk error vs expert {r['expert_chunk_rel_mse']:.3f} "
          f"(measured {measured['expert_chunk_rel_mse']:.3f})")
    assert r["success_mean"] >= 0.6 * measured["success_mean"] - 0.1
    assert r["expert_chunk_rel_mse"] <= max(0.6, 2.0 * measured["expert_chunk_rel_mse"])
    # pushing progress: the share of the initial puck-goal distance removed by the end of the episode. While success is
    # rare this is what catches a collapse (a random or frozen model leaves the pucks where they were: progress 0)
    def initial_dist(seeds):
        return float(P.initial_states(list(seeds), "push_short").distances().mean())
    n = measured["episodes_per_seed"]
    init_measured = np.mean([initial_dist(P.data_roles(s).test[:n]) for s in measured["protocol_seeds"]])
    progress_measured = 1.0 - measured["final_dist_mean"] / init_measured
    progress = 1.0 - r["final_dist_mean"] / initial_dist(P.data_roles(42).test[:16])
    print(f"[push2d smoke] pushing progress {progress:.3f} (measured {progress_measured:.3f})")
    if progress_measured > 0.05:
        assert progress >= 0.5 * progress_measured
