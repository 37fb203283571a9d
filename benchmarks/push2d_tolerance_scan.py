#!/usr/bin/env python
"""How much does precision matter on push2d at a given success tolerance?

    python benchmarks/push2d_tolerance_scan.py [--tols 0.015,0.02,0.025,0.03] [--seeds 100]

For each tolerance, the success rate over seeds 4000.. of the scripted expert, of the expert with its actions
quantised to 3 levels per axis, of the expert with N(0, 0.5) action noise, and of the expert's 16-step chunks with
N(0, 0.5) added after planning, executed 8 at a time (the released loop), on both tasks (the figures behind the choice
of tolerance in docs/push2d.md). The tolerance is swapped in this process only.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

import qwc.benchmark_plugins.push2d as P  # noqa: E402
from qwc.benchmark_plugins.push2d import tasks as T  # noqa: E402


def run_expert(task, seeds, noise_std=0.0, quant_levels=None, seed=0):
    s = P.initial_states(seeds, task)
    rng = np.random.default_rng(seed)
    while not s.done.all():
        s = P.step_state(s, P.crude_action(P.expert_action(s), noise_std, quant_levels, rng))
    return s


def run_noisy_chunks(task, seeds, noise_std, execute_steps=8, seed=0):
    """The expert's open-loop 16-step chunks with N(0, noise_std) added *after* planning (errors the plan does not
    know of, as a learned chunk policy's are), executed ``execute_steps`` at a time: the released Fast-WAM loop."""
    policy = P.ExpertChunkPolicy(task, 16)
    rng = np.random.default_rng(seed)

    def noisy(obs):
        c = policy(obs)
        return c + noise_std * rng.standard_normal(c.shape)

    return P.rollout(noisy, task, seeds, execute_steps=execute_steps, privileged=True, progress=False)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tols", default="0.015,0.02,0.025,0.03")
    ap.add_argument("--seeds", type=int, default=100)
    a = ap.parse_args(argv)
    seeds = list(range(4000, 4000 + a.seeds))
    original = dict(T.TASKS)
    print(f"{'tol':>6} {'task':<11} {'expert':>7} {'3-level':>8} {'noise 0.5':>10} {'chunks+noise 0.5':>17} "
          f"{'median steps':>13}")
    try:
        for tol in [float(x) for x in a.tols.split(",")]:
            for k in original:
                T.TASKS[k] = dataclasses.replace(original[k], tol=tol)
            for task in original:
                e = run_expert(task, seeds)
                q = run_expert(task, seeds, quant_levels=3)
                n = run_expert(task, seeds, noise_std=0.5, seed=1)
                c = run_noisy_chunks(task, seeds, 0.5)
                med = np.median(e.steps_to_success[e.success]) if e.success.any() else float("nan")
                print(f"{tol:6.3f} {task:<11} {e.success.mean():7.2f} {q.success.mean():8.2f} {n.success.mean():10.2f} "
                      f"{c['success'].mean():17.2f} "
                      f"{med:9.0f}/{original[task].max_steps}")
    finally:
        T.TASKS.update(original)


if __name__ == "__main__":
    main()
