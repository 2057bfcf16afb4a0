"""The dashboard: its page at `/`, its scripts and styles under `/dashboard/`, all shipped in
the package (nothing from a CDN)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

PAGE_DIR = Path(__file__).resolve().parent.parent / "dashboard"
ASSETS = "/dashboard"

router = APIRouter(tags=["dashboard"])


@router.get("/", response_class=FileResponse, include_in_schema=False)
def page() -> FileResponse:
    return FileResponse(PAGE_DIR / "index.html", media_type="text/html")


def mount_assets(app: FastAPI) -> None:
    app.mount(ASSETS, StaticFiles(directory=PAGE_DIR), name="dashboard")
