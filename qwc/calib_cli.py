"""`qwc calib schema | check | export`: what an arch's calibration set must hold, whether a set on disk holds it, and
the converter from a benchmark's D_cal (its expert demonstrations) or an older torch file to the on-disk format
(qwc.calibset, docs/calibration.md). The arch is built on the meta device: nothing here needs its weights."""
from __future__ import annotations

from .errors import CalibrationError


def _meta_model(arch: str, config: str | None):
    from .plugins import registry
    plugin = registry().arch(arch)
    config = config or getattr(plugin, "default_config", "tiny")
    if config not in plugin.configs:
        raise CalibrationError(f"{arch} has no config {config!r} (configs: {', '.join(plugin.configs)})")
    return plugin, plugin.build(config, device="meta")


def schema(arch: str, config: str | None = None) -> dict:
    """The arch's declared calibration fields as the set's calibration.json declares them (+ required / value)."""
    from .calibset import dtype_name
    plugin, model = _meta_model(arch, config)
    decl = plugin.calibration_schema(model)
    if decl is None:
        raise CalibrationError(f"{arch}/{model.qwc_config} declares no calibration schema (calibration_schema): "
                               f"any fields its policy accepts are taken, checked by a dry run")
    fields = {}
    for k, f in decl.items():
        if k == "id":
            continue
        d = ({"dtype": dtype_name(f.dtype), "shape": list(f.shape)} if f.kind == "tensor" else {"kind": f.kind})
        if not f.required:
            d["required"] = False
        if f.value is not None:
            d["value"] = f.value
        fields[k] = d
    return {"arch": plugin.name, "config": str(model.qwc_config), "fields": fields}


def schema_text(s: dict) -> str:
    lines = [f"{s['arch']}/{s['config']}: one episode holds (P, k: sizes of your choosing, the same in every field of "
             f"an episode; k*4: a multiple of 4)"]
    for k, d in s["fields"].items():
        what = (f"{d['dtype']} ({', '.join(map(str, d['shape']))})" if "dtype" in d
                else d["kind"] + (f" == {d['value']!r}" if "value" in d else ""))
        where = "tensor in the episode's file" if "dtype" in d else "in the episode's entry of calibration.json"
        lines.append(f"  {k:<16} {what:<36} {where}{'' if d.get('required', True) else ' (optional)'}")
    return "\n".join(lines)


def check(path, arch: str | None = None, config: str | None = None):
    """The set at ``path`` read with every check, for ``arch`` / ``config`` (default: those its header names)."""
    from . import calibset
    if not calibset.is_calibration_set(path):
        raise CalibrationError(f"{path}: no {calibset.HEADER} there (docs/calibration.md)")
    if arch is None:
        import json
        try:
            h = json.loads(calibset.header_path(path).read_text())
            arch, config = str(h["arch"]), config or str(h["config"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CalibrationError(f"calibration set {path}: its header names no arch / config "
                                   f"({type(exc).__name__}: {exc}); pass --arch and --config") from None
    plugin, model = _meta_model(arch, config)
    return calibset.read(path, plugin, model)


def export(out, arch: str, config: str | None = None, benchmark: str | None = None, torch_file=None, n: int = 32,
           seed: int = 42, episodes_per_file: int = 1):
    """Write a calibration set: the D_cal of ``benchmark`` (n trajectories of protocol seed ``seed``, from its expert
    demonstrations) or the trajectories of an older torch file, for ``arch``/``config``; checked by reading it back."""
    from . import calibset, calibset_write
    from .calib_source import load_torch, resolve
    if (benchmark is None) == (torch_file is None):
        raise CalibrationError("qwc calib export takes one of --benchmark NAME and --torch FILE")
    plugin, model = _meta_model(arch, config)
    calibset_write.check_output(out)        # before any drawing
    if benchmark is not None:
        src = resolve(benchmark)
        if src.kind != "benchmark":
            raise CalibrationError(f"--benchmark {benchmark}: not a benchmark name")
        trajectories = src.load(plugin, model, n, seed)
        meta = {"source": src.describe(n, seed)}
    else:
        from pathlib import Path
        trajectories = load_torch(Path(torch_file))
        meta = {"source": f"torch file {torch_file}"}
    if plugin.calibration_schema(model) is not None:     # the data first: nothing is written for a bad set
        from .schema import check_calibration_schema
        check_calibration_schema(plugin, model, trajectories)
    path = calibset_write.write(out, trajectories, plugin.name, str(model.qwc_config),
                                plugin.calibration_schema(model), episodes_per_file=episodes_per_file, meta=meta)
    return calibset.read(path, plugin, model)
