"""Entry point of the built-in passes (registered like any third-party plugin)."""
from qwc.plugins import hookimpl

from .allocate_bits import AllocateBits
from .assign_formats import AssignFormats
from .gptq import GPTQ
from .outliers import Outliers
from .rotate import Rotate
from .saliency import SaliencyPass
from .schedule import Schedule
from .smooth import Smooth


@hookimpl
def qwc_passes():
    return [AssignFormats, Rotate, Smooth, Outliers, SaliencyPass, AllocateBits, GPTQ, Schedule]
