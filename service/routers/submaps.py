"""``GET /submaps/{id}`` and ``GET /index``: what the map holds."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi import Path as PathParam

from service.errors import NotFoundError
from service.routers.common import ERRORS, MAX_ID, to_submap
from service.runtime import IndexDep
from service.schemas import IndexInfo, Submap

router = APIRouter()

# Bounded here, not left to SQLite: an id past 64 bits would overflow its integer binding.
_ID = PathParam(ge=0, le=MAX_ID, description="a submap id, as in a match's `id`")


@router.get("/submaps/{submap_id}", response_model=Submap, responses=ERRORS)
async def submap(index: IndexDep, submap_id: int = _ID) -> Submap:
    record = index.get(submap_id)
    if record is None:
        raise NotFoundError(f"no submap with id {submap_id} in index {index.index_id}")
    return to_submap(record, index)


@router.get("/index", response_model=IndexInfo, responses=ERRORS)
async def index_info(index: IndexDep) -> IndexInfo:
    return describe_index(index)


def describe_index(index: Any) -> IndexInfo:
    """What a client needs to know of the loaded index, and no more (no paths, no build internals)."""
    info = dict(index.info())
    runs = info.get("runs") or {}
    calibration = info.get("calibration") or {}  # a stand-in index may not say
    return IndexInfo(index_id=index.index_id, count=int(info.get("count") or 0),
                     kind=str(info.get("kind")), spec=info.get("spec") or {},
                     weights_digest=str(info.get("weights_digest")),
                     built_at=None if info.get("built_at") is None else str(info["built_at"]),
                     bbox=info.get("bbox"),
                     runs={str(k): int(v) for k, v in runs.items()} if isinstance(runs, dict) else {},
                     calibrated=bool(calibration.get("calibrated", False)),
                     calibration_current=calibration.get("current"))
