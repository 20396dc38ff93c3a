"""The FastAPI application: ``create_app(settings)`` wires the runtime, the lifespan and the routers.

The encoder and the index are loaded once, in the lifespan (:meth:`Runtime.start`); a missing
or mismatched index stops start-up with an error that names the file. The routes live in
:mod:`service.routers`, one module per area, and take the runtime's parts through the
dependencies of :mod:`service.runtime` (override them with ``app.dependency_overrides``).
Each request leases the current index at its start, so an admin reload swaps it atomically
while requests in flight finish on the old one, which is closed after the last of them.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from service.handlers import add_exception_handlers
from service.live import LiveMetrics
from service.metrics import Metrics
from service.middleware import RequestContext
from service.routers import admin, dashboard, health, localize, submaps, ui
from service.runtime import Runtime
from service.runtime import load_encoder as _load_encoder  # looked up at start: tests replace it
from service.settings import ServiceSettings

__all__ = ["create_app"]


def create_app(settings: ServiceSettings, *, encoder: Any = None, replica: str | None = None) -> FastAPI:
    """Build the application.

    Args:
        settings: validated settings; paths are checked when the lifespan starts.
        encoder: an already loaded ``Encoder`` to use instead of loading ``settings.weights``
            (tests and the benchmark share one this way).
        replica: which replica this is ("i/N", under ``rpr-serve --replicas``), for ``/ready``.

    Returns:
        The FastAPI app; run it with uvicorn, or ``with TestClient(app)`` so the lifespan runs.
        Its runtime is ``app.state.runtime``.
    """
    rt = Runtime(settings=settings, metrics=Metrics(), replica=replica)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await rt.start(encoder, load=_load_encoder)
        try:
            yield
        finally:
            await rt.stop()

    app = FastAPI(title="rpr", version=_version(), lifespan=lifespan,
                  description="Rotation-invariant LiDAR place recognition: post a scan, get where it was taken.")
    app.state.runtime = rt
    app.state.live_metrics = LiveMetrics(rt.metrics)
    app.add_middleware(RequestContext, metrics=rt.metrics)
    if settings.cors_origins:  # none by default: a browser on another origin is refused
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST"], max_age=600,
                           allow_headers=["content-type", "x-request-id", "if-none-match"],
                           expose_headers=["etag", "x-request-id"])
    add_exception_handlers(app)
    app.include_router(localize.router)
    app.include_router(dashboard.router)  # the map listed and paged, entry clouds, live metrics
    app.include_router(submaps.router)
    app.include_router(ui.router)
    app.include_router(health.router)
    if settings.admin_key is not None:  # without a configured key the admin route does not exist
        app.include_router(admin.router)
    return app


def _version() -> str:
    import model

    return model.__version__
