"""What ``qwc compile --calib SPEC`` names: a calibration set on disk or a benchmark's D_cal, told apart here alone.

- A SPEC with a path separator, or starting with "." or "~", is a path, and must exist.
- A bare word is a registered benchmark's name when no file or folder of that name exists; a path when one exists
  and it names no benchmark; both at once is refused as ambiguous (write ``./NAME`` for the folder). Neither is an
  error listing the benchmarks.

A path is a calibration set folder or its calibration.json (qwc.calibset, docs/calibration.md), or a torch file of a
list of trajectory dicts (the older format, read with ``weights_only``). A benchmark's D_cal is drawn for the arch,
config and protocol seed of the compile.

``BENCHMARKS`` maps a benchmark name to the function that draws its D_cal; the benchmark registry (issue 25) replaces
it: re-point ``benchmarks()``, nothing else here names a benchmark."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .errors import CalibrationError


def _arch_dcal(benchmark: str):
    """A benchmark's D_cal as today's arch plugins draw it: their ``calibration_set`` on the configs they declare for
    the benchmark (``benchmark_configs``; every such config runs push2d today)."""
    def draw(plugin, model, n: int, seed: int) -> list[dict]:
        configs = tuple(getattr(plugin, "benchmark_configs", ()) or ())
        if not callable(getattr(plugin, "benchmark_roles", None)) or model.qwc_config not in configs:
            raise CalibrationError(f"benchmark {benchmark} has no D_cal for {plugin.name}/{model.qwc_config} "
                                   f"(it supports: {', '.join(supported(benchmark)) or 'no installed arch'})")
        try:
            return plugin.calibration_set(model, n, seed)
        except ValueError as exc:
            raise CalibrationError(f"benchmark {benchmark}: D_cal(n={n}, seed={seed}) of {plugin.name}/"
                                   f"{model.qwc_config} cannot be drawn: {exc}") from None
    return draw


def benchmarks() -> dict[str, Callable]:
    """name -> draw(plugin, model, n, seed): the benchmarks whose D_cal ``--calib NAME`` takes."""
    return {"push2d": _arch_dcal("push2d")}


def supported(benchmark: str) -> list[str]:
    from .plugins import registry
    reg = registry()
    out = []
    for name in reg.names("arch"):
        p = reg.arch(name)
        if callable(getattr(p, "benchmark_roles", None)):
            out += [f"{name}/{c}" for c in getattr(p, "benchmark_configs", ())]
    return out


@dataclass(frozen=True)
class CalibSource:
    kind: str                    # "path" or "benchmark"
    spec: str
    path: Path | None = None
    draw: Callable | None = None

    def load(self, plugin, model, n: int, seed: int):
        """The trajectories: a validated set read from disk (qwc.calibset; a torch file as before) or the benchmark's
        D_cal of ``n`` trajectories for protocol seed ``seed``."""
        if self.kind == "benchmark":
            return self.draw(plugin, model, n, seed)
        from . import calibset
        if calibset.is_calibration_set(self.path):
            return calibset.read(self.path, plugin, model)
        if self.path.is_dir():
            raise CalibrationError(f"calibration set {self.path}: a folder without {calibset.HEADER} "
                                   f"(docs/calibration.md)")
        if self.path.name.endswith(".json"):
            raise CalibrationError(f"calibration set {self.path}: a calibration set's header is named "
                                   f"{calibset.HEADER}")
        return load_torch(self.path)

    def describe(self, n: int, seed: int) -> str:
        """The manifest's calibration ``source``."""
        return f"benchmark:{self.spec} D_cal(n={n}, seed={seed})" if self.kind == "benchmark" else str(self.path)


def resolve(spec) -> CalibSource:
    """The source ``spec`` names (see the module docstring); CalibrationError if it names none or is ambiguous."""
    text = os.fspath(spec)
    if not isinstance(text, str) or not text:
        raise CalibrationError(f"--calib {spec!r}: expected a calibration set path or a benchmark name")
    known = benchmarks()
    looks_like_path = os.sep in text or "/" in text or text.startswith((".", "~"))
    p = Path(text).expanduser()
    if looks_like_path or text not in known:
        if not p.exists():
            raise CalibrationError(f"--calib {text}: no such file or folder" + ("" if looks_like_path else
                                   f", and no benchmark of that name (benchmarks: {', '.join(sorted(known))})"))
        return CalibSource("path", text, path=p)
    if p.exists():
        raise CalibrationError(f"--calib {text}: ambiguous, both the benchmark {text} and the path {p} exist "
                               f"(write ./{text} for the path)")
    return CalibSource("benchmark", text, draw=known[text])


def load_torch(path: Path) -> list[dict]:
    """A torch file holding a list of trajectory dicts (read with weights_only: no code runs)."""
    import torch

    from .checkpoint import verify_zip_crcs
    verify_zip_crcs(path, f"calibration set {path}", CalibrationError)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CalibrationError(f"calibration set {path} cannot be read: {exc}") from None
    if not isinstance(data, list) or not all(isinstance(t, dict) for t in data):
        raise CalibrationError(f"calibration set {path}: expected a list of trajectory dicts")
    return data
