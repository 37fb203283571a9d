#!/usr/bin/env python
"""Wall time of GPTQ on one Linear of a real Fast-WAM / LingBot-VA width, as the gptq pass runs it: the quantization
(Cholesky factorisations, the lazy-batch column loop, the packed tensors) plus the three proxy losses of its evidence
(RTN, GPTQ, the weight).

The weight is random ([N, K] = out x in, N(0, 0.02)), the Hessian E[x^T x] of --tokens random calibration inputs with
a few heavy channels (so act-order and damping do real work). --module times another revision of passes/gptq.py,
e.g. the one before the lazy-batch rewrite:

    git show 35d15a9:passes/gptq.py > /tmp/gptq_before.py
    OMP_NUM_THREADS=1 python benchmarks/bench_gptq.py --shape 3072x1024 --module /tmp/gptq_before.py

Figures: docs/performance.md ("GPTQ"). Prints one line per shape: format, device, precision, wall and process CPU
seconds of the GPTQ call (CPU time is the steadier figure on a shared machine), peak RSS of the process.
"""
from __future__ import annotations

import argparse
import importlib.util
import inspect
import resource
import sys
import time

import torch


def load_module(path: str | None):
    if path is None:
        from qwc.passes import gptq
        return gptq
    spec = importlib.util.spec_from_file_location("qwc.passes._gptq_bench", path)   # its relative imports resolve
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod              # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def problem(n: int, k: int, tokens: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(n, k, generator=g) * 0.02
    h = torch.zeros(k, k, dtype=torch.float64 if device == "cpu" else torch.float32, device=device)
    heavy = torch.randperm(k, generator=g)[:max(1, k // 256)]
    for t0 in range(0, tokens, 1024):      # accumulated in chunks, as calibration does
        x = torch.randn(min(1024, tokens - t0), k, generator=g)
        x[:, heavy] *= 20.0
        x = x.to(device, h.dtype)
        h += x.T @ x
    return w.to(device), h / tokens


def run(mod, w, h, fmt: str, precision: str) -> tuple[float, float]:
    from qwc.passes.allocate_bits import rtn_dequant
    t, c = time.perf_counter(), time.process_time()
    if "losses" in inspect.signature(mod.gptq_quantize).parameters:
        res = mod.gptq_quantize(w, h, fmt, precision=precision, losses=True)
        losses = res.proxy
    else:   # the pass before the rewrite: gptq_quantize, then proxy_loss three times
        res = mod.gptq_quantize(w, h, fmt)
        losses = {"rtn": mod.proxy_loss(rtn_dequant(w, fmt) - w, h), "gptq": mod.proxy_loss(res.dequant - w, h),
                  "weight": mod.proxy_loss(w, h)}
    if w.is_cuda:
        torch.cuda.synchronize()
    dt, dc = time.perf_counter() - t, time.process_time() - c
    print(f"  proxy ratio gptq/rtn {losses['gptq'] / losses['rtn']:.4f}", flush=True)
    return dt, dc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shape", action="append", default=None, help="NxK (out x in), repeatable; default 3072x1024")
    ap.add_argument("--fmt", default="nvfp4")
    ap.add_argument("--precision", default="auto", help="gptq precision option (auto / float64 / float32)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tokens", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--module", default=None, help="a copy of passes/gptq.py to time instead of the installed one")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    mod = load_module(a.module)
    for shape in a.shape or ["3072x1024"]:
        n, k = (int(v) for v in shape.lower().split("x"))
        w, h = problem(n, k, a.tokens, a.device)
        dt, dc = run(mod, w, h, a.fmt, a.precision)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
        print(f"gptq {n}x{k} {a.fmt} device={a.device} precision={a.precision} threads={a.threads} "
              f"module={a.module or 'qwc.passes.gptq'}: {dt:.1f} s wall, {dc:.1f} s CPU, peak RSS {rss:.2f} GiB "
              f"(whole process)", flush=True)


if __name__ == "__main__":
    main()
