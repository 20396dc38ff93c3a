"""What several routers share: the documented error responses and record-to-schema helpers."""

from __future__ import annotations

from typing import Any

from index.records import SubmapRecord, map_relative
from service.schemas import ErrorResponse, Orientation, Position, Submap

ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorResponse} for s in (400, 401, 403, 404, 409, 413, 415, 422, 503)}

# Path and query parameters that name a submap: SQLite and FAISS ids are signed 64-bit.
MAX_ID = 2**63 - 1


def orientation(r: SubmapRecord) -> Orientation:
    return Orientation(qw=r.qw, qx=r.qx, qy=r.qy, qz=r.qz, yaw=r.yaw)


def source_roots(index: Any) -> list[str]:
    """The map folders an index was built from (its manifest's ``sources``), for relative names."""
    manifest = getattr(index, "manifest", None)
    roots = manifest.get("sources", []) if isinstance(manifest, dict) else []
    return [str(r) for r in roots if isinstance(r, str)]


def to_submap(r: SubmapRecord, index: Any = None) -> Submap:
    """A record as clients see it: its source named relative to its map folder, never a server path.

    Pass the record's ``index`` where it is at hand: the name is then relative to the map folder
    the index was built from; without it, it starts at the run's folder.
    """
    source = map_relative(r.source, r.run, source_roots(index) if index is not None else ())
    return Submap(id=r.id, run=r.run, timestamp=r.timestamp, source=source,
                  position=Position(x=r.x, y=r.y, z=r.z), orientation=orientation(r))
