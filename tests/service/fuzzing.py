"""Strategies (hypothesis) for what a client can send, and the properties every answer must have.

Used by ``test_fuzz_scans.py`` (the parsers), ``test_fuzz_app.py`` (the app in process) and
``test_fuzz_server.py`` (a real uvicorn on loopback, raw HTTP/1.1 on keep-alive connections).

The default profile is small and derandomised, so CI runs the same few hundred cases quickly
every time; ``RPR_FUZZ_EXAMPLES=2000`` scales every test up and explores fresh examples.
"""

from __future__ import annotations

import io
import os
import string
from urllib.parse import quote

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

# ------------------------------------------------------------------ profile

_SCALE = int(os.environ.get("RPR_FUZZ_EXAMPLES", "0"))


def fuzz_settings(examples: int) -> settings:
    """``examples`` cases (or RPR_FUZZ_EXAMPLES), no per-example deadline (encoder calls vary)."""
    return settings(max_examples=_SCALE or examples, deadline=None, derandomize=not _SCALE,
                    database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture,
                                           HealthCheck.filter_too_much])


# ------------------------------------------------------------------ small pieces

FORMATS = ("kitti", "oxford", "npy", "pcd", "ply")
_TOKEN_CHARS = string.ascii_letters + string.digits + "-_.+:"

junk_token = st.text(alphabet=_TOKEN_CHARS, min_size=0, max_size=8)
# integers as text: ordinary, negative, zero, past 64 bits, malformed
int_token = st.one_of(
    st.integers(-3, 70).map(str),
    st.integers(-(2**70), 2**70).map(str),
    st.sampled_from(["", "0x10", "1e3", "4.5", "nan", "+5", " 7", "99999999999999999999999", "-0"]),
    junk_token,
)
any_float = st.floats(allow_nan=True, allow_infinity=True)
finite_float = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


def points(min_n: int = 0, max_n: int = 40, finite: bool = False) -> st.SearchStrategy[np.ndarray]:
    """Small (n, 3) float64 clouds, with NaN and infinities unless ``finite``."""
    el = finite_float if finite else st.one_of(finite_float, any_float)
    return st.integers(min_n, max_n).flatmap(
        lambda n: st.lists(st.tuples(el, el, el), min_size=n, max_size=n)).map(
        lambda rows: np.array(rows, dtype=np.float64).reshape(-1, 3))


# ------------------------------------------------------------------ well-formed files

# float32 writers: values past float32 become infinities, as a client's would
np.seterr(over="ignore")


def kitti_file(pts: np.ndarray) -> bytes:
    return np.c_[pts, np.zeros(len(pts))].astype("<f4").tobytes()


def oxford_file(pts: np.ndarray) -> bytes:
    return np.ascontiguousarray(pts, dtype="<f8").tobytes()


def npy_file(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def pcd_file(pts: np.ndarray, mode: str = "binary") -> bytes:
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA {mode}\n")
    if mode == "ascii":
        return (head + "".join(f"{x} {y} {z}\n" for x, y, z in pts)).encode()
    return head.encode() + pts.astype("<f4").tobytes()


def ply_file(pts: np.ndarray, fmt: str = "binary_little_endian") -> bytes:
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n"
            f"property float z\nend_header\n")
    if fmt == "ascii":
        return (head + "".join(f"{x} {y} {z}\n" for x, y, z in pts)).encode()
    return head.encode() + pts.astype("<f4" if fmt == "binary_little_endian" else ">f4").tobytes()


WRITERS = {
    "kitti": st.just(kitti_file),
    "oxford": st.just(oxford_file),
    "npy": st.just(npy_file),
    "pcd": st.sampled_from(["binary", "ascii"]).map(lambda m: lambda p: pcd_file(p, m)),
    "ply": st.sampled_from(["binary_little_endian", "binary_big_endian", "ascii"]).map(
        lambda f: lambda p: ply_file(p, f)),
}


# ------------------------------------------------------------------ malformed files

