#!/usr/bin/env python
"""Regenerate push2d expert demonstrations deterministically.

    python scripts/make_demos.py --task push_long --num 32 --out demos_long.npz

Seeds are the training range (``qwc.benchmark_plugins.push2d.train_seeds``): ``offset .. offset+num-1``,
disjoint from every evaluation role of ``data_roles``. ``--noise`` adds DART noise to the executed
actions of a fraction ``--noisy-frac`` of the trajectories (the others are clean); labels are
always the clean expert actions. Same arguments -> byte-identical arrays.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from qwc.benchmark_plugins.push2d.demos import collect_demos  # noqa: E402
from qwc.benchmark_plugins.push2d import TASKS, train_seeds  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="push_short", choices=sorted(TASKS))
    ap.add_argument("--num", type=int, default=32, help="number of trajectories")
    ap.add_argument("--offset", type=int, default=0, help="first training seed")
    ap.add_argument("--noise", type=float, default=0.0, help="DART noise std on executed actions")
    ap.add_argument("--noisy-frac", type=float, default=1.0, help="fraction of trajectories with noise")
    ap.add_argument("--frame-stride", type=int, default=1, help="keep every k-th frame")
    ap.add_argument("--batch", type=int, default=256, help="trajectories collected in lockstep")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    seeds = train_seeds(args.num, args.offset)
    n_noisy = int(round(args.noisy_frac * args.num))
    noise = np.where(np.arange(args.num) < n_noisy, args.noise, 0.0)
    t0 = time.time()
    parts = [collect_demos(args.task, seeds[i:i + args.batch], noise[i:i + args.batch], args.frame_stride,
                           progress=True) for i in range(0, args.num, args.batch)]
    demos = parts[0] if len(parts) == 1 else _concat(parts)
    demos.save(args.out)
    print(f"{args.task}: {len(demos)} trajectories, success {demos.success.mean():.3f}, "
          f"mean length {demos.lengths.mean():.1f}, frames {demos.frames.shape[0]}, "
          f"{os.path.getsize(args.out) / 1e6:.1f} MB -> {args.out} ({time.time() - t0:.1f}s)")


def _concat(parts):
    from qwc.benchmark_plugins.push2d.demos import Demos
    cat = lambda k: np.concatenate([getattr(p, k) for p in parts])  # noqa: E731
    keys = ["seeds", "lengths", "noise_std", "success", "steps_to_success", "final_dist", "proprio",
            "states", "actions", "exec_actions", "frames", "goals"]
    kw = {k: cat(k) for k in keys}
    return Demos(task=parts[0].task, frame_stride=parts[0].frame_stride,
                 ids=np.arange(len(kw["seeds"]), dtype=np.int64), **kw)


if __name__ == "__main__":
    main()
