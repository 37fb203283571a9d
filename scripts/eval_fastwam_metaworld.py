#!/usr/bin/env python
"""Closed-loop evaluation of a Meta-World Fast-WAM checkpoint, FP and compiled (qwc.compile -> qwc.load emulator).

    OMP_NUM_THREADS=1 python scripts/eval_fastwam_metaworld.py --checkpoint runs/metaworld/fastwam_metaworld_reach.pt \
        --recipe fp32 --episodes 50 --json runs/metaworld/eval_fp32.json
    OMP_NUM_THREADS=1 python scripts/eval_fastwam_metaworld.py --checkpoint runs/metaworld/fastwam_metaworld_reach.pt \
        --recipe rtn-w4a4 --episodes 50 --json runs/metaworld/eval_rtn-w4a4.json

Protocol: for each protocol seed p (42, 43, 44) the test episodes are the seeds ``seeds_for("test", n, p)`` =
p * 10,000 + i (disjoint from the training, validation and calibration seeds); all episodes of a seed run in lockstep;
Fast-WAM's loop (a 16-action chunk, the first ``--execute-steps`` executed, then replan); policy noise seed 42 at every
call; an episode ends at its first success or at ``--max-steps``. Reported: success mean +- sample std over the
protocol seeds, with the per-seed values.

``--recipe fp32`` evaluates the checkpoint itself; any other recipe compiles it with
``qwc.compile(arch="fastwam", config="metaworld", checkpoint=..., recipe=..., calib=<D_cal file>)`` where D_cal is
``metaworld_wam.calibration_set`` (clean expert demos of the calibration seeds 90,000 + i, 4 points each, saved with
torch.save; the plugin's own calibration_set knows only push2d), then loads the artifact with the emulator backend.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

from qwc.benchmark_plugins.metaworld import fastwam_adapter as M  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--recipe", default="fp32")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--protocol-seeds", default="42,43,44")
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--execute-steps", type=int, default=8)
    ap.add_argument("--calib-size", type=int, default=32)
    ap.add_argument("--work-dir", default=os.path.join("runs", "metaworld"))
    ap.add_argument("--json", default=None)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    import qwc
    from qwc.plugins import registry
    plugin = registry().arch("fastwam")
    t0 = time.time()
    info = {}
    if args.recipe == "fp32":
        model = plugin.load(args.checkpoint, M.CONFIG)
    else:
        fp = plugin.load(args.checkpoint, M.CONFIG)
        tc = time.time()
        cal = M.calibration_set(fp, args.task, args.calib_size)
        cal_path = os.path.join(args.work_dir, f"calib_{args.task}_{args.calib_size}.pt")
        os.makedirs(args.work_dir, exist_ok=True)
        torch.save(cal, cal_path)
        out = os.path.join(args.work_dir, f"artifact_{args.recipe}")
        art = qwc.compile(arch="fastwam", config=M.CONFIG, checkpoint=args.checkpoint, recipe=args.recipe,
                          calib=cal_path, out=out, force=True, progress=False)
        model = qwc.load(out, backend="emulator")
        info = {"artifact": out, "calibration": art.manifest["calibration"], "compile_s": round(time.time() - tc, 1),
                "descriptors": {k: v for k, v in art.plan.descriptors.items() if not isinstance(v, (dict, list))}}
    model.eval()
    res = M.evaluate(model, plugin, args.task, args.episodes, [int(s) for s in args.protocol_seeds.split(",")],
                     args.execute_steps, args.max_steps, progress=False)
    res.update(recipe=args.recipe, checkpoint=args.checkpoint, max_steps=args.max_steps, wall_s=round(time.time() - t0, 1),
               command="python " + " ".join([os.path.relpath(__file__)] + (sys.argv[1:] if argv is None else argv)),
               **info)
    sv = res["success_per_seed"]
    print(f"{args.task} {args.recipe}: success {res['success_mean']:.3f} +- {res['success_std']:.3f} over "
          f"{len(sv)} seeds x {args.episodes} episodes {sv} ({res['wall_s']}s)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1, sort_keys=True)


if __name__ == "__main__":
    main()
