"""/docs and /redoc work offline: every asset comes from the API itself, none from a CDN."""

from __future__ import annotations

import re
from urllib.parse import urljoin, urlparse

import httpx
import pytest


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_use_local_assets_only(api_url, page):
    r = httpx.get(api_url + page, timeout=10)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    html = r.text
    absolute = re.findall(r"""https?://[^\s"'<>)]+""", html)
    assert not absolute, f"{page} references external hosts: {absolute}"
    assets = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", html)
    assets += re.findall(r"""url:\s*['"]([^'"]+)['"]""", html)  # the spec Swagger UI loads
    assert assets, html
    for ref in assets:
        url = urljoin(api_url + page, ref)
        assert urlparse(url).netloc == urlparse(api_url).netloc, ref
        got = httpx.get(url, timeout=10)
        assert got.status_code == 200 and len(got.content) > 100, (ref, got.status_code)
    if page == "/docs":
        assert any(a.endswith("swagger-ui-bundle.js") for a in assets)
