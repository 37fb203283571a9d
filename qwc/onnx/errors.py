"""The exporter's error type and its optional dependency on the ``onnx`` package."""
from __future__ import annotations

from ..errors import QwcError


class ExportError(QwcError):
    """An artifact, layer or graph node that the ONNX exporter cannot express (names it and says why)."""


def _onnx():
    try:
        import onnx  # noqa: F401
        from onnx import TensorProto, helper, numpy_helper  # noqa: F401
    except ImportError:  # pragma: no cover - onnx is an optional dependency
        raise ExportError("ONNX export needs the 'onnx' package (pip install onnx; onnxruntime to run the graphs)") \
            from None
    import onnx
    return onnx
