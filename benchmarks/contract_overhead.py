"""Wall time the pre-compile contract check (qwc.contract.require_contract) adds to `qwc compile`, per tiny config.

    OMP_NUM_THREADS=1 python benchmarks/contract_overhead.py [--repeats 3]

For each built-in arch (tiny) and the example plugin examples/qwc-toywam: the model and calibration set `qwc compile`
uses (the bundled checkpoint where there is one, else a seeded build; 2 calibration trajectories), then the median
over ``--repeats`` runs of the check, next to the wall time of the tiny rtn-w4a4 compile it runs inside.
"""
import argparse
import importlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

import qwc
import qwc.plugins
from qwc.contract import require_contract
from qwc.benchmark import calibration_for, compile_benchmark

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "qwc-toywam"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sys.path.insert(0, str(EXAMPLE))
    toy = importlib.import_module("qwc_toywam.plugin")
    reg = qwc.plugins.build_registry()
    if "toywam" not in reg.names("arch"):
        reg = qwc.plugins.build_registry(extra_plugins=[(toy, "qwc-toywam")])
    qwc.plugins._REGISTRY = reg
    print(f"{'arch':<12} {'check s':>8} {'compile s':>10}")
    for name in ("fastwam", "lingbot_va", "toywam"):
        plugin = reg.arch(name)
        bench = compile_benchmark(reg, name, "tiny")
        bundled = bench.bundled_checkpoint(name, "tiny") if bench is not None else None
        model = plugin.load(bundled, "tiny") if bundled else plugin.build("tiny", seed=42)
        model.requires_grad_(False)
        cal = calibration_for(plugin, model, 2, 42)
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            require_contract(plugin, model, cal)
            times.append(time.perf_counter() - t)
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            qwc.compile(arch=name, config="tiny", recipe="rtn-w4a4", out=Path(d) / "a", progress=False, calib_size=2)
            total = time.perf_counter() - t
        print(f"{name:<12} {statistics.median(times):>8.2f} {total:>10.2f}")


if __name__ == "__main__":
    main()
