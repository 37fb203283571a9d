"""The torch intra-op thread count of a compile.

torch's default is one thread per logical CPU, whatever else runs. On a machine that other processes already load,
that oversubscribes the cores: on the 2-core development machine with ~8 other busy processes, one thread was 6-12x faster than
the default for calibration and GPTQ (issue 23: GPTQ of one 3072x1024 Linear 4.1 s at 1 thread, 49.9 s at the
default; benchmarks/bench_compile.py --threads-probe measures it). So the default is the physical cores this process
may run on that the 1-minute load average leaves idle, at least 1 and at most 4 (a cap, not a measured optimum: the
compile's per-Linear work is small and a shared host's other processes need cores too), and never more than the process's torch thread count (an
OMP_NUM_THREADS or torch.set_num_threads the caller chose). ``--threads N`` overrides it; the count used is in the
manifest.
"""
from __future__ import annotations

import os
from contextlib import contextmanager

import torch

from .errors import QwcError

MAX_DEFAULT_THREADS = 4


def usable_cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


def physical_cores(cpus: list[int] | None = None, sysfs: str = "/sys/devices/system/cpu") -> int:
    """Distinct (package, core) pairs among ``cpus`` (SMT siblings count once); the CPU count where sysfs is silent."""
    cpus = usable_cpus() if cpus is None else cpus
    cores = set()
    for c in cpus:
        top = os.path.join(sysfs, f"cpu{c}", "topology")
        try:
            with open(os.path.join(top, "physical_package_id")) as f:
                pkg = f.read().strip()
            with open(os.path.join(top, "core_id")) as f:
                core = f.read().strip()
        except OSError:
            return len(cpus)
        cores.add((pkg, core))
    return max(1, len(cores))


def default_threads(cores: int | None = None, load: float | None = None, current: int | None = None) -> int:
    """max(1, min(4, physical cores, round(physical cores - 1-minute load average), current)), where ``current`` is
    the process's torch thread count (default torch.get_num_threads()): an OMP_NUM_THREADS or torch.set_num_threads
    the caller chose is never exceeded."""
    cores = physical_cores() if cores is None else cores
    current = torch.get_num_threads() if current is None else current
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = 0.0
    return max(1, min(MAX_DEFAULT_THREADS, cores, round(cores - load), current))


def check_threads(n) -> int:
    limit = len(usable_cpus())
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= limit:
        raise QwcError(f"threads must be an integer from 1 to {limit} (the CPUs this process may use), got {n!r}")
    return n


@contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch intra-op threads; the caller's count is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)
