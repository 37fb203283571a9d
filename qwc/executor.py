"""Where independent units of work run: in this process, in a local process pool, or on a Ray cluster.

One interface, :meth:`Executor.map`: ``fn(*args)`` for every item, results returned in submission order whatever the
order of completion, each unit retried (``retries`` times, default once) when it raises or its worker dies, and then
reported as a failed :class:`Outcome` with its error -- never dropped. A :class:`Progress` line is printed per finished
unit (done / failed / remaining / running, the unit's time and the mean time per unit).

* :class:`LocalExecutor` (``--executor local``): ``workers=1`` runs the units here, one after the other; more workers
  run them in a pool of spawned processes (one torch thread each).
* :class:`RayExecutor` (``--executor ray``): one Ray task per unit, each declaring its resources (CPUs; GPUs where the
  unit runs on CUDA). Without an address Ray starts on this machine (the embedded default); with one it joins that
  cluster, and an unreachable address is an error at once. ``ray`` is imported only here, only for this executor (the
  optional extra ``qwc[ray]``).

Every unit runs with one torch intra-op thread (and OMP/MKL_NUM_THREADS=1), so that N workers use N cores. The module
knows nothing of what the units are: the callers (``benchmarks/paper_tables.py``, ``qwc eval``) decide that.
"""
from __future__ import annotations

import os
import socket
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

from .errors import QwcError

__all__ = ["Outcome", "Progress", "Executor", "LocalExecutor", "RayExecutor", "make_executor", "add_executor_args",
           "executor_from_args", "EXECUTORS"]

EXECUTORS = ("local", "ray")
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass
class Outcome:
    """What became of one unit: ``value`` where ``ok``, else ``error`` (the last attempt's traceback or the worker's
    death); ``attempts`` made and the seconds of the last one."""
    label: str
    ok: bool
    value: Any = None
    error: Optional[str] = None
    attempts: int = 1
    seconds: float = 0.0


def run_one_thread(fn: Callable, args: tuple) -> tuple:
    """A unit's body on its worker: one torch thread (and OMP/MKL_NUM_THREADS=1), then ``(value, seconds)``. The
    caller's thread count and environment are restored afterwards (the local executor runs units in its process)."""
    import torch
    env = {k: os.environ.get(k) for k in THREAD_ENV}
    before = torch.get_num_threads()
    os.environ.update(THREAD_ENV)
    torch.set_num_threads(1)
    try:
        t0 = time.perf_counter()
        value = fn(*args)
        return value, time.perf_counter() - t0
    finally:
        torch.set_num_threads(before)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@dataclass
class Progress:
    """A live count of units done, failed and remaining, with the time per unit, printed to ``stream``."""
    total: int
    what: str = "units"
    stream: Any = None
    enabled: bool = True
    done: int = 0
    failed: int = 0
    retried: int = 0
    seconds: list = field(default_factory=list)
    t0: float = field(default_factory=time.perf_counter)

    def line(self, o: Outcome, running: int, note: str = "") -> str:
        mean = sum(self.seconds) / len(self.seconds) if self.seconds else 0.0
        state = "ok" if o.ok else f"FAILED after {o.attempts} attempts"
        return (f"[{self.what}: {self.done} done, {self.failed} failed, {self.total - self.done - self.failed} "
                f"remaining ({running} running); {time.perf_counter() - self.t0:.0f} s] {o.label}: {state} in "
                f"{o.seconds:.1f} s (mean {mean:.1f} s/unit)" + (f" {note}" if note else ""))

    def finished(self, o: Outcome, running: int, note: str = "") -> None:
        if o.ok:
            self.done += 1
            self.seconds.append(o.seconds)
        else:
            self.failed += 1
        self._print(self.line(o, running, note))

    def retry(self, label: str, attempt: int, error: str) -> None:
        self.retried += 1
        last = error.strip().splitlines()[-1] if error.strip() else "?"
        self._print(f"[{self.what}] {label}: attempt {attempt} failed ({last[:200]}); retrying")

    def _print(self, s: str) -> None:
        if self.enabled:
            print(s, file=self.stream or sys.stderr, flush=True)


