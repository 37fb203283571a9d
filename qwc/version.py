"""qwc's version: its own module, so that the modules that record it (the artifact's manifest, the ONNX producer)
import no package that imports them back."""
__version__ = "0.1.0"
