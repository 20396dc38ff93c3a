"""The root of the project's error hierarchy and the errors of the encoder runtime.

Every message says what was expected and what was found. `service/` maps these classes to
HTTP status codes once, the CLIs map them to exit codes; each class carries a stable `code`.
Errors of the other packages derive from :class:`RprError` and live next to the code that
raises them (`datasets.errors`, `index.errors`).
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


# Exit statuses shared by every command-line tool (rpr-data, rpr-index, rpr-serve, rpr-train,
# rpr-eval), so scripts can tell a bad map from a busy index without parsing messages.
EXIT_OK = 0
EXIT_CHECK_FAILED = 1  # a check ran and failed (rpr-index verify)
EXIT_USAGE = 2  # bad command line (argparse's own status)
EXIT_ERROR = 3  # any other error of this project
EXIT_INTERRUPTED = 130
_EXIT_BY_CODE = {"dataset": 4, "index_mismatch": 5, "index_corrupt": 6, "index": 7, "config": 8,
                 "checkpoint": 8, "index_busy": 10}
EXIT_SCAN = 9  # every scan_* error and point_count

EXIT_HELP = """\
exit status:
  0 success, 1 a check failed, 2 usage, 3 other error, 4 dataset, 5 index mismatch,
  6 index corrupt, 7 index, 8 config or checkpoint, 9 scan, 10 index busy (retry later),
  130 interrupted"""


def exit_code(error: RprError) -> int:
    """The documented exit status (:data:`EXIT_HELP`) of a command that failed with ``error``."""
    code = error.code
    if code.startswith("scan") or code in ("point_count", "unknown_format", "empty_scan"):
        return EXIT_SCAN
    return _EXIT_BY_CODE.get(code, EXIT_ERROR)
