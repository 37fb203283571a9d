"""qwc number formats: the bit-exact specification every backend shares.

Modules: e2m1 (FP4 element codes, packing), nvfp4, fp8 (E4M3), bf16, intq (symmetric INT4/INT8 fake-quant).
``FORMATS`` maps a format name to a ``FormatSpec`` (name, bits = effective weight bits used for average-bit
counting, block = block size along K or None); ``get_format(name)`` raises FormatError on unknown names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from qwc.errors import FormatError
from qwc.formats import bf16, e2m1, fp8, intq, nvfp4


@dataclass(frozen=True)
class FormatSpec:
    name: str
    bits: int
    block: Optional[int] = None
    group: Optional[int] = None  # integer group size along K (int4_g128) or None


FORMATS = {
    "nvfp4": FormatSpec("nvfp4", 4, 16),
    "fp8_e4m3": FormatSpec("fp8_e4m3", 8, None),
    "bf16": FormatSpec("bf16", 16, None),
    "fp32": FormatSpec("fp32", 32, None),
    "int4_g128": FormatSpec("int4_g128", 4, None, 128),
    "int8": FormatSpec("int8", 8, None),
}


def get_format(name: str) -> FormatSpec:
    try:
        return FORMATS[name]
    except (KeyError, TypeError):
        raise FormatError(f"unknown format {name!r}; known formats: {', '.join(sorted(FORMATS))}") from None


__all__ = ["FORMATS", "FormatSpec", "get_format", "bf16", "e2m1", "fp8", "intq", "nvfp4"]
