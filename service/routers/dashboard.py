"""The API dashboards build on: the map listed and paged, an entry's points, live metrics.

``GET /submaps`` pages through the map in id order (keyset cursor), filtered by a bounding box
and a run, as JSON, GeoJSON or compact columns (what the map page draws 100k entries from).
``GET /submaps/{id}/cloud`` gives an entry's stored registration cloud, decimated for display.
Map data changes only when the index does, so these answers carry an ETag made of the index
id and the query; ``If-None-Match`` with it gets 304 and no body.
``GET /metrics/summary`` is the service's own metrics as rates and percentiles over a window.
"""

from __future__ import annotations

import hashlib
import math
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from index.browse import BBox
from service.errors import BadRequestError, NotFoundError
from service.routers.common import ERRORS, MAX_ID, to_submap
from service.runtime import IndexDep, RuntimeDep
from service.schemas import Submap

router = APIRouter(tags=["map"])

# Rows per page at most, by format: JSON and GeoJSON carry every field; columns only what a
# map needs to draw, so a 100k-entry map comes in one page.
MAX_LIMIT = {"json": 10_000, "geojson": 10_000, "columns": 100_000}
GEOJSON = "application/geo+json"
_CACHE = "no-cache"  # keep it, but ask again: the ETag makes asking cheap