class Executor:
    """Runs ``fn(*args)`` for each item of :meth:`map`; subclasses say how a unit is submitted and awaited."""
    name = "?"
    retries = 1

    def map(self, fn: Callable, items: Sequence[tuple], labels: Optional[Sequence[str]] = None,
            num_cpus: float = 1, num_gpus: float = 0, what: str = "units", progress: bool = True,
            note: Optional[Callable[[Outcome], str]] = None) -> list:
        """[Outcome] in the order of ``items``. ``num_cpus`` / ``num_gpus``: what each unit asks of the scheduler
        (Ray; the local pool runs one unit per worker). ``note(outcome)``: extra text for the unit's progress line."""
        items = [tuple(x) for x in items]
        labels = [str(i) for i in range(len(items))] if labels is None else [str(x) for x in labels]
        if len(labels) != len(items):
            raise QwcError(f"executor: {len(labels)} labels for {len(items)} units")
        prog = Progress(len(items), what, enabled=progress)
        out: list = [None] * len(items)
        attempts = [0] * len(items)
        pending: dict = {}

        def submit(i):
            attempts[i] += 1
            pending[self._submit(fn, items[i], num_cpus, num_gpus)] = i

        try:
            for i in range(len(items)):
                submit(i)
            while pending:                      # bounded: each unit is submitted at most 1 + retries times
                for h in self._wait(list(pending)):
                    i = pending.pop(h)
                    try:
                        value, secs = self._result(h)
                        out[i] = Outcome(labels[i], True, value, None, attempts[i], secs)
                    except BaseException as exc:  # noqa: BLE001 -- a unit's failure, whatever it is, is reported
                        if isinstance(exc, KeyboardInterrupt):
                            raise
                        err = self._error_text(exc)
                        if attempts[i] <= self.retries:
                            prog.retry(labels[i], attempts[i], err)
                            submit(i)
                            continue
                        out[i] = Outcome(labels[i], False, None, err, attempts[i], 0.0)
                    prog.finished(out[i], len(pending), note(out[i]) if note and out[i].ok else "")
        finally:
            self._cancel(list(pending))
        return out

    # --- what a subclass provides --------------------------------------------------------------------------------
    def _submit(self, fn, args, num_cpus, num_gpus):
        raise NotImplementedError

    def _wait(self, handles: list) -> list:
        raise NotImplementedError

    def _result(self, handle) -> tuple:
        raise NotImplementedError

    def _cancel(self, handles: list) -> None:
        pass

    @staticmethod
    def _error_text(exc: BaseException) -> str:
        return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))

    def gpus(self) -> float:
        """GPUs the scheduler can hand to units (the local executor schedules none: its units see this machine's)."""
        return 0.0

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LocalExecutor(Executor):
    """``workers`` = 1: each unit runs here, when submitted; more: a pool of that many spawned processes. A pool whose
    worker died is rebuilt and the units that were in it are submitted again (each such resubmission counts as an
    attempt of that unit)."""
    name = "local"

    def __init__(self, workers: int = 1, retries: int = 1):
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise QwcError(f"--workers must be a positive integer, got {workers!r}")
        self.workers, self.retries = workers, retries
        self._pool: Optional[ProcessPoolExecutor] = None
        self._jobs: dict = {}           # pool future -> the pool it was submitted to

    def _submit(self, fn, args, num_cpus, num_gpus):
        if self.workers == 1:
            f: Future = Future()
            try:
                f.set_result(run_one_thread(fn, args))
            except Exception as exc:   # noqa: BLE001 -- reported (and retried) by map
                f.set_exception(exc)
            return f
        if self._pool is None:
            import multiprocessing as mp
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        f = self._pool.submit(run_one_thread, fn, args)
        self._jobs[f] = self._pool
        return f

    def _wait(self, handles):
        return list(wait(handles, return_when=FIRST_COMPLETED).done)

    def _result(self, f):
        pool = self._jobs.pop(f, None)
        try:
            return f.result()
        except BrokenProcessPool as exc:
            # a worker died: that pool is unusable (its other units fail the same way and are resubmitted too);
            # the next submission builds a new one
            if pool is not None and pool is self._pool:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
            raise WorkerDied(f"a local worker process died: {exc}") from None

    def _cancel(self, handles):
        for f in handles:
            f.cancel()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class WorkerDied(RuntimeError):
    pass


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """An explicit Ray address whose host:port accepts no TCP connection is an error now, not after Ray's own
    (minutes-long) connection retries. ``auto`` (the cluster this machine belongs to) is left to Ray."""
    if address == "auto" or address.startswith("local"):
        return
    hp = address.split("://", 1)[1] if "://" in address else address
    if ":" not in hp:
        raise QwcError(f"--ray-address {address!r}: expected HOST:PORT (the head's GCS port, 6379 by default), "
                       f"ray://HOST:PORT (Ray Client, 10001) or auto")
    host, port = hp.rsplit(":", 1)
    try:
        port_n = int(port)
    except ValueError:
        raise QwcError(f"--ray-address {address!r}: port {port!r} is not a number") from None
    try:
        with socket.create_connection((host, port_n), timeout=timeout):
            pass
    except OSError as exc:
        raise QwcError(f"--ray-address {address}: no Ray head reachable at {host}:{port_n} ({exc}); start one with "
                       f"`ray start --head --port={port_n}` or leave --ray-address out to run Ray on this machine"
                       ) from None


def import_ray():
    try:
        import ray
    except ImportError:
        raise QwcError("--executor ray needs Ray: pip install 'qwc[ray]' (or pip install 'ray>=2.40,<3')") from None
    return ray


