"""Entry point of the built-in passes (registered like any third-party plugin)."""
from qwc.plugins import hookimpl

from .assign_formats import AssignFormats
from .outliers import Outliers
from .rotate import Rotate
from .smooth import Smooth


@hookimpl
def qwc_passes():
    return [AssignFormats, Rotate, Smooth, Outliers]
