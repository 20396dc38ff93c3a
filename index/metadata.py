"""Pose metadata of the submaps in SQLite (stdlib ``sqlite3``), one row per submap id."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterable
from pathlib import Path

from index.errors import IndexCorruptError
from index.records import FIELDS, SubmapRecord

METADATA_FILE = "metadata.sqlite"

_SCHEMA = """
CREATE TABLE submaps (
    id INTEGER PRIMARY KEY,
    source TEXT NOT NULL,
    run TEXT NOT NULL,
    timestamp INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    qw REAL, qx REAL, qy REAL, qz REAL, yaw REAL
);
CREATE INDEX submaps_run_time ON submaps (run, timestamp);
CREATE INDEX submaps_xy ON submaps (x, y);
"""
_COLUMNS = ", ".join(FIELDS)


def write_metadata(path: Path, records: Iterable[SubmapRecord]) -> int:
    """Write a fresh metadata database at ``path`` (which must not exist); returns the row count."""
    con = sqlite3.connect(path)
    try:
        con.executescript(_SCHEMA)
        rows = ([getattr(r, f) for f in FIELDS] for r in records)
        con.executemany(f"INSERT INTO submaps ({_COLUMNS}) VALUES ({', '.join('?' * len(FIELDS))})", rows)
        con.commit()
        (count,) = con.execute("SELECT COUNT(*) FROM submaps").fetchone()
    finally:
        con.close()
    return int(count)


def open_read_only(path: Path, probe: str) -> sqlite3.Connection:
    """A read-only connection to an index's metadata, checked with the ``probe`` query.

    Raises:
        IndexCorruptError: the file is missing or is not a database the probe can read.
    """
    if not path.is_file():
        raise IndexCorruptError(f"{path}: missing, expected the SQLite metadata of the index")
    # immutable=1: the index directory is never written in place, so skip locking entirely
    uri = f"{path.resolve().as_uri()}?mode=ro&immutable=1"
    try:
        con = sqlite3.connect(uri, uri=True, check_same_thread=False)
        con.execute(probe).fetchall()
    except sqlite3.DatabaseError as e:
        raise IndexCorruptError(f"{path}: not a readable metadata database with a 'submaps' table ({e})") from None
    return con


class MetadataReader:
    """Read-only, thread-safe access to a metadata database.

    One connection guarded by a lock: lookups are a few rows by primary key, so contention is
    negligible next to the encoder, and one connection keeps the file handle count flat.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._con = open_read_only(self.path, "SELECT id FROM submaps LIMIT 1")
        self._lock = threading.Lock()

    def close(self) -> None:
        self._con.close()

    def count(self) -> int:
        with self._lock:
            return int(self._con.execute("SELECT COUNT(*) FROM submaps").fetchone()[0])

    def ids(self) -> list[int]:
        with self._lock:
            return [row[0] for row in self._con.execute("SELECT id FROM submaps ORDER BY id")]

    def all(self) -> list[SubmapRecord]:
        with self._lock:
            rows = self._con.execute(f"SELECT {_COLUMNS} FROM submaps ORDER BY id").fetchall()
        return [SubmapRecord(*row) for row in rows]

    def within(self, x: float, y: float, z: float, radius: float) -> list[tuple[float, SubmapRecord]]:
        """(distance, record) of the entries within ``radius`` metres (3D) of (x, y, z), nearest
        first. A range on the (x, y) index where the database has one (built since it was
        added), else a scan of the table."""
        with self._lock:
            rows = self._con.execute(
                f"SELECT {_COLUMNS} FROM submaps WHERE x BETWEEN ? AND ? AND y BETWEEN ? AND ?",
                (x - radius, x + radius, y - radius, y + radius)).fetchall()
        out = []
        for row in rows:
            rec = SubmapRecord(*row)
            d = ((rec.x - x) ** 2 + (rec.y - y) ** 2 + (rec.z - z) ** 2) ** 0.5
            if d <= radius:
                out.append((d, rec))
        out.sort(key=lambda t: (t[0], t[1].id))
        return out

    def lookup(self, ids: Iterable[int]) -> dict[int, SubmapRecord]:
        """Records by id for the ids that exist (unknown ids are simply absent)."""
        wanted = sorted({int(i) for i in ids if int(i) >= 0})
        found: dict[int, SubmapRecord] = {}
        with self._lock:
            for start in range(0, len(wanted), 500):  # stay below SQLite's bound-parameter limit
                chunk = wanted[start:start + 500]
                rows = self._con.execute(
                    f"SELECT {_COLUMNS} FROM submaps WHERE id IN ({', '.join('?' * len(chunk))})", chunk
                ).fetchall()
                found.update((row[0], SubmapRecord(*row)) for row in rows)
        return found

    def bbox_and_runs(self) -> tuple[dict | None, dict[str, int]]:
        with self._lock:
            mins = self._con.execute("SELECT MIN(x), MIN(y), MIN(z), MAX(x), MAX(y), MAX(z) FROM submaps").fetchone()
            runs = dict(self._con.execute("SELECT run, COUNT(*) FROM submaps GROUP BY run ORDER BY run").fetchall())
        if mins[0] is None:
            return None, runs
        return {"min": [round(v, 3) for v in mins[:3]], "max": [round(v, 3) for v in mins[3:]]}, runs
