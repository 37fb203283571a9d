#!/usr/bin/env python
"""Block-sequential calibration with cached block inputs vs replaying every recorded call from its start.

One block sweep of ``assign_formats{w=nvfp4,a=nvfp4},rotate,smooth{alpha=0.5}`` plus a pass that collects every
unit's Hessians (two calibrations per unit, as smooth + gptq would), on a seeded random model of an arch's config
with ``--layers`` blocks per stack (the config's widths, e.g. tiny's), run twice in this process: with block-boundary
caching (qwc.blockcache, the default) and with ``CompileState.cache_blocks = False`` (the replay it replaces).
Reported per mode: the sweep's wall and CPU time, the block steps the cache ran, and whether the statistics of the
two runs are bit-identical (they must be).

    OMP_NUM_THREADS=1 python benchmarks/bench_calibration.py [--arch fastwam] [--config tiny] [--layers 8]
        [--calib-size 2] [--block-inputs fp,quantized] [--json out.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import time
from dataclasses import dataclass

import torch

from qwc.compiler import init_state
from qwc.pipeline import Pass, PassManager, build_passes
from qwc.plugins import registry

PIPELINE = "assign_formats{w=nvfp4,a=nvfp4},rotate,smooth{alpha=0.5}"


@dataclass(frozen=True)
class CollectHessians(Pass):
    """Every unit's Hessians, as gptq collects them (kept for the comparison)."""
    name = "collect_hessians"
    requires = ("formats",)
    scope = "block"

    def run(self, state):
        state.cache.setdefault("collected", []).append(state.calibrate(hessian_for=state.layer_names()))


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", default="fastwam")
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--calib-size", type=int, default=2)
    ap.add_argument("--block-inputs", default="fp,quantized")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    p = registry().arch(a.arch)
    name = f"{a.config}_{a.layers}layers"
    p.configs = {**p.configs, name: dataclasses.replace(p.get_config(a.config), num_layers=a.layers)}
    model = p.build(name, seed=0)
    model.requires_grad_(False)
    cal = p.calibration_set(model, a.calib_size, 0)
    rows = []
    for block_inputs in a.block_inputs.split(","):
        runs = {}
        for cached in (True, False):
            passes = build_passes(registry(), PIPELINE) + [CollectHessians()]
            st = init_state(p, model, "bench", [q.spec() for q in passes], cal, 0, False, block_inputs=block_inputs)
            st.cache_blocks = cached
            st.recording()                  # the sampler's one recording run is common to both: not timed
            t0, c0 = time.perf_counter(), _cpu()
            PassManager(passes).run(st)
            runs[cached] = (st, time.perf_counter() - t0, _cpu() - c0)
        (sc, wc, cc), (sr, wr, cr) = runs[True], runs[False]
        same = all(_equal(x.__dict__, y.__dict__) for x, y in zip(sc.cache["collected"], sr.cache["collected"]))
        row = {"arch": a.arch, "config": name, "units": len(sc.units), "calls": sc.block_stats[0]["calls"],
               "block_inputs": block_inputs, "cached_wall_s": wc, "cached_cpu_s": cc, "replay_wall_s": wr,
               "replay_cpu_s": cr, "block_steps_cached": sc.block_stats[0]["steps_run"],
               "statistics_identical": same}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| arch (config) | units | recorded calls | block inputs | replayed: wall s / CPU s | cached: wall s / CPU s "
          "| block steps run (cached) | statistics identical |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['arch']} ({r['config']}) | {r['units']} | {r['calls']} | {r['block_inputs']} | "
              f"{r['replay_wall_s']:.1f} / {r['replay_cpu_s']:.1f} | "
              f"{r['cached_wall_s']:.1f} / {r['cached_cpu_s']:.1f} | {r['block_steps_cached']} | "
              f"{'yes' if r['statistics_identical'] else 'NO'} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0 if all(r["statistics_identical"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
