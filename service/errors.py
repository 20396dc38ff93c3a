"""HTTP errors: the service's own error classes and the one map from error class to status.

Every error body has the same shape::

    {"error": {"code": "point_count", "message": "..."}, "request_id": "..."}
"""

from __future__ import annotations

from index.errors import IndexCorruptError, IndexMismatchError
from model.errors import (
    CheckpointError,
    ConfigError,
    EmptyScanError,
    PointCountError,
    RprError,
    ScanFormatError,
    ScanValueError,
    UnknownFormatError,
)


class NotBenchmarkFormError(ScanValueError):
    """A scan sent with ``preprocessed=true`` that is not 4096 points, zero mean, inside [-1, 1]."""

    code = "not_benchmark_form"


class PayloadTooLargeError(RprError):
    """A request body over the configured size limit."""

    code = "payload_too_large"


class BadRequestError(RprError):
    """A request whose parameters or multipart parts are wrong (not the scan's bytes)."""

    code = "invalid_request"


class OverloadedError(RprError):
    """The encoder's queue is full; the client should retry after a moment."""

    code = "overloaded"


class NotReadyError(RprError):
    """The encoder or the index is not loaded (start-up or shutdown)."""

    code = "not_ready"


class UnauthorizedError(RprError):
    """A missing or wrong admin API key."""

    code = "unauthorized"


class ForbiddenError(RprError):
    """An authenticated request for something the service is configured not to do."""

    code = "forbidden"


class NotFoundError(RprError):
    """An id that is not in the index."""

    code = "not_found"


# Most specific first: the first class an error is an instance of decides its status.
_STATUS: tuple[tuple[type[RprError], int], ...] = (
    (UnknownFormatError, 415),
    (PayloadTooLargeError, 413),
    (EmptyScanError, 422),
    (ScanFormatError, 422),
    (ScanValueError, 422),
    (PointCountError, 422),
    (BadRequestError, 422),
    (UnauthorizedError, 401),
    (ForbiddenError, 403),
    (NotFoundError, 404),
    (IndexMismatchError, 409),
    (IndexCorruptError, 409),
    (OverloadedError, 503),
    (NotReadyError, 503),
    (CheckpointError, 500),
    (ConfigError, 500),
)


def status_for(error: RprError) -> int:
    """The HTTP status of one of the project's errors (500 for any not listed)."""
    for cls, status in _STATUS:
        if isinstance(error, cls):
            return status
    return 500


def error_body(code: str, message: str, request_id: str | None) -> dict:
    """The JSON body every error response carries."""
    return {"error": {"code": code, "message": message}, "request_id": request_id}
