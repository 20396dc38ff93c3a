"""MapIndex: a built map index opened read-only: FAISS search plus SQLite pose metadata.

An index directory holds ``faiss.index``, ``metadata.sqlite`` and ``manifest.json``. It is
never modified in place: ``build``, ``add`` and ``remove`` write a new directory and swap it
in atomically (``datasets.files``), so an open MapIndex always sees one consistent build.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import faiss
import numpy as np

from index import kinds
from index.browse import MapBrowser
from index.calibration_state import calibration_state
from index.clouds import CloudReader, StoredCloud
from index.errors import IndexCorruptError, IndexMismatchError
from index.manifest import (
    check_compatible,
    make_manifest,
    read_manifest,
    verify_checksums,
    write_manifest,
)
from index.metadata import METADATA_FILE, MetadataReader, write_metadata
from index.records import SubmapRecord, bounding_box
from index.registration_settings import MANIFEST_KEY, manifest_registration, settings_of
from index.verification_settings import manifest_verify_k
from model.preprocess import PrepareConfig
from model.spec import DESCRIPTOR_SPEC, DescriptorSpec

if TYPE_CHECKING:
    from registration import RegistrationConfig

log = logging.getLogger(__name__)

FAISS_FILE = "faiss.index"


class MapIndex:
    """A read-only map index. Safe to search and look up from several threads at once.

    Use :meth:`open`; do not construct directly.
    """

    def __init__(self, index_dir: Path, manifest: dict, faiss_index: faiss.Index, meta: MetadataReader):
        self.index_dir = Path(index_dir)
        self.manifest = manifest
        self.faiss_index = faiss_index
        self._meta = meta
        self.spec = DescriptorSpec.from_dict(manifest["spec"])
        # read once, at open (which checked it first): a malformed entry fails there, not on a query
        self._registration = manifest_registration(manifest, str(self.index_dir))
        self._verify_k = manifest_verify_k(manifest, str(self.index_dir))
        self._clouds = CloudReader(self.index_dir) if CloudReader.present(self.index_dir) else None
        self._browser: MapBrowser | None = None  # opened on first use: most clients never list the map
        self._browser_lock = threading.Lock()

    @classmethod
    def open(cls, index_dir: str | Path, *, expected_spec: DescriptorSpec | None = DESCRIPTOR_SPEC,
             expected_weights_digest: str | None = None, verify: bool = True,
             mmap: bool = True, ef_search: int | None = None) -> MapIndex:
        """Open an index directory for searching.

        Args:
            index_dir: a directory written by ``rpr-index build``.
            expected_spec: the spec of the encoder that will query it (None skips the check).
            expected_weights_digest: the encoder's weights digest (None skips the check).
            verify: check every file's sha256 against the manifest (reads every byte once).
            mmap: memory-map the FAISS file where FAISS supports it (read-only use only).
            ef_search: override the HNSW efSearch stored in the manifest (recall against latency).

        Raises:
            IndexMismatchError: the manifest disagrees with the expected spec or weights.
            IndexCorruptError: files are missing, fail their checksums, or disagree with each other,
                or the manifest's registration settings are malformed.
        """
        index_dir = Path(index_dir)
        manifest = read_manifest(index_dir)
        check_compatible(manifest, expected_spec, expected_weights_digest, str(index_dir))
        manifest_registration(manifest, str(index_dir))  # a malformed entry: refused before any file opens
        if verify:
            problems = verify_checksums(index_dir, manifest)
            if problems:
                raise IndexCorruptError(f"{index_dir}: checksum verification failed: " + "; ".join(problems))
        for name in (FAISS_FILE, METADATA_FILE):
            if name not in manifest["files"]:
                raise IndexCorruptError(f"{index_dir}: manifest lists no {name}, expected it among its files")
        index = _read_faiss(index_dir / FAISS_FILE, mmap, manifest["kind"])
        spec = DescriptorSpec.from_dict(manifest["spec"])
        if index.d != spec.dim:
            raise IndexCorruptError(f"{index_dir}: FAISS index has dimension {index.d}, the manifest says {spec.dim}")
        if index.ntotal != manifest["count"]:
            raise IndexCorruptError(f"{index_dir}: FAISS index holds {index.ntotal} descriptors, the manifest says {manifest['count']}")
        meta = MetadataReader(index_dir / METADATA_FILE)
        n_meta = meta.count()
        if n_meta != manifest["count"]:
            meta.close()
            raise IndexCorruptError(f"{index_dir}: metadata holds {n_meta} submaps, the manifest says {manifest['count']}")
        params = dict(manifest["params"])
        if ef_search is not None:
            params["efSearch"] = int(ef_search)
        kinds.apply_search_params(index, manifest["kind"], params)
        log.info("opened index %s: %d submaps, kind %s, id %s", index_dir, index.ntotal, manifest["kind"], manifest["index_id"])
        return cls(index_dir, manifest, index, meta)

    def close(self) -> None:
        self._meta.close()
        if self._clouds is not None:
            self._clouds.close()
            self._clouds = None
        with self._browser_lock:
            if self._browser is not None:
                self._browser.close()
                self._browser = None

    @property
    def browser(self) -> MapBrowser:
        """Paged, filtered listing of the map's entries (:class:`index.browse.MapBrowser`)."""
        with self._browser_lock:
            if self._browser is None:
                self._browser = MapBrowser(self.index_dir)
            return self._browser

    @property
    def prepare_config(self) -> PrepareConfig:
        """The preprocessing the map's scans went through; queries must go through the same."""
        return PrepareConfig.from_dict(self.manifest.get("preprocess", {}))

    @property
    def registration_config(self) -> RegistrationConfig:
        """The registration settings the map's stored clouds were prepared with (the manifest's
        ``registration``; an index built before it was recorded: the 60 m defaults of the time).
        A query must be prepared with the same (:func:`index.verification.prepare_query`)."""
        return self._registration

    @property
    def verify_k(self) -> int:
        """Candidates a query verifies where it names no number (the manifest's ``verification``,
        recorded by ``rpr-index build --sensor`` or ``--verify-k``; 10 without one)."""
        return self._verify_k

    @property
    def calibration(self) -> dict | None:
        """The confidence fit of ``rpr-index calibrate`` (None: uncalibrated)."""
        return self.manifest.get("calibration")

    def __enter__(self) -> MapIndex:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.faiss_index.ntotal)

    @property
    def index_id(self) -> str:
        """A stable id of this build (changes with any change of content)."""
        return self.manifest["index_id"]

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` most similar stored submaps of each descriptor.

        Args:
            descriptors: (n, dim) array, unit norm (converted to contiguous float32).
            k: neighbours per query, >= 1.

        Returns:
            (scores (n, k) float32 inner products, best first; ids (n, k) int64 submap ids).
            Where the index holds fewer than ``k`` submaps, ids are -1 and scores -inf.
        """
        q = np.ascontiguousarray(descriptors, dtype=np.float32)
        if q.ndim == 1:
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] != self.spec.dim:
            raise IndexMismatchError(f"descriptors must be (n, {self.spec.dim}), found shape {descriptors.shape}")
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        if len(q) == 0:
            return np.zeros((0, k), np.float32), np.zeros((0, k), np.int64)
        if self.faiss_index.ntotal == 0:
            return np.full((len(q), k), -np.inf, np.float32), np.full((len(q), k), -1, np.int64)
        # ivfpq re-ranks a fixed number of candidates whatever k (kinds.search_params)
        scores, ids = self.faiss_index.search(q, k, params=kinds.search_params(self.kind, self.manifest["params"], k))
        scores[ids < 0] = -np.inf
        return scores, ids.astype(np.int64, copy=False)

    def metadata(self, ids: Iterable[int]) -> list[SubmapRecord | None]:
        """Records for ``ids`` in the same order (None for -1 padding or unknown ids)."""
        ids = np.asarray(ids if isinstance(ids, np.ndarray) else list(ids), dtype=np.int64).ravel().tolist()
        found = self._meta.lookup(ids)
        return [found.get(i) for i in ids]

    def within(self, position, radius_m: float) -> list[tuple[float, SubmapRecord]]:
        """(distance, record) of the entries within ``radius_m`` metres of ``position`` (x, y, z,
        map frame), nearest first."""
        x, y, z = (float(v) for v in position)
        return self._meta.within(x, y, z, float(radius_m))

    def scores(self, descriptor: np.ndarray, ids: Iterable[int]) -> dict[int, float]:
        """The similarity of ``descriptor`` to the stored descriptor of each of ``ids`` the index
        holds, also of entries a search did not return (an ivfpq index answers its stored
        float16 copy's, the one it re-ranks with)."""
        import faiss

        q = np.asarray(descriptor, np.float32).ravel()
        out: dict[int, float] = {}
        missing = []
        for i in {int(v) for v in ids}:
            try:
                out[i] = float(np.dot(self.faiss_index.reconstruct(i), q))
            except RuntimeError:  # unknown id, or an IVF index without a direct map
                missing.append(i)
        if missing and self.kind == "ivf" and self.faiss_index.ntotal:
            wrapped: Any = self.faiss_index  # an IndexIDMap2 around the IVF index (the stubs lack .index)
            params: Any = faiss.SearchParametersIVF()
            params.sel = faiss.IDSelectorBatch(np.asarray(missing, np.int64))
            inner: Any = faiss.downcast_index(wrapped.index)
            params.nprobe = inner.nlist  # every list: the ids may lie anywhere
            sc, found = self.faiss_index.search(q[None], len(missing), params=params)
            out.update((int(i), float(v)) for v, i in zip(sc[0], found[0], strict=True) if i >= 0)
        return out

    def get(self, submap_id: int) -> SubmapRecord | None:
        """The record of one submap id, or None."""
        return self._meta.lookup([submap_id]).get(int(submap_id))

    @property
    def has_clouds(self) -> bool:
        """Whether the index stores registration clouds (built since clouds were added)."""
        return self._clouds is not None

    def cloud(self, submap_id: int) -> StoredCloud | None:
        """The stored registration cloud of one entry (memory-mapped), or None."""
        return self._clouds.get(int(submap_id)) if self._clouds is not None else None

    def records(self) -> list[SubmapRecord]:
        """Every record, by id."""
        return self._meta.all()

    def ids(self) -> list[int]:
        """Every submap id in the metadata, ascending."""
        return self._meta.ids()

    def info(self) -> dict:
        """A summary: count, kind, spec, weights digest, build date, bounding box, runs, id."""
        bbox, runs = self._meta.bbox_and_runs()
        m = self.manifest
        return {
            "index_dir": str(self.index_dir),
            "index_id": m["index_id"],
            "count": m["count"],
            "kind": m["kind"],
            "params": m["params"],
            "spec": m["spec"],
            "weights_digest": m["encoder"]["weights_digest"],
            "built_at": m.get("built_at"),
            "package_version": m.get("package", {}).get("version"),
            "bbox": bbox,
            "runs": runs,
            "sources": m.get("sources", []),
            # the settings of the stored clouds; "recorded": False for an index built before them
            "registration": {**settings_of(self._registration), "recorded": MANIFEST_KEY in m},
            "verify_k": self._verify_k,  # candidates a query verifies by default
            "calibration": calibration_state(m),
        }


def set_search_threads(n: int) -> None:
    """Use ``n`` OpenMP threads for FAISS searches started from the calling thread.

    A server searches one request's few descriptors at a time: a thread team for that costs
    more in wake-ups than it saves, and its spinning threads would take cores from the encoder.
    """
    faiss.omp_set_num_threads(int(n))


def _read_faiss(path: Path, mmap: bool, kind: str = "flat") -> faiss.Index:
    # each kind maps what it can leave on disk (ivfpq: its float16 re-ranking copy; see kinds.read_flags)
    flags = kinds.read_flags(kind) if mmap else 0
    try:
        index = faiss.read_index(str(path), flags)
    except RuntimeError as e:
        if mmap:  # not every index type can be memory-mapped; a plain read tells real corruption apart
            log.debug("memory-mapping %s failed (%s); reading it whole", path, e)
            return _read_faiss(path, mmap=False, kind=kind)
        raise IndexCorruptError(f"{path}: not a readable FAISS index ({str(e).splitlines()[0][:200]})") from None
    if not isinstance(index, faiss.IndexIDMap2):
        raise IndexCorruptError(f"{path}: expected a FAISS IndexIDMap2, found {type(index).__name__}")
    return index


def write_index_dir(out_dir: Path, faiss_index: faiss.Index, records: list[SubmapRecord], *,
                    spec: DescriptorSpec, encoder_config: dict, weights_digest: str, kind: str,
                    params: dict, next_id: int, sources: list[str], preprocess: dict,
                    kind_requested: str | None = None, clouds=None, registration: dict | None = None) -> dict:
    """Write a complete index into the empty directory ``out_dir``; returns its manifest.

    ``kind_requested`` ("auto" or a kind) is kept so that ``add`` and ``remove`` can re-choose
    an automatically chosen kind as the map grows or shrinks. ``registration``: the settings
    the ``clouds`` were prepared with (``index.registration_settings.settings_of``), checked
    and written as the manifest's ``registration``; None writes none (read back as the
    defaults of indexes made before it was recorded).

    The caller swaps the directory into place (see ``datasets.files.replace_dir``).
    """
    out_dir = Path(out_dir)
    if registration is not None:  # refuse to write what could not be read back
        from index.registration_settings import config_from_settings

        config_from_settings(registration, f"{out_dir}: registration settings to write")
    out_dir.mkdir(parents=True, exist_ok=True)
    ids = kinds.stored_ids(faiss_index)
    if sorted(ids.tolist()) != sorted(r.id for r in records):
        raise IndexCorruptError(f"{out_dir}: refusing to write an index whose FAISS ids and metadata ids differ")
    faiss.write_index(faiss_index, str(out_dir / FAISS_FILE))
    write_metadata(out_dir / METADATA_FILE, records)
    if clouds is not None and len(clouds):
        clouds.write(out_dir)
    manifest = make_manifest(
        out_dir, spec=spec, encoder_config=encoder_config, weights_digest=weights_digest,
        count=faiss_index.ntotal, kind=kind, params=params, next_id=next_id,
        bbox=bounding_box(records), sources=sources, preprocess=preprocess,
        extra={**({"kind_requested": kind_requested} if kind_requested else {}),
               **({MANIFEST_KEY: dict(registration)} if registration is not None else {})} or None,
    )
    write_manifest(out_dir, manifest)
    return manifest
