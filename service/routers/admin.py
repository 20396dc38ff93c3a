"""``POST /admin/reload``: swap in a rebuilt index behind an API key.

:func:`service.app.create_app` includes this router only when ``admin_key`` is configured;
without a key the route does not exist (404, and absent from the OpenAPI document). A reload
opens only folders under ``reload_root`` (default: the folder holding ``index_dir``), so a
leaked key cannot make the service open arbitrary files.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
from pathlib import Path

from fastapi import APIRouter, Depends, Header, Query

from model.errors import RprError
from service.errors import (
    BadRequestError,
    ForbiddenError,
    NotFoundError,
    NotReadyError,
    UnauthorizedError,
)
from service.routers.common import ERRORS
from service.runtime import RuntimeDep, SettingsDep, open_index
from service.schemas import Reloaded
from service.settings import ServiceSettings

log = logging.getLogger("rpr.service")

router = APIRouter()


def require_admin_key(settings: SettingsDep, x_api_key: str | None = Header(None)) -> None:
    """401 unless the X-API-Key header matches the configured key.

    Both sides are hashed first, so the comparison takes the same time whatever the key's
    length and content (hmac.compare_digest alone still reveals a length mismatch).
    """
    key = settings.admin_key
    if key is None or x_api_key is None or not hmac.compare_digest(
            hashlib.sha256(x_api_key.encode("utf-8", "surrogateescape")).digest(),
            hashlib.sha256(key.get_secret_value().encode()).digest()):
        raise UnauthorizedError("a valid X-API-Key header is required for /admin/reload")


def reload_root(settings: ServiceSettings) -> Path:
    """The folder a reload may open indexes under (symbolic links resolved)."""
    return Path(os.path.realpath(settings.reload_root or settings.index_dir.absolute().parent))


def reload_folder(settings: ServiceSettings, index_dir: str | None) -> Path:
    """The folder a reload asked for: the configured one, or one under the reload root.

    A relative ``index_dir`` is taken relative to the reload root.

    Raises:
        BadRequestError: a name no folder can have.
        ForbiddenError: a folder outside the reload root (after resolving links and ``..``).
        NotFoundError: no such folder.
    """
    if not index_dir:
        folder = settings.index_dir
        shown = "the configured index folder"
    else:
        if "\x00" in index_dir or len(index_dir) > 1024:
            raise BadRequestError("index_dir must be a folder name of at most 1024 characters without NUL")
        root = reload_root(settings)
        folder = Path(os.path.realpath(root / index_dir))  # an absolute index_dir replaces root
        configured = Path(os.path.realpath(settings.index_dir))
        if folder != configured and not folder.is_relative_to(root):
            raise ForbiddenError(f"index_dir {index_dir!r} is outside the folder reloads may open "
                                 f"(the reload_root setting, RPR_RELOAD_ROOT); expected a folder under it")
        shown = f"index folder {index_dir!r}"
    if not folder.is_dir():
        raise NotFoundError(f"{shown} does not exist")
    return folder


@router.post("/admin/reload", response_model=Reloaded, responses=ERRORS,
             dependencies=[Depends(require_admin_key)],
             summary="Swap in a rebuilt index (requests in flight finish on the old one)")
async def reload(rt: RuntimeDep, settings: SettingsDep,
                 index_dir: str | None = Query(None, description="a folder under reload_root, "
                                               "absolute or relative to it; default: the configured folder")
                 ) -> Reloaded:
    rt.require_ready()
    async with rt.reload_lock:  # one reload at a time
        folder = reload_folder(settings, index_dir)
        try:  # raises, and keeps the old index, on a mismatch or a broken folder
            new = await rt.run(open_index, folder, rt.encoder)
        except RprError as exc:  # name the folder as the client did, not by its server path
            raise type(exc)(str(exc).replace(str(folder), index_dir or "the configured index folder")) from None
        if not rt.ready:  # the service began to stop while the new index was being opened
            new.close()
            raise NotReadyError("the service is shutting down; the index was not reloaded")
        count = int(new.info()["count"])
        old = rt.swap_index(new)  # closed once the last request using it has answered
    assert old is not None  # ready was checked above, with no await since
    log.info("index reloaded", extra={"previous_index_id": old.index_id, "index_id": new.index_id,
                                      "index_dir": str(folder)})
    return Reloaded(previous_index_id=old.index_id, index_id=new.index_id, count=count)
