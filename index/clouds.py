"""Each map entry's registration cloud, stored compactly and memory-mapped.

Verification (``registration``) aligns a query scan with its candidates; it needs each
candidate's points in its own frame, their normals and their local features. They are computed
once, at build time (:func:`registration.prepare_for_registration`), and stored here in the
compact form of :meth:`registration.RegCloud.to_compact` (int16 points, int8 normals, uint8
FPFH; about 50-95 KB an entry for a KITTI scan):

    clouds.ids.npy               (n,)   int64   entry ids, ascending
    clouds.metric.npy            (n,)   bool    False: a benchmark-form submap, known up to scale
    clouds.unit.npy              (n,)   float32 metres of one stored unit (1 where metric)
    clouds.<field>.npy           (rows, ...)    every entry's rows of that compact field, in order
    clouds.<field>.offsets.npy   (n+1,) int64   entry i's rows: offsets[i]:offsets[i+1]

The files sit at the top of the index folder, so the manifest checksums them like the rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from index.errors import IndexCorruptError

PREFIX = "clouds"


@dataclass(frozen=True)
class StoredCloud:
    """One entry as stored: the compact arrays, and whether its units are metres."""

    arrays: dict[str, np.ndarray]
    metric: bool = True
    unit: float = 1.0  # metres per stored unit; for benchmark-form submaps a nominal value


class CloudWriter:
    """Collects entries in ascending id order and writes the ``clouds.*`` files of a new index."""

    def __init__(self) -> None:
        self._ids: list[int] = []
        self._entries: list[StoredCloud] = []

    def add(self, entry_id: int, cloud: StoredCloud) -> None:
        if self._ids and entry_id <= self._ids[-1]:
            raise ValueError(f"entry ids must ascend: {entry_id} after {self._ids[-1]}")
        if self._entries and set(cloud.arrays) != set(self._entries[0].arrays):
            raise ValueError(f"entry {entry_id} has fields {sorted(cloud.arrays)}, expected {sorted(self._entries[0].arrays)}")
        self._ids.append(int(entry_id))
        self._entries.append(cloud)

    def __len__(self) -> int:
        return len(self._ids)

    def write(self, index_dir: Path) -> None:
        out = Path(index_dir)
        np.save(out / f"{PREFIX}.ids.npy", np.array(self._ids, np.int64))
        np.save(out / f"{PREFIX}.metric.npy", np.array([e.metric for e in self._entries], bool))
        np.save(out / f"{PREFIX}.unit.npy", np.array([e.unit for e in self._entries], np.float32))
        fields = sorted(self._entries[0].arrays) if self._entries else []
        np.save(out / f"{PREFIX}.fields.npy", np.array(fields, dtype="U32"))
        for name in fields:
            parts = [np.asarray(e.arrays[name]) for e in self._entries]
            counts = np.array([len(p) for p in parts], np.int64)
            np.save(out / f"{PREFIX}.{name}.offsets.npy", np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
            np.save(out / f"{PREFIX}.{name}.npy", np.concatenate(parts, axis=0))


class CloudReader:
    """Read-only, memory-mapped access to the stored clouds of an index; safe across threads."""

    def __init__(self, index_dir: Path):
        d = Path(index_dir)
        try:
            self._ids = np.load(d / f"{PREFIX}.ids.npy", mmap_mode="r")
            self._metric = np.load(d / f"{PREFIX}.metric.npy")
            self._unit = np.load(d / f"{PREFIX}.unit.npy")
            fields = [str(f) for f in np.load(d / f"{PREFIX}.fields.npy")]
            self._fields = {f: (np.load(d / f"{PREFIX}.{f}.npy", mmap_mode="r"),
                                np.load(d / f"{PREFIX}.{f}.offsets.npy")) for f in fields}
        except (OSError, ValueError) as e:
            raise IndexCorruptError(f"{d}: unreadable stored clouds ({e})") from None
        n = len(self._ids)
        for name, (rows, offsets) in self._fields.items():
            if len(offsets) != n + 1 or offsets[-1] != len(rows):
                raise IndexCorruptError(f"{d}: stored clouds' field {name} has {len(offsets)} offsets over "
                                        f"{len(rows)} rows, expected {n + 1} ending at the row count")

    @staticmethod
    def present(index_dir: Path) -> bool:
        return (Path(index_dir) / f"{PREFIX}.ids.npy").is_file()

    def close(self) -> None:
        """Drop the memory maps (each is unmapped once no view handed out still refers to it)."""
        self._fields = {}
        self._ids = np.empty(0, np.int64)

    def __len__(self) -> int:
        return len(self._ids)

    def get(self, entry_id: int) -> StoredCloud | None:
        """The stored entry (arrays are memory-mapped views), or None when it has no cloud."""
        i = int(np.searchsorted(self._ids, entry_id))
        if i >= len(self._ids) or int(self._ids[i]) != int(entry_id):
            return None
        arrays = {name: rows[offsets[i]:offsets[i + 1]] for name, (rows, offsets) in self._fields.items()}
        return StoredCloud(arrays=arrays, metric=bool(self._metric[i]), unit=float(self._unit[i]))
