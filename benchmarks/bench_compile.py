#!/usr/bin/env python
"""Compile cost at scale: wall time per phase and per pass, peak host memory and peak GPU memory of ``qwc.compile``
for the tiny, mid (full widths, 4 blocks) and full configs and the recipes rtn-w4a4, quantwams-synthetic, quantwams.

Each (config, recipe) runs in a fresh subprocess, so its peaks are its own:
  - peak RSS: VmHWM of /proc/self/status at the end (includes file-backed pages of memory-mapped checkpoints), and
    sampled every 50 ms by a thread: the peaks of RssAnon (anonymous memory: what the compile allocated), of RssFile
    (file-backed pages mapped: the memory-mapped checkpoint's pages read so far, reclaimable by the kernel) and of
    their sum;
  - peak GPU memory: torch.cuda.max_memory_allocated (when CUDA is in use);
  - CPU time of the compile process (user + system), next to the wall time (which a loaded machine stretches);
  - phases: checkpoint load, calibration set, the memory check, each pass (CompileState.pass_seconds), lowering,
    the lowered graphs, writing the artifact; total = the whole qwc.compile call;
  - the up-front estimate (qwc.memory) next to the measured peak.
Configs without a bundled checkpoint compile from a synthetic bf16 checkpoint (scripts/make_synthetic_checkpoint.py,
written once into --ckpt-dir and reused; its writing time is reported apart). A run that fails (e.g. refused by the
memory check) is reported with its error, the others go on. quantwams needs a closed-loop benchmark (tiny only).

Usage: python benchmarks/bench_compile.py --configs tiny,mid --recipes rtn-w4a4 --threads 1 --out bench-compile
Writes OUT/bench_compile.json and prints a table.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
import weakref

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    return 0


class Sampler(threading.Thread):
    def __init__(self, period=0.05, limit=None):
        super().__init__(daemon=True)
        self.period, self.stop, self.limit = period, threading.Event(), limit
        self.peak_anon = self.peak_file = self.peak_rss = 0

    def sample(self):
        anon, file = _status("RssAnon"), _status("RssFile")
        self.peak_anon, self.peak_file = max(self.peak_anon, anon), max(self.peak_file, file)
        self.peak_rss = max(self.peak_rss, anon + file + _status("RssShmem"))

    def run(self):
        while not self.stop.is_set():
            self.sample()
            if self.limit is not None and self.peak_anon > self.limit:     # a shared machine: stop before the OOM
                print(f"[bench] RssAnon {self.peak_anon / 2 ** 30:.2f} GiB is above --max-anon-gib: stopped",
                      file=sys.stderr, flush=True)
                os._exit(EXIT_MEMORY)
            self.stop.wait(self.period)


EXIT_MEMORY = 75


def child(spec: dict) -> dict:
    """One compile in this process, instrumented; returns the measurements."""
    import torch
    import qwc
    import qwc.compiler as C

    sampler = Sampler(limit=None if spec.get("max_anon_gib") is None else spec["max_anon_gib"] * 2 ** 30)
    sampler.start()
    phases: dict[str, float] = {}
    captured = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                phases[name] = phases.get(name, 0.0) + time.perf_counter() - t0
        return wrapper

    def grab_state(*a, **k):
        st = orig_init(*a, **k)
        captured["pass_seconds"] = st.pass_seconds    # not the state: the compile frees it after lowering
        captured["block_stats"] = st.block_stats      # per block sweep: block steps run, carries spilled, ...
        captured["state"] = weakref.ref(st)           # where the passes are now, for the progress file
        return st

    import qwc.pipeline as P
    orig_verify = P.PassManager._verify
    t_last = [time.perf_counter()]

    def verify(state, p):       # each pass as it ends (a run killed later still says how far it got)
        orig_verify(state, p)
        now = time.perf_counter()
        print(f"[bench] pass {p.name} done at +{now - t0:.1f} s (pass {state.pass_seconds[-1][1]:.1f} s, "
              f"{cpu_by_pass.get(p.name, 0.0):.1f} s CPU), RssAnon "
              f"{_status('RssAnon') / 2 ** 30:.2f} GiB, sampled peak anon {sampler.peak_anon / 2 ** 30:.2f} GiB",
              file=sys.stderr, flush=True)
        t_last[0] = now
    P.PassManager._verify = staticmethod(verify)

    cpu_by_pass: dict[str, float] = {}      # process CPU seconds inside each pass's run (summed over a sweep's units)
    orig_pm_init = P.PassManager.__init__

    def pm_init(self, passes):
        orig_pm_init(self, passes)
        for cls in {type(p) for p in passes}:
            if getattr(cls.run, "_bench_cpu", False):
                continue

            def make(fn):
                def run(self_, state):
                    c = time.process_time()
                    try:
                        return fn(self_, state)
                    finally:
                        cpu_by_pass[self_.name] = cpu_by_pass.get(self_.name, 0.0) + time.process_time() - c
                run._bench_cpu = True
                return run
            cls.run = make(cls.run)
    P.PassManager.__init__ = pm_init

    def progress():     # every 2 s: how far the compile got, so a run the deadline kills still reports it
        import torch as _t
        while not sampler.stop.wait(2.0):
            st = captured.get("state", lambda: None)()
            rec = {"elapsed_s": time.perf_counter() - t0, "phases_s": dict(phases),
                   "passes_s": list(captured.get("pass_seconds", [])),
                   "unit": None if st is None or st.active is None else st.active,
                   "units": None if st is None else len(st.units),
                   "peak_rss_bytes": _status("VmHWM"),
                   "peak_gpu_bytes": _t.cuda.max_memory_allocated() if cuda else None}
            with open(spec["progress"] + ".tmp", "w") as f:
                json.dump(rec, f)
            os.replace(spec["progress"] + ".tmp", spec["progress"])

    orig_init = C.init_state
    C.init_state = timed("init_state", grab_state)
    C.check_compile = timed("memory_check", C.check_compile)
    C.lower_into = timed("lower", C.lower_into)
    C.lowered_graphs = timed("lowered_graphs", C.lowered_graphs)
    C.write_artifact = timed("write_artifact", C.write_artifact)
    plugin = C.registry().arch(spec["arch"])
    for name in ("load", "calibration_set", "build"):   # load builds on the meta device: "build" times random init
        setattr(plugin, name, timed(name, getattr(plugin, name)))
    kwargs = dict(arch=spec["arch"], config=spec["config"], checkpoint=spec.get("checkpoint"),
                  **({"pipeline": spec["pipeline"]} if spec.get("pipeline") else {"recipe": spec["recipe"]}),
                  out=spec["out"], force=True, progress=False, calib_size=spec["calib_size"], seed=spec["seed"],
                  threads=spec["threads"])
    if spec.get("device") and "device" in inspect.signature(qwc.compile).parameters:
        kwargs["device"] = spec["device"]
    if spec.get("offload") and "offload" in inspect.signature(qwc.compile).parameters:
        kwargs["offload"] = spec["offload"]
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    reporter = None
    if spec.get("progress"):
        reporter = threading.Thread(target=progress, daemon=True)
        reporter.start()
    result = {"ok": True}
    try:
        art = qwc.compile(**kwargs)
        result["manifest"] = {k: art.manifest.get(k) for k in ("threads", "memory_estimate", "recipe", "config",
                                                               "offload", "device")}
    except Exception as exc:      # reported, not raised: the other runs go on
        result = {"ok": False, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:400] if str(exc) else ''}"}
    result["total_s"] = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    result["cpu_s"] = ru.ru_utime + ru.ru_stime      # on a loaded machine the CPU time says more than the wall time
    sampler.stop.set()
    sampler.join()
    if reporter is not None:
        # joined, not left to die at exit: a daemon thread the interpreter stops inside a torch call (it pthread_exits
        # threads that want the GIL back while finalizing) unwinds through noexcept C++ frames and aborts the process
        # ("terminate called without an active exception", the mid compiles of runs r5 and r1)
        reporter.join()
    sampler.sample()
    result.update({"phases_s": phases, "passes_s": list(captured.get("pass_seconds", [])),
                   "passes_cpu_s": dict(cpu_by_pass),
                   "block_stats": list(captured.get("block_stats", [])),
                   "peak_rss_bytes": _status("VmHWM"), "peak_anon_bytes": sampler.peak_anon,
                   "peak_file_bytes": sampler.peak_file, "peak_sampled_rss_bytes": sampler.peak_rss,
                   "peak_gpu_bytes": torch.cuda.max_memory_allocated() if cuda else None,
                   "torch": torch.__version__, "torch_threads": torch.get_num_threads()})
    return result


def threads_probe(n: int | None) -> float:
    """Seconds of GPTQ on one random 1024 x 3072 Linear (NVFP4, a random SPD Hessian) at ``n`` torch threads (None:
    torch's default), in this process."""
    import torch
    from qwc.passes.gptq import gptq_quantize
    if n is not None:
        torch.set_num_threads(n)
    g = torch.Generator().manual_seed(0)
    w = torch.randn(1024, 3072, generator=g)
    x = torch.randn(4096, 3072, generator=g)
    h = (x.T @ x / x.shape[0]).double()
    t0 = time.perf_counter()
    gptq_quantize(w, h, "nvfp4")
    return time.perf_counter() - t0


def synthetic_checkpoint(arch: str, config: str, ckpt_dir: str, seed: int, threads: int,
                         timeout: float | None) -> tuple[str, float | None]:
    path = os.path.join(ckpt_dir, f"{arch}_{config}_seed{seed}" + (".pt" if arch == "fastwam" else ""))
    if os.path.exists(path):
        return path, None
    t0 = time.perf_counter()
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "make_synthetic_checkpoint.py"), "--arch", arch,
                    "--config", config, "--out", path, "--seed", str(seed), "--threads", str(threads),
                    "--workers", str(max(1, min(8, (os.cpu_count() or 1) - 1)))], check=True,
                   timeout=timeout)
    return path, time.perf_counter() - t0


