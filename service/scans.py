"""From a request to network-ready clouds: bounded body reading, parsing, preprocessing."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from starlette.datastructures import UploadFile
from starlette.requests import Request

from model.errors import RprError
from model.io import read_scan
from model.preprocess import BENCHMARK_POINTS, PrepareConfig, is_benchmark_form, prepare
from service.errors import BadRequestError, NotBenchmarkFormError, PayloadTooLargeError


@dataclass(frozen=True)
class PreparedScan:
    """One scan turned into the encoder's input, with what it cost."""

    cloud: np.ndarray  # (4096, 3) float64
    raw: np.ndarray  # (n, 3) the points as read, for registration against the map's clouds
    points: int  # points read from the body
    parse_ms: float
    preprocess_ms: float


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refusing one over ``limit`` bytes before reading it where possible.

    Raises:
        PayloadTooLargeError: a Content-Length, or a streamed body, over the limit.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError:
            raise BadRequestError(f"Content-Length must be an integer, found {declared!r}") from None
        if size > limit:
            raise PayloadTooLargeError(f"the body is {size} bytes, more than the limit of {limit}")
    chunks, total = [], 0
    async for chunk in request.stream():  # chunked uploads have no length: count as they come
        total += len(chunk)
        if total > limit:
            raise PayloadTooLargeError(f"the body is over the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def read_scans(request: Request, limit: int, max_files: int) -> list[tuple[str, bytes]]:
    """The scans in a request: the raw body, or each file of a multipart form, with their names.

    Raises:
        PayloadTooLargeError, BadRequestError (a form without files, or with too many).
    """
    body = await read_body(request, limit)
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        return [("body", body)]
    replayed = False

    async def receive():  # hand the already bounded body to the form parser
        nonlocal replayed
        if replayed:
            return {"type": "http.disconnect"}
        replayed = True
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, receive).form(max_files=max_files, max_fields=max_files)
    except Exception as exc:  # starlette raises its own types for broken forms
        raise BadRequestError(f"unreadable multipart body ({getattr(exc, 'detail', exc)})") from None
    files = [(f.filename or key, f) for key, f in form.multi_items() if isinstance(f, UploadFile)]
    if not files:
        raise BadRequestError("the multipart form holds no file; expected the scan as a file part")
    if len(files) > max_files:
        raise BadRequestError(f"{len(files)} files in one request, more than the limit of {max_files}")
    out = [(name, await f.read()) for name, f in files]
    await form.close()
    return out


def prepare_scan(data: bytes, fmt: str, preprocessed: bool, max_points: int,
                 config: PrepareConfig | None = None) -> PreparedScan:
    """Parse one scan and bring it into benchmark form (CPU work: call it off the event loop).

    ``config`` is the preprocessing the map was built with (its manifest's ``preprocess``), so
    queries are prepared exactly as the map's entries were.

    Raises:
        UnknownFormatError, EmptyScanError, ScanFormatError, ScanValueError, PointCountError,
        NotBenchmarkFormError (``preprocessed`` set on a cloud that is not in benchmark form).
    """
    t0 = time.perf_counter()
    points = read_scan(data, fmt, max_points=max_points)
    t1 = time.perf_counter()
    if preprocessed:
        if not is_benchmark_form(points, BENCHMARK_POINTS):
            mean = np.abs(points.mean(axis=0)).max()
            raise NotBenchmarkFormError(
                f"preprocessed=true expects {BENCHMARK_POINTS} points with zero mean inside [-1, 1]; "
                f"found {len(points)} points, largest |mean| {mean:.3g}, largest |coordinate| "
                f"{np.abs(points).max():.3g} (send preprocessed=false to have the service prepare it)")
        cloud = points
    else:
        cloud = prepare(points, config)
    cloud = np.require(cloud, np.float64, ["C", "W"])  # bytes-backed arrays are read-only views
    return PreparedScan(cloud, points[:, :3], len(points), (t1 - t0) * 1e3,
                        (time.perf_counter() - t1) * 1e3)


def name_error(exc: RprError, name: str, position: int) -> RprError:
    """The same error, its message prefixed with which scan of a batch it concerns."""
    out = type(exc)(f"scan {position} ({name}): {exc}")
    return out
