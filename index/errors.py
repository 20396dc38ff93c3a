"""Errors of map indexes: mismatched, corrupt or busy index folders."""

from model.errors import RprError


class IndexError_(RprError):
    """Base class of map-index errors (named with a trailing underscore to keep the builtin)."""

    code = "index"


class IndexMismatchError(IndexError_):
    """An index whose manifest disagrees with the encoder (dimension, spec, weights digest)."""

    code = "index_mismatch"


class IndexCorruptError(IndexError_):
    """An index whose files are missing or fail their checksums."""

    code = "index_corrupt"


class IndexBusyError(IndexError_):
    """Another build, add or remove is writing the same index directory."""

    code = "index_busy"