def _pipeline(recipe: str, gptq_precision: str | None) -> str | None:
    """The recipe's pipeline with gptq{precision=...} where --gptq-precision is given (None: the recipe itself)."""
    if gptq_precision is None:
        return None
    from qwc.plugins import registry
    pipe = registry().recipe(recipe).pipeline
    if "gptq" not in pipe:
        return None
    if "gptq{" in pipe:
        return pipe.replace("gptq{", f"gptq{{precision={gptq_precision},")
    return pipe.replace("gptq", f"gptq{{precision={gptq_precision}}}")


def gib(n):
    return "-" if n is None else f"{n / 1024 ** 3:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", default="fastwam")
    ap.add_argument("--configs", default="tiny,mid")
    ap.add_argument("--recipes", default="rtn-w4a4")
    ap.add_argument("--calib-size", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="qwc compile --threads (default: qwc's own)")
    ap.add_argument("--device", default=None, help="qwc compile --device, where qwc.compile has it")
    ap.add_argument("--offload", default=None, help="qwc compile --offload (auto, none, blocks), where it has it")
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--ckpt-dir", default=None, help="where synthetic checkpoints are written / reused")
    ap.add_argument("--timeout-s", type=int, default=3600, help="per compile")
    ap.add_argument("--deadline-s", type=float, default=None,
                    help="the whole benchmark: later runs get the time left, and none starts after it")
    ap.add_argument("--out", default="bench-compile")
    ap.add_argument("--gptq-precision", default=None, choices=("auto", "float64", "float32"),
                    help="run each recipe's pipeline with gptq{precision=...} (the manifest's recipe is then custom)")
    ap.add_argument("--max-anon-gib", type=float, default=None,
                    help="stop a compile whose anonymous RSS goes above this (exit %d): a shared machine" % 75)
    ap.add_argument("--threads-probe", action="store_true",
                    help="only time GPTQ of one 1024 x 3072 Linear at 1 thread and at torch's default, and exit")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--probe-child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.probe_child:
        import torch
        secs = threads_probe(None if a.probe_child == "default" else int(a.probe_child))
        print(json.dumps({"seconds": secs, "threads": torch.get_num_threads()}))
        return 0
    if a.threads_probe:
        import torch
        out = {}
        for n in ("1", "default"):
            env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
            r = subprocess.run([sys.executable, os.path.abspath(__file__), "--probe-child", n], capture_output=True,
                               text=True, check=True, env=env)
            res = json.loads(r.stdout.strip().splitlines()[-1])
            out[f"{n} ({res['threads']} threads)"] = res["seconds"]
        print(json.dumps({"gptq_1024x3072_s": out, "loadavg": os.getloadavg(), "torch": torch.__version__}))
        return 0
    if a.child:
        spec = json.loads(a.child)
        res = child(spec)
        with open(spec["result"], "w") as f:
            json.dump(res, f)
        return 0
    import torch
    from qwc.benchmark import compile_benchmark, has_closed_loop
    from qwc.plugins import registry
    os.makedirs(a.out, exist_ok=True)
    ckpt_dir = a.ckpt_dir or os.path.join(a.out, "checkpoints")
    os.makedirs(ckpt_dir, exist_ok=True)
    plugin = registry().arch(a.arch)
    rows = []
    start = time.perf_counter()
    left = lambda: float("inf") if a.deadline_s is None else a.deadline_s - (time.perf_counter() - start)
    for config in a.configs.split(","):
        if left() <= 0:
            rows.append({"arch": a.arch, "config": config, "recipe": "*", "ok": False, "error": "not run: deadline"})
            continue
        ckpt, write_s = None, None
        bench = compile_benchmark(registry(), a.arch, config)
        if not (bench is not None and bench.bundled_checkpoint(a.arch, config)):
            try:
                ckpt, write_s = synthetic_checkpoint(a.arch, config, ckpt_dir, 0, a.threads or 1,
                                                     None if a.deadline_s is None else max(1.0, left()))
            except (subprocess.TimeoutExpired, subprocess.CalledProcessError) as exc:
                rows.append({"arch": a.arch, "config": config, "recipe": "*", "ok": False,
                             "error": f"synthetic checkpoint not written: {type(exc).__name__}"})
                continue
        for recipe in a.recipes.split(","):
            if recipe == "quantwams" and not has_closed_loop(bench):
                continue      # no closed-loop environment to replay schedules in
            if left() <= 1:
                rows.append({"arch": a.arch, "config": config, "recipe": recipe, "ok": False,
                             "error": "not run: deadline"})
                continue
            with tempfile.TemporaryDirectory(dir=a.out) as tmp:
                spec = {"arch": a.arch, "config": config, "recipe": recipe, "checkpoint": ckpt,
                        "calib_size": a.calib_size, "seed": a.seed, "threads": a.threads, "device": a.device,
                        "max_anon_gib": a.max_anon_gib,
                        "pipeline": _pipeline(recipe, a.gptq_precision),
                        "offload": a.offload, "progress": os.path.join(tmp, "progress.json"),
                        "out": os.path.join(tmp, "art"), "result": os.path.join(tmp, "result.json")}
                t0 = time.perf_counter()
                try:
                    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)],
                                          timeout=min(a.timeout_s, left()))
                    res = json.load(open(spec["result"])) if proc.returncode == 0 else \
                        {"ok": False, "error": f"child exited {proc.returncode}" + (
                            f" (RssAnon above --max-anon-gib {a.max_anon_gib})" if proc.returncode == EXIT_MEMORY
                            else "") + (
                            " (SIGKILL: the kernel's OOM killer?)" if proc.returncode == -9 else "")}
                except subprocess.TimeoutExpired:
                    res = {"ok": False, "error": f"timed out after {min(a.timeout_s, left() + (time.perf_counter() - t0)):.0f} s"}
                if not res.get("ok") and os.path.exists(spec["progress"]):     # how far it got before it ended
                    res["partial"] = json.load(open(spec["progress"]))
                    res.setdefault("passes_s", res["partial"]["passes_s"])
                    res.setdefault("peak_gpu_bytes", res["partial"]["peak_gpu_bytes"])
                    res.setdefault("peak_rss_bytes", res["partial"]["peak_rss_bytes"])
                res["wall_s"] = time.perf_counter() - t0
            res.update({"arch": a.arch, "config": config, "recipe": recipe, "checkpoint": ckpt,
                        "pipeline": _pipeline(recipe, a.gptq_precision),
                        "checkpoint_write_s": write_s, "calib_size": a.calib_size})
            rows.append(res)
            print(json.dumps({k: res.get(k) for k in ("config", "recipe", "ok", "total_s", "peak_rss_bytes",
                                                      "peak_gpu_bytes", "error", "partial")}), flush=True)
    machine = {"cpus": os.cpu_count(), "loadavg": os.getloadavg(), "torch": torch.__version__,
               "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    with open(os.path.join(a.out, "bench_compile.json"), "w") as f:
        json.dump({"machine": machine, "args": vars(a), "runs": rows}, f, indent=1)
    print(f"\nmachine: {machine}")
    print(f"| config | recipe | ok | total s | CPU s | passes (s) | other phases (s) | peak RSS GiB | peak anon GiB | "
          f"peak file GiB | peak GPU GiB | estimate GiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        passes = ", ".join(f"{n} {s:.1f}" for n, s in r.get("passes_s", []))
        other = ", ".join(f"{n} {s:.1f}" for n, s in r.get("phases_s", {}).items())
        est = ((r.get("manifest") or {}).get("memory_estimate") or {}).get("total")
        print(f"| {r['config']} | {r['recipe']} | {'yes' if r['ok'] else r.get('error', 'no')[:80]} | "
              f"{r.get('total_s', 0):.1f} | {r.get('cpu_s', 0):.1f} | {passes} | {other} | {gib(r.get('peak_rss_bytes'))} | "
              f"{gib(r.get('peak_anon_bytes'))} | {gib(r.get('peak_file_bytes'))} | {gib(r.get('peak_gpu_bytes'))} | "
              f"{gib(est)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
