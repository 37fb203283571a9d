"""qwc: a post-training quantization compiler for World Action Models (the QuantWAMs method)."""
__version__ = "0.1.0"

__all__ = ["compile", "load", "__version__"]


def __getattr__(name):
    # qwc.compile / qwc.load are qwc.compiler's own functions (real signatures and docstrings for help() and
    # inspect), imported on first use so that `import qwc` stays cheap
    if name in ("compile", "load"):
        from . import compiler
        fn = getattr(compiler, name)
        globals()[name] = fn
        return fn
    raise AttributeError(f"module 'qwc' has no attribute {name!r}")
