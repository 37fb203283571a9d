from qwc.backend import Backend, Capabilities
from qwc.errors import CapabilityError
from qwc.plugins import hookimpl


class TritonUnavailable(Backend):
    """Stands in for the triton backend where the triton package is missing: any use names the fix."""
    name = "triton"
    capabilities = Capabilities(w_formats=(), a_formats=(), devices=(), notes="triton is not installed")

    def check(self, plan):
        raise CapabilityError("backend 'triton' needs the triton package: pip install 'qwc[triton]'")

    load = check


@hookimpl
def qwc_backends():
    import importlib.util
    if importlib.util.find_spec("triton") is None:   # a probe, not an import: the kernels set TRITON_INTERPRET first
        return [TritonUnavailable()]
    from .backend import TritonBackend
    return [TritonBackend()]
