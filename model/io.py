"""Reading LiDAR scans from files or bytes into (N, 3) float64 arrays.

The caller names the format: a ``.bin`` of float32 x, y, z, r (KITTI) and one of float64
x, y, z (PointNetVLAD/Oxford) cannot be told apart safely by their bytes alone.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from model.errors import (
    EmptyScanError,
    PointCountError,
    ScanFormatError,
    ScanValueError,
    UnknownFormatError,
)

SCAN_FORMATS = ("kitti", "oxford", "npy", "pcd", "ply")
DEFAULT_MAX_POINTS = 2_000_000

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4",
              ("I", 8): "<i8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2",
              "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def format_from_suffix(path: str | Path) -> str:
    """Guess a format from a file name; ``.bin`` is taken as KITTI (name it to read Oxford)."""
    suffix = Path(path).suffix.lower().lstrip(".")
    return {"bin": "kitti", "npy": "npy", "pcd": "pcd", "ply": "ply"}.get(suffix, suffix)


def read_scan(source: str | Path | bytes | bytearray | memoryview, fmt: str,
              max_points: int = DEFAULT_MAX_POINTS) -> np.ndarray:
    """Read one scan and return its points as a C-contiguous (N, 3) float64 array.

    Args:
        source: a path, or the file's bytes.
        fmt: one of ``SCAN_FORMATS``.
        max_points: scans with more points are refused (a guard for servers).

    Raises:
        UnknownFormatError, EmptyScanError, ScanFormatError, ScanValueError, PointCountError.
    """
    if fmt not in SCAN_FORMATS:
        raise UnknownFormatError(f"unknown scan format {fmt!r}; expected one of {', '.join(SCAN_FORMATS)}")
    where = "scan bytes"
    if isinstance(source, (str, Path)):
        where = str(source)
        try:
            data = Path(source).read_bytes()
        except FileNotFoundError:
            raise ScanFormatError(f"{where}: no such file") from None
        except IsADirectoryError:
            raise ScanFormatError(f"{where}: is a directory, expected a scan file") from None
    else:
        data = bytes(source)
    if len(data) == 0:
        raise EmptyScanError(f"{where}: empty input, expected a {fmt} scan")
    points = _READERS[fmt](data, where)
    if points.shape[0] == 0:
        raise EmptyScanError(f"{where}: the {fmt} scan holds no points")
    if points.shape[0] > max_points:
        raise PointCountError(f"{where}: {points.shape[0]} points, more than the limit of {max_points}")
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        raise ScanValueError(f"{where}: {bad} of {points.shape[0]} points have NaN or infinite coordinates")
    return np.ascontiguousarray(points, dtype=np.float64)


def _read_raw(data: bytes, where: str, dtype: str, width: int, fmt: str) -> np.ndarray:
    itemsize = np.dtype(dtype).itemsize
    record = itemsize * width
    if len(data) % record:
        raise ScanFormatError(
            f"{where}: {len(data)} bytes is not a whole number of {fmt} points "
            f"({width} x {np.dtype(dtype).name} = {record} bytes each); "
            f"check the format (kitti = float32 x,y,z,r; oxford = float64 x,y,z)")
    return np.frombuffer(data, dtype=dtype).reshape(-1, width)[:, :3]


def _read_kitti(data: bytes, where: str) -> np.ndarray:
    return _read_raw(data, where, "<f4", 4, "kitti")


def _read_oxford(data: bytes, where: str) -> np.ndarray:
    return _read_raw(data, where, "<f8", 3, "oxford")


def _read_npy(data: bytes, where: str) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError or others for malformed headers
        raise ScanFormatError(f"{where}: not a valid .npy file ({exc})") from None
    real = np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    if arr.ndim != 2 or arr.shape[1] < 3 or not real:
        raise ScanFormatError(f"{where}: expected a numeric (N, 3+) array of real numbers, found {arr.dtype} {arr.shape}")
    return arr[:, :3].astype(np.float64)


_MAX_FIELD_COUNT = 4096  # values in one PCD field (PCL's widest descriptors hold a few hundred)


def _header_int(value: str, what: str, where: str, minimum: int = 0) -> int:
    """An integer header value, or a ScanFormatError naming the header entry and what was found."""
    try:
        n = int(value)
    except ValueError:
        raise ScanFormatError(f"{where}: {what} must be an integer, found {value!r}") from None
    if n < minimum:
        raise ScanFormatError(f"{where}: {what} must be at least {minimum}, found {n}")
    return n


def _check_xyz(names: list[str], kind: str, where: str) -> None:
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ScanFormatError(f"{where}: {kind} {names} name {dup} more than once; expected unique names")
    if not {"x", "y", "z"} <= set(names):
        raise ScanFormatError(f"{where}: {kind} {names} lack x, y, z")


def _pcd_header(data: bytes, where: str) -> tuple[dict[str, list[str]], int]:
    """The PCD header's entries (upper-case keys) and the offset of the body after DATA."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise ScanFormatError(f"{where}: PCD header has no DATA line")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            return header, pos


