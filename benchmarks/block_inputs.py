#!/usr/bin/env python
"""FP vs quantized block inputs of block-sequential compilation, on the bundled tiny push2d models.

For each arch, the bundled checkpoint is compiled twice with the same recipe and calibration set: each block
calibrated on the FP model's activations (``block_inputs=fp``, the default) and on the activations of the earlier
blocks quantized so far (``block_inputs=quantized``). Reported: the open-loop relative MSE of each artifact's action
chunks vs the FP model's on held-out push2d states (qwc.evaluate.open_loop_error: same observations and noise seed),
the FP model's own noise floor, and the compile wall time.

    OMP_NUM_THREADS=1 python benchmarks/block_inputs.py [--archs fastwam,lingbot_va] [--recipe quantwams-synthetic]
        [--calib-size 8] [--trajectories 16] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

import qwc
from qwc.evaluate import open_loop_error
from qwc.plugins import registry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--archs", default="fastwam,lingbot_va")
    ap.add_argument("--recipe", default="quantwams-synthetic")
    ap.add_argument("--calib-size", type=int, default=8)
    ap.add_argument("--trajectories", type=int, default=16)
    ap.add_argument("--task", default="push_short")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for arch in a.archs.split(","):
            p = registry().arch(arch)
            push2d = registry().benchmark("push2d")
            config = next(c for c in push2d.supports[arch] if push2d.bundled_checkpoint(arch, c))
            ckpt = push2d.bundled_checkpoint(arch, config)
            fp = p.load(ckpt, config)
            for mode in ("fp", "quantized"):
                t0 = time.time()
                art = qwc.compile(arch=arch, config=config, checkpoint=ckpt, recipe=a.recipe,
                                  out=Path(tmp) / f"{arch}-{mode}", calib_size=a.calib_size, progress=False,
                                  block_inputs=mode)
                secs = time.time() - t0
                err = open_loop_error(p, qwc.load(art), fp, a.task, trajectories=a.trajectories)
                rows.append({"arch": arch, "config": config, "recipe": a.recipe, "block_inputs": mode, "calib_size": a.calib_size,
                             "compile_s": round(secs, 1), **err})
                print(json.dumps(rows[-1]), flush=True)
    print("\n| arch (config) | block inputs | open-loop rel. MSE vs FP | FP noise floor | compile s |\n"
          "| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['arch']} ({r['config']}) | {r['block_inputs']} | {r['rel_mse']:.4g} | {r['noise_floor_rel_mse']:.4g} | "
              f"{r['compile_s']} |")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
