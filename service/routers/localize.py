"""``POST /localize`` and ``POST /localize/batch``: scans in, the places they were taken out."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request

from index.errors import IndexError_
from index.verification import more_depth
from index.verification_settings import map_verify_k
from model.errors import RprError
from model.spec import DESCRIPTOR_SPEC
from service.answers import Verified, answer_of, verify_matches
from service.batcher import BatchResult
from service.errors import BadRequestError, NotReadyError
from service.logs import request_id_var
from service.routers.common import ERRORS, to_submap
from service.runtime import (
    BatcherDep,
    EncoderDep,
    IndexDep,
    MetricsDep,
    RuntimeDep,
    SettingsDep,
)
from service.scans import PreparedScan, name_error, prepare_scan, read_scans
from service.schemas import BatchLocalization, Localization, Match, Timings

router = APIRouter()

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

_FMT = Query("kitti", alias="format", description="kitti, oxford, npy, pcd or ply")
_TOP_K = Query(5, ge=1, le=100, description="matches to return")
_PRE = Query(False, description="the scan is already in benchmark form (4096 points, unit ball)")
_VERIFY = Query(True, description="re-rank the top verify_k by registration and give the scan's pose, "
                "a status and a confidence (false: descriptor ranking only, the fast path)")
_VERIFY_K = Query(None, ge=1, le=50, description="candidates to register when verifying (default: the "
                  "map's, 10 unless it was built for a sensor that needs more: livox 25)")
_VERIFY_MORE_K = Query(None, ge=0, le=50, description="where the top verify_k leave the scan unknown, "
                       "also register the search's candidates up to this rank (0: never; default: the "
                       "server's verify_more_k)")


def _more_k(settings: Any, verify_k: int, verify_more_k: int | None) -> int:
    """The request's verify_more_k (the server's where not given), checked against verify_k."""
    try:
        return more_depth(verify_k, verify_more_k, settings.verify_more_k)
    except IndexError_ as e:
        raise BadRequestError(str(e)) from None


def search(index: Any, descriptors: np.ndarray, k: int) -> tuple[list[list[Match]], float]:
    """Top-k matches per descriptor, and the milliseconds it took (CPU work: run it off the loop)."""
    t0 = time.perf_counter()
    if len(index) == 0:
        raise NotReadyError(f"index {index.index_id} holds no submaps; rebuild it with a map")
    scores, ids = index.search(descriptors, min(k, len(index)))
    out = []
    for row_scores, row_ids in zip(scores, ids, strict=True):
        keep = [(float(sc), int(i)) for sc, i in zip(row_scores, row_ids, strict=True) if i >= 0]
        records = index.metadata([i for _, i in keep])
        out.append([Match(**to_submap(r, index).model_dump(), rank=rank, score=sc,
                          distance=float(DESCRIPTOR_SPEC.distance_from_score(sc)))
                    for rank, ((sc, _), r) in enumerate(zip(keep, records, strict=True), start=1)
                    if r is not None])
    return out, (time.perf_counter() - t0) * 1e3


def _localization(matches: list[Match], verified: Verified | None, scan: PreparedScan,
                  batch: BatchResult, search_ms: float, total_ms: float, index: Any,
                  encoder: Any) -> Localization:
    return Localization(
        answer=answer_of(verified.matches if verified else matches, verified),
        matches=verified.matches if verified else matches, points=scan.points,
        batch_size=batch.batch_size,
        timings_ms=Timings(parse=scan.parse_ms, preprocess=scan.preprocess_ms, queue=batch.wait_ms,
                           encode=batch.encode_ms, search=search_ms,
                           verify_features=verified.features_ms if verified else 0.0,
                           verify=verified.ms if verified else 0.0, total=total_ms),
        index_id=index.index_id, weights_digest=encoder.weights_digest,
        request_id=request_id_var.get())


def _query_features(rt: Any, scan: PreparedScan, verify: bool, index: Any) -> asyncio.Task | None:
    """Start the query's registration features (they need the scan only) so that they run
    beside the encoder: at one request in flight the preprocessing pool's thread is otherwise
    idle while the encoder works, and verification after the search starts from them.

    They are prepared with the map's registration settings (its manifest's: the range of its
    sensor profile, 100 m for a Livox map), as its entries were."""
    if not verify:
        return None
    from index.verification import map_registration_config, prepare_query

    return asyncio.ensure_future(rt.run(prepare_query, scan.raw, map_registration_config(index)))


async def _drop(tasks: list[asyncio.Task | None]) -> None:
    """Wait out query features no answer will use (the request failed before verifying)."""
    pending = [t for t in tasks if t is not None]
    if pending:
        await asyncio.gather(*pending, return_exceptions=True)


async def _checked(rt: Any, index: Any, features: asyncio.Task | None, matches: list[Match],
                   verify_k: int, more_k: int, top_k: int, descriptor: np.ndarray
                   ) -> tuple[list[Match], Verified | None]:
    """The matches cut to ``top_k``, and their verification where asked and possible
    (``features``: the :func:`_query_features` task, None where not verified)."""
    if features is None:
        return matches[:top_k], None
    query = await features
    verified = await rt.run(verify_matches, index, query, matches, verify_k,
                            rt.settings.verify_threads, descriptor, more_k)
    return matches, Verified(**{**verified.__dict__, "matches": verified.matches[:top_k]})


# The index comes first among the dependencies: it checks that the whole service is ready.

@router.post("/localize", response_model=Localization, responses=ERRORS, openapi_extra=_SCAN_BODY,
             summary="Where was this scan taken?")
async def localize(request: Request, index: IndexDep, batcher: BatcherDep, encoder: EncoderDep,
                   rt: RuntimeDep, settings: SettingsDep, metrics: MetricsDep,
                   fmt: str = _FMT, top_k: int = _TOP_K, preprocessed: bool = _PRE,
                   verify: bool = _VERIFY, verify_k: int | None = _VERIFY_K,
                   verify_more_k: int | None = _VERIFY_MORE_K) -> Localization:
    t0 = time.perf_counter()
    verify_k = map_verify_k(index) if verify_k is None else verify_k
    more_k = _more_k(settings, verify_k, verify_more_k)
    scans = await read_scans(request, settings.max_body_bytes, max_files=1)
    scan = await rt.run(prepare_scan, scans[0][1], fmt, preprocessed, settings.max_points,
                        index.prepare_config)
    verify = verify and index.has_clouds
    features = _query_features(rt, scan, verify, index)
    try:
        batch = await batcher.submit(scan.cloud[None])
        [matches], search_ms = await rt.run(search, index, batch.descriptors,
                                            max(top_k, verify_k, more_k) if verify else top_k)
    except BaseException:
        await _drop([features])
        raise
    metrics.search.observe(search_ms / 1e3)
    matches, verified = await _checked(rt, index, features, matches, verify_k, more_k, top_k,
                                       batch.descriptors[0])
    return _localization(matches, verified, scan, batch, search_ms,
                         (time.perf_counter() - t0) * 1e3, index, encoder)


@router.post("/localize/batch", response_model=BatchLocalization, responses=ERRORS,
             openapi_extra=_BATCH_BODY, summary="Several scans in one request, one encoder batch")
async def localize_batch(request: Request, index: IndexDep, batcher: BatcherDep,
                         encoder: EncoderDep, rt: RuntimeDep, settings: SettingsDep,
                         metrics: MetricsDep, fmt: str = _FMT, top_k: int = _TOP_K,
                         preprocessed: bool = _PRE, verify: bool = _VERIFY,
                         verify_k: int | None = _VERIFY_K,
                         verify_more_k: int | None = _VERIFY_MORE_K) -> BatchLocalization:
    t0 = time.perf_counter()
    verify_k = map_verify_k(index) if verify_k is None else verify_k
    more_k = _more_k(settings, verify_k, verify_more_k)
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise BadRequestError("/localize/batch expects a multipart form with one file per scan")
    scans = await read_scans(request, settings.max_body_bytes, max_files=settings.max_batch_files)

    async def one(pos: int, name: str, data: bytes) -> PreparedScan:
        try:
            return await rt.run(prepare_scan, data, fmt, preprocessed, settings.max_points,
                                index.prepare_config)
        except RprError as exc:
            raise name_error(exc, name, pos) from None

    prepared = await asyncio.gather(*(one(i, n, d) for i, (n, d) in enumerate(scans)))
    verify = verify and index.has_clouds
    features = [_query_features(rt, p, verify, index) for p in prepared]
    try:
        batch = await batcher.submit(np.stack([p.cloud for p in prepared]))
        rows, search_ms = await rt.run(search, index, batch.descriptors,
                                       max(top_k, verify_k, more_k) if verify else top_k)
    except BaseException:
        await _drop(features)
        raise
    metrics.search.observe(search_ms / 1e3)
    checked = await asyncio.gather(*(_checked(rt, index, f, m, verify_k, more_k, top_k, d)
                                     for m, f, d in zip(rows, features, batch.descriptors, strict=True)))
    total = (time.perf_counter() - t0) * 1e3
    results = [_localization(m, v, p, batch, search_ms, total, index, encoder)
               for (m, v), p in zip(checked, prepared, strict=True)]
    return BatchLocalization(
        results=results,
        timings_ms=Timings(parse=sum(p.parse_ms for p in prepared),
                           preprocess=sum(p.preprocess_ms for p in prepared), queue=batch.wait_ms,
                           encode=batch.encode_ms, search=search_ms,
                           verify_features=sum(v.features_ms for _, v in checked if v is not None),
                           verify=sum(v.ms for _, v in checked if v is not None), total=total),
        index_id=index.index_id, weights_digest=encoder.weights_digest,
        request_id=request_id_var.get())
