"""Response models of the REST API (shared with the planner client)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class ApiModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Bounds(ApiModel):
    """Axis-aligned extent in map metres of the cells that hold data (empty map: all zeros)."""

    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float


class MapSummary(ApiModel):
    map_id: str
    resolution_m: float
    tile_cells: int
    model: str = Field(description="sensor model of the update: halting | simplified")
    version: int = Field(description="increases with every integrated scan")
    bounds: Bounds
    tiles: int
    robots: list[str]
    scans_integrated: int
    readings_integrated: int


class MapList(ApiModel):
    maps: list[MapSummary]


class PoseOut(ApiModel):
    x_m: float
    y_m: float
    yaw_rad: float


class IngestCounts(ApiModel):
    accepted: int = 0
    duplicates: int = 0
    refused: dict[str, int] = Field(default_factory=dict)


class Ellipse(ApiModel):
    """Confidence ellipse of the position: semi-axes in metres, major-axis angle from +x."""

    confidence: float
    semi_major_m: float
    semi_minor_m: float
    angle_rad: float


class RobotState(ApiModel):
    robot_id: str
    map_id: str | None
    sensors: int
    epoch: int | None
    last_seq: int | None = Field(description="highest seq accepted in the current epoch")
    acked_seq: int | None = Field(description="seq watermark: every seq up to it is settled")
    last_stamp_ns: int | None
    last_pose: PoseOut | None
    last_seen_unix_s: float | None
    counts: IngestCounts
    pose_covariance: list[float] | None = Field(
        default=None, description="row-major 3x3 covariance of (x, y, yaw) at the last integrated scan"
    )
    ellipse_90: Ellipse | None = Field(default=None, description="90% confidence ellipse of the position")


class RobotList(ApiModel):
    robots: list[RobotState]


class Health(ApiModel):
    status: str
    zenoh: str
    journal_jseq: int = Field(description="last journal position written")
    mapper_jseq: int = Field(description="journal position of the last observation integrated")
    mapper_lag: int = Field(description="observations released to the mapper and not yet integrated")
    maps: int
    robots: int
    uptime_s: float


class Problem(ApiModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None


class QualityReport(ApiModel):
    """A stored map scored against an uploaded ground truth (Min et al. 1997 Eq. 21-23 and more)."""

    map_id: str
    map_version: int
    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    width: int
    height: int
    eps: float = Field(description="probabilities clamped to [eps, 1 - eps] in the weighted match")
    weighted_match: float
    match_occupied: float
    match_empty: float
    n_occupied: int
    n_empty: int
    blank_weighted_match: float = Field(description="the weighted match of an all-unknown map (-2H)")
    precision: float
    recall: float
    f1: float
    mcc: float
    occ_thresh: float
    coverage: float = Field(description="share of scored truth cells the map has observed")


class Contributions(BaseModel):
    """GET /v1/maps/{map_id}/contributions: robot_id -> weight of its contribution (1 = full)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    map_id: str
    weights: dict[str, float]


class ContributionChange(BaseModel):
    """DELETE /v1/maps/{map_id}/contributions/{robot_id}: the new weight and the rebuilt map's version."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    map_id: str
    robot_id: str
    weight: float
    version: int
