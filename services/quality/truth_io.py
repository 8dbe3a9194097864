"""Decode an uploaded ground-truth grid: ``.npy``, binary PGM (P5) or 8-bit PNG.

Result: int8 (h, w) with 1 occupied, 0 free, -1 excluded (unknown or inside solid), row 0 at the
lowest y (map frame). Images follow Nav2 map_server's trinary reading with negate 0: the top row is
the highest y, p = (255 - v) / 255, occupied if p > 0.65, free if p < 0.196, otherwise excluded.
A ``.npy`` holds either those int8 codes or probabilities in [0, 1] (0.5 excluded), row 0 lowest y.
Every failure is a BadRequestError naming what is wrong; nothing is ever evaluated (no pickles).
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import Literal

import numpy as np

from schemas.grid import FREE_THRESH, OCCUPIED_THRESH
from services.runtime.errors import BadRequestError

TruthFormat = Literal["npy", "pgm", "png"]
MAX_TRUTH_CELLS = 4096 * 4096
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _fail(msg: str) -> BadRequestError:
    return BadRequestError(msg)


def _check_shape(h: int, w: int) -> None:
    if h <= 0 or w <= 0 or h * w > MAX_TRUTH_CELLS:
        msg = f"ground truth of {w} x {h} cells: need 1 to {MAX_TRUTH_CELLS} cells"
        raise _fail(msg)


def _from_shades(shades: np.ndarray) -> np.ndarray:
    p = (255.0 - shades.astype(np.float64)) / 255.0
    out = np.full(shades.shape, -1, dtype=np.int8)
    out[p > OCCUPIED_THRESH] = 1
    out[p < FREE_THRESH] = 0
    return np.ascontiguousarray(out[::-1])


def _check_npy_header(data: bytes) -> None:
    """Check the shape a .npy header claims against the limit and the bytes sent, before numpy
    allocates it: a 100 bytes upload claiming (100000, 100000) must be a 422, not a 10 GB allocation."""
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            msg = f"unsupported .npy version {version}"
            raise ValueError(msg)
    except (ValueError, OSError, EOFError, TypeError, SyntaxError) as exc:
        msg = f"not a .npy array: {type(exc).__name__}"
        raise _fail(msg) from None
    if len(shape) != 2:
        msg = f"ground truth must be 2-D, got {len(shape)}-D"
        raise _fail(msg)
    _check_shape(int(shape[0]), int(shape[1]))
    expected = int(shape[0]) * int(shape[1]) * dtype.itemsize
    if dtype.hasobject or len(data) - stream.tell() < expected:
        msg = f"the .npy header claims {shape[1]} x {shape[0]} cells of {dtype}, but the body is shorter"
        raise _fail(msg)


def decode_npy(data: bytes) -> np.ndarray:
    _check_npy_header(data)
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        msg = f"not a .npy array: {type(exc).__name__}"
        raise _fail(msg) from None
    if arr.ndim != 2:
        msg = f"ground truth must be 2-D, got {arr.ndim}-D"
        raise _fail(msg)
    _check_shape(*arr.shape)
    if arr.dtype.kind in "iu":
        if not np.isin(arr, (-1, 0, 1)).all():
            msg = "integer ground truth must hold only 1 (occupied), 0 (free), -1 (excluded)"
            raise _fail(msg)
        codes: np.ndarray = arr.astype(np.int8)
        return codes
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all() or arr.min() < 0.0 or arr.max() > 1.0:
            msg = "probability ground truth must be finite and within [0, 1]"
            raise _fail(msg)
        out = np.full(arr.shape, -1, dtype=np.int8)
        out[arr > 0.5] = 1
        out[arr < 0.5] = 0
        return out
    msg = f"unsupported dtype {arr.dtype}"
    raise _fail(msg)


def decode_pgm(data: bytes) -> np.ndarray:
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            while pos < len(data) and data[pos : pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            msg = "truncated PGM header"
            raise _fail(msg)
        tokens.append(data[start:pos])
    pos += 1  # the single whitespace after maxval
    if tokens[0] != b"P5":
        msg = "only binary PGM (P5) is supported"
        raise _fail(msg)
    try:
        w, h, maxval = (int(t) for t in tokens[1:])
    except ValueError:
        msg = "bad PGM header numbers"
        raise _fail(msg) from None
    _check_shape(h, w)
    if maxval != 255:
        msg = "only 8-bit PGM (maxval 255) is supported"
        raise _fail(msg)
    body = data[pos : pos + w * h]
    if len(body) != w * h:
        msg = f"PGM body has {len(body)} bytes, expected {w * h}"
        raise _fail(msg)
    return _from_shades(np.frombuffer(body, dtype=np.uint8).reshape(h, w))


def _unfilter(raw: bytes, h: int, w: int, bpp: int) -> np.ndarray:
    stride = w * bpp
    if len(raw) != h * (stride + 1):
        msg = "PNG image data has the wrong length"
        raise _fail(msg)
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(h):
        kind = raw[y * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int32)
        if kind == 0:
            cur = line
        elif kind == 2:
            cur = (line + prev) & 0xFF
        elif kind in (1, 3, 4):
            cur = np.zeros(stride, dtype=np.int32)
            for x in range(stride):  # left-dependent filters: sequential by nature
                a = int(cur[x - bpp]) if x >= bpp else 0
                b = int(prev[x])
                c = int(prev[x - bpp]) if x >= bpp else 0
                if kind == 1:
                    pred = a
                elif kind == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[x] = (int(line[x]) + pred) & 0xFF
        else:
            msg = f"bad PNG filter type {kind}"
            raise _fail(msg)
        out[y] = cur
        prev = cur
    return out


def decode_png(data: bytes) -> np.ndarray:
    """8-bit greyscale, grey+alpha, RGB or RGBA, non-interlaced; colour is reduced to its mean."""
    if not data.startswith(_PNG_SIGNATURE):
        msg = "not a PNG file"
        raise _fail(msg)
    pos, idat, header = 8, [], None
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        chunk = data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", chunk)
        elif kind == b"IDAT":
            idat.append(chunk)
        elif kind == b"IEND":
            break
    if header is None:
        msg = "PNG without IHDR"
        raise _fail(msg)
    w, h, depth, colour, _, _, interlace = header
    _check_shape(h, w)
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(colour)
    if depth != 8 or channels is None or interlace != 0:
        msg = "only 8-bit, non-interlaced grey, grey+alpha, RGB or RGBA PNGs are supported"
        raise _fail(msg)
    try:
        raw = zlib.decompressobj().decompress(b"".join(idat), h * (w * channels + 1) + 1)
    except zlib.error:
        msg = "corrupt PNG image data"
        raise _fail(msg) from None
    pixels = _unfilter(raw, h, w, channels).reshape(h, w, channels)
    colour_channels = pixels[:, :, : 1 if channels <= 2 else 3].astype(np.float64)
    return _from_shades(np.rint(colour_channels.mean(axis=2)).astype(np.uint8))


def decode_truth(data: bytes, fmt: TruthFormat) -> np.ndarray:
    if fmt == "npy":
        return decode_npy(data)
    if fmt == "pgm":
        return decode_pgm(data)
    return decode_png(data)
