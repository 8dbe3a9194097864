"""The viewer's static files: vendored Leaflet pinned by sha256, served with ETags and a CSP, packaged."""

from __future__ import annotations

import fnmatch
import hashlib
import re
import tomllib
from pathlib import Path

import numpy as np

from services.api.app import ApiSettings, create_app
from services.api.memory_backend import MemoryBackend
from services.api.routes_viewer import CSP
from tests.asgi import open_client

ROOT = Path(__file__).resolve().parents[2]
VIEWER = ROOT / "services" / "api" / "viewer"
# leaflet@1.9.4 from the npm registry (tarball sha512 nxS1ynzJOmOlHp+iL3FyWqK89GtNL8U8rvlMOsQdTTssxZwCXh8N2NB3GDQOL+YR3X
# nWyZAxwQixURb+FA74PA==), package/dist/* and package/LICENSE, unchanged.
LEAFLET_SHA256 = {
    "leaflet.js": "db49d009c841f5ca34a888c96511ae936fd9f5533e90d8b2c4d57596f4e5641a",
    "leaflet.css": "a7837102824184820dfa198d1ebcd109ff6d0ff9a2672a074b9a1b4d147d04c6",
    "LICENSE": "53e8dc25862014e4324741ca18fbe3611e11d42ef69f59f86ea8c5389647d4cb",
    "images/layers-2x.png": "066daca850d8ffbef007af00b06eac0015728dee279c51f3cb6c716df7c42edf",
    "images/layers.png": "1dbbe9d028e292f36fcba8f8b3a28d5e8932754fc2215b9ac69e4cdecf5107c6",
    "images/marker-icon-2x.png": "00179c4c1ee830d3a108412ae0d294f55776cfeb085c60129a39aa6fc4ae2528",
    "images/marker-icon.png": "574c3a5cca85f4114085b6841596d62f00d7c892c7b03f28cbfa301deb1dc437",
    "images/marker-shadow.png": "264f5c640339f042dd729062cfc04c17f8ea0f29882b538e3848ed8f10edb4da",
}

# swagger-ui-dist@5.36.0 from the npm registry (tarball sha512 Lt6/Kb0gXmLdiabLhvso4VdJP9V7qJWB0zh0gzeXUV3+CMOTzMm
# vpJRSXN7EAjfwixwmoi9ezDbLHiexC7lA9A==): the files /docs needs, with their licence notices, unchanged.
SWAGGER_UI_SHA256 = {
    "swagger-ui-bundle.js": "b164c5a22535e40dae08c00271674a67e437ec195098c55fcedf8ffac7ac3c88",
    "swagger-ui.css": "7eb9f5a125e4bc9b3f0b71869b66d1a3d7c501f972f53d44ef91c2ae6c5bda5e",
    "swagger-ui-bundle.js.LICENSE.txt": "37eb6e7e59aed57b2c1acf076574b818ea07b74265717e0bd67b59e0baf9abbb",
    "favicon-32x32.png": "3ed612f41e050ca5e7000cad6f1cbe7e7da39f65fca99c02e99e6591056e5837",
    "LICENSE": "cfc7749b96f63bd31c3c42b5c471bf756814053e847c10f3eb003417bc523d30",
    "NOTICE": "0d20d1adef18aee3f40dd258172155521ce702ac445cb5f7b7d60ed32dad2fb2",
}


def app() -> object:
    backend = MemoryBackend()
    backend.add_map("m", np.zeros((4, 4), np.float32))
    return create_app(ApiSettings(), backend)


def test_vendored_leaflet_is_pinned() -> None:
    vendor = VIEWER / "vendor" / "leaflet"
    files = {p.relative_to(vendor).as_posix() for p in vendor.rglob("*") if p.is_file()}
    assert files == set(LEAFLET_SHA256)
    for name, digest in LEAFLET_SHA256.items():
        assert hashlib.sha256((vendor / name).read_bytes()).hexdigest() == digest, name
    assert (vendor / "LICENSE").read_text().startswith("BSD 2-Clause License")
    assert b'version="1.9.4"' in (vendor / "leaflet.js").read_bytes()


def test_vendored_swagger_ui_is_pinned_and_served() -> None:
    vendor = VIEWER / "vendor" / "swagger-ui"
    assert {p.name for p in vendor.iterdir() if p.is_file()} == set(SWAGGER_UI_SHA256)
    for name, digest in SWAGGER_UI_SHA256.items():
        assert hashlib.sha256((vendor / name).read_bytes()).hexdigest() == digest, name
    with open_client(app()) as client:
        docs = client.get("/docs")
        assert docs.status_code == 200 and docs.headers["content-type"].startswith("text/html")
        assert docs.headers["content-security-policy"] == CSP
        refs = re.findall(r'(?:src|href)="([^"]+)"', docs.text)
        assert refs and all(r.startswith("viewer/") for r in refs), refs
        for ref in refs:
            assert client.get(f"/{ref}").status_code == 200, ref


def test_page_and_files_are_served_with_etag_and_csp() -> None:
    with open_client(app()) as client:
        page = client.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert page.headers["content-security-policy"] == CSP and "default-src 'self'" in CSP
        again = client.get("/", headers={"If-None-Match": page.headers["etag"]})
        assert again.status_code == 304 and again.content == b""
        for name, digest in LEAFLET_SHA256.items():
            got = client.get(f"/viewer/vendor/leaflet/{name}")
            assert got.status_code == 200 and hashlib.sha256(got.content).hexdigest() == digest, name
        js = client.get("/viewer/viewer.js")
        assert js.headers["content-type"].startswith("text/javascript")
        assert client.get("/viewer/viewer.js", headers={"If-None-Match": js.headers["etag"]}).status_code == 304
        for bad in ("/viewer/nope.js", "/viewer/../routes_viewer.py", "/viewer/__init__.py", "/viewer/vendor",
                    "/viewer/%2e%2e/app.py"):
            got = client.get(bad)
            assert got.status_code in (404, 422), bad
            assert got.headers["content-type"].startswith("application/problem+json"), bad


def test_every_reference_of_the_page_resolves_to_a_served_file() -> None:
    """index.html's scripts and styles, the modules' imports and the CSS images: all on this origin."""
    html = (VIEWER / "index.html").read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs and all(not re.match(r"^[a-z]+://", r) for r in refs), refs
    wanted = {r.removeprefix("viewer/") for r in refs if r.startswith("viewer/")}
    for js in VIEWER.glob("*.js"):
        wanted |= set(re.findall(r"from '\./([^']+)'", js.read_text()))
        assert not re.search(r"[\"'`](?:https?|wss?)://", js.read_text()), f"{js.name} names an absolute address"
    css = (VIEWER / "vendor" / "leaflet" / "leaflet.css").read_text()
    wanted |= {f"vendor/leaflet/{u}" for u in re.findall(r"url\((images/[^)]+)\)", css)}
    with open_client(app()) as client:
        for path in sorted(wanted):
            assert client.get(f"/viewer/{path}").status_code == 200, path


def test_package_data_patterns_cover_every_viewer_file() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["services.api.viewer"]
    files = [p.relative_to(VIEWER).as_posix() for p in VIEWER.rglob("*")
             if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".py"]
    missing = [f for f in files if not any(fnmatch.fnmatch(f, pat) and f.count("/") == pat.count("/")
                                           for pat in patterns)]
    assert files and not missing, missing
