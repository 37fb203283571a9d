"""The LIBERO benchmark plugin (optional extra ``qwc[libero]``; env.py): the four suites as tasks. No WAM adapter
yet, so it supports no (arch, config) pair: `qwc eval --benchmark libero` refuses every model, naming that."""
from __future__ import annotations

from typing import Optional

from qwc.benchmark import Benchmark
from qwc.plugins import hookimpl

from .env import SUITES


class Libero(Benchmark):
    name = "libero"
    title = "LIBERO"
    tasks = SUITES
    default_episodes = 50
    compile_default = False
    supports: dict = {}

    def available(self) -> Optional[str]:
        try:
            from .env import require_libero
            require_libero()
        except ImportError as e:
            return str(e)
        return None


@hookimpl
def qwc_benchmarks():
    return [Libero()]
