#!/usr/bin/env python
"""Create, reset and step one LIBERO task, timing each part (needs the extra qwc[libero]).

    python scripts/libero_smoke.py --suite libero_10 --task 0 --img 224 --steps 20

Resets from init state ``--episode`` with ``--seed`` and ``--wait`` settle steps (30 in the Fast-WAM evaluation),
then executes ``--steps`` zero-motion, gripper-open actions; prints the instruction, observation shapes and
seconds per part (wall).
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from qwc.benchmark_plugins.libero.env import DUMMY_ACTION, IMG_FASTWAM, LiberoEnv  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_10")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--img", type=int, default=IMG_FASTWAM)
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wait", type=int, default=30)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with LiberoEnv(args.suite, args.task, img=args.img) as env:
        t1 = time.perf_counter()
        obs = env.reset(args.episode, args.seed, wait_steps=args.wait)
        t2 = time.perf_counter()
        for _ in range(args.steps):
            obs, _, success, _ = env.step(DUMMY_ACTION)
        t3 = time.perf_counter()
        print(f"{args.suite} task {args.task}: {env.instruction!r}, horizon {env.horizon}, "
              f"{len(env.init_states)} init states")
        print({k: (v.shape, str(v.dtype)) for k, v in obs.items()}, "success", success)
        print(f"create {t1 - t0:.1f}s, reset (+{args.wait} wait steps) {t2 - t1:.1f}s, "
              f"step {1e3 * (t3 - t2) / max(args.steps, 1):.0f} ms at {args.img}x{args.img} x 2 cameras")


if __name__ == "__main__":
    main()