_EXAMPLE_SUBMAP = {"id": 12, "run": "run01", "timestamp": 1400000012, "source": "run01/pointcloud_20m/1400000012.bin",
                   "position": {"x": 240.0, "y": 5.0, "z": 0.0},
                   "orientation": {"qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "yaw": 0.0}}
_EXAMPLE_FEATURE = {"type": "Feature", "id": 12, "geometry": {"type": "Point", "coordinates": [240.0, 5.0]},
                    "properties": {"run": "run01", "timestamp": 1400000012, "z": 0.0, "yaw": 0.0,
                                   "source": "run01/pointcloud_20m/1400000012.bin"}}


class SubmapPage(BaseModel):
    """One page of the map, in id order."""

    items: list[Submap]
    next_cursor: str | None = Field(description="pass as `cursor` for the next page; null on the last")
    index_id: str


class SubmapColumns(BaseModel):
    """One page of the map as parallel arrays (``format=columns``): compact, for drawing."""

    id: list[int]
    x: list[float]
    y: list[float]
    yaw: list[float | None]
    run: list[int] = Field(description="each entry's run, as a position in `runs`")
    runs: list[str] = Field(description="every run of the map, sorted (the same on every page)")
    next_cursor: str | None
    index_id: str


class SubmapCloud(BaseModel):
    """An entry's stored registration cloud, decimated for display."""

    id: int
    frame: Literal["entry", "map"] = Field(description="entry: the entry's sensor frame; map: the map frame")
    metric: bool = Field(description="false: a benchmark-form submap, whose metres are nominal")
    unit: float = Field(description="not metric: the nominal radius in metres a benchmark-form submap "
                        "was scaled to (points below are in those metres); metric: 1")
    stored_points: int
    points: list[list[float]] = Field(description="x, y, z rows, metres, centimetre precision")
    index_id: str

    model_config = {"json_schema_extra": {"examples": [{
        "id": 12, "frame": "map", "metric": True, "unit": 1.0, "stored_points": 5210,
        "points": [[241.31, 4.02, 0.35], [239.87, 6.6, 1.12]], "index_id": "3f1c..."}]}}


_LIST_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    200: {"content": {
        "application/json": {"examples": {
            "json": {"summary": "format=json", "value": {"items": [_EXAMPLE_SUBMAP], "next_cursor": "YWZ0ZXI6MTI",
                                                         "index_id": "3f1c..."}},
            "columns": {"summary": "format=columns", "value": {
                "id": [11, 12], "x": [220.0, 240.0], "y": [5.0, 5.0], "yaw": [0.0, 0.0], "run": [0, 0],
                "runs": ["run01", "run02"], "next_cursor": None, "index_id": "3f1c..."}}}},
        GEOJSON: {"example": {"type": "FeatureCollection", "features": [_EXAMPLE_FEATURE],
                              "next_cursor": None, "index_id": "3f1c..."}}}},
    304: {"description": "Not modified: the If-None-Match ETag is still current"},
}


def etag_for(index_id: str, *parts: Any) -> str:
    """A strong ETag: the index build and the request's parameters decide the body entirely."""
    digest = hashlib.sha256(repr((index_id, parts)).encode()).hexdigest()[:24]
    return f'"{digest}"'


def not_modified(request: Request, etag: str) -> bool:
    """Whether ``If-None-Match`` names ``etag`` (or ``*``); weak forms count (RFC 9110 13.1.2)."""
    header = request.headers.get("if-none-match")
    if not header:
        return False
    tags = [t.strip() for t in header.split(",")]
    return "*" in tags or etag in (t.removeprefix("W/") for t in tags)


def _round(v: float | None, digits: int = 3) -> float | None:
    """Rounded, or None where unknown (JSON has no NaN)."""
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


@router.get("/submaps", response_model=SubmapPage, responses=_LIST_RESPONSES,
            summary="List the map's entries, a page at a time")
async def list_submaps(
    request: Request, index: IndexDep, rt: RuntimeDep,
    bbox: str | None = Query(None, description="minx,miny,maxx,maxy in map metres (bounds included)",
                             examples=["0,0,500,200"]),
    run: str | None = Query(None, description="only this run", examples=["run01"]),
    limit: int = Query(1000, ge=1, le=MAX_LIMIT["columns"],
                       description="entries per page: at most 10000 for json and geojson, 100000 for columns"),
    cursor: str | None = Query(None, description="the next_cursor of the previous page"),
    fmt: Literal["json", "geojson", "columns"] = Query(
        "json", alias="format", description="json: submaps as GET /submaps/{id} gives them; geojson: a "
        "FeatureCollection of points (x = easting, y = northing, map metres, not WGS84); columns: "
        "parallel arrays for drawing"),
) -> Response:
    if limit > MAX_LIMIT[fmt]:
        raise BadRequestError(f"limit: at most {MAX_LIMIT[fmt]} for format={fmt}, found {limit}")
    try:
        box = BBox.parse(bbox) if bbox is not None else None
    except ValueError as exc:
        raise BadRequestError(str(exc)) from None
    etag = etag_for(index.index_id, "list", fmt, box, run, limit, cursor)
    if not_modified(request, etag):
        return Response(status_code=304, headers={"ETag": etag, "Cache-Control": _CACHE})

    def work() -> tuple[dict, str]:
        browser = index.browser
        try:
            if fmt == "columns":
                page = browser.page(columns=("id", "run", "x", "y", "yaw"), bbox=box, run=run,
                                    limit=limit, cursor=cursor)
                runs = browser.runs()
                slot = {name: i for i, name in enumerate(runs)}
                ids, run_names, xs, ys, yaws = zip(*page.rows, strict=True) if page.rows else ((),) * 5
                return {"id": list(ids), "x": [round(v, 3) for v in xs], "y": [round(v, 3) for v in ys],
                        "yaw": [_round(v, 4) for v in yaws], "run": [slot[r] for r in run_names],
                        "runs": runs, "next_cursor": page.next_cursor,
                        "index_id": index.index_id}, "application/json"
            records, next_cursor = browser.records(bbox=box, run=run, limit=limit, cursor=cursor)
        except ValueError as exc:  # a cursor that is not one of ours
            raise BadRequestError(str(exc)) from None
        submaps = [to_submap(r, index) for r in records]  # sources relative to the map, never server paths
        if fmt == "json":
            return {"items": [s.model_dump() for s in submaps], "next_cursor": next_cursor,
                    "index_id": index.index_id}, "application/json"
        features = [{"type": "Feature", "id": r.id,
                     "geometry": {"type": "Point", "coordinates": [r.x, r.y]},
                     "properties": {"run": r.run, "timestamp": r.timestamp, "source": s.source,
                                    "z": r.z, "yaw": _round(r.yaw, 6)}}
                    for r, s in zip(records, submaps, strict=True)]
        # next_cursor and index_id are foreign members, which RFC 7946 (6.1) allows
        return {"type": "FeatureCollection", "features": features, "next_cursor": next_cursor,
                "index_id": index.index_id}, GEOJSON

    body, media_type = await rt.run(work)
    return JSONResponse(body, media_type=media_type, headers={"ETag": etag, "Cache-Control": _CACHE})


@router.get("/submaps/{submap_id}/cloud", response_model=SubmapCloud,
            responses={**ERRORS, 304: {"description": "Not modified"}},
            summary="An entry's points, decimated for display")
async def submap_cloud(
    request: Request, index: IndexDep, rt: RuntimeDep,
    submap_id: int = PathParam(ge=0, le=MAX_ID, description="a submap id, as in a match's `id`"),
    max_points: int = Query(2000, ge=1, le=50_000, description="points at most (evenly chosen)"),
    frame: Literal["entry", "map"] = Query("entry", description="entry: the entry's own sensor frame; "
                                           "map: placed at the entry's stored pose"),
) -> Response:
    if not index.has_clouds:
        raise NotFoundError(f"index {index.index_id} stores no registration clouds (built before "
                            "they were added); rebuild it with `rpr-index build` to get them")
    record = index.get(submap_id)
    if record is None:
        raise NotFoundError(f"no submap with id {submap_id} in index {index.index_id}")
    etag = etag_for(index.index_id, "cloud", submap_id, max_points, frame)

    def work() -> tuple[dict, str]:
        stored = index.cloud(submap_id)
        if stored is None:
            raise NotFoundError(f"submap {submap_id} of index {index.index_id} has no stored cloud")
        raw = stored.arrays["points_i16"]
        step = float(np.asarray(stored.arrays["scales_f32"])[0])
        n = len(raw)
        pick = np.unique(np.linspace(0, n - 1, min(n, max_points)).round().astype(np.int64)) if n else \
            np.zeros(0, np.int64)
        pts = np.asarray(raw[pick], dtype=np.float64) * step  # stored in metres (nominal ones if not metric)
        if frame == "map":
            from index.verification import record_pose

            pose = record_pose(record)
            if pose is None:  # no orientation stored: place it by position alone
                pts = pts + [record.x, record.y, record.z]
            else:
                pts = pts @ pose[:3, :3].T + pose[:3, 3]
        return {"id": submap_id, "frame": frame, "metric": stored.metric, "unit": stored.unit,
                "stored_points": n, "points": np.round(pts, 2).tolist(),
                "index_id": index.index_id}, "application/json"

    if not_modified(request, etag):
        return Response(status_code=304, headers={"ETag": etag, "Cache-Control": _CACHE})
    body, media_type = await rt.run(work)
    return JSONResponse(body, media_type=media_type, headers={"ETag": etag, "Cache-Control": _CACHE})


@router.get("/metrics/summary", tags=["health"],
            summary="Requests per second and latency percentiles over the last seconds",
            responses={200: {"content": {"application/json": {"example": {
                "window_s": 10.0, "uptime_s": 120.5,
                "requests": {"count": 52, "per_s": 5.2, "errors_per_s": 0.0},
                "localize": {"count": 50, "per_s": 5.0, "errors_per_s": 0.0,
                             "latency_ms": {"p50": 61.2, "p90": 92.0, "p99": 141.0}},
                "encode_ms": {"p50": 38.0, "p90": 45.0, "p99": 49.0},
                "search_ms": {"p50": 0.6, "p90": 0.9, "p99": 1.0},
                "batch_size_mean": 1.2, "overloaded_per_s": 0.0, "queue_depth": 0.0, "encoders_busy": 1.0,
                "routes": [{"route": "/localize", "requests": 50, "per_s": 5.0,
                            "latency_ms": {"p50": 61.2, "p90": 92.0, "p99": 141.0}}]}}}}})
async def metrics_summary(request: Request,
                          window_s: float = Query(10.0, ge=1.0, le=600.0,
                                                  description="how far back to look")) -> dict:
    return request.app.state.live_metrics.summary(window_s)