def _read_pcd(data: bytes, where: str) -> np.ndarray:
    header, pos = _pcd_header(data, where)
    missing = [k for k in ("FIELDS", "SIZE", "TYPE") if k not in header]
    if missing:
        raise ScanFormatError(f"{where}: malformed PCD header: no {', '.join(missing)} line")
    fields, types = header["FIELDS"], [t.upper() for t in header["TYPE"]]
    sizes = [_header_int(s, "PCD SIZE", where, 1) for s in header["SIZE"]]
    counts = [_header_int(c, "PCD COUNT", where, 1) for c in header.get("COUNT", ["1"] * len(fields))]
    lengths = {"FIELDS": len(fields), "SIZE": len(sizes), "TYPE": len(types), "COUNT": len(counts)}
    if len(set(lengths.values())) != 1:
        raise ScanFormatError(f"{where}: malformed PCD header: FIELDS, SIZE, TYPE and COUNT must have "
                              f"one entry per field, found {lengths}")
    _check_xyz(fields, "PCD fields", where)
    if any(c > _MAX_FIELD_COUNT for c in counts):
        raise ScanFormatError(f"{where}: PCD COUNT {max(counts)} is over {_MAX_FIELD_COUNT} values a field")
    if any(counts[fields.index(a)] != 1 for a in "xyz"):
        raise ScanFormatError(f"{where}: PCD fields x, y, z must have COUNT 1, found "
                              f"{[counts[fields.index(a)] for a in 'xyz']}")
    if "POINTS" in header or "WIDTH" in header:
        key = "POINTS" if "POINTS" in header else "WIDTH"
        n = _header_int((header[key] or [""])[0], f"PCD {key}", where)
    else:
        n = 0
    mode = (header["DATA"] or [""])[0].lower()
    cols = []
    for f, s, t, c in zip(fields, sizes, types, counts, strict=True):
        if (t, s) not in _PCD_TYPES:
            raise ScanFormatError(f"{where}: PCD field {f} has unsupported type {t}{s}; expected F4, F8, "
                                  f"I1-I8 or U1-U8")
        cols.append((f, _PCD_TYPES[(t, s)], (c,) if c > 1 else ()))
    body = data[pos:]
    if mode == "ascii":
        if not body.strip():
            return np.zeros((0, 3))
        try:
            table = np.loadtxt(io.StringIO(body.decode("ascii")), ndmin=2, dtype=np.float64)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ScanFormatError(f"{where}: unreadable PCD ascii body ({exc})") from None
        if table.size == 0:
            return np.zeros((0, 3))
        columns = [f for f, c in zip(fields, counts, strict=True) for _ in range(c)]
        if table.shape[1] != len(columns):
            raise ScanFormatError(f"{where}: PCD rows have {table.shape[1]} values, header says {len(columns)}")
        return table[:, [columns.index(a) for a in "xyz"]]
    if mode == "binary":
        dtype = np.dtype([(name, typ, shape) if shape else (name, typ) for name, typ, shape in cols])
        need = n * dtype.itemsize
        if len(body) < need:
            raise ScanFormatError(f"{where}: PCD says {n} points ({need} bytes), found {len(body)} bytes")
        rec = np.frombuffer(body, dtype=dtype, count=n)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    raise ScanFormatError(f"{where}: PCD DATA {mode!r} is not supported (ascii or binary)")


