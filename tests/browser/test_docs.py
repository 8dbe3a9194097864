"""GET /docs in chromium: Swagger UI from the vendored files renders every operation, with no request
leaving the server and nothing refused by the page's Content-Security-Policy."""

from __future__ import annotations

import numpy as np
import pytest

from services.api.memory_backend import MemoryBackend
from tests.browser.conftest import BrowserPage
from tests.browser.helpers import serve_backend

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def test_docs_render_offline_from_vendored_files(browser: BrowserPage) -> None:
    backend = MemoryBackend()
    backend.add_map("m", np.zeros((4, 4), np.float32))
    with serve_backend(backend) as served:
        browser.page.goto(f"{served.base_url}/docs")
        # Every route of the API as an operation block (27 today).
        browser.wait("() => document.querySelectorAll('.opblock').length > 20", 60.0)
        title = browser.page.locator(".info .title").inner_text()
        assert "sonarmap" in title
        assert browser.page.locator(".opblock-summary-path", has_text="/v1/maps/{map_id}/grid").count() >= 1
    assert browser.requests and browser.non_loopback() == [], browser.non_loopback()
    assert not browser.page_errors, browser.page_errors
    assert not browser.console_errors, browser.console_errors
