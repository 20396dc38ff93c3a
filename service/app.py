"""The FastAPI application: ``create_app(settings)`` wires encoder, index, batcher and routes.

The encoder and the index are loaded once, in the lifespan; a missing or mismatched index stops
start-up with an error that names the file. Each request grabs the current index at its start,
so an admin reload swaps it atomically while requests in flight finish on the old one.
"""

from __future__ import annotations

import asyncio
import contextvars
import hmac
import logging
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.errors import RprError
from model.spec import DESCRIPTOR_SPEC
from service.batcher import MicroBatcher
from service.errors import (
    BadRequestError,
    NotFoundError,
    NotReadyError,
    OverloadedError,
    UnauthorizedError,
    error_body,
    status_for,
)
from service.logs import request_id_var
from service.metrics import Metrics
from service.scans import PreparedScan, name_error, prepare_scan, read_scans
from service.schemas import (
    Answer,
    BatchLocalization,
    ErrorResponse,
    Health,
    IndexInfo,
    Localization,
    Match,
    Orientation,
    Position,
    Ready,
    Reloaded,
    Submap,
    Timings,
)
from service.settings import ServiceSettings

log = logging.getLogger("rpr.service")
access_log = logging.getLogger("rpr.access")

_SCAN_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {"schema": {"type": "object", "properties": {
                "scan": {"type": "string", "format": "binary"}}}},
        },
    }
}
_BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {"type": "object", "properties": {
            "scans": {"type": "array", "items": {"type": "string", "format": "binary"}}}}}},
    }
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorResponse} for s in (401, 404, 409, 413, 415, 422, 503)}


@dataclass
class Runtime:
    """What the lifespan loads, shared by every request."""

    settings: ServiceSettings
    metrics: Metrics
    encoder: Any = None
    index: Any = None
    batcher: MicroBatcher | None = None
    pool: ThreadPoolExecutor | None = None  # parsing, preprocessing, search
    encode_pool: ThreadPoolExecutor | None = None  # the encoder's workers: all torch work runs here
    weights_source: str | None = None
    reload_lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    async def run(self, fn, *args):
        """Run CPU work on the preprocessing pool, keeping the request id for its logs."""
        ctx = contextvars.copy_context()
        return await asyncio.get_running_loop().run_in_executor(self.pool, ctx.run, fn, *args)


def _open_index(index_dir: Path, encoder) -> Any:
    from index.store import MapIndex

    return MapIndex.open(index_dir, expected_spec=encoder.spec,
                         expected_weights_digest=encoder.weights_digest)


def _load_encoder(weights: Path | None):
    from model.encoder import Encoder

    return Encoder.from_pretrained(weights=str(weights) if weights else None)


def _encode_pool(settings: ServiceSettings) -> ThreadPoolExecutor:
    """The encoder's worker threads, each set to ``torch_threads`` before its first torch call.

    Loading, warm-up and encoding all run here, never on the event loop's thread or the
    preprocessing pool: every other thread that touched torch would add an OpenMP team, and
    more team threads than cores make libgomp give up spin-waiting (see set_encoder_threads).
    """
    from model.encoder import set_encoder_threads

    return ThreadPoolExecutor(settings.encode_workers, thread_name_prefix="rpr-encode",
                              initializer=set_encoder_threads, initargs=(settings.torch_threads,))


def _prepare_pool(settings: ServiceSettings) -> ThreadPoolExecutor:
    from index.store import set_search_threads

    return ThreadPoolExecutor(settings.prepare_threads, thread_name_prefix="rpr-prepare",
                              initializer=set_search_threads, initargs=(1,))


def _warm_up(encoder) -> None:
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(int(getattr(encoder, "n_points", 4096)), 3))
    cloud = (cloud - cloud.mean(axis=0)) / np.linalg.norm(cloud - cloud.mean(axis=0), axis=1).max()
    encoder.encode(cloud[None])


