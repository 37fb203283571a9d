"""The up-front memory estimate of a compile (qwc.memory.estimate_compile, what ``qwc compile`` checks before any
large allocation and records as the manifest's ``memory_estimate``) without running it: the arch built on the meta
device (shapes only), the compile's default calibration set of ``--calib-size`` trajectories, a checkpoint's
storage dtype (bf16 by default). Prints each part and the total, on the device and (for cuda) on the host.

    python benchmarks/estimate_memory.py --arch fastwam --config full --recipe quantwams-synthetic --device cuda \\
        --calib-size 32
"""
from __future__ import annotations

import argparse
import json

import torch

from qwc.benchmark import calibration_for
from qwc.memory import estimate_compile, gib, unit_fqns
from qwc.offload import resolve_offload
from qwc.pipeline import build_passes
from qwc.plugins import registry

DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": None}


def estimate(arch: str, config: str, recipe: str, device: str = "cpu", calib_size: int = 32, seed: int = 0,
             storage: str = "bf16", offload: str = "auto", whole_model: bool = False, pipeline: str | None = None):
    reg = registry()
    plugin = reg.arch(arch)
    model = plugin.build(config, device="meta")
    passes = build_passes(reg, pipeline or reg.recipe(recipe).pipeline)
    calibration = calibration_for(plugin, model, calib_size, seed)
    dev = torch.device(device)
    return estimate_compile(plugin, model, passes, calibration, dev, storage_dtype=DTYPES[storage],
                            hessian_units=None if whole_model else unit_fqns(plugin, model),
                            offload=resolve_offload(offload, dev) if dev.type == "cuda" else "none")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", default="fastwam")
    ap.add_argument("--config", default="full")
    ap.add_argument("--recipe", default="quantwams-synthetic")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (no CUDA device needed: shapes only)")
    ap.add_argument("--offload", default="auto", help="auto | none | blocks (a cuda compile's, as qwc compile)")
    ap.add_argument("--calib-size", type=int, default=32)
    ap.add_argument("--storage", default="bf16", choices=sorted(DTYPES), help="the checkpoint's Linear weights")
    ap.add_argument("--whole-model", action="store_true")
    ap.add_argument("--gptq-precision", default=None, help="float32: the recipe with gptq{precision=float32}")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    pipeline = None
    if a.gptq_precision:
        pipeline = registry().recipe(a.recipe).pipeline.replace("gptq", f"gptq{{precision={a.gptq_precision}}}")
    est = estimate(a.arch, a.config, a.recipe, a.device, a.calib_size, storage=a.storage, offload=a.offload,
                   whole_model=a.whole_model, pipeline=pipeline)
    if a.json:
        print(json.dumps(est.as_json(), indent=1))
        return 0
    print(f"{a.arch}/{a.config} {a.recipe} on {est.device}, {a.calib_size} calibration trajectories, {a.storage} "
          f"storage: {gib(est.total)} = the largest phase of {est.describe(est.parts)}")
    if est.host_parts:
        print(f"  host: {gib(est.host_total)} = the largest phase of {est.describe(est.host_parts)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
