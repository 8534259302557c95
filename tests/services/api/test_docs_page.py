"""The API contract page works on a network without internet: /docs loads Swagger UI from the
service itself (vendored by scripts/vendor_static.sh), nothing from another origin."""

from __future__ import annotations

import re
from pathlib import Path

from tests.support.api import Api


def test_docs_reference_only_same_origin_urls_that_answer(api: Api, vendored_static: Path) -> None:
    page = api.client.get("/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    urls = re.findall(r'(?:src|href)="([^"]+)"', page.text) + re.findall(
        r"url: '([^']+)'", page.text
    )
    assert len(urls) == 4, page.text  # stylesheet, icon, script, the OpenAPI document
    assert not re.search(r"https?://|//[a-z]", page.text), "a URL of another origin"
    for url in urls:
        assert url.startswith("/") and not url.startswith("//"), url
        response = api.client.get(url)
        assert response.status_code == 200 and response.content, url
    assert '"validatorUrl": null' in page.text  # no badge fetched from the public validator
    assert api.client.get("/redoc").status_code == 404
