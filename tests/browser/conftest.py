"""Fixtures of the browser tests: Debian's chromium driven by playwright, one fresh profile per test.

The browser is never downloaded (playwright's own download is not reachable): /usr/bin/chromium from the
Debian package, which .ci/run installs. Without it these tests fail with that message, never skip.
"""

from __future__ import annotations

import base64
import json
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1200, "height": 800}
LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}
_DIFF_JS = """async ([a, b]) => {
  const load = async (b64) => {
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    const bitmap = await createImageBitmap(new Blob([bytes], { type: 'image/png' }));
    const canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
    const ctx = canvas.getContext('2d');
    ctx.drawImage(bitmap, 0, 0);
    return ctx.getImageData(0, 0, bitmap.width, bitmap.height);
  };
  const [ia, ib] = [await load(a), await load(b)];
  if (ia.width !== ib.width || ia.height !== ib.height) throw new Error('screenshots differ in size');
  let box = null;
  for (let y = 0; y < ia.height; y++) {
    for (let x = 0; x < ia.width; x++) {
      const i = 4 * (y * ia.width + x);
      if (ia.data[i] !== ib.data[i] || ia.data[i + 1] !== ib.data[i + 1] || ia.data[i + 2] !== ib.data[i + 2]) {
        box = box ? [Math.min(box[0], x), Math.min(box[1], y), Math.max(box[2], x), Math.max(box[3], y)] : [x, y, x, y];
      }
    }
  }
  return box;
}"""


@pytest.fixture(scope="session")
def playwright_driver() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: the browser tests need Debian's chromium "
                    "(apt-get install -y chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is missing: install the test extra (pip install -e '.[test]')")
    driver = sync_playwright().start()
    try:
        yield driver
    finally:
        driver.stop()


@dataclass
class BrowserPage:
    """A page in a fresh chromium profile that records every request, console error and page error."""

    page: Any
    tmp: Path
    requests: list[Any] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)

    def open_viewer(self, base_url: str, *, key: str | None = None, **params: object) -> None:
        query = urllib.parse.urlencode({k: str(v) for k, v in params.items()})
        self.page.goto(f"{base_url}/{'?' + query if query else ''}{'#key=' + key if key else ''}")
        self.wait("() => Boolean(window.sonarmapViewer)", 30.0)
        self.js("() => window.sonarmapViewer.ready")

    def js(self, expression: str, arg: Any = None) -> Any:
        """Evaluate a function expression in the page (functions, not strings: the viewer's CSP forbids eval)."""
        return self.page.evaluate(expression, arg)

    def wait(self, predicate: str, timeout_s: float, arg: Any = None) -> None:
        self.page.wait_for_function(predicate, arg=arg, timeout=timeout_s * 1000.0, polling=100)

    def screenshot(self, name: str) -> Path:
        path = self.tmp / f"{name}.png"
        self.page.screenshot(path=str(path))
        return path

    def map_box(self) -> dict[str, float]:
        box = self.page.locator("#map").bounding_box()
        assert box is not None
        return dict(box)

    def changed_box(self, png_a: bytes, png_b: bytes) -> list[int] | None:
        """[x0, y0, x1, y1] (inclusive) of the pixels that differ between two screenshots, None if none do.

        Decoded by the browser in a blank page of its own, so no Python image library is needed.
        """
        helper = self.page.context.new_page()
        try:
            box: list[int] | None = helper.evaluate(_DIFF_JS, [base64.b64encode(png_a).decode(),
                                                               base64.b64encode(png_b).decode()])
            return box
        finally:
            helper.close()

    def non_loopback(self) -> list[str]:
        """URLs of requests that went to any host but the loopback (data: and about: are no requests)."""
        out = []
        for request in self.requests:
            url = urllib.parse.urlsplit(request.url)
            if url.scheme in ("data", "about", "blob"):
                continue
            if url.scheme not in ("http", "https") or url.hostname not in LOOPBACK:
                out.append(request.url)
        return out


@pytest.fixture
def browser(playwright_driver: Any, tmp_path: Path) -> Iterator[BrowserPage]:
    context = playwright_driver.chromium.launch_persistent_context(
        str(tmp_path / "chromium-profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
        viewport=VIEWPORT)
    context.set_default_timeout(20_000)
    try:
        page = context.pages[0] if context.pages else context.new_page()
        bp = BrowserPage(page, tmp_path)
        context.on("request", bp.requests.append)
        page.on("console", lambda m: bp.console_errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: bp.page_errors.append(str(e)))
        yield bp
    finally:
        context.close()


def dumps(value: Any) -> str:
    return json.dumps(value, indent=1, default=str)[:4000]
