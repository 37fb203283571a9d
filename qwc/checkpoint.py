"""Strict state-dict matching shared by the arch plugins' loaders: every mismatch is collected and reported at once."""
from __future__ import annotations

import torch
from torch import nn

from .errors import CheckpointError
from .finite import all_finite

FLOAT_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def check_state_dict(expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor], where: str) -> None:
    """Raise CheckpointError listing missing, unexpected, mis-shaped and wrong-dtype keys of ``got``."""
    problems = []
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    if missing:
        problems.append(f"missing keys ({len(missing)}): {', '.join(missing[:20])}{' ...' if len(missing) > 20 else ''}")
    if unexpected:
        problems.append(f"unexpected keys ({len(unexpected)}): {', '.join(unexpected[:20])}"
                        f"{' ...' if len(unexpected) > 20 else ''}")
    for k in sorted(set(expected) & set(got)):
        e, g = expected[k], got[k]
        if not isinstance(g, torch.Tensor):
            problems.append(f"{k}: not a tensor ({type(g).__name__})")
            continue
        if tuple(e.shape) != tuple(g.shape):
            problems.append(f"{k}: shape {tuple(g.shape)}, expected {tuple(e.shape)}")
        if g.dtype not in FLOAT_DTYPES:
            problems.append(f"{k}: dtype {g.dtype}, expected a floating dtype ({', '.join(map(str, FLOAT_DTYPES))})")
    if problems:
        raise CheckpointError(f"{where}: " + "; ".join(problems))


def load_into(module: nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    expected = module.state_dict()
    check_state_dict(expected, state, where)
    for k, v in state.items():
        if not all_finite(v):
            raise CheckpointError(f"{where}: tensor {k} holds NaN or Inf")
    module.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()}, strict=True)


def assign_into(module: nn.Module, state: dict[str, torch.Tensor], where: str, dtype: torch.dtype | None = None) -> None:
    """Strictly check ``state`` against ``module`` (which may live on the meta device) and make its tensors the module's
    own (``load_state_dict(assign=True)``): nothing is initialised or copied; memory-mapped tensors stay mapped. The
    stored dtype is kept unless ``dtype`` is given (then each tensor is cast on its own). Every floating tensor must
    be finite (checked tensor by tensor, no fp32 copy of the model)."""
    expected = module.state_dict()
    check_state_dict(expected, state, where)
    for k, v in state.items():
        if not all_finite(v):
            raise CheckpointError(f"{where}: tensor {k} holds NaN or Inf")
    if dtype is not None:
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    module.load_state_dict(state, strict=True, assign=True)


def verify_zip_crcs(path, where: str, error: type[Exception] = CheckpointError) -> None:
    """torch.save files are zip archives whose records carry CRC-32s that torch.load never checks: verify them, so a
    flipped byte anywhere in the pickle or the tensor data is an error instead of silently different values.
    ZipFile.testzip reads each record in 1 MiB chunks: the whole file is read once, in bounded memory."""
    import zipfile
    try:
        if not zipfile.is_zipfile(path):
            return  # the legacy (pre-1.6) format has no checksums; torch.load judges it
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except Exception as exc:  # BadZipFile, OSError, NotImplementedError (a flipped method field), ...
        raise error(f"{where}: corrupt zip archive: {type(exc).__name__}: {exc}") from None
    if bad is not None:
        raise error(f"{where}: record {bad} does not match its CRC-32 (the file is corrupt)")
