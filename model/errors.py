"""The project's error hierarchy, in one place.

Every message says what was expected and what was found. `service/` maps these classes to
HTTP status codes once, the CLIs map them to exit codes; each class carries a stable `code`.
"""


class RprError(Exception):
    """Base class of every error this project raises on purpose."""

    code = "rpr_error"


class ScanFormatError(RprError):
    """Bytes or a file that cannot be a scan of the named format."""

    code = "scan_format"


class UnknownFormatError(ScanFormatError):
    """A format name the reader does not know."""

    code = "unknown_format"


class EmptyScanError(ScanFormatError):
    """A scan with no bytes or no points."""

    code = "empty_scan"


class ScanValueError(RprError):
    """A scan that parses but holds NaN or infinite coordinates."""

    code = "scan_values"


class PointCountError(RprError):
    """Too few points (after preprocessing) or too many points for the configured limits."""

    code = "point_count"


class CheckpointError(RprError):
    """A weights file that is missing, unreadable or does not fit the network config."""

    code = "checkpoint"


class ConfigError(RprError):
    """A configuration with an unknown key or an impossible value."""

    code = "config"


class DatasetError(RprError):
    """A dataset folder or file that does not follow the expected layout."""

    code = "dataset"


class IndexError_(RprError):
    """Base class of map-index errors (named with a trailing underscore to keep the builtin)."""

    code = "index"


class IndexMismatchError(IndexError_):
    """An index whose manifest disagrees with the encoder (dimension, spec, weights digest)."""

    code = "index_mismatch"


class IndexCorruptError(IndexError_):
    """An index whose files are missing or fail their checksums."""

    code = "index_corrupt"


class IndexBusyError(IndexError_):
    """Another build, add or remove is writing the same index directory."""

    code = "index_busy"
