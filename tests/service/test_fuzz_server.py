"""A real uvicorn on loopback under fuzzed requests, written as raw HTTP/1.1 on keep-alive
connections: every request gets a response, on the connection it came on, and the good
request that follows on the same connection gets the same answer as before.

Also here: request ids over one keep-alive connection, pipelined requests, and a reload
during traffic that loses no request.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from urllib.parse import urlencode

import httpx
import pytest
import uvicorn
from hypothesis import given
from hypothesis import strategies as st

from service.app import create_app
from tests.conftest import REPO_ROOT
from tests.service.conftest import oxford_bytes, place_cloud, rotate_z
from tests.service.fuzzing import (
    CONTENT_TYPES,
    any_scan,
    check_answer,
    fuzz_settings,
    localize_query,
    multipart,
    path_value,
    scan_bytes,
)

KEY = "fuzz-server-key"


class Raw:
    """One client connection that writes requests as bytes and reads whole responses."""

    def __init__(self, port: int):
        self.port = port
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=60)
        self.buf = b""
        self.used = time.monotonic()

    def close(self) -> None:
        self.sock.close()

    def send(self, method: str, target: str, headers: dict[str, str] | None = None,
             body: bytes = b"", chunked: bool = False) -> None:
        head = [f"{method} {target} HTTP/1.1", "Host: 127.0.0.1"]
        head += [f"{k}: {v}" for k, v in (headers or {}).items()]
        if chunked:
            head.append("Transfer-Encoding: chunked")
            payload = b"".join(b"%x\r\n%s\r\n" % (len(body[i:i + 50]), body[i:i + 50])
                               for i in range(0, len(body), 50)) + b"0\r\n\r\n"
        else:
            head.append(f"Content-Length: {len(body)}")
            payload = body
        self.sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + payload)

    def _fill(self) -> None:
        chunk = self.sock.recv(65536)
        if not chunk:
            raise ConnectionError("the server closed the connection without a (whole) response")
        self.buf += chunk

    def _line(self) -> bytes:
        while b"\r\n" not in self.buf:
            self._fill()
        line, self.buf = self.buf.split(b"\r\n", 1)
        return line

    def _take(self, n: int) -> bytes:
        while len(self.buf) < n:
            self._fill()
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def read(self, head_only: bool = False) -> tuple[int, dict[str, str], bytes]:
        """(status, headers with lower-case names, body) of the next response."""
        status = int(self._line().split(b" ", 2)[1])
        headers: dict[str, str] = {}
        while line := self._line():
            k, v = line.decode("latin-1").split(":", 1)
            headers[k.strip().lower()] = v.strip()
        if head_only or status in (204, 304):
            return status, headers, b""
        if headers.get("transfer-encoding") == "chunked":
            body = b""
            while size := int(self._line().split(b";")[0], 16):
                body += self._take(size)
                self._take(2)
            self._line()
            return status, headers, body
        return status, headers, self._take(int(headers.get("content-length", "0")))

    def request(self, method: str, target: str, headers: dict[str, str] | None = None,
                body: bytes = b"", chunked: bool = False) -> tuple[int, dict[str, str], bytes]:
        self.send(method, target, headers, body, chunked)
        try:
            return self.read(head_only=method == "HEAD")
        finally:
            self.used = time.monotonic()


class Server:
    """uvicorn in a thread on a free loopback port, and what its good answers were."""

    def __init__(self, app):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port,
                                                    log_config=None, access_log=False,
                                                    timeout_keep_alive=30))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 120
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.05)
        self.url = f"http://127.0.0.1:{self.port}"
        self.conn = Raw(self.port)
        self.cheap = self.good(self.conn)
        self.cases = 0

    def idle_check(self) -> None:
        """uvicorn closes a connection idle past its keep-alive timeout: start a fresh one."""
        if time.monotonic() - self.conn.used > 2.0:
            self.conn.close()
            self.conn = Raw(self.port)

    def good(self, conn: Raw):
        out = []
        for target in ("/submaps/1", "/index"):
            status, headers, body = conn.request("GET", target)
            assert status == 200, body
            out.append(json.loads(body))
        return out

    def stop(self) -> None:
        self.conn.close()
        self.server.should_exit = True
        self.thread.join(timeout=30)


@pytest.fixture(scope="module")
def server(make_settings, encoder, index_dirs):
    s = Server(create_app(make_settings(admin_key=KEY, max_body_bytes=1 << 18), encoder=encoder))
    s.forbidden = [str(index_dirs[0].parent), str(REPO_ROOT)]
    yield s
    s.stop()


def _case(server: Server, method: str, target: str, headers: dict[str, str], body: bytes,
          chunked: bool = False) -> None:
    """Send one fuzzed request on the kept-alive connection; check its answer and the next."""
    server.cases += 1
    server.idle_check()
    conn = server.conn
    status, got, answer = conn.request(method, target, headers, body, chunked)
    check_answer(status, got, answer, server.forbidden)
    if got.get("connection", "").lower() == "close":  # allowed, when the server says so
        conn.close()
        server.conn = conn = Raw(server.port)
    assert server.good(conn) == server.cheap


@fuzz_settings(50)
@given(case=any_scan, chunked=st.booleans())
def test_scan_bodies_over_tcp(server, case, chunked):
    fmt, data = case
    _case(server, "POST", f"/localize?format={fmt}&verify=false",
          {"Content-Type": "application/octet-stream"}, data, chunked)


@fuzz_settings(40)
@given(form=st.one_of(st.tuples(CONTENT_TYPES, st.binary(max_size=200)), multipart(scan_bytes("pcd"))),
       route=st.sampled_from(["/localize", "/localize/batch"]), query=localize_query)
def test_content_types_forms_and_queries_over_tcp(server, form, route, query):
    ctype, body = form
    _case(server, "POST", f"{route}?{urlencode(query)}", {"Content-Type": ctype}, body)


@fuzz_settings(40)
@given(route=st.sampled_from(["/submaps/{}", "/submaps/{}/cloud", "/ui/{}", "/{}"]), value=path_value(),
       method=st.sampled_from(["GET", "GET", "POST", "HEAD", "OPTIONS", "DELETE"]),
       rid=st.one_of(st.none(), st.text(alphabet="abcXYZ019-_.:; ", max_size=70)))
def test_path_parameters_methods_and_request_ids_over_tcp(server, route, value, method, rid):
    _case(server, method, route.format(value), {"X-Request-ID": rid} if rid is not None else {}, b"")


def test_two_requests_on_one_keep_alive_connection_get_two_request_ids(server):
    conn = Raw(server.port)
    try:
        ids = [conn.request("GET", target)[1]["x-request-id"]
               for target in ("/health", "/health", "/submaps/999999", "/nope")]
        assert len(set(ids)) == 4, ids
        status, headers, body = conn.request("GET", "/submaps/999999", {"X-Request-ID": "client-7.a:b"})
        assert headers["x-request-id"] == json.loads(body)["request_id"] == "client-7.a:b"
        status, headers, body = conn.request("GET", "/submaps/999999", {"X-Request-ID": "bad id\"<>"})
        assert headers["x-request-id"] == json.loads(body)["request_id"] != "bad id\"<>"
        # the same well-formed id twice is the client's choice: kept both times
        twice = [conn.request("GET", "/health", {"X-Request-ID": "same"})[1]["x-request-id"] for _ in range(2)]
        assert twice == ["same", "same"]
    finally:
        conn.close()


def test_pipelined_requests_are_all_answered_in_order(server):
    """A bad request does not cost the requests queued behind it on the connection."""
    conn = Raw(server.port)
    try:
        conn.send("POST", "/localize?format=pcd", {"Content-Type": "application/octet-stream"},
                  b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA binary\n" + b"\0" * 12)
        conn.send("GET", "/submaps/123456789012345678901")
        conn.send("GET", "/submaps/1")
        assert [conn.read()[0] for _ in range(3)] == [422, 422, 200]
    finally:
        conn.close()


def test_a_body_cut_short_closes_only_that_connection(server):
    conn = Raw(server.port)
    conn.sock.sendall(b"POST /localize?format=kitti HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n"
                      b"Content-Type: application/octet-stream\r\n\r\n" + b"\0" * 100)
    conn.close()
    server.idle_check()
    assert server.good(server.conn) == server.cheap


def test_a_reload_during_traffic_loses_no_request(server, index_dirs):
    """4 clients post scans while the index is swapped back and forth: every request answered 200."""
    main, second, _ = index_dirs
    ids = {}
    with httpx.Client(base_url=server.url, timeout=60) as c:
        ids[main.name] = c.get("/index").json()["index_id"]
    stop = threading.Event()
    results: list[tuple[int, str]] = []

    def client(seed: int) -> None:
        body = oxford_bytes(rotate_z(place_cloud(seed % 8), 0.3 * seed))
        with httpx.Client(base_url=server.url, timeout=60) as c:
            while not stop.is_set():
                r = c.post("/localize", params={"format": "oxford", "verify": "false"}, content=body,
                           headers={"content-type": "application/octet-stream"})
                results.append((r.status_code, r.json().get("index_id", r.text)))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    reloads = []
    try:
        with httpx.Client(base_url=server.url, timeout=60, headers={"x-api-key": KEY}) as admin:
            for target in [second.name, main.name] * 2:
                mark = len(results)
                r = admin.post("/admin/reload", params={"index_dir": target})
                assert r.status_code == 200, r.text
                ids[target] = new_id = r.json()["index_id"]
                reloads.append(new_id)
                deadline = time.monotonic() + 30  # let traffic reach the new index before the next swap
                while not any(i == new_id for _, i in results[mark:]) and time.monotonic() < deadline:
                    time.sleep(0.02)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=120)
    assert len(reloads) == 4 and len(results) >= 4
    assert all(status == 200 for status, _ in results), [r for r in results if r[0] != 200][:5]
    assert {index_id for _, index_id in results} == set(ids.values())  # both indexes served
    server.idle_check()
    assert server.good(server.conn) == server.cheap  # back on the main index


def test_an_unexpected_error_answers_500_and_keeps_the_connection(server):
    """Left to Starlette, an unhandled exception made uvicorn close the connection after the 500."""
    from service.runtime import get_index

    def broken():
        raise RuntimeError("boom")

    app = server.server.config.app
    app.dependency_overrides[get_index] = broken
    server.idle_check()
    try:
        status, headers, body = server.conn.request("GET", "/submaps/1", {"X-Request-ID": "boom-1"})
    finally:
        app.dependency_overrides.clear()
    assert status == 500 and json.loads(body) == {
        "error": {"code": "internal", "message": "internal error (RuntimeError); see the server log"},
        "request_id": "boom-1"}
    assert server.good(server.conn) == server.cheap  # the same connection still serves
