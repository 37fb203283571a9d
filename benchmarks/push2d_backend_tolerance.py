#!/usr/bin/env python
"""How far can closed-loop success move between two correct backends? The tolerance of the GPU test that compares
`qwc eval --backend triton` with the emulator (tests/test_gpu_e2e.py).

    python benchmarks/push2d_backend_tolerance.py ARTIFACT [--episodes 128] [--seeds 42,43,44] [--eps 1e-6,1e-5]

A fast backend matches the emulator up to fp32 accumulation order in every GEMM (the Triton tests bound it at
1e-5 relative per layer). Here every quantized Linear of the emulator gets a seeded relative perturbation of its
output of that size (y * (1 + eps * n), n ~ N(0, 1) per element, the stream of noise fixed per eps), and the
per-seed push2d success and the flipped episode outcomes are printed against the unperturbed emulator on both tasks,
after the relative error of one policy call's action chunks on 32 held-out states.
A quantizer's rounding can flip on such a change, so chunks and then whole episodes may diverge: this measures how
much. CPU only, as the emulator runs here.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import qwc
from qwc.backends.emulator.linear import EmulatedLinear
from qwc.benchmark_plugins.push2d.fastwam_adapter import held_out_obs as _held_out_obs, make_policy_fn
from qwc.evaluate import evaluate
from qwc.plugins import registry


def perturbed(eps: float, seed: int = 0):
    """Patch EmulatedLinear._forward with a relative output perturbation of size eps; returns the undo function."""
    real = EmulatedLinear._forward
    g = torch.Generator().manual_seed(seed)

    def fwd(self, x):
        y = real(self, x)
        return y * (1 + eps * torch.randn(y.shape, generator=g, dtype=torch.float64).to(y.dtype))

    EmulatedLinear._forward = fwd
    return lambda: setattr(EmulatedLinear, "_forward", real)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("artifact")
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--seeds", default="42,43,44")
    ap.add_argument("--eps", default="1e-6,1e-5")
    ap.add_argument("--tasks", default="push_short,push_long")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = [int(s) for s in a.seeds.split(",")]
    model = qwc.load(a.artifact, backend="emulator")
    plugin = registry().arch(model.qwc_artifact.plan.arch)
    out = {"artifact": a.artifact, "episodes": a.episodes, "seeds": seeds, "tasks": {}, "open_loop": {}}
    # open loop: one policy call on 32 held-out states (8 clean expert demos of seed 42's D_val, 4 points each)
    obs, _ = _held_out_obs("push_short", seeds[0], 8)
    base_chunks = make_policy_fn(plugin, model)(obs)
    for eps in [float(e) for e in a.eps.split(",")]:
        undo = perturbed(eps)
        try:
            c = make_policy_fn(plugin, model)(obs)
        finally:
            undo()
        out["open_loop"][f"eps={eps:g}"] = e = float(np.linalg.norm(c - base_chunks) / np.linalg.norm(base_chunks))
        print(f"open-loop chunk relative error at eps={eps:g}: {e:.4f} (32 held-out states)")
    for task in [t for t in a.tasks.split(",") if t]:      # --tasks "": the open-loop figure only
        t0 = time.time()
        base = evaluate(model, plugin, task, a.episodes, seeds, progress=False, expert_error=False)
        rows = {"emulator": base["success_per_seed"]}
        flips = {}
        for eps in [float(e) for e in a.eps.split(",")]:
            undo = perturbed(eps)
            try:
                r = evaluate(model, plugin, task, a.episodes, seeds, progress=False, expert_error=False)
            finally:
                undo()
            rows[f"eps={eps:g}"] = r["success_per_seed"]
            flips[f"eps={eps:g}"] = [sum(x != y for x, y in zip(e0["outcomes"], e1["outcomes"]))
                                     for e0, e1 in zip(base["per_seed"], r["per_seed"])]
        out["tasks"][task] = {"success_per_seed": rows, "flipped_outcomes_per_seed": flips,
                              "wall_s": round(time.time() - t0, 1)}
        print(f"{task} ({a.episodes} episodes x seeds {a.seeds}, {time.time() - t0:.0f} s)")
        for k, v in rows.items():
            d = "" if k == "emulator" else (f"  max |d| {max(abs(x - y) for x, y in zip(v, rows['emulator'])):.4f}, "
                                           f"flipped outcomes {flips[k]}")
            print(f"  {k:<10} {' '.join(f'{x:.4f}' for x in v)}{d}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
