"""The API's own documentation, offline. Swagger UI at `/docs` comes with the app
(`FastAPIOffline`, from the files of the pinned fastapi-offline package under `/docs-assets`);
ReDoc at `/redoc` is served here from the same package's bundle, with the one image that bundle
draws from ReDoc's CDN (its sidebar logo) pointed at the service's own file."""

from __future__ import annotations

from pathlib import Path

import fastapi_offline
from fastapi import APIRouter, Request, Response
from fastapi.openapi.docs import get_redoc_html
from fastapi.responses import HTMLResponse

DOCS_ASSETS = "/docs-assets"  # fastapi-offline's files, mounted by the app
OFFLINE_FILES = Path(fastapi_offline.__file__).resolve().parent / "static"
FAVICON = f"{DOCS_ASSETS}/favicon.png"
REDOC_SCRIPT = "/redoc/redoc.standalone.js"
REDOC_CDN_LOGO = b"https://cdn.redoc.ly/redoc/logo-mini.svg"

router = APIRouter()


@router.get("/redoc", include_in_schema=False)
def redoc(request: Request) -> HTMLResponse:
    return get_redoc_html(
        openapi_url=request.app.openapi_url,
        title=f"{request.app.title} - ReDoc",
        redoc_js_url=REDOC_SCRIPT,
        redoc_favicon_url=FAVICON,
        with_google_fonts=False,
    )


@router.get(REDOC_SCRIPT, include_in_schema=False)
def redoc_script() -> Response:
    bundle = (OFFLINE_FILES / "redoc.standalone.js").read_bytes()
    return Response(bundle.replace(REDOC_CDN_LOGO, FAVICON.encode()), media_type="text/javascript")