class RayExecutor(Executor):
    """One Ray task per unit. ``address`` None: a Ray instance on this machine with ``num_cpus`` CPUs (default: the
    CPUs this process may use), shut down by :meth:`close`; else the cluster at ``address`` (checked reachable first).
    If Ray is already initialised in this process, that instance is used as it is (and left running).
    ``pythonpath``: folders prepended to every worker's PYTHONPATH (they must exist at the same path on every node)."""
    name = "ray"

    def __init__(self, address: Optional[str] = None, num_cpus: Optional[int] = None, retries: int = 1,
                 pythonpath: Sequence[str] = (), object_store_mb: int = 256):
        ray = import_ray()
        self.ray, self.retries, self._owns, self._remote = ray, retries, False, {}
        if address:
            check_reachable(address)
        if ray.is_initialized():
            return
        env = dict(THREAD_ENV)
        paths = [str(p) for p in pythonpath]
        if paths:
            env["PYTHONPATH"] = os.pathsep.join(paths + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH")
                                                         else []))
        kw: dict = {"include_dashboard": False, "log_to_driver": True, "configure_logging": False}
        if address:
            kw["address"] = address
            kw["runtime_env"] = {"env_vars": env}       # the cluster's workers were not started from this process
        else:
            # the embedded instance's workers inherit this environment (a runtime_env would cost each worker a
            # start-up through Ray's runtime-env agent: ~3 s here)
            os.environ.update(env)
            from .threads import usable_cpus
            kw["num_cpus"] = num_cpus or len(usable_cpus())
            kw["object_store_memory"] = object_store_mb * 2 ** 20
            # Ray runs its workers at nice 15 by default: on a machine other processes load, that starves them
            # (tiny Fast-WAM units ran 2x slower than the local executor's); the local executor's workers run at 0
            kw["_system_config"] = {"worker_niceness": 0}
        try:
            ray.init(**kw)
        except (ConnectionError, TimeoutError, RuntimeError) as exc:
            raise QwcError(f"--executor ray: could not start or join Ray"
                           f"{' at ' + address if address else ''}: {exc}") from None
        self._owns = True

    def _task(self, num_cpus, num_gpus):
        key = (num_cpus, num_gpus)
        if key not in self._remote:
            # retries are map's own (the same for every executor): none inside Ray
            self._remote[key] = self.ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=0,
                                                retry_exceptions=False)(run_one_thread)
        return self._remote[key]

    def map(self, fn, items, labels=None, num_cpus=1, num_gpus=0, what="units", progress=True, note=None):
        if num_gpus and self.gpus() < num_gpus:     # Ray would wait forever for the infeasible tasks
            raise QwcError(f"--executor ray: each task asks for {num_gpus} GPU(s), the cluster has {self.gpus():g}; "
                           f"give --gpus-per-task 0 or join a cluster with GPUs (--ray-address)")
        return super().map(fn, items, labels, num_cpus, num_gpus, what, progress, note)

    def _submit(self, fn, args, num_cpus, num_gpus):
        return self._task(num_cpus, num_gpus).remote(fn, args)

    def _wait(self, handles):
        return self.ray.wait(handles, num_returns=1)[0]

    def _result(self, ref):
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayTaskError as exc:     # the unit raised: its own traceback
            cause = exc.as_instanceof_cause() if hasattr(exc, "as_instanceof_cause") else exc
            raise UnitError(str(cause)) from None

    def _cancel(self, handles):
        for r in handles:
            try:
                self.ray.cancel(r, force=True)
            except Exception:   # noqa: BLE001 -- best effort on the way out
                pass

    def gpus(self) -> float:
        return float(self.ray.cluster_resources().get("GPU", 0.0))

    def close(self):
        if self._owns:
            self.ray.shutdown()
            self._owns = False


class UnitError(RuntimeError):
    pass


def make_executor(kind: str = "local", workers: Optional[int] = None, address: Optional[str] = None,
                  pythonpath: Sequence[str] = (), retries: int = 1) -> Executor:
    if kind not in EXECUTORS:
        raise QwcError(f"--executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")
    if kind == "local":
        if address:
            raise QwcError("--ray-address is for --executor ray")
        return LocalExecutor(workers or 1, retries)
    return RayExecutor(address, workers, retries, pythonpath)


def add_executor_args(p, what: str = "units") -> None:
    """``--executor {local,ray}``, ``--workers N``, ``--ray-address ADDR``, ``--gpus-per-task G`` on an argparse
    parser."""
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help=f"where the {what} run: local (this machine; --workers processes) or ray (one Ray task per "
                        f"unit; a local Ray instance unless --ray-address names a cluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="local: worker processes (default 1: in this process); ray without an address: the CPUs of "
                        "the local Ray instance (default: every CPU this process may use)")
    p.add_argument("--ray-address", default=None,
                   help="a running Ray cluster: HOST:PORT of its head, ray://HOST:10001 or auto")
    p.add_argument("--gpus-per-task", type=float, default=None,
                   help="GPUs each Ray task asks for (default: 1 where the work runs on CUDA, else 0)")


def executor_from_args(a, pythonpath: Sequence[str] = ()) -> Executor:
    if a.workers is not None and a.workers < 1:
        raise QwcError(f"--workers must be a positive integer, got {a.workers}")
    if a.gpus_per_task is not None and a.gpus_per_task < 0:
        raise QwcError(f"--gpus-per-task must be >= 0, got {a.gpus_per_task}")
    return make_executor(a.executor, a.workers, a.ray_address, pythonpath)
