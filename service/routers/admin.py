"""``POST /admin/reload``: swap in a rebuilt index behind an API key.

:func:`service.app.create_app` includes this router only when ``admin_key`` is configured;
without a key the route does not exist (404, and absent from the OpenAPI document).
"""

from __future__ import annotations

import hmac
import logging
from pathlib import Path

from fastapi import APIRouter, Depends, Header, Query

from service.errors import NotFoundError, NotReadyError, UnauthorizedError
from service.routers.common import ERRORS
from service.runtime import RuntimeDep, SettingsDep, open_index
from service.schemas import Reloaded

log = logging.getLogger("rpr.service")

router = APIRouter()


def require_admin_key(settings: SettingsDep, x_api_key: str | None = Header(None)) -> None:
    """401 unless the X-API-Key header matches the configured key (compared in constant time)."""
    key = settings.admin_key
    expected = key.get_secret_value().encode() if key is not None else None
    if expected is None or x_api_key is None or not hmac.compare_digest(x_api_key.encode(), expected):
        raise UnauthorizedError("a valid X-API-Key header is required for /admin/reload")


@router.post("/admin/reload", response_model=Reloaded, responses=ERRORS,
             dependencies=[Depends(require_admin_key)],
             summary="Swap in a rebuilt index (requests in flight finish on the old one)")
async def reload(rt: RuntimeDep, settings: SettingsDep,
                 index_dir: str | None = Query(None, description="default: the configured folder")
                 ) -> Reloaded:
    rt.require_ready()
    async with rt.reload_lock:  # one reload at a time
        folder = Path(index_dir) if index_dir else settings.index_dir
        if not folder.is_dir():
            raise NotFoundError(f"index folder {folder} does not exist")
        new = await rt.run(open_index, folder, rt.encoder)  # raises, and keeps the old, on mismatch
        if not rt.ready:  # the service began to stop while the new index was being opened
            new.close()
            raise NotReadyError("the service is shutting down; the index was not reloaded")
        count = int(new.info()["count"])
        old = rt.swap_index(new)  # closed once the last request using it has answered
    assert old is not None  # ready was checked above, with no await since
    log.info("index reloaded", extra={"previous_index_id": old.index_id, "index_id": new.index_id,
                                      "index_dir": str(folder)})
    return Reloaded(previous_index_id=old.index_id, index_id=new.index_id, count=count)
