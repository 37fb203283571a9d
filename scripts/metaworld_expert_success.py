#!/usr/bin/env python
"""Measure Meta-World's scripted-expert success per task and the frame render cost (needs qwc[metaworld]).

    python scripts/metaworld_expert_success.py --num 50 [--json out.json]

Success: the expert from seeds ``offset .. offset+num-1`` (lockstep, no rendering), an episode succeeding at its
first ``info["success"]`` within the horizon (500). Render cost: --frames frames of the corner camera at --img,
after 5 warm-up frames, with shadows/reflections off (qwc's default) and on, as wall and process-CPU ms per frame.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from qwc.benchmark_plugins.metaworld.env import IMG, TASKS, ExpertPolicy, MetaWorldBatch, MetaWorldEnv, rollout  # noqa: E402


def render_cost(img, frames, shadows):
    with MetaWorldEnv("reach-v3", img=img, shadows=shadows) as env:
        env.reset(0)
        for _ in range(5):
            env.render()
        w, c = time.perf_counter(), time.process_time()
        for _ in range(frames):
            env.render()
        return {"wall_ms": 1e3 * (time.perf_counter() - w) / frames, "cpu_ms": 1e3 * (time.process_time() - c) / frames}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num", type=int, default=50, help="episodes (seeds) per task")
    ap.add_argument("--offset", type=int, default=0)
    ap.add_argument("--batch", type=int, default=25)
    ap.add_argument("--img", type=int, default=IMG)
    ap.add_argument("--frames", type=int, default=100, help="frames timed per render setting (0: skip)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    seeds = list(range(args.offset, args.offset + args.num))
    out = {"num": args.num, "offset": args.offset, "tasks": {}}
    for task in TASKS:
        t0 = time.time()
        succ, steps = [], []
        for i in range(0, len(seeds), args.batch):
            chunk = seeds[i:i + args.batch]
            with MetaWorldBatch(task, len(chunk), render=False) as batch:
                r = rollout(batch, ExpertPolicy(task), chunk)
            succ.append(r["success"])
            steps.append(r["steps_to_success"])
        succ, steps = np.concatenate(succ), np.concatenate(steps)
        rec = {"success_rate": float(succ.mean()), "n": int(succ.size),
               "failed_seeds": [s for s, ok in zip(seeds, succ) if not ok],
               "steps_to_success_mean": float(steps[succ].mean()) if succ.any() else None,
               "steps_to_success_max": int(steps[succ].max()) if succ.any() else None, "seconds": time.time() - t0}
        out["tasks"][task] = rec
        print(f"{task}: success {rec['success_rate']:.3f} ({int(succ.sum())}/{succ.size}), steps mean "
              f"{rec['steps_to_success_mean']}, max {rec['steps_to_success_max']}, {rec['seconds']:.1f}s", flush=True)
    if args.frames > 0:
        out["render"] = {"img": args.img, "frames": args.frames, "gl": os.environ.get("MUJOCO_GL"),
                         "no_shadows": render_cost(args.img, args.frames, False),
                         "shadows": render_cost(args.img, args.frames, True)}
        print("render ms/frame:", json.dumps(out["render"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
