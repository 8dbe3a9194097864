"""How the server's roles talk to each other over zenoh when they run as separate processes.

Internal payloads are frames: ``SMF1``, a u32 little-endian header length, a JSON header, then raw
bytes (array data, or message blobs). Errors travel as ``reply_err`` with a JSON body naming an
HTTP-like status, which the receiving side turns back into the same exception the in-process call
would have raised, so the api answers the same problem either way.

Observation batches (ingest -> mapper) carry, per observation, its journal position, robot id, the
robot's config JSON (deduplicated within a batch) and the scan JSON, exactly as journaled; each map's
observations are numbered by ``rseq``, the release order, so a mapper sees gaps and fetches what it
missed from the ingest.
"""

from __future__ import annotations

import json
import logging
import queue
import struct
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from schemas.codec import decode, encode
from schemas.wire import RobotConfig, Scan
from services.runtime.errors import BadRequestError, NotFoundError, RegionTooLargeError, SonarmapError, UnavailableError
from services.runtime.observation import Observation

log = logging.getLogger("sonarmap.transport")

MAGIC = b"SMF1"
# Replies are awaited this long; a mapper replaying a long journal answers after its catch-up.
QUERY_TIMEOUT_S = 10.0


def frame(header: dict[str, Any], body: bytes = b"") -> bytes:
    head = json.dumps(header, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + body


def unframe(payload: bytes) -> tuple[dict[str, Any], bytes]:
    if payload[:4] != MAGIC or len(payload) < 8:
        msg = "not a sonarmap frame"
        raise UnavailableError(msg)
    (n,) = struct.unpack("<I", payload[4:8])
    header = json.loads(payload[8 : 8 + n])
    if not isinstance(header, dict):
        msg = "frame header is not an object"
        raise UnavailableError(msg)
    return header, payload[8 + n :]


def array_frame(header: dict[str, Any], array: np.ndarray | None) -> bytes:
    if array is None:
        return frame({**header, "array": None})
    arr = np.ascontiguousarray(array)
    return frame({**header, "array": {"dtype": arr.dtype.str, "shape": list(arr.shape)}}, arr.tobytes())


def array_of(header: dict[str, Any], body: bytes) -> np.ndarray | None:
    spec = header.get("array")
    if spec is None:
        return None
    return np.frombuffer(body, dtype=np.dtype(spec["dtype"])).reshape(spec["shape"]).copy()


# ---------------------------------------------------------------------------------------- errors

_STATUS = {NotFoundError: 404, RegionTooLargeError: 413, BadRequestError: 422, UnavailableError: 503}


def error_payload(exc: SonarmapError) -> bytes:
    status = next((code for cls, code in _STATUS.items() if isinstance(exc, cls)), 500)
    return json.dumps({"status": status, "detail": str(exc)}).encode()


def raise_error(payload: bytes) -> None:
    try:
        body = json.loads(payload)
        status, detail = int(body["status"]), str(body["detail"])
    except (ValueError, KeyError, TypeError):
        status, detail = 503, "malformed error reply"
    if status == 404:
        raise NotFoundError(detail)
    if status == 413:
        raise RegionTooLargeError(detail)
    if status == 422:
        raise BadRequestError(detail)
    raise UnavailableError(detail)


def get_all(session: zenoh.Session, selector: str, payload: bytes | None = None,
            timeout_s: float = QUERY_TIMEOUT_S) -> list[tuple[str, bytes | None, bytes | None]]:
    """(key, ok payload, error payload) of every reply from every matching queryable."""
    out: list[tuple[str, bytes | None, bytes | None]] = []
    replies = session.get(selector, payload=payload, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for r in replies:
        if r.ok is not None:
            out.append((str(r.ok.key_expr), r.ok.payload.to_bytes(), None))
        elif r.err is not None:
            out.append(("", None, r.err.payload.to_bytes()))
    return out


def get_one(session: zenoh.Session, selector: str, payload: bytes | None = None,
            timeout_s: float = QUERY_TIMEOUT_S, what: str = "the owner") -> tuple[dict[str, Any], bytes]:
    """The first ok reply's frame; the first error reply raised as its exception if none is ok."""
    replies = get_all(session, selector, payload, timeout_s)
    errors = [e for _, ok, e in replies if ok is None and e is not None]
    for _, ok, _ in replies:
        if ok is not None:
            return unframe(ok)
    # A 404 from one mapper means "not mine"; another's answer wins, so prefer non-404 errors.
    for e in errors:
        if json.loads(e).get("status") != 404:
            raise_error(e)
    if errors:
        raise_error(errors[0])
    msg = f"no reply from {what} (is it running?)"
    raise UnavailableError(msg)


# ---------------------------------------------------------------------------------------- observations


@dataclass(frozen=True)
class ObservationBatch:
    map_id: str
    first_rseq: int
    observations: list[Observation]


def encode_observations(map_id: str, first_rseq: int, items: Iterable[tuple[Observation, bytes, bytes]]) -> bytes:
    """items: (observation, config JSON, scan JSON). One frame for the batch."""
    configs: dict[bytes, int] = {}
    index = []
    blobs = []
    for obs, config_json, scan_json in items:
        c = configs.setdefault(config_json, len(configs))
        index.append([obs.jseq, obs.robot_id, c, len(scan_json)])
        blobs.append(scan_json)
    config_list = sorted(configs, key=configs.__getitem__)
    header = {"map_id": map_id, "first_rseq": first_rseq, "items": index,
              "configs": [len(c) for c in config_list]}
    return frame(header, b"".join(config_list) + b"".join(blobs))


def decode_observations(payload: bytes, configs: dict[bytes, RobotConfig]) -> ObservationBatch:
    """The batch; ``configs`` caches parsed configs by their JSON (robots rarely change theirs)."""
    header, body = unframe(payload)
    pos = 0
    parsed: list[RobotConfig] = []
    for n in header["configs"]:
        raw = body[pos : pos + n]
        pos += n
        cfg = configs.get(raw)
        if cfg is None:
            cfg = configs[raw] = decode(raw, RobotConfig)
        parsed.append(cfg)
    out = []
    for jseq, robot_id, c, n in header["items"]:
        scan = decode(body[pos : pos + n], Scan)
        pos += n
        cfg = parsed[c]
        out.append(Observation(int(jseq), str(robot_id), cfg.map_id, cfg, scan))
    return ObservationBatch(str(header["map_id"]), int(header["first_rseq"]), out)


def observation_blobs(
    obs: Observation, config_cache: dict[int, tuple[RobotConfig, bytes]]
) -> tuple[Observation, bytes, bytes]:
    """(obs, config JSON, scan JSON), with the config's encoding cached per config object (the cached
    object is kept, so its id cannot be reused by another config). The scan JSON is the journaled wire
    bytes when the observation carries them (they decode to the same Scan): a scan is encoded once, by
    its robot."""
    cached = config_cache.get(id(obs.config))
    if cached is None or cached[0] is not obs.config:
        cached = config_cache[id(obs.config)] = (obs.config, encode(obs.config))
    return obs, cached[1], obs.scan_json if obs.scan_json is not None else encode(obs.scan)


# ---------------------------------------------------------------------------------------- query serving

Handler = Callable[[zenoh.Query], list[tuple[str, bytes]]]


class QueryServer:
    """Queryables served by our own threads (zenoh's callback threads only enqueue).

    Each route is a key expression and a handler returning (key, payload) replies; a SonarmapError
    becomes an error reply. Every query is dropped explicitly once answered, which is what sends the
    final reply to the asker.
    """

    def __init__(self, session: zenoh.Session, routes: dict[str, Handler], threads: int = 2) -> None:
        self._queue: queue.Queue[tuple[zenoh.Query, Handler]] = queue.Queue(1024)
        self._stop = threading.Event()
        self._queryables: list[Any] = []
        for key, handler in routes.items():
            self._queryables.append(session.declare_queryable(key, self._enqueue(handler)))
        self._threads = [threading.Thread(target=self._serve, name=f"query-{k}", daemon=True) for k in range(threads)]
        for t in self._threads:
            t.start()

    def _enqueue(self, handler: Handler) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            try:
                self._queue.put_nowait((query, handler))
            except queue.Full:
                query.reply_err(json.dumps({"status": 503, "detail": "too many queries in flight"}).encode())
                query.drop()  # type: ignore[no-untyped-call]

        return on_query

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                query, handler = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                for key, payload in handler(query):
                    query.reply(key, payload)
            except SonarmapError as exc:
                query.reply_err(error_payload(exc))
            except Exception as exc:
                log.exception("query %s failed", query.selector)
                query.reply_err(json.dumps({"status": 500, "detail": f"internal error: {type(exc).__name__}"}).encode())
            finally:
                query.drop()  # type: ignore[no-untyped-call]

    def close(self) -> None:
        for qbl in self._queryables:
            qbl.undeclare()
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)


def param(query: zenoh.Query, name: str, default: str | None = None) -> str | None:
    value = query.parameters.get(name)
    return default if value is None else str(value)


def int_param(query: zenoh.Query, name: str, default: int) -> int:
    value = param(query, name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        msg = f"parameter {name} must be an integer"
        raise BadRequestError(msg) from None
