"""Exception types. Every error a user can cause derives from ForestgenError.

The CLI prints ``forestgen: error: <message>`` (one line) and exits with status 2 for these.
"""


class ForestgenError(ValueError):
    """Base class of all errors caused by bad input, bad models or a bad environment."""


class DataError(ForestgenError):
    """Bad gait data: NaN/inf, wrong lengths, unknown subjects, missing channels."""


class ModelFormatError(ForestgenError):
    """A model file that is corrupt, truncated, of another format version or inconsistent."""


class QuantizationError(ForestgenError):
    """A model that cannot be represented in the fixed-point format (overflow, too many features...)."""


class ExportError(ForestgenError):
    """Code generation failed: bad name, bad output directory, unsupported estimator."""


class BudgetError(ForestgenError):
    """A model that exceeds a flash, RAM, tree or latency budget."""


class ToolchainError(ForestgenError):
    """A compiler or emulator that is missing or failed."""


class VerificationError(ForestgenError):
    """C and the Python fixed-point reference disagree."""


class OutputError(ForestgenError):
    """An output that cannot be written: missing or read-only folder, full disk, not a regular file."""
