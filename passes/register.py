"""Entry point of the built-in passes (registered like any third-party plugin)."""
from qwc.plugins import hookimpl

from .allocate_bits import AllocateBits
from .assign_formats import AssignFormats
from .clip import Clip
from .gptq import GPTQ
from .low_rank import LowRank
from .outliers import Outliers
from .reorder import Reorder
from .rotate import Rotate
from .saliency import SaliencyPass
from .schedule import Schedule
from .smooth import Smooth


@hookimpl
def qwc_passes():
    return [AssignFormats, Rotate, Smooth, Outliers, SaliencyPass, AllocateBits, GPTQ, Schedule, Reorder, LowRank,
            Clip]
