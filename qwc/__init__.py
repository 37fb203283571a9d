"""qwc: a post-training quantization compiler for World Action Models (the QuantWAMs method)."""
__version__ = "0.1.0"

import os as _os

# In a source checkout the sub-packages qwc.passes / qwc.arch_plugins / qwc.backends live at the repository root
# (pyproject.toml's package-dir maps them). When this qwc/ is imported straight from the checkout (a script that puts
# the root first on sys.path, an editable install whose finder does not honour the mapping), Python would not find
# them; extend the package path to the root for exactly that layout. An installed wheel has them inside qwc/.
_here = _os.path.dirname(_os.path.abspath(__file__))
_root = _os.path.dirname(_here)
if not _os.path.isdir(_os.path.join(_here, "backends")) and all(
        _os.path.isfile(_os.path.join(_root, d, "__init__.py")) for d in ("passes", "arch_plugins", "backends")):
    __path__.append(_root)  # noqa: F821  (the package's own __path__)


def compile(*args, **kwargs):
    """Compile a WAM into an artifact directory; see qwc.compiler.compile."""
    from .compiler import compile as _compile
    return _compile(*args, **kwargs)


def load(path, backend: str = "emulator", **kwargs):
    """Load a compiled artifact; returns a module with the FP model's call API (see qwc.compiler.load)."""
    from .compiler import load as _load
    return _load(path, backend=backend, **kwargs)
