"""``GET /health``, ``GET /ready`` and ``GET /metrics``: for probes and scrapers."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from service.runtime import MetricsDep, RuntimeDep
from service.schemas import Health, Ready

router = APIRouter()


@router.get("/health", response_model=Health)
async def health() -> Health:
    return Health(status="ok")


@router.get("/ready", response_model=Ready, responses={503: {"model": Ready}})
async def ready(rt: RuntimeDep) -> JSONResponse:
    index = rt.index
    body = Ready(ready=rt.ready, encoder=rt.encoder is not None, index=index is not None,
                 weights_digest=getattr(rt.encoder, "weights_digest", None),
                 weights_source=rt.weights_source,
                 index_id=getattr(index, "index_id", None))
    return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)


@router.get("/metrics", include_in_schema=False)
async def metrics(m: MetricsDep) -> Response:
    return Response(m.render(), media_type=m.content_type)
