"""One CUDA graph of many calls, timed: the shared timer of the GPU benchmarks (bench_blocks, bench_gemm, bench_act).

graph_time(fns, reps, per, cpu): run every zero-arg callable once eagerly (Triton compiles, split-K workspaces grow:
nothing may allocate during capture), warm them up on the capture stream, capture them all in ONE graph, replay it
`reps` times and return (median, population sd) of the replay time in seconds, each divided by `per`. With cpu=True
(the interpreter smoke runs) one eager pass is timed by the wall clock instead, sd 0.
"""
from __future__ import annotations

import statistics
import time

import torch


def graph_time(fns, reps: int, per: int = 1, cpu: bool = False) -> tuple[float, float]:
    for f in fns:
        f()
    if cpu:
        t = time.perf_counter()
        for f in fns:
            f()
        return (time.perf_counter() - t) / per, 0.0
    torch.cuda.synchronize()
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for f in fns:          # warm-up on the capture stream too
            f()
    torch.cuda.current_stream().wait_stream(s)
    torch.cuda.synchronize()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        for f in fns:
            f()
    for _ in range(3):
        g.replay()
    torch.cuda.synchronize()
    ts = []
    for _ in range(reps):
        a, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        g.replay()
        e.record()
        e.synchronize()
        ts.append(a.elapsed_time(e) * 1e-3)
    del g
    return statistics.median(ts) / per, statistics.pstdev(ts) / per
