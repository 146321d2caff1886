"""``GET /``: the page that localizes a photo and draws the answer on the scene's map.

Static HTML, CSS and plain JavaScript shipped in the package (``service/web``, served under
``/web``); the page calls the public API like any client (``/v1/model``, ``/v1/model/map``,
``/v1/model/samples/{name}``, ``/v1/localize``) and fetches nothing from outside.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
ASSETS_URL = "/web"
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; connect-src 'self'; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
"""Only this server's own scripts, styles, images and API: the browser refuses anything else."""

router = APIRouter()


@router.get("/", include_in_schema=False)
async def index() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html", headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY})


def mount_assets(app: FastAPI) -> None:
    """Serve the page's CSS and JavaScript under ``/web``."""
    app.mount(ASSETS_URL, StaticFiles(directory=WEB_DIR), name="web")
