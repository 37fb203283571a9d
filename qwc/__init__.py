"""qwc: a post-training quantization compiler for World Action Models (the QuantWAMs method)."""
from .version import __version__

import os as _os

__all__ = ["compile", "load", "__version__"]

# In a source checkout the sub-packages qwc.passes / qwc.arch_plugins / qwc.backends live at the repository root
# (pyproject.toml's package-dir maps them). When this qwc/ is imported straight from the checkout (a script that puts
# the root first on sys.path, an editable install whose finder does not honour the mapping), Python would not find
# them; extend the package path to the root for exactly that layout. An installed wheel has them inside qwc/.
_here = _os.path.dirname(_os.path.abspath(__file__))
_root = _os.path.dirname(_here)
if not _os.path.isdir(_os.path.join(_here, "backends")) and all(
        _os.path.isfile(_os.path.join(_root, d, "__init__.py")) for d in ("passes", "arch_plugins", "backends")):
    __path__.append(_root)  # noqa: F821  (the package's own __path__)


def __getattr__(name):
    # qwc.compile / qwc.load are qwc.compiler's own functions (real signatures and docstrings for help() and
    # inspect), imported on first use so that `import qwc` stays cheap
    if name in ("compile", "load"):
        from . import compiler
        fn = getattr(compiler, name)
        globals()[name] = fn
        return fn
    raise AttributeError(f"module 'qwc' has no attribute {name!r}")
