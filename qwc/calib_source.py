"""What ``qwc compile --calib SPEC`` names: a calibration set on disk or a benchmark's D_cal, told apart here alone.

- A SPEC with a path separator, or starting with "." or "~", is a path, and must exist.
- A bare word is a registered benchmark's name when no file or folder of that name exists; a path when one exists
  and it names no benchmark; both at once is refused as ambiguous (write ``./NAME`` for the folder). Neither is an
  error listing the benchmarks.

A path is a calibration set folder or its calibration.json (qwc.calibset, docs/calibration.md), or a torch file of a
list of trajectory dicts (the older format, read with ``weights_only``). A benchmark's D_cal is drawn for the arch,
config and protocol seed of the compile.

``benchmarks()`` maps each registered benchmark plugin's name (qwc.benchmark, the ``qwc`` entry-point group) to the
function that draws its D_cal; nothing here names a benchmark."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .errors import CalibrationError


def _benchmark_dcal(name: str):
    """The D_cal of the registered benchmark ``name`` (qwc.benchmark), for the (arch, config) pairs it supports."""
    def draw(plugin, model, n: int, seed: int) -> list[dict]:
        from .benchmark import model_config
        from .plugins import registry
        bench, config = registry().benchmark(name), model_config(model)
        if not bench.supports_pair(plugin.name, config):
            raise CalibrationError(f"benchmark {name} has no D_cal for {plugin.name}/{config} "
                                   f"(it supports: {', '.join(supported(name)) or 'no arch'})")
        try:
            return bench.calibration_set(plugin, model, n, seed)
        except ValueError as exc:
            raise CalibrationError(f"benchmark {name}: D_cal(n={n}, seed={seed}) of {plugin.name}/{config} cannot "
                                   f"be drawn: {exc}") from None
    return draw


def benchmarks() -> dict[str, Callable]:
    """name -> draw(plugin, model, n, seed): the registered benchmarks, whose D_cal ``--calib NAME`` takes."""
    from .plugins import registry
    return {name: _benchmark_dcal(name) for name in registry().names("benchmark")}


def supported(benchmark: str) -> list[str]:
    """The "arch/config" pairs the registered benchmark declares."""
    from .plugins import registry
    b = registry().benchmark(benchmark)
    return [f"{a}/{c}" for a, configs in sorted(b.supports.items()) for c in configs]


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
