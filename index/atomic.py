"""Swap a freshly written directory into place so readers see the old index or the new one.

On Linux, ``renameat2(RENAME_EXCHANGE)`` swaps the two directories in one step; elsewhere
(or on file systems without it) two renames leave a window of microseconds in which the
target is absent, and the old index survives as ``<target>.old-*`` if a crash falls there.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import shutil
import uuid
from pathlib import Path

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


def replace_dir(staged: Path, target: Path) -> None:
    """Make ``staged`` appear at ``target``, replacing any previous directory there."""
    staged, target = Path(staged), Path(target)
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
