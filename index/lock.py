"""One writer per index directory: ``build``, ``add`` and ``remove`` take an exclusive lock.

Two writers of the same folder would each encode into the same work directory and swap in
their own result, so one user's submaps silently vanish. The lock is an ``flock`` on a sibling
file, so it is released by the kernel when its process exits, however it exits: a crashed
build never leaves a stale lock behind. The holder deletes the file before it lets go; a
writer that locked a file which was deleted meanwhile notices (its inode is no longer the
path's) and starts again, so two writers never hold locks on two different files. Readers
(the service, ``query``) never take it; they see the old index or the new one, thanks to the
atomic swap.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from index.errors import IndexBusyError, IndexError_


def lock_path_for(index_dir: Path) -> Path:
    """The lock file of ``index_dir`` (next to it: the folder itself is replaced by a swap).

    The path is resolved first, so a folder and a symlink to it share one lock.
    """
    index_dir = Path(index_dir).resolve()
    return index_dir.parent / f".{index_dir.name}.lock"


@contextmanager
def writer_lock(index_dir: str | Path, operation: str) -> Iterator[None]:
    """Hold the exclusive writer lock of ``index_dir`` for ``operation`` (build, add, remove).

    The folder's parent must exist (``build`` creates it first); nothing is created otherwise.

    Raises:
        IndexBusyError: another process (or thread) holds it; its pid and operation are named.
        IndexError_: the parent folder is missing or the lock file cannot be created there.
    """
    path = lock_path_for(Path(index_dir))
    if not path.parent.is_dir():
        raise IndexError_(f"{index_dir}: no such folder {path.parent}")
    fd = _acquire(path, index_dir)
    try:
        os.pwrite(fd, f"{operation} (pid {os.getpid()}, since {time.strftime('%Y-%m-%d %H:%M:%S')})"
                  .encode(), 0)
        yield
    finally:
        if _is_file_at(path, fd):  # never delete a file some other writer has locked
            path.unlink()  # while still holding it: see the module docstring
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _is_file_at(path: Path, fd: int) -> bool:
    """Whether ``path`` still names the open file ``fd``."""
    try:
        here, held = os.stat(path), os.fstat(fd)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino)


def _acquire(path: Path, index_dir) -> int:
    """An open, exclusively flocked descriptor of the file now at ``path``."""
    for _ in range(100):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise IndexError_(f"{index_dir}: cannot create the writer lock {path} ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another writer"
            os.close(fd)
            raise IndexBusyError(
                f"{index_dir} is being written by {holder}; wait for it to finish (one build, "
                f"add or remove at a time per index folder)") from None
        if _is_file_at(path, fd):
            os.ftruncate(fd, 0)
            return fd
        os.close(fd)  # the holder we waited on deleted that file as it let go: open the new one
    raise IndexBusyError(f"{index_dir}: could not take the writer lock {path}; it keeps changing hands")
