"""qwc's Triton GPU backend (registered as "triton" by plugin.py): NVFP4 W4A4 and FP8 W8A8 kernels with the BF16
outlier path. Without CUDA its kernels run in Triton's CPU interpreter (TRITON_INTERPRET=1, set by .kernels)."""
from .backend import TritonBackend
from .linear import TritonLinear

__all__ = ["TritonBackend", "TritonLinear"]
