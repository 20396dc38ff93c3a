"""What several routers share: the documented error responses and record-to-schema helpers."""

from __future__ import annotations

from typing import Any

from index.records import SubmapRecord
from service.schemas import ErrorResponse, Orientation, Position, Submap

ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorResponse} for s in (401, 404, 409, 413, 415, 422, 503)}


def orientation(r: SubmapRecord) -> Orientation:
    return Orientation(qw=r.qw, qx=r.qx, qy=r.qy, qz=r.qz, yaw=r.yaw)


def to_submap(r: SubmapRecord) -> Submap:
    return Submap(id=r.id, run=r.run, timestamp=r.timestamp, source=r.source,
                  position=Position(x=r.x, y=r.y, z=r.z), orientation=orientation(r))
