"""``GET /ui``: the map page, served from the package (``service/ui/``: plain HTML, JS and CSS).

Nothing is fetched from elsewhere at run time (the machines that run the service often have no
internet): the page is three hand-written files and draws with a canvas. ``GET /`` redirects
to it.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from service.errors import NotFoundError

router = APIRouter(include_in_schema=False)

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
# The page's own files only: a name is looked up here, never joined onto a path.
ASSETS = {p.name: p for p in UI_DIR.iterdir() if p.suffix in _TYPES} if UI_DIR.is_dir() else {}


def _file(name: str) -> FileResponse:
    path = ASSETS.get(name)
    if path is None:
        raise NotFoundError(f"no file {name!r} in the map page's assets; expected one of {sorted(ASSETS)}")
    # FileResponse sends ETag and Last-Modified; no-cache makes the browser revalidate each load
    return FileResponse(path, media_type=_TYPES[path.suffix], headers={"Cache-Control": "no-cache"})


@router.get("/")
async def root() -> RedirectResponse:
    return RedirectResponse("/ui", status_code=307)


@router.get("/ui")
async def page() -> FileResponse:
    return _file("index.html")


@router.get("/ui/{name}")
async def asset(name: str) -> FileResponse:
    return _file(name)
