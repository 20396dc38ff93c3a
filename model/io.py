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
    if arr.ndim != 2 or arr.shape[1] < 3 or not np.issubdtype(arr.dtype, np.number):
        raise ScanFormatError(f"{where}: expected a numeric (N, 3+) array, found {arr.dtype} {arr.shape}")
    return arr[:, :3].astype(np.float64)


def _read_pcd(data: bytes, where: str) -> np.ndarray:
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
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = int(header.get("POINTS", header.get("WIDTH", ["0"]))[0])
        mode = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as exc:
        raise ScanFormatError(f"{where}: malformed PCD header ({exc})") from None
    if not {"x", "y", "z"} <= set(fields):
        raise ScanFormatError(f"{where}: PCD fields {fields} lack x, y, z")
    cols = []
    for f, s, t, c in zip(fields, sizes, types, counts, strict=True):
        if (t, s) not in _PCD_TYPES:
            raise ScanFormatError(f"{where}: PCD field {f} has unsupported type {t}{s}")
        cols.append((f if c == 1 else f"{f}__", _PCD_TYPES[(t, s)], (c,) if c > 1 else ()))
    dtype = np.dtype([(name, typ, shape) if shape else (name, typ) for name, typ, shape in cols])
    body = data[pos:]
    if mode == "ascii":
        try:
            table = np.loadtxt(io.StringIO(body.decode("ascii")), ndmin=2)
        except ValueError as exc:
            raise ScanFormatError(f"{where}: unreadable PCD ascii body ({exc})") from None
        names = [f for f, c in zip(fields, counts, strict=True) for _ in range(c)]
        if table.size == 0:
            return np.zeros((0, 3))
        if table.shape[1] != len(names):
            raise ScanFormatError(f"{where}: PCD rows have {table.shape[1]} values, header says {len(names)}")
        return table[:, [names.index(a) for a in "xyz"]]
    if mode == "binary":
        need = n * dtype.itemsize
        if len(body) < need:
            raise ScanFormatError(f"{where}: PCD says {n} points ({need} bytes), found {len(body)} bytes")
        rec = np.frombuffer(body[:need], dtype=dtype)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    raise ScanFormatError(f"{where}: PCD DATA {mode!r} is not supported (ascii or binary)")


def _read_ply(data: bytes, where: str) -> np.ndarray:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanFormatError(f"{where}: not a PLY file (no 'ply' magic or 'end_header')")
    body_start = data.find(b"\n", end) + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, n, props, in_vertex = None, 0, [], False
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                n = int(tok[2])
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise ScanFormatError(f"{where}: PLY vertex list properties are not supported")
            if tok[1] not in _PLY_TYPES:
                raise ScanFormatError(f"{where}: PLY property type {tok[1]!r} is not supported")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    names = [p for p, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise ScanFormatError(f"{where}: PLY vertex properties {names} lack x, y, z")
    body = data[body_start:]
    if fmt == "ascii":
        rows = body.decode("ascii", errors="replace").split("\n")[:n]
        try:
            table = np.array([[float(v) for v in r.split()[: len(names)]] for r in rows], ndmin=2)
        except ValueError as exc:
            raise ScanFormatError(f"{where}: unreadable PLY ascii body ({exc})") from None
        if n and (table.shape[0] != n or table.shape[1] != len(names)):
            raise ScanFormatError(f"{where}: PLY says {n} vertices of {len(names)} values, found {table.shape}")
        return table[:, [names.index(a) for a in "xyz"]] if n else np.zeros((0, 3))
    if fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(p, order + t) for p, t in props])
        need = n * dtype.itemsize
        if len(body) < need:
            raise ScanFormatError(f"{where}: PLY says {n} vertices ({need} bytes), found {len(body)} bytes")
        rec = np.frombuffer(body[:need], dtype=dtype)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    raise ScanFormatError(f"{where}: PLY format {fmt!r} is not supported")


_READERS = {"kitti": _read_kitti, "oxford": _read_oxford, "npy": _read_npy, "pcd": _read_pcd, "ply": _read_ply}


def write_kitti(path: str | Path, points: np.ndarray, reflectance: np.ndarray | None = None) -> None:
    """Write a KITTI ``.bin`` (float32 x, y, z, reflectance)."""
    refl = np.zeros(len(points)) if reflectance is None else reflectance
    out = np.concatenate([points[:, :3], np.asarray(refl).reshape(-1, 1)], axis=1).astype("<f4")
    Path(path).write_bytes(out.tobytes())


def write_oxford(path: str | Path, points: np.ndarray) -> None:
    """Write a PointNetVLAD/Oxford ``.bin`` (float64 x, y, z)."""
    Path(path).write_bytes(np.ascontiguousarray(points[:, :3], dtype="<f8").tobytes())
