"""Exception handlers: every error, expected or not, answers with the one error body."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.errors import RprError
from service.errors import NotReadyError, OverloadedError, error_body, status_for
from service.logs import request_id_var
from service.runtime import get_runtime

log = logging.getLogger("rpr.service")


def _error(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message, request_id_var.get()), status_code=status,
                        headers=headers)


async def _rpr(request: Request, exc: RprError) -> JSONResponse:
    status = status_for(exc)
    headers = None
    if isinstance(exc, OverloadedError | NotReadyError):
        rt = get_runtime(request)
        headers = {"Retry-After": str(rt.settings.retry_after_s)}
        if isinstance(exc, OverloadedError):
            rt.metrics.rejected.inc()
    if status >= 500 and not isinstance(exc, OverloadedError | NotReadyError):
        log.error("request failed: %s", exc, extra={"code": exc.code})
    else:
        log.info("refused: %s", exc, extra={"code": exc.code, "status": status})
    return _error(status, exc.code, str(exc), headers)


async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
    parts = [f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']} (found {e.get('input')!r})"
             for e in exc.errors()]
    return _error(422, "invalid_parameters", "; ".join(parts))


async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
    return _error(exc.status_code, code, str(exc.detail), getattr(exc, "headers", None))


async def _crash(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error")
    return _error(500, "internal", f"internal error ({type(exc).__name__}); see the server log")


def add_exception_handlers(app: FastAPI) -> None:
    """Our errors get their status and code; invalid parameters 422; anything else 500."""
    app.exception_handler(RprError)(_rpr)
    app.exception_handler(RequestValidationError)(_invalid)
    app.exception_handler(StarletteHTTPException)(_http)
    app.exception_handler(Exception)(_crash)
