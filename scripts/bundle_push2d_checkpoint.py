#!/usr/bin/env python
"""Bundle a trained push2d Fast-WAM as qwc's default checkpoint, keeping its lineage.

    python scripts/bundle_push2d_checkpoint.py RUN.pt [RUN2.pt ...] --launcher "how it was run" [--evaluate 256]

Each RUN.pt comes with the RUN.json that scripts/train_fastwam_push2d.py wrote. The runs are stages of one lineage,
oldest first: each is appended to the bundled metadata's ``lineage`` (command, device, steps, data, DAgger rounds,
timing, validation, and the test figures the run measured on its own device); the last one becomes
``benchmark_plugins/push2d/data/fastwam_push2d.pt`` and the top level of ``benchmark_plugins/push2d/data/fastwam_push2d.json``. With ``--evaluate N`` the bundled
model is evaluated here (``qwc.evaluate.evaluate``, N test episodes x protocol seeds 42, 43, 44 per task, open-loop chunk
error vs the expert) and that becomes the metadata's ``test`` (what the CI smoke test derives its bounds from) and
``status`` (against the issue's targets: FP success >= 0.85 on push_short, >= 0.70 on push_long).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

TARGETS = {"push_short": 0.85, "push_long": 0.70}
_STAGE_KEYS = ("command", "device", "steps", "best_step", "data", "timing_s", "torch", "final_losses")


def stage_record(meta: dict, number: int, launcher: str) -> dict:
    rec = {k: meta[k] for k in _STAGE_KEYS if k in meta}
    rec.update(stage=number, batch=meta["args"]["batch"], lr=meta["args"]["lr"], launcher=launcher,
               validation_best=meta["validation"]["best"], validation_history=meta["validation"]["history"])
    if "test" in meta:
        rec["test_on_training_device"] = meta["test"]
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="training outputs (.pt with its .json), oldest stage first")
    ap.add_argument("--launcher", action="append", default=[],
                    help="how each run was launched (once per run, or once for all)")
    ap.add_argument("--dest", default=os.path.join("benchmark_plugins", "push2d", "data", "fastwam_push2d.pt"))
    ap.add_argument("--evaluate", type=int, default=0, metavar="N", help="test episodes per protocol seed and task")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    launchers = a.launcher * len(a.runs) if len(a.launcher) == 1 else a.launcher
    if len(launchers) != len(a.runs):
        ap.error(f"--launcher: give one, or one per run ({len(a.runs)})")
    metas = []
    for run in a.runs:
        mp = os.path.splitext(run)[0] + ".json"
        if not (os.path.isfile(run) and os.path.isfile(mp)):
            ap.error(f"{run}: needs the checkpoint and its metadata {mp}")
        with open(mp) as f:
            metas.append(json.load(f))
    dest_meta = os.path.splitext(a.dest)[0] + ".json"
    with open(dest_meta) as f:
        old = json.load(f)
    lineage = list(old.get("lineage", []))
    for meta, launcher in zip(metas, launchers):
        lineage.append(stage_record(meta, len(lineage) + 1, launcher))

    from qwc.plugins import registry
    plugin = registry().arch("fastwam")
    model = plugin.load(a.runs[-1])                      # fails loudly on a wrong layout before anything is written
    new = dict(metas[-1])
    new.pop("test", None)
    new.update(lineage=lineage, arch="fastwam", checkpoint=f"{a.dest} (plugin.save, released layout)",
               launcher=launchers[-1])
    if "test" in metas[-1]:
        new["test_on_training_device"] = metas[-1]["test"]
    if a.evaluate:
        from qwc.evaluate import evaluate, format_table
        torch.set_num_threads(a.threads)
        res = [evaluate(model, plugin, t, a.evaluate, protocol_seeds=(42, 43, 44), progress=True)
               for t in TARGETS]
        print(format_table(res))
        keys = ("success_mean", "success_std", "success_per_seed", "episodes_per_seed", "protocol_seeds",
                "final_dist_mean", "steps_to_success_mean", "execute_steps", "noise_seed", "expert_chunk_rel_mse")
        new["test"] = {r["task"]: {**{k: r[k] for k in keys},
                                   "expert_chunk_rel_mse_per_seed": [e["expert_chunk_rel_mse"] for e in r["per_seed"]],
                                   "final_dist_median_per_seed": [e["final_dist_median"] for e in r["per_seed"]],
                                   "outcomes_per_seed": [e["outcomes"] for e in r["per_seed"]]}
                       for r in res}
        new["test"]["command"] = (f"python -m qwc.evaluate {a.dest} --benchmark push2d --episodes {a.evaluate} "
                                  f"--seeds 42,43,44")
        new["test"]["device"] = f"cpu ({os.cpu_count()} cores, {a.threads} thread), torch {torch.__version__}"
        met = {t: new["test"][t]["success_mean"] >= v for t, v in TARGETS.items()}
        figures = " / ".join(f"{new['test'][t]['success_mean']:.3f}" for t in TARGETS)
        new["status"] = ("meets the issue's targets (FP success >= 0.85 push_short, >= 0.70 push_long): " if all(met.values())
                         else "does NOT meet the issue's targets (FP success >= 0.85 push_short, >= 0.70 push_long): "
                         ) + f"measured {figures}"
    else:
        new["status"] = "not evaluated here (bundle_push2d_checkpoint.py without --evaluate)"
    new["python"] = platform.python_version()
    shutil.copyfile(a.runs[-1], a.dest + ".tmp")
    with open(dest_meta + ".tmp", "w") as f:
        json.dump(new, f, indent=1, sort_keys=True)
    os.replace(a.dest + ".tmp", a.dest)
    os.replace(dest_meta + ".tmp", dest_meta)
    print(f"bundled {a.runs[-1]} -> {a.dest}; lineage {len(lineage)} stages; {new['status']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
