"""A calibration set against its arch's declared input schema (ArchPlugin.calibration_schema): run by every compile
before any pass (qwc.compiler) and by the contract check on the plugin's own calibration_set (qwc.contract)."""
from __future__ import annotations

import torch

from .errors import CalibrationError


def check_calibration_schema(plugin, model, calibration: list[dict]) -> None:
    """Every trajectory against the arch's declared input schema (ArchPlugin.calibration_schema): the field names
    (none missing, none unexpected), each tensor's dtype and shape with its symbolic dims bound consistently, each
    scalar's type and value. Runs before any pass, for every recipe (one that never calibrates would otherwise
    record wrong-shaped data in the manifest). An arch without a schema gets one policy call per distinct signature
    of field names, dtypes and shapes."""
    schema = plugin.calibration_schema(model)
    if schema is None:
        _dry_run_signatures(plugin, model, calibration)
        return
    for t in calibration:
        who = f"calibration trajectory {t.get('id')}"
        missing = sorted(k for k, f in schema.items() if f.required and k not in t)
        extra = sorted(set(t) - set(schema))
        if missing or extra:
            raise CalibrationError(f"{who}: fields missing {missing}, unexpected {extra} (the {plugin.name} schema: "
                                   f"{', '.join(sorted(schema))})")
        bound: dict[str, int] = {}
        for key in sorted(schema, key=lambda k: (schema[k].kind != "tensor", k)):
            if key not in t:
                continue
            f, v = schema[key], t[key]
            if f.kind == "tensor":
                _check_field_tensor(who, key, f, v, bound)
            else:
                tp = {"int": int, "str": str}[f.kind]
                if not isinstance(v, tp) or isinstance(v, bool) or (f.value is not None and v != f.value):
                    raise CalibrationError(f"{who}: field {key!r} is {v!r:.60}, expected {f.describe()}")


def _check_field_tensor(who: str, key: str, f, v, bound: dict) -> None:
    want = f"{f.dtype} of shape {describe_shape(f.shape)}"
    if not isinstance(v, torch.Tensor):
        raise CalibrationError(f"{who}: field {key!r} is a {type(v).__name__}, expected a tensor {want}")
    if v.dtype != f.dtype or v.dim() != len(f.shape):
        raise CalibrationError(f"{who}: field {key!r} is {v.dtype} of shape {tuple(v.shape)}, expected {want}")
    axis = shape_matches(f.shape, tuple(v.shape), bound)
    if axis is not None:
        got = ", ".join(f"{s}={n}" for s, n in sorted(bound.items()))
        raise CalibrationError(f"{who}: field {key!r} has shape {tuple(v.shape)}, expected "
                               f"{describe_shape(f.shape)} (dim {axis} is {v.shape[axis]}"
                               + (f"; bound so far: {got}" if got else "") + ")")


def shape_matches(spec: tuple, shape: tuple, bound: dict) -> int | None:
    """The first axis of ``shape`` that ``spec`` refuses (None: it matches; same rank assumed). A spec dim is an int,
    a symbol "P" (any size >= 1) or a multiple "k*4" (4 k, k >= 1); a symbol takes one value per trajectory, kept in
    ``bound`` across its fields."""
    for axis, (d, size) in enumerate(zip(spec, shape)):
        if isinstance(d, int):
            ok = size == d
        else:
            sym, _, mult = d.partition("*")
            m = int(mult) if mult else 1
            ok = size >= m and size % m == 0 and bound.setdefault(sym, size // m) == size // m
        if not ok:
            return axis
    return None


def describe_shape(spec) -> str:
    return f"({', '.join(map(str, spec))})"


def _dry_run_signatures(plugin, model, calibration: list[dict]) -> None:
    seen = set()
    for t in calibration:
        sig = tuple(sorted((k, (str(v.dtype), tuple(v.shape)) if isinstance(v, torch.Tensor) else type(v).__name__)
                           for k, v in t.items() if k != "id"))
        if sig in seen:
            continue
        seen.add(sig)
        try:
            with torch.no_grad():
                plugin.policy(model, plugin.trajectory_obs(t))
        except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
            raise CalibrationError(f"calibration trajectory {t.get('id')} cannot run through {plugin.name}.policy "
                                   f"(missing keys or wrong shapes?): {type(exc).__name__}: {exc}") from None
