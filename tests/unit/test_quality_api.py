"""Ground-truth decoding and POST /v1/maps/{map_id}/quality against a real map."""

from __future__ import annotations

import io
from collections.abc import Iterator

import numpy as np
import pytest

from services.api.app import ApiSettings, create_app
from services.api.backend import Region
from services.api.memory_backend import MemoryBackend
from services.api.render import encode_png_grey, render_pgm
from services.runtime.errors import BadRequestError
from services.quality.truth_io import decode_npy, decode_pgm, decode_png
from tests.asgi import SyncClient, open_client

TRUTH = np.full((40, 30), -1, np.int8)
TRUTH[10, :] = 1
TRUTH[11:, :] = 0


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _truth_log_odds() -> np.ndarray:
    lo = np.zeros(TRUTH.shape, np.float32)
    lo[TRUTH == 1] = 5.0
    lo[TRUTH == 0] = -5.0
    return lo


def test_decoders_agree() -> None:
    assert np.array_equal(decode_npy(_npy(TRUTH)), TRUTH)
    region = Region("m", _truth_log_odds(), 0.0, 0.0, 0.1, 1)
    assert np.array_equal(decode_pgm(render_pgm(region)), TRUTH)
    shades = np.where(TRUTH == 1, 0, np.where(TRUTH == 0, 254, 205)).astype(np.uint8)[::-1]
    assert np.array_equal(decode_png(encode_png_grey(np.ascontiguousarray(shades))), TRUTH)
    probs = np.where(TRUTH == 1, 1.0, np.where(TRUTH == 0, 0.0, 0.5))
    assert np.array_equal(decode_npy(_npy(probs)), TRUTH)


@pytest.mark.parametrize(
    "payload",
    [b"", b"junk", _npy(np.zeros((3, 3, 3))), _npy(np.full((2, 2), 7)), _npy(np.array([[np.nan, 0.0]])),
     b"P2 3 3 255\n", b"P5 3 3 255\n\x00"],
)
def test_bad_truth_is_refused(payload: bytes) -> None:
    with pytest.raises(BadRequestError):
        if payload.startswith(b"P"):
            decode_pgm(payload)
        else:
            decode_npy(payload)


@pytest.fixture
def client() -> Iterator[SyncClient]:
    backend = MemoryBackend()
    backend.add_map("m", _truth_log_odds(), origin_m=(0.0, 0.0), resolution_m=0.1)
    backend.add_map("blank", np.zeros(TRUTH.shape, np.float32), origin_m=(0.0, 0.0), resolution_m=0.1)
    with open_client(create_app(ApiSettings(), backend)) as c:
        yield c


def test_quality_of_perfect_and_blank_maps(client: SyncClient) -> None:
    r = client.request("POST", "/v1/maps/m/quality?resolution_m=0.1&format=npy", content=_npy(TRUTH))
    assert r.status_code == 200, r.text
    report = r.json()
    assert report["precision"] == report["recall"] == 1.0
    assert report["n_occupied"] == 30 and report["n_empty"] == int((TRUTH == 0).sum())
    assert -1.0 < report["weighted_match"] <= 0.0 and report["eps"] == 1e-3
    blank = client.request("POST", "/v1/maps/blank/quality?resolution_m=0.1&format=npy", content=_npy(TRUTH)).json()
    assert blank["weighted_match"] == pytest.approx(blank["blank_weighted_match"])
    assert blank["coverage"] == 0.0


@pytest.mark.parametrize(
    "query",
    ["resolution_m=0.2&format=npy", "resolution_m=nan&format=npy", "resolution_m=0.1&format=gif",
     "resolution_m=0.1&format=npy&eps=0", "format=npy", "resolution_m=0.1&format=npy&origin_x_m=0.05"],
)
def test_bad_quality_requests_are_4xx(client: SyncClient, query: str) -> None:
    r = client.request("POST", f"/v1/maps/m/quality?{query}", content=_npy(TRUTH))
    assert 400 <= r.status_code < 500 and r.headers["content-type"].startswith("application/problem+json")
    assert client.request("POST", "/v1/maps/nope/quality?resolution_m=0.1", content=_npy(TRUTH)).status_code == 404


def _npy_claiming(shape: tuple[int, ...], body: bytes = b"") -> bytes:
    """A .npy header claiming ``shape`` of int8 followed by ``body`` (not that many bytes)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|i1", "fortran_order": False, "shape": shape})
    return buf.getvalue() + body


@pytest.mark.parametrize(
    "payload",
    [_npy_claiming((100_000, 100_000)), _npy_claiming((40, 30), b"\x00" * 100), _npy_claiming((2**40, 1)),
     _npy_claiming((10, 10, 10))],
)
def test_npy_header_claims_are_checked_before_allocating(client: SyncClient, payload: bytes) -> None:
    r = client.request("POST", "/v1/maps/m/quality?resolution_m=0.1&format=npy", content=payload)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
