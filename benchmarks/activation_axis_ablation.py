"""Held-out action-chunk error of the activation-axis passes on the tiny Fast-WAM with planted outlier channels.

    OMP_NUM_THREADS=1 python benchmarks/activation_axis_ablation.py [--magnitude 150] [--held-out 8]

Plants two massive channels per block (the modulation's scale terms and the affine norm before cross-attention, as
DiTs grow them; ``--magnitude`` times their size), compiles each pipeline on 8 calibration trajectories, and prints the
mean relative L2 error of the action chunk against the FP model on held-out push2d trajectories.
"""
import argparse
import sys
import tempfile
from pathlib import Path

import torch

import qwc

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_outliers import PLANTED_MAGNITUDE, _planted_outlier_model  # noqa: E402  (the model the test asserts on)
from qwc.benchmark import calibration_for

PIPELINES = {
    "rtn-w4a4": "assign_formats{w=nvfp4,a=nvfp4}",
    "outliers (screened)": "assign_formats{w=nvfp4,a=nvfp4},outliers",
    "smooth + outliers": "assign_formats{w=nvfp4,a=nvfp4},smooth,outliers",
    "rotate + outliers": "assign_formats{w=nvfp4,a=nvfp4},rotate,outliers",
    "rotate": "assign_formats{w=nvfp4,a=nvfp4},rotate",
    "rotate + smooth + outliers (sbc-w4a4)": "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth,outliers",
}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--magnitude", type=float, default=PLANTED_MAGNITUDE)
    ap.add_argument("--held-out", type=int, default=8)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp())
    p, ckpt = _planted_outlier_model(tmp, a.magnitude)
    fp = p.load(str(ckpt), "tiny")
    held_out = [p.trajectory_obs(calibration_for(p, fp, 1, 1000 + s)[0]) for s in range(a.held_out)]
    print(f"planted magnitude {a.magnitude:g}x, {a.held_out} held-out trajectories")
    refs = [p.policy(fp, o) for o in held_out]
    print("| pipeline | held-out rel. action-chunk error |\n| --- | --- |")
    for i, (name, pipe) in enumerate(PIPELINES.items()):
        art = qwc.compile(checkpoint=str(ckpt), pipeline=pipe, out=tmp / f"a{i}", calib_size=8, progress=False)
        q = qwc.load(art.path)
        err = sum(float((p.policy(q, o) - r).norm() / r.norm()) for o, r in zip(held_out, refs)) / len(refs)
        print(f"| {name} | {err:.4f} |")


if __name__ == "__main__":
    main()