@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` with one to three cuts, flips, insertions or deletions."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "newline"]))
        at = draw(st.integers(0, len(out)))
        if op == "truncate":
            del out[at:]
        elif op == "flip" and at < len(out):
            out[at] ^= draw(st.integers(1, 255))
        elif op == "insert":
            out[at:at] = draw(st.binary(min_size=1, max_size=12))
        elif op == "delete":
            del out[at:at + draw(st.integers(1, 16))]
        elif op == "newline":
            out[at:at] = b"\n"
    return bytes(out)


def _sometimes(draw, p_bad: int = 5) -> bool:
    """True about once in ``p_bad`` draws (hypothesis favours small integers: avoid them here)."""
    return draw(st.sampled_from([False] * (p_bad - 1) + [True]))


def _entries(draw, n: int, good: st.SearchStrategy[str]) -> str:
    """One header line's values: one per field, sometimes one short or long, or one malformed."""
    size = n + (draw(st.sampled_from([-1, 1])) if n and _sometimes(draw) else 0)
    values = [draw(good) for _ in range(size)]
    if values and _sometimes(draw):
        values[draw(st.integers(0, len(values) - 1))] = draw(int_token)
    return " ".join(values)


@st.composite
def pcd_headers(draw) -> bytes:
    """PCD files built from header lines that are each plausible, missing, short or malformed."""
    fields = draw(st.lists(st.sampled_from(["x", "y", "z", "intensity", "rgb", "_", "normal_x"]),
                           max_size=4))
    if not _sometimes(draw, 4):
        fields = ["x", "y", "z"] + fields
    n = len(fields)
    points = draw(st.integers(0, 8).map(str)) if not _sometimes(draw) else draw(int_token)
    lines = {
        "FIELDS": " ".join(fields),
        "SIZE": _entries(draw, n, st.just("4")) if not _sometimes(draw, 3) else _entries(
            draw, n, st.sampled_from(["4", "8", "1", "2"])),
        "TYPE": _entries(draw, n, st.just("F")) if not _sometimes(draw, 3) else _entries(
            draw, n, st.sampled_from(["F", "I", "U", "f"])),
        "COUNT": _entries(draw, n, st.sampled_from(["1", "1", "1", "2", "3"])),
        "WIDTH": points if not _sometimes(draw) else draw(int_token),
        "HEIGHT": draw(st.sampled_from(["1", "1", "0", "2"])),
        "POINTS": points,
        "DATA": draw(st.sampled_from(["binary", "ascii", "binary", "ascii", "binary_compressed", "",
                                      "ASCII", "x y"])),
    }
    keep = [k for k in lines if k == "DATA" or not _sometimes(draw, 12)]
    head = "".join(f"{k} {lines[k]}\n" for k in keep)
    if lines["DATA"] != "ascii" or _sometimes(draw):
        body = draw(st.binary(max_size=200))
    else:
        width = sum(int(c) if c.isdigit() else 1 for c in lines["COUNT"].split()) or 3
        rows = draw(st.lists(st.lists(finite_float.map(repr), min_size=width, max_size=width), max_size=8))
        if rows and _sometimes(draw):
            rows[-1] = rows[-1][:-1] + [draw(int_token)]
        body = "".join(" ".join(r) + "\n" for r in rows).encode()
    return head.encode() + body


@st.composite
def ply_headers(draw) -> bytes:
    """PLY files built from plausible and malformed header lines."""
    lines = [draw(st.sampled_from(["ply", "ply", "ply", "PLY", "ply x"]))]
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian", "", "binary"]))
    lines.append(f"format {fmt} 1.0" if fmt else "format")
    if draw(st.integers(0, 4)) == 0:
        lines.append(f"element face {draw(int_token)}")
        lines.append("property list uchar int vertex_indices")
    lines.append(f"element vertex {draw(st.one_of(st.integers(0, 6).map(str), int_token))}")
    names = draw(st.lists(st.sampled_from(["x", "y", "z", "nx", "red", "x"]), max_size=5))
    if draw(st.booleans()):
        names = ["x", "y", "z"] + names
    types = st.sampled_from(["float", "double", "uchar", "int", "float32", "int64", "list"])
    for name in names:
        lines.append(draw(st.sampled_from([f"property {draw(types)} {name}", "property",
                                           "property float", f"property {draw(types)} {name} extra"])))
    if draw(st.integers(0, 5)) == 0:
        lines.append("element face 0")
    if draw(st.integers(0, 7)) > 0:
        lines.append("end_header")
    head = "\n".join(lines) + draw(st.sampled_from(["\n", "", "\r\n"]))
    if draw(st.booleans()):
        body = draw(st.binary(max_size=120))
    else:
        rows = draw(st.lists(st.lists(st.one_of(finite_float.map(repr), int_token), max_size=5),
                             max_size=6))
        body = "".join(" ".join(r) + "\n" for r in rows).encode()
    return head.encode() + body


@st.composite
def npy_headers(draw) -> bytes:
    """.npy files of odd dtypes and shapes, some with their header or body damaged."""
    dtype = draw(st.sampled_from(["<f4", "<f8", ">f8", "<f2", "<i4", "|u1", "|b1", "<c8", "<U2"]))
    shape = draw(st.sampled_from([(0, 3), (5, 3), (4, 4), (3,), (2, 2), (3, 3, 1), (6, 2), ()]))
    size = int(np.prod(shape)) if shape else 1
    values = draw(st.lists(finite_float, min_size=size, max_size=size))
    arr = np.array(values).reshape(shape).astype(dtype)
    data = npy_file(arr)
    return draw(st.one_of(st.just(data), mutated(data)))


def scan_bytes(fmt: str) -> st.SearchStrategy[bytes]:
    """Bytes sent as a ``fmt`` scan: well-formed, damaged, built from odd headers, or noise."""
    good = st.tuples(WRITERS[fmt], points(0, 30)).map(lambda wp: wp[0](wp[1]))
    damaged = good.flatmap(lambda b: mutated(b))
    extra = {"pcd": [pcd_headers()], "ply": [ply_headers()], "npy": [npy_headers()]}.get(fmt, [])
    return st.one_of(good, damaged, st.binary(max_size=300), *extra)


any_scan = st.sampled_from(FORMATS).flatmap(lambda f: st.tuples(st.just(f), scan_bytes(f)))


# ------------------------------------------------------------------ requests

CONTENT_TYPES = st.one_of(
    st.sampled_from(["application/octet-stream", "multipart/form-data", "multipart/form-data; boundary=",
                     "multipart/form-data; boundary=xyz", "text/plain", "application/json", "",
                     "application/x-www-form-urlencoded", "multipart/mixed; boundary=b"]),
    st.text(alphabet=string.ascii_letters + "/;=-+. ", max_size=30),
)


@st.composite
def multipart(draw, scan: st.SearchStrategy[bytes] | None = None) -> tuple[str, bytes]:
    """(content type, body) of a multipart form: parts with and without files, odd boundaries."""
    boundary = draw(st.text(alphabet=string.ascii_letters + string.digits + "-_'()+,./:=?",
                            min_size=1, max_size=20))
    parts = []
    for _ in range(draw(st.integers(0, 4))):
        name = draw(st.sampled_from(["scan", "scans", "file", "", 'a"b']))
        filename = draw(st.one_of(st.none(), st.sampled_from(["s.bin", "", "../../etc/passwd", "é.pcd"])))
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
        head = draw(st.sampled_from([f"Content-Disposition: {disp}\r\n", "",
                                     f"Content-Disposition: {disp}\r\nContent-Type: application/octet-stream\r\n"]))
        content = draw(scan if scan is not None else st.binary(max_size=200))
        parts.append(f"--{boundary}\r\n{head}\r\n".encode() + content + b"\r\n")
    end = draw(st.sampled_from([f"--{boundary}--\r\n", "", f"--{boundary}", "--other--\r\n"]))
    body = b"".join(parts) + end.encode()
    said = draw(st.sampled_from([boundary, boundary, "", "other", f'"{boundary}"']))
    ctype = f"multipart/form-data; boundary={said}" if said else "multipart/form-data"
    return ctype, body


text_value = st.text(alphabet=string.printable.strip() + " é", max_size=12)
bool_value = st.sampled_from(["true", "false", "1", "0", "yes", "no", "on", "", "TRUE", "maybe"])

# Localize's query: each value valid or not. Verification stays off unless a case asks for it
# by a spelling of "true": a verified answer costs ~1 s here, a parse error ~1 ms.
localize_query = st.fixed_dictionaries({}, optional={
    "format": st.one_of(st.sampled_from(FORMATS), text_value),
    "top_k": int_token,
    "preprocessed": bool_value,
    "verify": st.one_of(st.just("false"), text_value.filter(lambda v: v.lower() not in
                                                           ("true", "1", "yes", "on", "t", "y"))),
    "verify_k": int_token,
    "junk": text_value,
})


def path_value() -> st.SearchStrategy[str]:
    """A path parameter as it appears in a URL (quoted): ids of every size, and text."""
    return st.one_of(st.integers(-(2**70), 2**70).map(str), st.integers(0, 20).map(str),
                     text_value.filter(bool).map(lambda t: quote(t, safe="")),
                     st.sampled_from(["1e3", "0x1", "%00", "..", "1.5", "nan", "-0"]))


# ------------------------------------------------------------------ properties

def check_answer(status: int, headers: dict[str, str], body: bytes, forbidden: list[str]) -> None:
    """No 5xx but 503 with Retry-After; an error has the one body with the request id; no paths."""
    assert status < 500 or (status == 503 and "retry-after" in headers), (status, body[:600])
    rid = headers.get("x-request-id")
    assert rid, f"no x-request-id on a {status} answer"
    if status >= 400 and body and headers.get("content-type", "").startswith("application/json"):
        import json

        err = json.loads(body)
        assert set(err) == {"error", "request_id"} and err["request_id"] == rid, err
        assert isinstance(err["error"]["code"], str) and err["error"]["message"], err
    text = body.decode("utf-8", errors="replace")
    for path in forbidden:
        assert path not in text, f"the answer shows the server path {path}: {text[:400]}"