def create_app(settings: ServiceSettings, *, encoder: Any = None) -> FastAPI:
    """Build the application.

    Args:
        settings: validated settings; paths are checked when the lifespan starts.
        encoder: an already loaded ``Encoder`` to use instead of loading ``settings.weights``
            (tests and the benchmark share one this way).

    Returns:
        The FastAPI app; run it with uvicorn, or ``with TestClient(app)`` so the lifespan runs.
    """
    rt = Runtime(settings=settings, metrics=Metrics())

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.check_paths()
        loop = asyncio.get_running_loop()
        rt.encode_pool = _encode_pool(settings)
        try:
            rt.encoder = encoder if encoder is not None else await loop.run_in_executor(
                rt.encode_pool, _load_encoder, settings.weights)
            rt.weights_source = str(getattr(rt.encoder, "source", settings.weights or "default"))
            rt.index = _open_index(settings.index_dir, rt.encoder)
            rt.pool = _prepare_pool(settings)
            # the first forward pass of each worker is slow; pay it before serving
            await asyncio.gather(*(loop.run_in_executor(rt.encode_pool, _warm_up, rt.encoder)
                                   for _ in range(settings.encode_workers)))
            rt.batcher = MicroBatcher(rt.encoder.encode, max_batch=settings.max_batch,
                                      max_wait_s=settings.max_wait_ms / 1e3, max_queue=settings.queue_size,
                                      workers=settings.encode_workers, executor=rt.encode_pool,
                                      on_batch=rt.metrics.observe_batch)
            rt.metrics.queue_depth.set_function(lambda: rt.batcher.depth if rt.batcher else 0)
            rt.metrics.encoders_busy.set_function(lambda: rt.batcher.busy if rt.batcher else 0)
            await rt.batcher.start()
            log.info("ready", extra={"index_dir": str(settings.index_dir), "index_id": rt.index.index_id,
                                     "submaps": rt.index.info().get("count"),
                                     "weights_digest": rt.encoder.weights_digest,
                                     "encode_workers": settings.encode_workers,
                                     "torch_threads": settings.torch_threads})
        except BaseException:  # a failed start must not leave worker threads behind
            rt.encode_pool.shutdown(wait=False, cancel_futures=True)
            if rt.pool is not None:
                rt.pool.shutdown(wait=False, cancel_futures=True)
            raise
        try:
            yield
        finally:
            try:
                await rt.batcher.stop()  # calls in flight finish; what is queued gets 503
            finally:
                rt.pool.shutdown(wait=False, cancel_futures=True)
                rt.encode_pool.shutdown(wait=False, cancel_futures=True)  # idle once stop() returned
                rt.batcher = None
                rt.index = None

    app = FastAPI(title="rpr", version=_version(), lifespan=lifespan,
                  description="Rotation-invariant LiDAR place recognition: post a scan, get where it was taken.")
    app.state.runtime = rt
    app.add_middleware(_RequestContext, metrics=rt.metrics)
    _add_error_handlers(app, rt)
    _add_routes(app, rt)
    return app


def _version() -> str:
    import model

    return model.__version__


# ---------------------------------------------------------------- middleware and errors

