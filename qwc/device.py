"""Where a compile runs: the ``--device`` choice and the precisions that follow from it.

* ``auto``: the first CUDA device when torch sees one, else the CPU; ``cuda`` (or ``cuda:N``) without CUDA is a
  QwcError; ``cpu`` keeps the CPU's dtypes and results (calibration statistics, Hessians and GPTQ bit for bit; the
  joint gradient statistic within 2e-6, tests/test_saliency.py).
* The model's forwards (calibration, the co-training gradients) run in bf16 autocast on a GPU and in fp32 on the CPU
  (the CPU results and goldens do not move); a model held in bf16 (a checkpoint's storage dtype) computes in fp32 one
  Linear at a time (qwc.compute), never through an fp32 copy of the model.
* Statistics and Hessians accumulate in fp32 on a GPU and in float64 on the CPU (``accumulation_dtype``); the test
  tests/test_device_consistency.py bounds the fp32 accumulation against float64.
* The plan's tensors (transformed weights, masks, lowered tensors) stay on the CPU; GPTQ runs where the Hessians are.
* CPU vs GPU: a recipe without calibration gives the same bytes; a calibrated one may flip decisions at near ties
  (bf16 forwards): test_cpu_and_cuda_compiles_agree (GPU only) states the tolerance.
"""
from __future__ import annotations

import contextlib

import torch

from .errors import QwcError

DEVICES = ("auto", "cuda", "cpu")


def resolve_device(spec: str | torch.device | None = "auto") -> torch.device:
    """``auto`` / ``cuda`` / ``cuda:N`` / ``cpu`` (or a torch.device) -> the torch.device the compile runs on."""
    if isinstance(spec, torch.device):
        spec = str(spec)
    spec = "auto" if spec is None else str(spec).strip().lower()
    if spec == "auto":
        return torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else torch.device("cpu")
    if spec == "cpu":
        return torch.device("cpu")
    if spec == "cuda" or spec.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise QwcError(f"device {spec!r}: torch sees no CUDA device (torch {torch.__version__}, "
                           f"torch.cuda.is_available() is False); use --device cpu or auto")
        dev = torch.device(spec)
        index = torch.cuda.current_device() if dev.index is None else dev.index
        if index >= torch.cuda.device_count():
            raise QwcError(f"device {spec!r}: only {torch.cuda.device_count()} CUDA device(s) are visible")
        return torch.device("cuda", index)
    raise QwcError(f"unknown device {spec!r} (choose from {', '.join(DEVICES)}, or cuda:N)")


def cpu_or_cuda(device: str, tool: str) -> torch.device:
    """A tool's ``--device`` (qwc eval, qwc bench): cpu or cuda[:N]; cuda without a CUDA device is an error naming
    why, never a fallback."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise QwcError(f"--device {device}: torch {torch.__version__} sees no CUDA device "
                       f"({'a CPU-only build' if torch.version.cuda is None else 'no GPU visible'}); use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise QwcError(f"--device {device}: {tool} runs on cpu or cuda")
    return dev


def describe(device: torch.device) -> dict:
    """The manifest's record of the compile device."""
    out = {"type": device.type, "name": str(device)}
    if device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
    return out


def accumulation_dtype(device: torch.device | str) -> torch.dtype:
    """float64 on the CPU (today's statistics, bit for bit), fp32 elsewhere."""
    return torch.float64 if torch.device(device).type == "cpu" else torch.float32


def forward_precision(device: torch.device | str):
    """The context the compiler runs the model's forwards in: bf16 autocast on a GPU, nothing on the CPU."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def model_device(model: torch.nn.Module) -> torch.device:
    """The device a model's inputs must live on (qwc.arch.model_placement's)."""
    from .arch import model_placement
    return model_placement(model)[0]


def to_device(batch, device: torch.device | str):
    """A trajectory / batch dict (nested dicts, lists, tuples) with every tensor on ``device``; the rest as is."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def _draw(fn, shape, generator, device):
    where = device if generator is None else generator.device
    return fn(tuple(shape), generator=generator, device=where).to(device)


def rand(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    """U[0, 1) noise of ``shape`` on ``device``, drawn on the generator's own device (a CPU generator gives the same
    numbers whatever device the model runs on, so CPU and GPU compiles see the same training noise)."""
    return _draw(torch.rand, shape, generator, device)


def randn(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    """N(0, 1) noise, as ``rand``."""
    return _draw(torch.randn, shape, generator, device)
