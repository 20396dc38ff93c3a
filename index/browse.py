"""Paged, filtered reads over an index's metadata, for listing and drawing the map.

Pages are keyset-paged on the submap id (``WHERE id > last ORDER BY id``): a page costs the
same wherever it falls, and a cursor stays valid across an ``add`` or ``remove`` (ids are
never reused). The index folder is never written in place, so the database is opened
read-only and immutable, on a connection of its own, apart from the lookups of
:class:`index.metadata.MetadataReader` that every /localize makes.
"""

from __future__ import annotations

import base64
import binascii
import threading
from dataclasses import dataclass
from pathlib import Path

from index.metadata import METADATA_FILE, open_read_only
from index.records import FIELDS, SubmapRecord

MAX_LIMIT = 100_000  # rows in one page; the HTTP routes set smaller limits per format


@dataclass(frozen=True)
class BBox:
    """A rectangle of the map's x-y plane, metres, bounds included."""

    min_x: float
    min_y: float
    max_x: float
    max_y: float

    @classmethod
    def parse(cls, text: str) -> BBox:
        """``"minx,miny,maxx,maxy"`` as GeoJSON orders a bbox.

        Raises:
            ValueError: not four finite numbers, or a min above its max.
        """
        parts = text.split(",")
        if len(parts) != 4:
            raise ValueError(f"bbox: expected four numbers minx,miny,maxx,maxy, found {len(parts)} in {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"bbox: expected four numbers minx,miny,maxx,maxy, found {text!r}") from None
        if not all(abs(v) < float("inf") for v in values):
            raise ValueError(f"bbox: expected finite numbers, found {text!r}")
        box = cls(*values)
        if box.min_x > box.max_x or box.min_y > box.max_y:
            raise ValueError(f"bbox: expected minx <= maxx and miny <= maxy, found {text!r}")
        return box


@dataclass(frozen=True)
class Page:
    """One page of a listing: its rows and the cursor of the next page (None on the last)."""

    rows: list[tuple]
    next_cursor: str | None


def encode_cursor(last_id: int) -> str:
    """An opaque cursor that resumes after ``last_id``."""
    return base64.urlsafe_b64encode(f"after:{int(last_id)}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> int:
    """The id a cursor resumes after.

    Raises:
        ValueError: a string that :func:`encode_cursor` did not make.
    """
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        kind, _, value = text.partition(":")
        if kind != "after":
            raise ValueError
        return int(value)
    except (ValueError, UnicodeDecodeError, binascii.Error):
        raise ValueError(f"cursor: expected the next_cursor of an earlier page, found {cursor!r}") from None


class MapBrowser:
    """Read-only listing of an index's submaps; thread-safe (one connection behind a lock)."""

    def __init__(self, index_dir: Path):
        self.path = Path(index_dir) / METADATA_FILE
        self._con = open_read_only(self.path, "SELECT id, run, x, y FROM submaps LIMIT 1")
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._con.close()

    def runs(self) -> list[str]:
        """Every run name, sorted."""
        with self._lock:
            return [r[0] for r in self._con.execute("SELECT DISTINCT run FROM submaps ORDER BY run")]

    def page(self, *, columns: tuple[str, ...] = FIELDS, bbox: BBox | None = None,
             run: str | None = None, limit: int = 1000, cursor: str | None = None) -> Page:
        """Rows of ``columns`` (``id`` first) in id order, filtered, after ``cursor``.

        Args:
            columns: metadata columns (names of :class:`SubmapRecord` fields); ``id`` is added first.
            bbox: keep entries whose x, y lie inside (bounds included).
            run: keep entries of this run only.
            limit: rows at most, 1 to :data:`MAX_LIMIT`.
            cursor: the ``next_cursor`` of the previous page; None starts at the first id.

        Raises:
            ValueError: an unknown column, a bad limit or a bad cursor.
        """
        unknown = [c for c in columns if c not in FIELDS]
        if unknown:
            raise ValueError(f"unknown metadata columns {unknown}, expected some of {list(FIELDS)}")
        if not 1 <= limit <= MAX_LIMIT:
            raise ValueError(f"limit: expected 1 to {MAX_LIMIT}, found {limit}")
        cols = ("id",) + tuple(c for c in columns if c != "id")
        where: list[str] = ["id > ?"]
        args: list[int | float | str] = [decode_cursor(cursor) if cursor else -1]
        if bbox is not None:
            where.append("x BETWEEN ? AND ? AND y BETWEEN ? AND ?")
            args += [bbox.min_x, bbox.max_x, bbox.min_y, bbox.max_y]
        if run is not None:
            where.append("run = ?")
            args.append(run)
        # one row past the limit tells whether another page follows, without a COUNT
        sql = f"SELECT {', '.join(cols)} FROM submaps WHERE {' AND '.join(where)} ORDER BY id LIMIT ?"
        with self._lock:
            rows = self._con.execute(sql, [*args, limit + 1]).fetchall()
        more = len(rows) > limit
        rows = rows[:limit]
        return Page(rows=rows, next_cursor=encode_cursor(rows[-1][0]) if more else None)

    def records(self, **filters) -> tuple[list[SubmapRecord], str | None]:
        """Like :meth:`page` with every column, as records."""
        page = self.page(columns=FIELDS, **filters)
        return [SubmapRecord(*row) for row in page.rows], page.next_cursor
