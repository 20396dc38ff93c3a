"""``manifest.json``: what an index directory holds and what it needs, with file checksums.

The manifest records the descriptor spec, the encoder's config and weights digest, the
package version, the count, the index kind and parameters, the settings the entries'
registration clouds were prepared with (``registration``, :mod:`index.registration_settings`)
and the sha256 of every other file in the directory. Opening an index compares it with the encoder that will query it.
"""

from __future__ import annotations

import hashlib
import json
from datetime import UTC, datetime
from pathlib import Path

from index.errors import IndexCorruptError, IndexMismatchError
from model.spec import DescriptorSpec

MANIFEST_FILE = "manifest.json"
FORMAT_VERSION = 1


def package_version() -> str:
    import model

    return model.__version__


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def make_manifest(index_dir: Path, *, spec: DescriptorSpec, encoder_config: dict, weights_digest: str,
                  count: int, kind: str, params: dict, next_id: int, bbox: dict | None,
                  sources: list[str], preprocess: dict, extra: dict | None = None) -> dict:
    """The manifest of the files already written in ``index_dir`` (checksummed here)."""
    files = {
        p.name: {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        for p in sorted(index_dir.iterdir())
        if p.is_file() and p.name != MANIFEST_FILE
    }
    manifest = {
        "format_version": FORMAT_VERSION,
        "package": {"name": "rpr", "version": package_version()},
        "built_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "spec": spec.to_dict(),
        "encoder": {"config": encoder_config, "weights_digest": weights_digest},
        "preprocess": preprocess,
        "count": int(count),
        "next_id": int(next_id),
        "kind": kind,
        "params": params,
        "bbox": bbox,
        "sources": sources,
        "files": files,
    }
    if extra:
        manifest.update(extra)
    manifest["index_id"] = index_id(manifest)
    return manifest


def index_id(manifest: dict) -> str:
    """A stable id of one build: a hash of its content checksums, spec and weights digest."""
    key = {k: manifest[k] for k in ("spec", "files", "count", "kind", "params")}
    key["weights_digest"] = manifest["encoder"]["weights_digest"]
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def write_manifest(index_dir: Path, manifest: dict) -> None:
    (index_dir / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def read_manifest(index_dir: Path) -> dict:
    """Parse ``manifest.json``; IndexCorruptError when it is missing or not a manifest."""
    path = Path(index_dir) / MANIFEST_FILE
    if not Path(index_dir).is_dir():
        raise IndexCorruptError(f"{index_dir}: no such index directory, expected one written by 'rpr-index build'")
    if not path.is_file():
        raise IndexCorruptError(f"{path}: missing, expected the manifest written by 'rpr-index build'")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise IndexCorruptError(f"{path}: expected JSON, found unparsable content ({e})") from None
    missing = [k for k in ("format_version", "spec", "encoder", "count", "kind", "params", "files", "index_id")
               if k not in manifest]
    if missing:
        raise IndexCorruptError(f"{path}: manifest lacks {', '.join(missing)}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise IndexMismatchError(
            f"{path}: index format version {manifest['format_version']}, this build of rpr reads version {FORMAT_VERSION}; rebuild the index"
        )
    return manifest


def verify_checksums(index_dir: Path, manifest: dict) -> list[str]:
    """Problems found comparing the files on disk with the manifest's list (empty when all agree)."""
    problems = []
    for name, entry in manifest["files"].items():
        path = Path(index_dir) / name
        if not path.is_file():
            problems.append(f"{path}: missing, the manifest lists it")
            continue
        size = path.stat().st_size
        if size != entry["bytes"]:
            problems.append(f"{path}: expected {entry['bytes']} bytes, found {size}")
            continue
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            problems.append(f"{path}: sha256 expected {entry['sha256'][:16]}..., found {digest[:16]}...")
    return problems


def check_compatible(manifest: dict, expected_spec: DescriptorSpec | None,
                     expected_weights_digest: str | None, where: str) -> None:
    """Raise IndexMismatchError when the index was built for another spec or other weights."""
    if expected_spec is not None:
        found = manifest["spec"]
        for key, want in expected_spec.to_dict().items():
            if found.get(key) != want:
                raise IndexMismatchError(
                    f"{where}: descriptor {key} expected {want!r} (the encoder's), the index was built with {found.get(key)!r}; rebuild the index"
                )
    if expected_weights_digest is not None:
        found = manifest["encoder"].get("weights_digest")
        if found != expected_weights_digest:
            raise IndexMismatchError(
                f"{where}: weights digest expected {expected_weights_digest[:16]}... (the encoder's), "
                f"the index was built with {str(found)[:16]}...; rebuild the index with these weights"
            )
