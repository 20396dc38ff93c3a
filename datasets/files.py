"""Folders written atomically: readers see the old folder or the new one, never a half.

The one helper for every folder this project writes whole (index folders, datasets, sets).
Files and the folder are fsynced before the swap, so a power cut cannot leave a swapped-in
folder whose files are still empty.

On Linux, ``renameat2(RENAME_EXCHANGE)`` swaps the two directories in one step; elsewhere
(or on file systems without it) two renames leave a window of microseconds in which the
target is absent, and the old index survives as ``<target>.old-*`` if a crash falls there.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

from datasets.errors import DatasetError

log = logging.getLogger(__name__)

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with renameat2; False where the call is unavailable."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    ok = renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0
    if not ok:
        log.debug("renameat2 exchange failed: %s", os.strerror(ctypes.get_errno()))
    return ok


def staging_dir(target: Path) -> Path:
    """A fresh sibling of ``target`` (same file system, so renames are atomic) to write into."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    path = target.parent / f".{target.name}.staging-{uuid.uuid4().hex[:8]}"
    path.mkdir()
    return path


def fsync_tree(root: Path) -> None:
    """Flush every file under ``root``, then the folders themselves, to stable storage."""
    root = Path(root)
    for dirpath, _dirs, names in os.walk(root, topdown=False):
        for name in names:
            path = os.path.join(dirpath, name)
            if os.path.islink(path):
                continue
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(dirpath))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace_dir(staged: Path, target: Path) -> None:
    """Make ``staged`` appear at ``target``, replacing any previous directory there.

    The staged tree is fsynced first and the parent folder after, so the swap is durable.
    """
    staged, target = Path(staged), Path(target)
    fsync_tree(staged)
    try:
        _replace(staged, target)
    finally:
        _fsync_dir(target.parent)


def _replace(staged: Path, target: Path) -> None:
    if not target.exists():
        os.rename(staged, target)
        return
    if _exchange(staged, target):
        shutil.rmtree(staged)  # now holds the previous index
        return
    old = target.parent / f"{target.name}.old-{uuid.uuid4().hex[:8]}"
    os.rename(target, old)
    os.rename(staged, target)
    shutil.rmtree(old)


@contextlib.contextmanager
def atomic_dir(target: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh folder beside ``target``; when the block succeeds it replaces ``target``.

    On an error the staged folder is removed and ``target`` is left as it was.

    Raises:
        DatasetError: ``target`` exists, is not empty, and ``overwrite`` is false.
    """
    target = Path(target)
    if target.exists() and any(target.iterdir()) and not overwrite:
        raise DatasetError(f"{target}: exists and is not empty; choose a new folder or overwrite it")
    staged = staging_dir(target)
    try:
        yield staged
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    staged.chmod(0o755)
    replace_dir(staged, target)
