"""Wire messages between robots and the server (JSON; every payload names its schema and version).

Units are in field names. "No echo" is an explicit ``null`` in ``ranges_m``, never a magic number.
Models are closed contracts: unknown fields, non-finite numbers and type coercions are refused.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from schemas.keys import ID_PATTERN
from schemas.presets import PRESETS

MAX_SENSORS = 64
MAX_PAYLOAD_BYTES = 64 * 1024
# Largest coordinate accepted anywhere on the wire: 1000 km is beyond any building or campus.
MAX_COORD_M = 1.0e6
MAX_RANGE_M = 50.0

RobotId = Annotated[str, Field(pattern=ID_PATTERN, description="[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")]
MapId = Annotated[str, Field(pattern=ID_PATTERN)]
Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]
# Epoch and seq are unsigned 63-bit so every language's int64 holds them.
U63 = Annotated[int, Field(ge=0, le=2**63 - 1)]


def _not_a_boolean(value: Any) -> Any:
    # JSON true equals 1 to Python, and would pass as version 1; the codec's slow path refuses it too.
    if isinstance(value, bool):
        msg = "version must be the number 1, not a boolean"
        raise ValueError(msg)
    return value


Version = Annotated[Literal[1], BeforeValidator(_not_a_boolean)]


class WireModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


SensorKind = Literal["sonar", "ir"]


class MountPose(WireModel):
    """Sensor pose in the robot frame (x forward, y left); yaw of the acoustic axis."""

    x_m: Annotated[float, Field(ge=-10.0, le=10.0)]
    y_m: Annotated[float, Field(ge=-10.0, le=10.0)]
    yaw_deg: Annotated[float, Field(ge=-360.0, le=360.0)]


class SensorSpec(WireModel):
    kind: SensorKind
    mount: MountPose
    beam_width_deg: Annotated[float, Field(gt=0.0, le=120.0, description="full aperture of the cone")]
    min_range_m: Annotated[float, Field(ge=0.0, le=MAX_RANGE_M)]
    max_range_m: Annotated[float, Field(gt=0.0, le=MAX_RANGE_M)]

    @model_validator(mode="after")
    def _check_limits(self) -> Self:
        if self.max_range_m <= self.min_range_m:
            msg = "max_range_m must exceed min_range_m"
            raise ValueError(msg)
        return self


class MotionModelSpec(WireModel):
    """How the server grows the robot's pose covariance from its odometry (docs/algorithms.md §1.3-1.4).

    ``random_walk``: C_u = |ds| Q_move + |dtheta| Q_turn per increment (streaming odometry).
    ``segment``: the paper's model, once per commanded straight move or turn, variance growing
    with the amount squared (segments are found from the odometry stream).
    ``preset``: Table 1 of Min et al. 1997 (the simulation's error) or Table 3 (measured on AMROYS-II).
    A scan's own ``pose_covariance`` (from the robot's localiser) always takes precedence.
    """

    kind: Literal["random_walk", "segment"] = "random_walk"
    preset: Literal["table1_sim", "table3_measured"] = "table1_sim"


class RobotConfig(WireModel):
    """Published (retained by the server's journal) on ``.../robots/{robot_id}/config``.

    Give either ``sensors`` or a ``preset`` name (its sensors are filled in). Index i of a scan's
    ``ranges_m`` belongs to ``sensors[i]``.
    """

    schema_: Literal["sonarmap.robot_config"] = Field("sonarmap.robot_config", alias="schema")
    version: Version = 1
    robot_id: RobotId
    map_id: MapId = "default"
    preset: Literal["p3dx16", "ring24"] | None = None
    sensors: Annotated[list[SensorSpec], Field(min_length=1, max_length=MAX_SENSORS)]
    motion_model: MotionModelSpec = Field(default_factory=MotionModelSpec)
    footprint_radius_m: Annotated[float, Field(gt=0.0, le=5.0)] | None = Field(
        None, description="radius (m) of a disc covering the robot's body, as the viewer draws it; optional"
    )

    model_config = ConfigDict(
        extra="forbid", frozen=True, strict=True, allow_inf_nan=False, populate_by_name=True
    )

    @model_validator(mode="before")
    @classmethod
    def _expand_preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("sensors") is None and isinstance(data.get("preset"), str):
            preset = PRESETS.get(data["preset"])
            if preset is not None:
                data = {**data, "sensors": preset}
        return data


class Pose2D(WireModel):
    x_m: Coord
    y_m: Coord
    yaw_rad: Annotated[float, Field(ge=-4 * math.pi, le=4 * math.pi)]


class Scan(WireModel):
    """One firing of the robot's sensors, on ``.../robots/{robot_id}/scan``.

    ``seq`` starts at 0 in each boot ``epoch`` and increases by one per scan; the robot keeps a scan
    until an ack covers it. ``odom`` is the odometry pose at the firing. ``pose_covariance`` is an
    optional row-major 3x3 covariance of (x, y, yaw) from the robot's own localiser.
    """

    schema_: Literal["sonarmap.scan"] = Field("sonarmap.scan", alias="schema")
    version: Version = 1
    robot_id: RobotId
    epoch: U63
    seq: U63
    stamp_ns: U63
    odom: Pose2D
    ranges_m: Annotated[
        list[Annotated[float, Field(ge=0.0, le=MAX_RANGE_M)] | None],
        Field(min_length=1, max_length=MAX_SENSORS),
    ]
    pose_covariance: (
        Annotated[list[Annotated[float, Field(ge=-1e6, le=1e6)]], Field(min_length=9, max_length=9)] | None
    ) = None

    model_config = ConfigDict(
        extra="forbid", frozen=True, strict=True, allow_inf_nan=False, populate_by_name=True
    )

    @model_validator(mode="after")
    def _check_covariance(self) -> Self:
        c = self.pose_covariance
        if c is None:
            return self
        # Unrolled (no generators): every localised robot's scan passes here, thousands a second.
        tol = 1e-9 * max(1.0, abs(c[0]), abs(c[1]), abs(c[2]), abs(c[3]), abs(c[4]), abs(c[5]), abs(c[6]),
                         abs(c[7]), abs(c[8]))
        if abs(c[3] - c[1]) > tol or abs(c[6] - c[2]) > tol or abs(c[7] - c[5]) > tol:
            msg = "pose_covariance must be symmetric"
            raise ValueError(msg)
        # Positive semi-definite <=> every principal minor >= 0.
        d = (c[0], c[4], c[8])
        minors2 = (c[0] * c[4] - c[1] ** 2, c[0] * c[8] - c[2] ** 2, c[4] * c[8] - c[5] ** 2)
        det = (c[0] * (c[4] * c[8] - c[5] * c[7]) - c[1] * (c[3] * c[8] - c[5] * c[6])
               + c[2] * (c[3] * c[7] - c[4] * c[6]))
        if min(d) < -tol or min(minors2) < -tol or det < -tol:
            msg = "pose_covariance must be positive semi-definite"
            raise ValueError(msg)
        return self


class Ack(WireModel):
    """Server to robot on ``.../robots/{robot_id}/ack``: every seq <= acked_seq of this epoch is settled.

    Settled means durably journaled, or refused for good (a reject with ``retry: false``).
    ``acked_seq`` is -1 while seq 0 is not settled.
    """

    schema_: Literal["sonarmap.ack"] = Field("sonarmap.ack", alias="schema")
    version: Version = 1
    robot_id: RobotId
    epoch: U63
    acked_seq: Annotated[int, Field(ge=-1, le=2**63 - 1)]

    model_config = ConfigDict(
        extra="forbid", frozen=True, strict=True, allow_inf_nan=False, populate_by_name=True
    )


class RejectReason(StrEnum):
    MALFORMED_JSON = "malformed_json"
    UNKNOWN_SCHEMA = "unknown_schema"
    UNSUPPORTED_VERSION = "unsupported_version"
    INVALID_FIELD = "invalid_field"
    NON_FINITE = "non_finite"
    NEGATIVE_VALUE = "negative_value"
    RANGE_OUT_OF_LIMITS = "range_out_of_limits"
    WRONG_RANGE_COUNT = "wrong_range_count"
    UNKNOWN_ROBOT = "unknown_robot"
    OVERSIZED = "oversized"
    TIME_BACKWARDS = "time_backwards"
    ROBOT_ID_MISMATCH = "robot_id_mismatch"
    SEQ_TOO_FAR_AHEAD = "seq_too_far_ahead"
    STALE_EPOCH = "stale_epoch"
    OVERLOADED = "overloaded"


class Reject(WireModel):
    """Server to robot on ``.../robots/{robot_id}/reject``.

    ``settled: true``: the (epoch, seq) is settled, refused for good (the ack moves past it: drop it).
    ``settled: false``: nothing was settled (no seq could be read, or the reason leaves it open); with
    ``retry: true`` the same message may succeed later (``unknown_robot`` before the config arrived,
    ``overloaded``), with ``retry: false`` it never will as sent: fix it, or drop it and know that the ack
    will not move past its seq in this epoch. docs/protocol.md lists both per reason.
    """

    schema_: Literal["sonarmap.reject"] = Field("sonarmap.reject", alias="schema")
    version: Version = 1
    robot_id: RobotId
    epoch: U63 | None = None
    seq: U63 | None = None
    reason: Annotated[RejectReason, Field(strict=False)]
    detail: Annotated[str, Field(max_length=500)]
    retry: bool = False
    settled: bool = Field(False, description="the seq is settled (refused for good): the ack moves past it")

    model_config = ConfigDict(
        extra="forbid", frozen=True, strict=True, allow_inf_nan=False, populate_by_name=True
    )


SCHEMA_OF_KIND: dict[str, type[WireModel]] = {"config": RobotConfig, "scan": Scan, "ack": Ack, "reject": Reject}


def wire_json_schema(model: type[WireModel]) -> dict[str, Any]:
    """The JSON Schema of a message as the server checks it (``sonarmap schema`` prints it).

    pydantic's own schema describes construction in Python, where ``schema`` and ``version`` have
    defaults and a preset is expanded before ``sensors`` is checked. On the wire ``schema`` and
    ``version`` must be present (codec.py), and a config needs ``sensors`` or a ``preset``.
    """
    schema = model.model_json_schema(by_alias=True)
    props = schema.get("properties", {})
    head = [name for name in ("schema", "version") if name in props]
    for name in head:
        props[name].pop("default", None)
    required = head + [name for name in schema.get("required", []) if name not in head]
    if model is RobotConfig:
        required.remove("sensors")
        props["sensors"] = {"anyOf": [props["sensors"], {"type": "null"}], "title": "Sensors",
                            "description": "required unless preset names one; given both, sensors are used"}
        schema["anyOf"] = [{"required": ["sensors"], "properties": {"sensors": {"type": "array"}}},
                           {"required": ["preset"], "properties": {"preset": {"type": "string"}}}]
    schema["required"] = required
    return schema
