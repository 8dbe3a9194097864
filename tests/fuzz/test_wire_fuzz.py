"""Hypothesis on the wire decoder and the ingest validation: hostile bytes never escape as anything but
WireError, and IngestState refuses them without crashing or releasing anything to the mapper."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from schemas.codec import decode, encode
from schemas.errors import WireError
from schemas.keys import ID_PATTERN, KeySpace, is_valid_id
from schemas.wire import SCHEMA_OF_KIND, Ack, Pose2D, Reject, RejectReason, RobotConfig, Scan, WireModel
from services.ingest.state import IngestState
from tests.fuzz.hostile import Deep, dumps, hostile_values, robot_ids

FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])
MODELS: tuple[type[WireModel], ...] = (Scan, RobotConfig, Ack, Reject)
N_SENSORS = 16
CONFIG = RobotConfig(robot_id="r1", preset="p3dx16")


def valid_scan(seq: int = 0, *, epoch: int = 1, robot_id: str = "r1") -> dict[str, Any]:
    scan = Scan(robot_id=robot_id, epoch=epoch, seq=seq, stamp_ns=1000 + seq,
                odom=Pose2D(x_m=0.1 * seq, y_m=0.0, yaw_rad=0.0), ranges_m=[1.0] * (N_SENSORS - 1) + [None],
                pose_covariance=[0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.001])
    data: dict[str, Any] = json.loads(encode(scan))
    return data


def valid_config() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(encode(RobotConfig(robot_id="r1", sensors=CONFIG.sensors)))
    return data


# Paths into a message where a hostile value goes ("*" picks an index of the list found there).
SCAN_PATHS = ("schema", "version", "robot_id", "epoch", "seq", "stamp_ns", "odom", "odom.x_m", "odom.y_m",
              "odom.yaw_rad", "ranges_m", "ranges_m.*", "pose_covariance", "pose_covariance.*", "extra")
CONFIG_PATHS = ("schema", "version", "robot_id", "map_id", "preset", "sensors", "sensors.*", "sensors.*.kind",
                "sensors.*.mount.x_m", "sensors.*.mount.yaw_deg", "sensors.*.beam_width_deg",
                "sensors.*.min_range_m", "sensors.*.max_range_m", "motion_model", "motion_model.kind", "extra")


@st.composite
def mutated(draw: st.DrawFn, base: dict[str, Any], paths: tuple[str, ...]) -> dict[str, Any]:
    """A valid message with 1-3 fields replaced by hostile values (or deleted)."""
    msg = copy.deepcopy(base)
    for path in draw(st.lists(st.sampled_from(paths), min_size=1, max_size=3)):
        parts = path.split(".")
        node: Any = msg
        for part in parts[:-1]:
            if isinstance(node, list):
                node = node[draw(st.integers(0, len(node) - 1))] if node else None
            elif isinstance(node, dict):
                node = node.get(part)
            if node is None or not isinstance(node, dict | list):
                break
        else:
            last = parts[-1]
            value = draw(hostile_values)
            if isinstance(node, list) and node:
                node[draw(st.integers(0, len(node) - 1))] = value
            elif isinstance(node, dict):
                if draw(st.integers(0, 9)) == 0:
                    node.pop(last, None)
                else:
                    node[last] = value
    return msg


@st.composite
def hostile_payloads(draw: st.DrawFn) -> bytes:
    """Bytes a robot might send: mutated messages, optionally truncated or with a byte flipped."""
    kind = draw(st.sampled_from(["scan", "config"]))
    msg = draw(mutated(valid_scan(), SCAN_PATHS) if kind == "scan" else mutated(valid_config(), CONFIG_PATHS))
    payload = dumps(msg)
    how = draw(st.sampled_from(["as is", "as is", "truncated", "flipped"]))
    if how == "truncated" and payload:
        payload = payload[: draw(st.integers(0, len(payload) - 1))]
    elif how == "flipped" and payload:
        at = draw(st.integers(0, len(payload) - 1))
        payload = payload[:at] + bytes([draw(st.integers(0, 255))]) + payload[at + 1 :]
    return payload


def _floats_in(value: Any) -> list[float]:
    if isinstance(value, float):
        return [value]
    if isinstance(value, dict):
        return [f for v in value.values() for f in _floats_in(v)]
    if isinstance(value, list):
        return [f for v in value for f in _floats_in(v)]
    return []


def check_decode(payload: bytes, model: type[WireModel]) -> WireModel | None:
    """decode() gives a finite, round-tripping model or a WireError that fits in a Reject."""
    try:
        message = decode(payload, model)
    except WireError as exc:
        assert isinstance(exc.reason, RejectReason)
        Reject(robot_id="r1", epoch=exc.epoch, seq=exc.seq, reason=exc.reason, detail=exc.detail)
        return None
    assert all(math.isfinite(f) for f in _floats_in(message.model_dump()))
    assert decode(encode(message), model) == message
    return message


@FUZZ
@given(payload=st.binary(max_size=512), model=st.sampled_from(MODELS))
def test_decode_arbitrary_bytes_raises_only_wire_error(payload: bytes, model: type[WireModel]) -> None:
    check_decode(payload, model)


@FUZZ
@given(payload=hostile_payloads(), model=st.sampled_from(MODELS))
def test_decode_hostile_json_raises_only_wire_error(payload: bytes, model: type[WireModel]) -> None:
    check_decode(payload, model)


@FUZZ
@given(text=st.text(alphabet="[]{}\":,0123456789.eE-+ NaInfityrulsaf\\", max_size=300))
def test_decode_json_like_text_raises_only_wire_error(text: str) -> None:
    check_decode(text.encode(), Scan)


@pytest.mark.parametrize("depth", [10, 900, 1100, 5000, 30_000])
@pytest.mark.parametrize("where", ["top", "field"])
def test_decode_deep_nesting(depth: int, where: str) -> None:
    msg: Any = Deep(depth) if where == "top" else {**valid_scan(), "odom": Deep(depth)}
    assert check_decode(dumps(msg), Scan) is None


@pytest.mark.parametrize("payload", [
    b'[NaN, {oops', b'{"schema": "sonarmap.scan", "epoch": 1, "seq": 2, "x": NaN', b'{"a": Infinity}}',
    b'{"a": -Infinity, "b": 1e99999', b"[" * 3000 + b"NaN",
])
def test_regression_non_finite_literal_then_malformed_json(payload: bytes) -> None:
    # Found by the fuzzer: decode() re-parses a payload with a NaN literal to read its (epoch, seq); that
    # second parse raised JSONDecodeError on JSON broken after the literal, and the ingest batch died.
    with pytest.raises(WireError) as info:
        decode(payload, Scan)
    assert info.value.reason in (RejectReason.NON_FINITE, RejectReason.MALFORMED_JSON)


def test_regression_epoch_and_seq_still_read_from_a_non_finite_scan() -> None:
    payload = dumps({**valid_scan(7, epoch=3), "odom": {"x_m": math.nan, "y_m": 0.0, "yaw_rad": 0.0}})
    with pytest.raises(WireError) as info:
        decode(payload, Scan)
    assert (info.value.reason, info.value.epoch, info.value.seq) == (RejectReason.NON_FINITE, 3, 7)


# ----------------------------------------------------------------------------- IngestState.handle

def _watermarks(state: IngestState, robot_id: str) -> dict[int, int]:
    rec = state.robots.get(robot_id)
    return {} if rec is None else {e: p.watermark for e, p in rec.epochs.items()}


def _snapshot(state: IngestState, robot_id: str) -> tuple[Any, ...]:
    rec = state.robots.get(robot_id)
    if rec is None:
        return (None,)
    return rec.config, rec.accepted, rec.last_scan, _watermarks(state, robot_id)


@st.composite
def message_streams(draw: st.DrawFn) -> list[tuple[str, bytes]]:
    """Valid scans (in a shuffled seq order, some repeated) interleaved with hostile payloads."""
    seqs = draw(st.lists(st.integers(0, 12), max_size=12))
    out: list[tuple[str, bytes]] = []
    for seq in seqs:
        out.append(("scan", encode(Scan.model_validate(valid_scan(seq)))))
        out.extend(draw(st.lists(st.tuples(st.sampled_from(["scan", "config", "odom", "ack"]), hostile_payloads()),
                                 max_size=2)))
    return out


@FUZZ
@given(stream=message_streams())
def test_ingest_refusals_never_raise_nor_release_and_settle_only_their_own_seq(stream: list[tuple[str, bytes]]) -> None:
    state = IngestState()
    assert state.handle("r1", "config", encode(CONFIG), 0.0).reject is None
    state.commit(list(range(1, len(state.pending_entries) + 1)))
    jseq = 1
    for kind, payload in stream:
        before = _snapshot(state, "r1")
        outcome = state.handle("r1", kind, payload, 0.0)
        jseqs = list(range(jseq + 1, jseq + 1 + len(state.pending_entries)))
        jseq += len(jseqs)
        released = state.commit(jseqs)
        reject = outcome.reject
        if reject is None:
            continue
        config, accepted, last_scan, marks = _snapshot(state, "r1")
        assert (config, accepted, last_scan) == before[:3]
        assert all((o.scan.epoch, o.scan.seq) != (reject.epoch, reject.seq) for o in released)
        if reject.retry or reject.epoch is None or reject.seq is None:
            # Retryable or unnumbered: nothing was settled, every watermark is where it was.
            assert marks == before[3] and not released
        else:
            # Refused for good: only the refused seq is settled (Ack: "settled means journaled or
            # refused for good"), so only its own epoch's watermark may move, and only past that seq.
            for epoch, mark in marks.items():
                old = before[3].get(epoch, -1)
                assert mark == old or (epoch == reject.epoch and old < reject.seq <= mark)


@FUZZ
@given(chunk=robot_ids | st.from_regex(ID_PATTERN) | st.text(max_size=70), kind=st.sampled_from(["config", "scan"]),
       payload=hostile_payloads() | st.binary(max_size=64))
def test_ingest_handle_never_raises_for_any_key_the_keyspace_accepts(chunk: str, kind: str, payload: bytes) -> None:
    # Whatever id KeySpace.parse_robot_key lets through reaches handle(); a refusal names it in a Reject,
    # whose robot_id field has the same pattern.
    parsed = KeySpace().parse_robot_key(f"sonarmap/v1/robots/{chunk}/{kind}")
    assume(parsed is not None)
    assert parsed is not None
    state = IngestState()
    state.handle(parsed[0], parsed[1], payload, 0.0)
    state.commit(list(range(1, len(state.pending_entries) + 1)))


def test_regression_key_id_with_trailing_newline_is_not_valid() -> None:
    # Found by the fuzzer: is_valid_id used re.match with "$", which also matches before a final "\n";
    # zenoh accepts "robots/r1\n/scan", the ingest took "r1\n" and Reject(robot_id="r1\n") raised.
    assert not is_valid_id("r1\n")
    assert KeySpace().parse_robot_key("sonarmap/v1/robots/r1\n/scan") is None
    assert is_valid_id("r1")


def test_ack_and_reject_kinds_are_decodable_models() -> None:
    assert SCHEMA_OF_KIND["ack"] is Ack
    ack = Ack(robot_id="r1", epoch=1, acked_seq=-1)
    assert check_decode(encode(ack), Ack) == ack