def _ply_header(data: bytes, where: str) -> tuple[str, int, list[tuple[str, str]], int]:
    """(format, vertex count, vertex properties as (name, numpy type), body offset) of a PLY file."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise ScanFormatError(f"{where}: not a PLY file (expected the line 'ply' first)")
    end = data.find(b"end_header")
    if end < 0:
        raise ScanFormatError(f"{where}: not a PLY file (no 'end_header' line)")
    newline = data.find(b"\n", end)
    body_start = len(data) if newline < 0 else newline + 1
    fmt, n, props, element = None, None, [], None
    for line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2:
                raise ScanFormatError(f"{where}: PLY format line names no format")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3:
                raise ScanFormatError(f"{where}: PLY element line {line.strip()!r}; expected 'element NAME COUNT'")
            count = _header_int(tok[2], f"PLY element {tok[1]} count", where)
            if tok[1] == "vertex":
                if n is not None:
                    raise ScanFormatError(f"{where}: PLY header has two vertex elements")
                n = count
            elif n is None and count:  # its rows would come before the vertices
                raise ScanFormatError(f"{where}: PLY element {tok[1]!r} comes before the vertices; "
                                      f"expected vertex first")
            element = tok[1]
        elif tok[0] == "property":
            if element is None:
                raise ScanFormatError(f"{where}: PLY property before any element")
            if element != "vertex":
                continue
            if len(tok) >= 2 and tok[1] == "list":
                raise ScanFormatError(f"{where}: PLY vertex list properties are not supported")
            if len(tok) != 3:
                raise ScanFormatError(f"{where}: PLY property line {line.strip()!r}; expected 'property TYPE NAME'")
            if tok[1] not in _PLY_TYPES:
                raise ScanFormatError(f"{where}: PLY property type {tok[1]!r} is not supported")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    if n is None:
        raise ScanFormatError(f"{where}: PLY header has no vertex element")
    if fmt is None:
        raise ScanFormatError(f"{where}: PLY header has no format line")
    return fmt, n, props, body_start


def _read_ply(data: bytes, where: str) -> np.ndarray:
    fmt, n, props, body_start = _ply_header(data, where)
    names = [p for p, _ in props]
    _check_xyz(names, "PLY vertex properties", where)
    body = data[body_start:]
    if fmt == "ascii":
        if n == 0:
            return np.zeros((0, 3))
        rows = body.decode("ascii", errors="replace").splitlines()[:n]
        values = [r.split()[: len(names)] for r in rows]
        if len(values) != n or any(len(v) != len(names) for v in values):
            short = next((i for i, v in enumerate(values) if len(v) != len(names)), len(values))
            raise ScanFormatError(f"{where}: PLY says {n} vertices of {len(names)} values; vertex {short} "
                                  f"is missing or short")
        try:
            table = np.array([[float(v) for v in r] for r in values], dtype=np.float64).reshape(n, len(names))
        except ValueError as exc:
            raise ScanFormatError(f"{where}: unreadable PLY ascii body ({exc})") from None
        return table[:, [names.index(a) for a in "xyz"]]
    if fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(p, order + t) for p, t in props])
        need = n * dtype.itemsize
        if len(body) < need:
            raise ScanFormatError(f"{where}: PLY says {n} vertices ({need} bytes), found {len(body)} bytes")
        rec = np.frombuffer(body, dtype=dtype, count=n)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    raise ScanFormatError(f"{where}: PLY format {fmt!r} is not supported (ascii, binary_little_endian "
                          f"or binary_big_endian)")


_READERS = {"kitti": _read_kitti, "oxford": _read_oxford, "npy": _read_npy, "pcd": _read_pcd, "ply": _read_ply}


def write_kitti(path: str | Path, points: np.ndarray, reflectance: np.ndarray | None = None) -> None:
    """Write a KITTI ``.bin`` (float32 x, y, z, reflectance)."""
    refl = np.zeros(len(points)) if reflectance is None else reflectance
    out = np.concatenate([points[:, :3], np.asarray(refl).reshape(-1, 1)], axis=1).astype("<f4")
    Path(path).write_bytes(out.tobytes())


def write_oxford(path: str | Path, points: np.ndarray) -> None:
    """Write a PointNetVLAD/Oxford ``.bin`` (float64 x, y, z)."""
    Path(path).write_bytes(np.ascontiguousarray(points[:, :3], dtype="<f8").tobytes())
