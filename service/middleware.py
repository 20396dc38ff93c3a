"""Request context for every HTTP request: request id, access log, request metrics, last-resort 500."""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any

from service.errors import error_body
from service.logs import request_id_var
from service.metrics import Metrics

access_log = logging.getLogger("rpr.access")
log = logging.getLogger("rpr.service")

# What a client may send as X-Request-ID: short, and safe to echo in headers, JSON and logs.
REQUEST_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:-]{0,63}")


def new_request_id() -> str:
    """A fresh, random request id (128 bits: unique for every practical purpose)."""
    return uuid.uuid4().hex


def request_id_from(headers: list[tuple[bytes, bytes]]) -> str:
    """The client's X-Request-ID when there is exactly one and it is well formed; else a new id."""
    given = [v for k, v in headers if k.lower() == b"x-request-id"]
    if len(given) == 1:
        value = given[0].decode("latin-1")
        if REQUEST_ID.fullmatch(value):
            return value
    return new_request_id()


class RequestContext:
    """Pure ASGI middleware: request id, access log, request metrics by route template.

    It also answers any exception that escapes the routes and their handlers with the one error
    body (and the request id) itself: left to Starlette, such an error would be answered outside
    the request's context, and uvicorn would then close the connection, taking any other
    requests the client had pipelined on it.
    """

    def __init__(self, app: Any, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        rid = request_id_from(scope["headers"])
        token = request_id_var.set(rid)
        status = 500
        started = False
        start = time.perf_counter()

        async def send_with_id(message):
            nonlocal status, started
            if message["type"] == "http.response.start":
                started = True
                status = message["status"]
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
                message = {**message, "headers": headers + [(b"x-request-id", rid.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception as exc:
            log.exception("unhandled error")
            if started:  # half an answer is out: nothing sound can follow on this connection
                raise
            body = json.dumps(error_body("internal", f"internal error ({type(exc).__name__}); "
                                         "see the server log", rid)).encode()
            await send_with_id({"type": "http.response.start", "status": 500,
                                "headers": [(b"content-type", b"application/json"),
                                            (b"content-length", str(len(body)).encode())]})
            await send_with_id({"type": "http.response.body", "body": body})
        finally:
            seconds = time.perf_counter() - start
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(route, scope["method"], str(status)).inc()
            self.metrics.latency.labels(route).observe(seconds)
            access_log.info("%s %s %d %.1f ms", scope["method"], scope["path"], status, seconds * 1e3,
                            extra={"route": route, "status": status, "ms": round(seconds * 1e3, 2),
                                   "request_id": rid})
            request_id_var.reset(token)
