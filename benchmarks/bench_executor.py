#!/usr/bin/env python
"""Units per hour of a paper-tables slice through the local executor and through Ray, on this machine.

    OMP_NUM_THREADS=1 python benchmarks/bench_executor.py --rounds 2 --workers 2

Each run is a fresh ``benchmarks/paper_tables.py`` process (so Ray's start-up and its workers' imports are counted, as
a user meets them) on a fresh results folder, with ``--executor local --workers N`` and ``--executor ray --workers N``
(an embedded Ray instance of N CPUs) alternating round by round, so that a change in what else loads the machine hits
both. Every run's per-unit JSON is compared with the first local run's (timing fields aside): a mismatch is an error.
Prints wall seconds, units per hour and Ray's overhead over local (median of the rounds), the sum of the units' own
wall_s (what the units took inside their workers: the rest of a run is start-up, imports and scheduling) and the load
average.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("wall_s", "compile_s")


def _units(folder: Path) -> tuple[dict, float]:
    """(per-unit results without their timing fields, the sum of the units' own wall_s)."""
    out, secs = {}, 0.0
    for f in sorted(folder.glob("*.json")):
        r = json.loads(f.read_text())
        out[f.name] = {k: v for k, v in r.items() if k not in TIMING}
        secs += r.get("wall_s", 0.0)
    return out, secs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--recipes", default="fp16,rtn-w4a4,gptq-w4a16,smoothquant-w8a8")
    ap.add_argument("--seeds", default="42,43")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--json", default=None, help="write the measurements here")
    a = ap.parse_args(argv)
    if a.rounds < 1 or a.workers < 1:
        ap.error("--rounds and --workers must be positive")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    tmp = Path(tempfile.mkdtemp(prefix="qwc_bench_executor_"))
    runs, ref = [], None
    try:
        for rnd in range(a.rounds):
            order = ("local", "ray") if rnd % 2 == 0 else ("ray", "local")
            for ex in order:
                res, work = tmp / f"res_{ex}_{rnd}", tmp / f"w_{ex}_{rnd}"
                cmd = [sys.executable, str(ROOT / "benchmarks" / "paper_tables.py"), "--archs", "fastwam",
                       "--recipes", a.recipes, "--seeds", a.seeds, "--episodes", str(a.episodes), "--calib-size", "4",
                       "--open-loop-trajectories", "2", "--results", str(res), "--workdir", str(work),
                       "--out", str(tmp / f"{ex}_{rnd}.md"), "--executor", ex, "--workers", str(a.workers)]
                load0 = os.getloadavg()[0]
                t0 = time.perf_counter()
                p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp)
                wall = time.perf_counter() - t0
                if p.returncode != 0:
                    print(p.stdout[-3000:], p.stderr[-3000:], file=sys.stderr)
                    raise SystemExit(f"bench_executor: {ex} run {rnd} failed (exit {p.returncode})")
                units, unit_s = _units(res)
                if ref is None:
                    ref = units
                elif units != ref:
                    raise SystemExit(f"bench_executor: the {ex} run of round {rnd} stored other per-unit results than "
                                     f"the first run")
                runs.append({"executor": ex, "round": rnd, "wall_s": round(wall, 1), "units": len(units),
                             "unit_wall_s_sum": round(unit_s, 1),
                             "units_per_hour": round(len(units) / wall * 3600, 1),
                             "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2)})
                print(json.dumps(runs[-1]), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    med = {ex: statistics.median(r["wall_s"] for r in runs if r["executor"] == ex) for ex in ("local", "ray")}
    pairs = [(r_l["wall_s"], r_r["wall_s"]) for r_l in runs if r_l["executor"] == "local"
             for r_r in runs if r_r["executor"] == "ray" and r_r["round"] == r_l["round"]]
    per_round = [round(100 * (r / l - 1), 1) for l, r in pairs]
    summary = {"machine": f"{os.cpu_count()} CPUs", "workers": a.workers, "units": len(ref),
               "median_wall_s": med, "units_per_hour": {k: round(len(ref) / v * 3600, 1) for k, v in med.items()},
               "ray_overhead_pct_median": round(100 * (med["ray"] / med["local"] - 1), 1),
               "ray_overhead_pct_per_round": per_round, "runs": runs}
    print(json.dumps(summary, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
