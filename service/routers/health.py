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


def weights_name(source: str | None, digest: str | None) -> str | None:
    """How the answers name the weights: seeded weights by their seed, a checkpoint by its digest.

    A checkpoint's path is the server's business; its digest is what a client can compare.
    """
    if source is None:
        return None
    if source.startswith("seeded-init"):
        return source
    return f"sha256:{digest}" if digest else "checkpoint"


@router.get("/ready", response_model=Ready, responses={503: {"model": Ready}})
async def ready(rt: RuntimeDep) -> JSONResponse:
    index = rt.index
    digest = getattr(rt.encoder, "weights_digest", None)
    body = Ready(ready=rt.ready, encoder=rt.encoder is not None, index=index is not None,
                 weights_digest=digest, weights_source=weights_name(rt.weights_source, digest),
                 index_id=getattr(index, "index_id", None), replica=rt.replica,
                 index_on_disk=rt.index_on_disk)
    return JSONResponse(body.model_dump(), status_code=200 if body.ready else 503)


@router.get("/metrics", include_in_schema=False)
async def metrics(m: MetricsDep) -> Response:
    return Response(m.render(), media_type=m.content_type)
