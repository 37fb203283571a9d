#!/usr/bin/env python
"""Regenerate Meta-World expert demonstrations from seeds (needs the extra qwc[metaworld]).

    python scripts/make_metaworld_demos.py --task reach-v3 --num 32 --out demos/reach.npz
    python scripts/make_metaworld_demos.py --task all --num 32 --out demos/       # one <task>.npz per task

Episode seeds are ``offset .. offset+num-1``. Meta-World's scripted policy acts on the state; episodes end at success
or the horizon (500). Frames (corner camera, --img square, shadows off unless --shadows) are kept every
--frame-stride steps; rendering dominates the time (tens of ms a frame on a CPU). Same arguments -> identical arrays.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from qwc.benchmark_plugins.metaworld.env import IMG, TASKS  # noqa: E402
from qwc.benchmark_plugins.metaworld.demos import collect_demos  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="reach-v3", help=f"one of {', '.join(TASKS)}, or 'all'")
    ap.add_argument("--num", type=int, default=32, help="trajectories per task")
    ap.add_argument("--offset", type=int, default=0, help="first episode seed")
    ap.add_argument("--frame-stride", type=int, default=1, help="keep every k-th frame")
    ap.add_argument("--img", type=int, default=IMG, help="frame size (square)")
    ap.add_argument("--batch", type=int, default=16, help="episodes stepped in lockstep")
    ap.add_argument("--shadows", action="store_true", help="render with Meta-World's shadows and reflections")
    ap.add_argument("--out", required=True, help="an .npz path (one task) or a directory (--task all)")
    args = ap.parse_args(argv)
    tasks = list(TASKS) if args.task == "all" else [args.task]
    if args.task == "all":
        os.makedirs(args.out, exist_ok=True)
    elif not args.out.endswith(".npz"):
        ap.error("--out must end with .npz for a single task")
    seeds = list(range(args.offset, args.offset + args.num))
    for task in tasks:
        t0 = time.time()
        parts = [collect_demos(task, seeds[i:i + args.batch], args.frame_stride, args.img, shadows=args.shadows)
                 for i in range(0, len(seeds), args.batch)]
        demos = parts[0] if len(parts) == 1 else _concat(parts)
        path = os.path.join(args.out, f"{task}.npz") if args.task == "all" else args.out
        demos.save(path)
        print(f"{task}: {len(demos)} trajectories, success {demos.success.mean():.3f}, "
              f"{int(demos.lengths.sum())} steps, {demos.frames.shape[0]} frames, {time.time() - t0:.1f}s -> {path}")


def _concat(parts):
    import numpy as np
    from qwc.benchmark_plugins.metaworld.demos import MetaWorldDemos
    cat = {k: np.concatenate([getattr(p, k) for p in parts]) for k in
           ("seeds", "lengths", "success", "steps_to_success", "proprio", "states", "actions", "frames")}
    return MetaWorldDemos(task=parts[0].task, frame_stride=parts[0].frame_stride,
                          ids=np.arange(len(cat["seeds"]), dtype=np.int64), **cat)


if __name__ == "__main__":
    main()
