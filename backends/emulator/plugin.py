from qwc.plugins import hookimpl

from .backend import EmulatorBackend


@hookimpl
def qwc_backends():
    return [EmulatorBackend()]
