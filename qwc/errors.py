"""Every error qwc raises on bad input derives from QwcError, so the CLI can report it in one line and exit non-zero."""


class QwcError(Exception):
    """Base class: a clear, user-facing error that names the offender."""


class FormatError(QwcError):
    """A tensor a number format cannot take (NaN/Inf, a dim not divisible by the block size, a wrong dtype)."""


class HadamardError(QwcError):
    """A Hadamard size with no known construction."""


class PlanError(QwcError):
    """plan.json violates its schema (unknown field, wrong type, unknown format, newer schema version)."""


class CheckpointError(QwcError):
    """A checkpoint with missing / unexpected / mis-shaped / wrong-dtype keys, or a corrupt or truncated file."""


class AdmissibilityError(QwcError):
    """A group whose members do not share one quantizer-input coordinate system."""


class PluginError(QwcError):
    """Unknown or duplicate plugin names, or a plugin that fails to load."""


class PipelineError(QwcError):
    """A recipe / pass pipeline that cannot run: unknown pass or option, unmet requirements, a pass that cannot comply."""


class CalibrationError(QwcError):
    """Calibration data that cannot be used: empty, too small, NaN / Inf activations, overlapping data roles."""


class ArtifactError(QwcError):
    """An artifact directory that is missing files, fails its hashes, or already exists."""


class CapabilityError(QwcError):
    """A plan that a backend cannot run; names the layer and the unsupported feature."""


class BenchmarkError(QwcError):
    """A benchmark that cannot serve a request: an (arch, config) pair it does not support, an unknown task, a
    missing optional simulator."""