class _RequestContext:
    """Pure ASGI middleware: request id, access log, request metrics by route template."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = dict(scope["headers"]).get(b"x-request-id", b"").decode("latin-1")
        rid = given if 0 < len(given) <= 64 and given.isprintable() else uuid.uuid4().hex[:16]
        token = request_id_var.set(rid)
        status = 500
        start = time.perf_counter()

        async def send_with_id(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + [(b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - start
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(route, scope["method"], str(status)).inc()
            self.metrics.latency.labels(route).observe(seconds)
            access_log.info("%s %s %d %.1f ms", scope["method"], scope["path"], status, seconds * 1e3,
                            extra={"route": route, "status": status, "ms": round(seconds * 1e3, 2)})
            request_id_var.reset(token)


def _error(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message, request_id_var.get()), status_code=status,
                        headers=headers)


def _add_error_handlers(app: FastAPI, rt: Runtime) -> None:
    @app.exception_handler(RprError)
    async def _rpr(request: Request, exc: RprError):
        status = status_for(exc)
        headers = None
        if isinstance(exc, OverloadedError | NotReadyError):
            headers = {"Retry-After": str(rt.settings.retry_after_s)}
            if isinstance(exc, OverloadedError):
                rt.metrics.rejected.inc()
        if status >= 500 and not isinstance(exc, OverloadedError | NotReadyError):
            log.error("request failed: %s", exc, extra={"code": exc.code})
        else:
            log.info("refused: %s", exc, extra={"code": exc.code, "status": status})
        return _error(status, exc.code, str(exc), headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        parts = [f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']} (found {e.get('input')!r})"
                 for e in exc.errors()]
        return _error(422, "invalid_parameters", "; ".join(parts))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _error(exc.status_code, code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception):
        log.exception("unhandled error")
        return _error(500, "internal", f"internal error ({type(exc).__name__}); see the server log")


# ---------------------------------------------------------------- routes

def _orientation(r) -> Orientation:
    return Orientation(qw=r.qw, qx=r.qx, qy=r.qy, qz=r.qz, yaw=r.yaw)


def _submap(r) -> Submap:
    return Submap(id=r.id, run=r.run, timestamp=r.timestamp, source=r.source,
                  position=Position(x=r.x, y=r.y, z=r.z), orientation=_orientation(r))


def _search(index, descriptors: np.ndarray, k: int) -> tuple[list[list[Match]], float]:
    """Top-k matches per descriptor (CPU work: run it off the event loop)."""
    t0 = time.perf_counter()
    if len(index) == 0:
        raise NotReadyError(f"index {index.index_id} holds no submaps; rebuild it with a map")
    scores, ids = index.search(descriptors, min(k, len(index)))
    out = []
    for row_scores, row_ids in zip(scores, ids, strict=True):
        keep = [(float(sc), int(i)) for sc, i in zip(row_scores, row_ids, strict=True) if i >= 0]
        records = index.metadata([i for _, i in keep])
        out.append([Match(**_submap(r).model_dump(), rank=rank, score=sc,
                          distance=float(DESCRIPTOR_SPEC.distance_from_score(sc)))
                    for rank, ((sc, _), r) in enumerate(zip(keep, records, strict=True), start=1)
                    if r is not None])
    return out, (time.perf_counter() - t0) * 1e3


def _localization(matches: list[Match], scan: PreparedScan, batch, search_ms: float, total_ms: float,
                  index, rt: Runtime) -> Localization:
    best = matches[0]
    return Localization(
        answer=Answer(submap_id=best.id, score=best.score, position=best.position,
                      orientation=best.orientation),
        matches=matches, points=scan.points, batch_size=batch.batch_size,
        timings_ms=Timings(parse=scan.parse_ms, preprocess=scan.preprocess_ms, queue=batch.wait_ms,
                           encode=batch.encode_ms, search=search_ms, total=total_ms),
        index_id=index.index_id, weights_digest=rt.encoder.weights_digest,
        request_id=request_id_var.get())


def _add_routes(app: FastAPI, rt: Runtime) -> None:
    s = rt.settings

    def ready_parts():
        if rt.batcher is None or rt.index is None or rt.encoder is None:
            raise NotReadyError("the encoder and the index are still loading (or shutting down)")
        return rt.index, rt.batcher

    fmt_q = Query("kitti", alias="format", description="kitti, oxford, npy, pcd or ply")
    topk_q = Query(5, ge=1, le=100, description="matches to return")
    pre_q = Query(False, description="the scan is already in benchmark form (4096 points, unit ball)")

    @app.post("/localize", response_model=Localization, responses=_ERRORS, openapi_extra=_SCAN_BODY,
              summary="Where was this scan taken?")
    async def localize(request: Request, fmt: str = fmt_q, top_k: int = topk_q,
                       preprocessed: bool = pre_q) -> Localization:
        t0 = time.perf_counter()
        index, batcher = ready_parts()  # this request's index, even if a reload swaps it meanwhile
        scans = await read_scans(request, s.max_body_bytes, max_files=1)
        scan = await rt.run(prepare_scan, scans[0][1], fmt, preprocessed, s.max_points)
        batch = await batcher.submit(scan.cloud[None])
        [matches], search_ms = await rt.run(_search, index, batch.descriptors, top_k)
        rt.metrics.search.observe(search_ms / 1e3)
        return _localization(matches, scan, batch, search_ms, (time.perf_counter() - t0) * 1e3,
                             index, rt)

    @app.post("/localize/batch", response_model=BatchLocalization, responses=_ERRORS,
              openapi_extra=_BATCH_BODY, summary="Several scans in one request, one encoder batch")
    async def localize_batch(request: Request, fmt: str = fmt_q, top_k: int = topk_q,
                             preprocessed: bool = pre_q) -> BatchLocalization:
        t0 = time.perf_counter()
        index, batcher = ready_parts()
        if not request.headers.get("content-type", "").startswith("multipart/form-data"):
            raise BadRequestError("/localize/batch expects a multipart form with one file per scan")
        scans = await read_scans(request, s.max_body_bytes, max_files=s.max_batch_files)

        async def one(pos: int, name: str, data: bytes) -> PreparedScan:
            try:
                return await rt.run(prepare_scan, data, fmt, preprocessed, s.max_points)
            except RprError as exc:
                raise name_error(exc, name, pos) from None

        prepared = await asyncio.gather(*(one(i, n, d) for i, (n, d) in enumerate(scans)))
        batch = await batcher.submit(np.stack([p.cloud for p in prepared]))
        rows, search_ms = await rt.run(_search, index, batch.descriptors, top_k)
        rt.metrics.search.observe(search_ms / 1e3)
        total = (time.perf_counter() - t0) * 1e3
        results = [_localization(m, p, batch, search_ms, total, index, rt)
                   for m, p in zip(rows, prepared, strict=True)]
        return BatchLocalization(
            results=results,
            timings_ms=Timings(parse=sum(p.parse_ms for p in prepared),
                               preprocess=sum(p.preprocess_ms for p in prepared), queue=batch.wait_ms,
                               encode=batch.encode_ms, search=search_ms, total=total),
            index_id=index.index_id, weights_digest=rt.encoder.weights_digest,
            request_id=request_id_var.get())

    @app.get("/submaps/{submap_id}", response_model=Submap, responses=_ERRORS)
    async def submap(submap_id: int) -> Submap:
        index, _ = ready_parts()
        try:
            record = index.get(submap_id)
        except (KeyError, LookupError):
            record = None
        if record is None:
            raise NotFoundError(f"no submap with id {submap_id} in index {index.index_id}")
        return _submap(record)

    @app.get("/index", response_model=IndexInfo, responses=_ERRORS)
    async def index_info() -> IndexInfo:
        index, _ = ready_parts()
        return _index_info(index)

    @app.get("/health", response_model=Health)
    async def health() -> Health:
        return Health(status="ok")

    @app.get("/ready", response_model=Ready, responses={503: {"model": Ready}})
    async def ready():
        body = Ready(ready=rt.batcher is not None and rt.index is not None and rt.encoder is not None,
                     encoder=rt.encoder is not None, index=rt.index is not None,
                     weights_digest=getattr(rt.encoder, "weights_digest", None),
                     weights_source=rt.weights_source,
                     index_id=getattr(rt.index, "index_id", None))
        return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)

    @app.get("/metrics", include_in_schema=False)
    async def metrics() -> Response:
        return Response(rt.metrics.render(), media_type=rt.metrics.content_type)

    if s.admin_key is None:
        return  # without a configured key the admin route does not exist
    admin_key = s.admin_key

    @app.post("/admin/reload", response_model=Reloaded, responses=_ERRORS,
              summary="Swap in a rebuilt index (requests in flight finish on the old one)")
    async def reload(x_api_key: str | None = Header(None),
                     index_dir: str | None = Query(None, description="default: the configured folder")
                     ) -> Reloaded:
        expected = admin_key.get_secret_value().encode()
        if x_api_key is None or not hmac.compare_digest(x_api_key.encode(), expected):
            raise UnauthorizedError("a valid X-API-Key header is required for /admin/reload")
        ready_parts()
        async with rt.reload_lock:  # one reload at a time
            folder = Path(index_dir) if index_dir else s.index_dir
            if not folder.is_dir():
                raise NotFoundError(f"index folder {folder} does not exist")
            new = await rt.run(_open_index, folder, rt.encoder)  # raises, and keeps the old, on mismatch
            old, rt.index = rt.index, new
        log.info("index reloaded", extra={"previous_index_id": old.index_id, "index_id": new.index_id,
                                          "index_dir": str(folder)})
        return Reloaded(previous_index_id=old.index_id, index_id=new.index_id,
                        count=int(new.info()["count"]))


def _index_info(index) -> IndexInfo:
    info = dict(index.info())
    known = {k: info.pop(k, None) for k in ("count", "kind", "spec", "weights_digest", "built_at", "bbox")}
    info.pop("index_id", None)
    return IndexInfo(index_id=index.index_id, count=int(known["count"] or 0), kind=str(known["kind"]),
                     spec=known["spec"] or {}, weights_digest=str(known["weights_digest"]),
                     built_at=None if known["built_at"] is None else str(known["built_at"]),
                     bbox=known["bbox"], extra=info)
