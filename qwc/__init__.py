"""qwc: a post-training quantization compiler for World Action Models (the QuantWAMs method)."""
__version__ = "0.1.0"


def compile(*args, **kwargs):
    """Compile a WAM into an artifact directory; see qwc.compiler.compile."""
    from .compiler import compile as _compile
    return _compile(*args, **kwargs)


def load(path, backend: str = "emulator", **kwargs):
    """Load a compiled artifact; returns a module with the FP model's call API (see qwc.compiler.load)."""
    from .compiler import load as _load
    return _load(path, backend=backend, **kwargs)
