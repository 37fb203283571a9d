"""qwc-toywam: an out-of-tree example architecture plugin for qwc (see README.md and qwc's docs/plugins.md)."""
from .model import ToyWAM, ToyWAMConfig

__version__ = "0.1.0"
__all__ = ["ToyWAM", "ToyWAMConfig", "__version__"]
