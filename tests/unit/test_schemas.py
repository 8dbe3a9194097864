"""Wire schemas: round trips, presets, key space, and the reason of every refusal."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from schemas.codec import decode, encode
from schemas.errors import WireError
from schemas.keys import KeySpace, is_valid_id
from schemas.presets import p3dx16, ring24
from schemas.wire import Ack, Pose2D, Reject, RejectReason, RobotConfig, Scan

ROOT = Path(__file__).resolve().parents[2]


def _scan(**over: object) -> dict[str, object]:
    base: dict[str, object] = {
        "schema": "sonarmap.scan", "version": 1, "robot_id": "r1", "epoch": 7, "seq": 3, "stamp_ns": 1000,
        "odom": {"x_m": 1.0, "y_m": 2.0, "yaw_rad": 0.5}, "ranges_m": [1.0, None, 2.5],
    }
    base.update(over)
    return base


def test_round_trips() -> None:
    messages = [
        RobotConfig(robot_id="r1", preset="p3dx16"),
        RobotConfig.model_validate({"robot_id": "r2", "map_id": "floor-2", "sensors": ring24()}),
        Scan(robot_id="r1", epoch=1, seq=0, stamp_ns=5, odom=Pose2D(x_m=0.5, y_m=-1.0, yaw_rad=3.0),
             ranges_m=[1.0, None], pose_covariance=[1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-5]),
        Ack(robot_id="r1", epoch=1, acked_seq=-1),
        Reject(robot_id="r1", epoch=1, seq=4, reason=RejectReason.TIME_BACKWARDS, detail="x", retry=False),
    ]
    for message in messages:
        assert decode(encode(message), type(message)) == message


def test_presets() -> None:
    p3 = p3dx16()
    assert len(p3) == 16
    assert p3[0]["mount"] == {"x_m": 0.069, "y_m": 0.136, "yaw_deg": 90.0}
    assert p3[11]["mount"] == {"x_m": -0.255, "y_m": -0.027, "yaw_deg": -170.0}
    r24 = ring24()
    assert len(r24) == 24
    assert math.isclose(math.hypot(r24[5]["mount"]["x_m"], r24[5]["mount"]["y_m"]), 0.3, abs_tol=1e-6)
    config = RobotConfig(robot_id="r1", preset="ring24")
    assert len(config.sensors) == 24


def test_key_space() -> None:
    keys = KeySpace("fleet")
    assert keys.robot("r1", "scan") == "fleet/v1/robots/r1/scan"
    assert keys.parse_robot_key("fleet/v1/robots/r1/scan") == ("r1", "scan")
    assert keys.parse_robot_key("fleet/v1/robots/r1/other") is None
    assert keys.parse_robot_key("sonarmap/v1/robots/r1/scan") is None
    assert not is_valid_id("a/b") and not is_valid_id("*") and not is_valid_id("") and is_valid_id("r-1.a_b")


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{not json", RejectReason.MALFORMED_JSON),
        (b"[1, 2]", RejectReason.MALFORMED_JSON),
        (b"[" * 50_000 + b"]" * 50_000, RejectReason.OVERSIZED),
        (b"[" * 20_000 + b"]" * 20_000, RejectReason.MALFORMED_JSON),
        (json.dumps(_scan(schema="sonarmap.lidar")).encode(), RejectReason.UNKNOWN_SCHEMA),
        (json.dumps(_scan(version=2)).encode(), RejectReason.UNSUPPORTED_VERSION),
        (json.dumps(_scan()).replace("0.5", "NaN").encode(), RejectReason.NON_FINITE),
        (json.dumps(_scan()).replace("2.5", "Infinity").encode(), RejectReason.NON_FINITE),
        (json.dumps(_scan()).replace("2.5", "1e999").encode(), RejectReason.NON_FINITE),
        (json.dumps(_scan(ranges_m=[1.0, -0.2])).encode(), RejectReason.NEGATIVE_VALUE),
        (json.dumps(_scan(ranges_m=[])).encode(), RejectReason.WRONG_RANGE_COUNT),
        (json.dumps(_scan(ranges_m=[1.0] * 65)).encode(), RejectReason.WRONG_RANGE_COUNT),
        (json.dumps(_scan(seq="3")).encode(), RejectReason.INVALID_FIELD),
        (json.dumps(_scan(odom={"x_m": False, "y_m": 0, "yaw_rad": 0})).encode(), RejectReason.INVALID_FIELD),
        (json.dumps(_scan(extra=1)).encode(), RejectReason.INVALID_FIELD),
        (json.dumps(_scan(robot_id="a/b")).encode(), RejectReason.INVALID_FIELD),
        (json.dumps(_scan(seq=-1)).encode(), RejectReason.NEGATIVE_VALUE),
        (json.dumps(_scan(ranges_m=[1e9])).encode(), RejectReason.RANGE_OUT_OF_LIMITS),
        (json.dumps(_scan(ranges_m=[1.0, 50.5])).encode(), RejectReason.RANGE_OUT_OF_LIMITS),
        (json.dumps(_scan(version="1")).encode(), RejectReason.UNSUPPORTED_VERSION),
        (json.dumps(_scan(version=True)).encode(), RejectReason.UNSUPPORTED_VERSION),
    ],
)
def test_refusal_reasons(payload: bytes, reason: RejectReason) -> None:
    with pytest.raises(WireError) as info:
        decode(payload, Scan)
    assert info.value.reason == reason


def test_refusal_keeps_seq_when_readable() -> None:
    bad = json.dumps(_scan()).replace("0.5", "NaN").encode()
    with pytest.raises(WireError) as info:
        decode(bad, Scan)
    assert (info.value.epoch, info.value.seq) == (7, 3)


def test_config_limits() -> None:
    sensor = dict(ring24()[0])
    sensor["min_range_m"], sensor["max_range_m"] = 3.0, 2.0
    with pytest.raises(WireError) as info:
        decode(json.dumps({"schema": "sonarmap.robot_config", "version": 1, "robot_id": "r",
                           "sensors": [sensor]}).encode(), RobotConfig)
    assert info.value.reason == RejectReason.INVALID_FIELD
