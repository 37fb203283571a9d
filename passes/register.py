"""Entry point of the built-in passes (registered like any third-party plugin)."""
from qwc.plugins import hookimpl

from .assign_formats import AssignFormats


@hookimpl
def qwc_passes():
    return [AssignFormats]
