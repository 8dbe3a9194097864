"""The operator's map viewer: static files served by the api at ``/`` (routes_viewer.py).

No build step and no CDN: ``index.html`` loads the vendored Leaflet 1.9.4 (``vendor/leaflet/``, BSD-2,
its LICENSE beside it) and the viewer's own ES modules. Everything the page fetches is relative to
its own address, so the viewer works behind a path prefix and offline.
"""

from __future__ import annotations

from importlib.resources import files
from importlib.resources.abc import Traversable


def asset_root() -> Traversable:
    """The package's directory of static files (works from a wheel as from a source tree)."""
    return files(__name__)
