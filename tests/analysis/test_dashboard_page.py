"""The dashboard page and the API's own docs come whole from the service: every file a page
names is served, and none names another origin (tests/browser loads them in Chromium)."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.analysis.routes.dashboard import ASSETS, PAGE_DIR
from services.analysis.routes.docs import DOCS_ASSETS, REDOC_CDN_LOGO, REDOC_SCRIPT
from services.core.settings import Settings

# src="...", href="...", import ... from "...", import("..."), url(...)
REFERENCE = re.compile(
    r"""(?:src|href)=["']([^"']+)["']|from\s+["']([^"']+)["']|import\(\s*["']([^"']+)["']"""
    r"""|url\(\s*["']?([^"')]+)["']?\s*\)"""
)
# a URL with a host; XML namespace names (the SVG one) are names, never fetched
OTHER_ORIGIN = re.compile(r"""["'(]\s*(?:https?:)?//(?!www\.w3\.org/)""")


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as client:
        yield client


def references(text: str) -> set[str]:
    return {next(g for g in found.groups() if g) for found in REFERENCE.finditer(text)}


def test_the_page_is_served_at_the_root(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert page.text == (PAGE_DIR / "index.html").read_text()


def test_every_file_the_page_names_is_served_and_none_is_from_elsewhere(client):
    shipped = sorted(PAGE_DIR.iterdir())
    assert shipped, "the package ships no dashboard"
    for path in shipped:
        text = path.read_text()
        assert not OTHER_ORIGIN.search(text), f"{path.name} names another origin"
        for reference in references(text):
            if reference.startswith(("data:", "#", "/live", "/docs", "/redoc")):
                continue
            if not reference.startswith("/"):
                reference = f"{ASSETS}/{reference.removeprefix('./')}"
            if "${" in reference:  # a template literal's URL, built at run time
                continue
            answer = client.get(reference)
            assert answer.status_code == 200, (path.name, reference)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_the_api_docs_load_their_files_from_the_service(client, page):
    html = client.get(page)
    assert html.status_code == 200
    named = references(html.text)
    assert named, html.text
    for reference in named:
        assert reference.startswith((DOCS_ASSETS, REDOC_SCRIPT, "/openapi.json")), reference
        assert client.get(reference).status_code == 200, reference
    assert not OTHER_ORIGIN.search(html.text.replace("'//'", "")), html.text


def test_redoc_s_bundle_draws_its_logo_from_the_service(client):
    bundle = client.get(REDOC_SCRIPT)
    assert bundle.status_code == 200
    assert bundle.headers["content-type"].startswith("text/javascript")
    assert REDOC_CDN_LOGO not in bundle.content and b"cdn.redoc.ly/redoc/" not in bundle.content
    assert b'src:"/docs-assets/favicon.png"' in bundle.content
