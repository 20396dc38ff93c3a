"""``GET /submaps/{id}`` and ``GET /index``: what the map holds."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.errors import NotFoundError
from service.routers.common import ERRORS, to_submap
from service.runtime import IndexDep
from service.schemas import IndexInfo, Submap

router = APIRouter()


@router.get("/submaps/{submap_id}", response_model=Submap, responses=ERRORS)
async def submap(submap_id: int, index: IndexDep) -> Submap:
    try:
        record = index.get(submap_id)
    except (KeyError, LookupError):
        record = None
    if record is None:
        raise NotFoundError(f"no submap with id {submap_id} in index {index.index_id}")
    return to_submap(record)


@router.get("/index", response_model=IndexInfo, responses=ERRORS)
async def index_info(index: IndexDep) -> IndexInfo:
    return describe_index(index)


def describe_index(index: Any) -> IndexInfo:
    info = dict(index.info())
    known = {k: info.pop(k, None) for k in ("count", "kind", "spec", "weights_digest", "built_at", "bbox")}
    info.pop("index_id", None)
    return IndexInfo(index_id=index.index_id, count=int(known["count"] or 0), kind=str(known["kind"]),
                     spec=known["spec"] or {}, weights_digest=str(known["weights_digest"]),
                     built_at=None if known["built_at"] is None else str(known["built_at"]),
                     bbox=known["bbox"], extra=info)
