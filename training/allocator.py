"""Keep freed memory in the process's heap between training steps (glibc only), so that the next
step reuses it instead of page-faulting fresh memory in.

Why: a batch-8 training step allocates and frees about 1 GB of tensors of 17-36 MB (the kernel
MLP's (B * Ns * K, 32) activations and their gradients, the convolutions' inputs). glibc serves
every block above its mmap threshold, which cannot be raised past 32 MB, with a fresh ``mmap``
and returns it on ``free``; the next step faults the same gigabyte back in, a page at a time,
zeroed by the kernel. Measured on this project's 2-core VM (one thread, cached scan-set step):
~240,000 minor faults and ~0.6 s of system time a step, a third of the fast path's step and
nearly half of the plain autograd path's (``bench/train_step.py``, the ``+heap`` rows).

:func:`retain_freed_memory` turns glibc's ``mmap`` use off and its heap trimming (nearly) off,
with ``mallopt``. Freed blocks then go back on glibc's free lists and the next step's tensors
of the same sizes reuse them without faulting. The cost is memory: the process keeps its
high-water mark (measured 1.26-1.29 GB for the fast path at batch 8, unchanged; 1.9 GB instead
of 1.6-1.7 GB for the plain path), which a training process reaches every step anyway.

The setting is process-wide and lasts until changed. The training fast path applies it on its
first call (:func:`training.gather_contract.gather_contract`); ``RPR_RETAIN_HEAP=0`` in the
environment opts out. Other C libraries (musl, macOS) are left alone: the functions return
False there.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import threading

# mallopt parameter numbers, from glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4

# heap top kept before glibc trims it: large enough that a step's peak never gets trimmed
# (a few GB at the paper's batch sizes), and below 2**31 because mallopt takes an int
RETAINED_TRIM_THRESHOLD = 2**31 - 1
# glibc's defaults at the top of their dynamic range, which a long-running process that frees
# large blocks converges to: blocks over 32 MB are mmapped, heap tops over 64 MB trimmed
DEFAULT_MMAP_MAX = 65536
DEFAULT_MMAP_THRESHOLD = 32 << 20
DEFAULT_TRIM_THRESHOLD = 64 << 20

_LOCK = threading.Lock()
_APPLIED = False


def _libc():
    """The C library, where it is glibc (else None)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def _glibc_mallopt():
    """glibc's ``mallopt``, or None where the C library is not glibc."""
    libc = _libc()
    fn = getattr(libc, "mallopt", None) if libc is not None else None
    if fn is not None:
        fn.argtypes, fn.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return fn


def retain_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse (no ``mmap`` for large blocks, no heap trimming).

    Returns:
        True when the setting took effect; False on other C libraries, or if ``mallopt``
        refused a value.
    """
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    # mallopt returns 1 on success, 0 on error
    return bool(mallopt(_M_MMAP_MAX, 0)) & bool(mallopt(_M_TRIM_THRESHOLD, RETAINED_TRIM_THRESHOLD))


def default_allocation() -> bool:
    """glibc's default behaviour, as a long-running process has it: blocks over 32 MB mmapped
    and returned on free, heap tops over 64 MB trimmed. The memory that
    :func:`retain_freed_memory` kept is given back first (``malloc_trim``), so that the next
    allocations fault their pages in as they did before. ``bench/train_step.py`` uses this to
    time the steps as they were before :func:`retain_freed_memory`, in the same process.

    Returns:
        True when the setting took effect, False where the C library is not glibc.
    """
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    ok = (bool(mallopt(_M_MMAP_MAX, DEFAULT_MMAP_MAX)) & bool(mallopt(_M_MMAP_THRESHOLD, DEFAULT_MMAP_THRESHOLD))
          & bool(mallopt(_M_TRIM_THRESHOLD, DEFAULT_TRIM_THRESHOLD)))
    # malloc_trim(0) returns the heap's free top and madvises away the free pages inside it
    _libc().malloc_trim(0)
    return ok


def retain_once() -> None:
    """:func:`retain_freed_memory` the first time it is called in a process, unless the
    environment sets ``RPR_RETAIN_HEAP=0`` (the training fast path calls this every step)."""
    global _APPLIED
    if _APPLIED:
        return
    with _LOCK:
        if not _APPLIED:
            if os.environ.get("RPR_RETAIN_HEAP", "1").strip() != "0":
                retain_freed_memory()
            _APPLIED = True
