#!/usr/bin/env python
"""Where does a policy lose push_long? Stage and per-puck distances over an episode.

    python benchmarks/push2d_stage_profile.py [MODEL] [--episodes 64] [--protocol-seed 42] [--every 32]

MODEL is an FP checkpoint or a compiled artifact (default: the bundled Fast-WAM). Runs the first ``--episodes``
D_test states of the protocol seed under the released loop and prints, every ``--every`` steps, how many episodes are
in each stage (0: red not yet placed, 1: red placed, 2: both), the share with each puck inside the tolerance and the
mean puck-goal distances; then the success rate and the quartiles of the final distance of each puck.
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", nargs="?", default=None)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--protocol-seed", type=int, default=42)
    ap.add_argument("--every", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from qwc.benchmark_plugins.push2d import data_roles, get_task, rollout
    from qwc.benchmark_plugins.push2d.fastwam_adapter import make_policy_fn
    from qwc.evaluate import load_model
    from qwc.plugins import registry
    path = a.model or registry().benchmark("push2d").bundled_checkpoint("fastwam", "tiny")
    model, plugin, _ = load_model(path)
    model.eval()
    policy = make_policy_fn(plugin, model, seed=42)
    spec = get_task("push_long")
    rows = []

    def logged(obs):
        s = obs["state"]
        if int(s.t[0]) % a.every < 8:
            d = s.distances()
            rows.append((int(s.t[0]), np.bincount(s.stage, minlength=3), (d <= spec.tol).mean(0), d.mean(0)))
        return policy(obs)

    seeds = data_roles(a.protocol_seed, n_test=a.episodes).test
    r = rollout(logged, spec.name, seeds, privileged=True, progress=False)
    print(f"{path}: push_long, {len(seeds)} D_test episodes of protocol seed {a.protocol_seed}")
    print(f"{'step':>5} {'stage 0/1/2':>14} {'red in':>7} {'blue in':>8} {'red dist':>9} {'blue dist':>10}")
    for t, st, inside, d in rows:
        print(f"{t:5d} {'/'.join(str(int(x)) for x in st):>14} {inside[0]:7.2f} {inside[1]:8.2f} {d[0]:9.3f} {d[1]:10.3f}")
    fd = r["final_dists"]
    q = lambda x: " ".join(f"{v:.3f}" for v in np.quantile(x, [0.25, 0.5, 0.75]))
    print(f"success {r['success'].mean():.3f}; final stage 0/1/2 {'/'.join(str(int(x)) for x in np.bincount(r['stage'], minlength=3))}; "
          f"final distance quartiles red {q(fd[:, 0])}, blue {q(fd[:, 1])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
