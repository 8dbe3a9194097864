"""The wire contract as published: every JSON example of docs/protocol.md and every reject the ingest
sends validate against the JSON Schemas ``sonarmap schema`` prints; the schemas accept exactly what the
server's decoder accepts; the reject table's retry and settled columns are what the server sends."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import jsonschema_rs
import pytest

from schemas.codec import decode, encode
from schemas.errors import WireError
from schemas.wire import SCHEMA_OF_KIND, Reject, RejectReason, RobotConfig, wire_json_schema
from services.ingest.journal import Journal
from services.ingest.service import overloaded_reject
from services.ingest.state import IngestState

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = (ROOT / "docs" / "protocol.md").read_text()
KIND_OF_SCHEMA = {model.model_fields["schema_"].default: kind for kind, model in SCHEMA_OF_KIND.items()}


def validator(kind: str) -> Any:
    return jsonschema_rs.validator_for(wire_json_schema(SCHEMA_OF_KIND[kind]))


def examples() -> list[dict[str, Any]]:
    blocks = re.findall(r"```json\n(.*?)```", PROTOCOL, flags=re.S)
    return [json.loads(b) for b in blocks]


def server_accepts(kind: str, message: dict[str, Any]) -> bool:
    try:
        decode(json.dumps(message).encode(), SCHEMA_OF_KIND[kind])
    except WireError:
        return False
    return True


def test_every_documented_example_validates_and_is_accepted() -> None:
    found = examples()
    assert len(found) >= 5
    for example in found:
        kind = KIND_OF_SCHEMA[example["schema"]]
        validator(kind).validate(example)
        assert server_accepts(kind, example), example


def test_sonarmap_schema_prints_the_published_schemas(capsys: pytest.CaptureFixture[str]) -> None:
    from services.commands.cli import main

    assert main(["schema"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == {kind: wire_json_schema(model) for kind, model in SCHEMA_OF_KIND.items()}


CONFIG = {"schema": "sonarmap.robot_config", "version": 1, "robot_id": "r1"}
SENSOR = {"kind": "sonar", "mount": {"x_m": 0.0, "y_m": 0.0, "yaw_deg": 0.0}, "beam_width_deg": 30.0,
          "min_range_m": 0.15, "max_range_m": 5.0}
SCAN = {"schema": "sonarmap.scan", "version": 1, "robot_id": "r1", "epoch": 1, "seq": 0, "stamp_ns": 5,
        "odom": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0}, "ranges_m": [1.0, None]}


def without(message: dict[str, Any], key: str) -> dict[str, Any]:
    return {k: v for k, v in message.items() if k != key}


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("config", {**CONFIG, "preset": "p3dx16"}),
        ("config", {**CONFIG, "sensors": [SENSOR]}),
        ("config", {**CONFIG, "preset": "p3dx16", "sensors": [SENSOR]}),
        ("config", {**CONFIG, "preset": "p3dx16", "sensors": None}),
        ("config", CONFIG),
        ("config", {**CONFIG, "preset": None}),
        ("config", {**CONFIG, "preset": "p3dx99"}),
        ("config", without({**CONFIG, "preset": "p3dx16"}, "schema")),
        ("config", without({**CONFIG, "preset": "p3dx16"}, "version")),
        ("scan", SCAN),
        ("scan", without(SCAN, "schema")),
        ("scan", without(SCAN, "version")),
        ("scan", {**SCAN, "version": "1"}),
        ("scan", {**SCAN, "version": True}),
        ("scan", {**SCAN, "version": 1.0}),
        ("scan", {**SCAN, "version": 2}),
        ("scan", {**SCAN, "ranges_m": [50.0]}),
        ("scan", {**SCAN, "ranges_m": [50.5]}),
        ("scan", {**SCAN, "ranges_m": [-0.1]}),
        ("scan", {**SCAN, "extra": 1}),
        ("scan", {**SCAN, "robot_id": "bad/id"}),
        ("scan", {**SCAN, "seq": -1}),
        ("scan", without(SCAN, "pose_covariance")),
        ("ack", {"schema": "sonarmap.ack", "version": 1, "robot_id": "r1", "epoch": 1, "acked_seq": -1}),
        ("ack", {"schema": "sonarmap.ack", "robot_id": "r1", "epoch": 1, "acked_seq": -1}),
    ],
)
def test_the_published_schema_accepts_what_the_server_accepts(kind: str, message: dict[str, Any]) -> None:
    assert validator(kind).is_valid(message) == server_accepts(kind, message), message


def reject_table() -> dict[str, tuple[str, str]]:
    """reason -> (retry, settled) columns of the reject table in docs/protocol.md."""
    rows = re.findall(r"^\| `([a-z_]+)` \| [^|]+ \| (yes|no) \| ([^|]+) \|$", PROTOCOL, flags=re.M)
    return {reason: (retry, settled.strip()) for reason, retry, settled in rows}


def scan(seq: int, **changes: Any) -> bytes:
    return json.dumps({**SCAN, "seq": seq, "stamp_ns": 1000 + seq, "ranges_m": [1.0] * 16, **changes}).encode()


def every_reject(tmp_path: Path) -> list[Reject]:
    """Drive the real ingest bookkeeping (and journal) into every reason it can give."""
    state, journal = IngestState(), Journal(tmp_path / "j.sqlite3")
    messages: list[tuple[str, str, bytes]] = [
        ("r9", "scan", scan(0, robot_id="r9")),  # unknown_robot: no config yet
        ("r1", "config", encode(RobotConfig(robot_id="r1", preset="p3dx16"))),
        ("r1", "scan", b"{not json"),
        ("r1", "scan", scan(1, schema="sonarmap.lidar")),
        ("r1", "scan", scan(2, version="1")),
        ("r1", "scan", scan(3, extra=1)),
        ("r1", "scan", scan(4).replace(b"1.0,", b"NaN,", 1)),
        ("r1", "scan", scan(5, ranges_m=[-1.0] * 16)),
        ("r1", "scan", scan(6, ranges_m=[7.2] * 16)),
        ("r1", "scan", scan(7, ranges_m=[60.0] * 16)),
        ("r1", "scan", scan(8, ranges_m=[1.0] * 3)),
        ("r1", "scan", scan(10)),
        ("r1", "scan", scan(9, stamp_ns=5_000)),  # later than seq 10's stamp: time_backwards
        ("r1", "scan", b"x" * 70_000),
        ("r1", "scan", scan(11, robot_id="r2")),
        ("r1", "scan", scan(200_000)),
        *[("r1", "scan", scan(0, epoch=100 + k)) for k in range(8)],  # 8 newer epochs retire epoch 1
        ("r1", "scan", scan(12)),
    ]
    out = []
    for robot, kind, payload in messages:
        outcome = state.handle(robot, kind, payload, 0.0)
        if outcome.reject is not None:
            out.append(outcome.reject)
    state.commit(journal.append(state.pending_entries))
    journal.close()
    return [*out, overloaded_reject("r1", 3, 1 << 20)]


def test_every_reject_validates_and_says_what_the_table_says(tmp_path: Path) -> None:
    table = reject_table()
    assert set(table) == {r.value for r in RejectReason}, "every reason documented, once"
    rejects = every_reject(tmp_path)
    assert {r.reason.value for r in rejects} == set(table), "every reason exercised"
    check = validator("reject")
    for reject in rejects:
        wire = json.loads(encode(reject))
        check.validate(wire)
        assert decode(encode(reject), Reject) == reject
        retry, settled = table[reject.reason.value]
        assert reject.retry == (retry == "yes"), reject
        assert reject.settled == (settled in ("yes", "if seq read")), reject
        if settled == "if seq read" or reject.reason == RejectReason.ROBOT_ID_MISMATCH:
            assert reject.seq is not None, reject  # carried where it could be read
