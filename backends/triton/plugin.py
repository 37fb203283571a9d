from qwc.plugins import hookimpl

from .backend import TritonBackend


@hookimpl
def qwc_backends():
    return [TritonBackend()]
