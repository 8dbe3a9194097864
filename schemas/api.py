"""Response models of the REST API (shared with the planner client)."""

from __future__ import annotations

from typing import Annotated, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator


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
    last_stamp_ns: int = Field(0, description="stamp (ns since the Unix epoch) of the newest scan integrated, the "
                               "map's time (the OccupancyGrid header stamp); 0 before the first")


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
    # Messages the ingest queue had no room for (answered ``overloaded``, not settled: the robot resends).
    overloaded: int = 0


class Ellipse(ApiModel):
    """Confidence ellipse of the position: semi-axes in metres, major-axis angle from +x."""

    confidence: float
    semi_major_m: float
    semi_minor_m: float
    angle_rad: float


class IdConflict(ApiModel):
    """Two sources publish under this robot id (services/ingest/takeover.py): give each its own id."""

    reason: Literal["alternating_epochs", "alternating_configs"]
    since_unix_s: float
    detail: str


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
    id_conflict: IdConflict | None = Field(
        default=None, description="set when two sources seem to use this robot id (their epochs or configs "
        "alternate); the server maps both as one robot, so give each robot its own id")
    pose_covariance: list[float] | None = Field(
        default=None, description="row-major 3x3 covariance of (x, y, yaw) at the last integrated scan"
    )
    footprint_radius_m: float | None = Field(default=None, description="the footprint its config gives, if any (m)")
    ellipse_90: Ellipse | None = Field(default=None, description="90% confidence ellipse of the position")
    # What became of the robot's readings (one range of one sensor in one scan), summed over its maps.
    readings_mapped: int = Field(
        default=0, description="readings whose evidence reached the global map (at once, or after being held)"
    )
    readings_not_mapped: dict[str, int] = Field(
        default_factory=dict,
        description="readings that did not reach the map when they arrived, by reason: rate_limit (the sensor "
        "moved less than a cell and turned less than 5 deg since its last used reading), repeated_pose (the "
        "same at exactly the previous scan's pose), no_echo (no-echo readings the sensor model skips), "
        "multipath (with the opt-in long-echo rule: an echo more than 0.5 m longer than a neighbouring sonar's in "
        "the same scan, taken as specular or multipath), too_uncertain (pose too uncertain for the "
        "uncertainty-aware update), held (kept in the robot's local grid while its anchor pose is more uncertain "
        "than half a cell; readings_held_then_fused of them reached the map later)",
    )
    readings_held_then_fused: int = Field(default=0, description="held readings that reached the map later")
    localiser: bool | None = Field(
        default=None,
        description="the robot sent a pose_covariance within the last 30 s of its clock: under the default anchor "
        "policy (auto) its evidence is held while its pose is uncertain, otherwise it is mapped at its odometry "
        "pose; None before the mapper has seen a scan",
    )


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


# -- planning (issue #5): requests are closed, strict and finite; bounds keep every number sane -------------

PLAN_MAX_COORD_M = 1.0e6
Coordinate = Annotated[float, Field(ge=-PLAN_MAX_COORD_M, le=PLAN_MAX_COORD_M)]
UnknownPolicyName = Literal["allow", "penalise", "forbid"]
CostModelName = Literal["octile", "uniform"]


class PlanningRequestModel(BaseModel):
    """Request bodies: unknown fields, NaN/Infinity and type coercions (\"1\" for 1, 1 for true) are refused."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class PointIn(PlanningRequestModel):
    x_m: Coordinate
    y_m: Coordinate


class PoseIn(PlanningRequestModel):
    x_m: Coordinate
    y_m: Coordinate
    yaw_rad: Annotated[float, Field(ge=-100.0, le=100.0)]


class BboxIn(PlanningRequestModel):
    """An axis-aligned box in map metres, min < max."""

    x_min_m: Coordinate
    y_min_m: Coordinate
    x_max_m: Coordinate
    y_max_m: Coordinate

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            msg = "bbox needs x_min_m < x_max_m and y_min_m < y_max_m"
            raise ValueError(msg)
        return self


class PlanRequest(PlanningRequestModel):
    """POST /v1/maps/{map_id}/plan. bbox_m: the region planned over (default: the map's bounds plus 1 m)."""

    start: PointIn
    goal: PointIn
    robot_radius_m: Annotated[float, Field(gt=0.0, le=5.0)] = 0.25
    inflation_m: Annotated[float, Field(ge=0.0, le=10.0, description="graded band beyond the radius")] = 0.5
    unknown: UnknownPolicyName = "penalise"
    cost_model: CostModelName = "octile"
    smooth: bool = False
    max_expansions: Annotated[int, Field(ge=1, le=1 << 40)] | None = None
    time_limit_s: Annotated[float, Field(gt=0.0, le=30.0)] = 2.0
    bbox_m: BboxIn | None = None


class BboxOut(ApiModel):
    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float


class PlanResponse(ApiModel):
    """A least-cost path, cell centres in map metres from start to goal ([[x_m, y_m], ...])."""

    map_id: str
    map_version: int = Field(description="region version of the map the costmap was built from")
    path_m: list[tuple[float, float]]
    length_m: float
    cost: float = Field(description="metres weighted by 1 + cost / 252 per step")
    expansions: int
    elapsed_s: float = Field(description="planner time (the costmap build not included)")
    cost_model: CostModelName
    smoothed_path_m: list[tuple[float, float]] | None = None
    smoothed_length_m: float | None = None
    costmap_bbox_m: BboxOut = Field(description="extent of the costmap planned on")
    costmap_cached: bool = Field(description="the costmap came from the cache (unchanged map, same parameters)")
    dynamic_layer: bool = Field(description="the map's dynamic layer was merged into the costmap")


class RosTime(ApiModel):
    """builtin_interfaces/Time."""

    sec: int
    nanosec: int


class RosHeader(ApiModel):
    """std_msgs/Header."""

    stamp: RosTime
    frame_id: str


class RosPoint(ApiModel):
    x: float
    y: float
    z: float


class RosQuaternion(ApiModel):
    x: float
    y: float
    z: float
    w: float


class RosPose(ApiModel):
    """geometry_msgs/Pose."""

    position: RosPoint
    orientation: RosQuaternion


class RosPoseStamped(ApiModel):
    """geometry_msgs/PoseStamped."""

    header: RosHeader
    pose: RosPose


class NavPath(ApiModel):
    """A plan as ROS nav_msgs/Path (POST .../plan?format=nav_path): frame "map", stamped with the map's time
    (its newest integrated scan); one pose per path point, heading along the path (the last point keeps the
    last segment's heading), z 0."""

    header: RosHeader
    poses: list[RosPoseStamped]


class VfhOverrides(PlanningRequestModel):
    """A few VFH parameters (services/planning/vfh.py VfhParams); omitted ones keep their defaults."""

    threshold: Annotated[float, Field(gt=0.0, le=1.0e5)] | None = None
    smoothing_l: Annotated[int, Field(ge=1, le=36)] | None = None
    s_max_sectors: Annotated[int, Field(ge=1, le=71)] | None = None
    window_cells: Annotated[int, Field(ge=3, le=101, description="odd")] | None = None
    robot_radius_m: Annotated[float, Field(ge=0.05, le=2.0)] | None = None
    stop_margin_m: Annotated[float, Field(ge=0.0, le=2.0)] | None = None
    clip_beyond_target_m: Annotated[float, Field(ge=0.0, le=10.0)] | None = None


class RobotSteerRequest(PlanningRequestModel):
    """POST /v1/robots/{robot_id}/steer: VFH on the robot's local grid at its last reported pose."""

    target: PointIn
    params: VfhOverrides | None = None


class MapSteerRequest(PlanningRequestModel):
    """POST /v1/maps/{map_id}/steer: VFH on the map region of half-size window_m around pose."""

    pose: PoseIn
    target: PointIn
    params: VfhOverrides | None = None
    window_m: Annotated[float, Field(ge=1.0, le=10.0)] = 4.0


class SteerResponse(ApiModel):
    """VFH steering: heading_rad None (with reason) when every direction is blocked."""

    map_id: str
    map_version: int | None = Field(description="region version (map steering); None for a local grid")
    pose: PoseOut
    pose_source: Literal["request", "last_pose", "anchor_pose"]
    heading_rad: float | None
    mode: str = Field(description="free | target | wide | narrow | blocked")
    reason: str | None
    speed_factor: float = Field(description="V / V_max in [0, 1]; 0 when blocked or the stop rule holds")
    blocked_ahead: bool = Field(description="the stop rule: an obstacle within radius + margin ahead")
    density_ahead: float
    sector_rad: float
    threshold: float
    target_sector: int
    histogram_raw: list[float] = Field(description="h_k per sector, sector k at [k, k + 1) sector_rad from +x")
    histogram_smoothed: list[float]
    valleys: list[tuple[int, int]] = Field(description="inclusive (start, end) sector runs, counter-clockwise")
    masked_sectors: list[int] = Field(description="sectors closed by a cell near the robot")
    vfh_resolution_m: float


# ------------------------------------------------------------------ state graph (docs/algorithms.md §9)


class GraphNode(ApiModel):
    id: str = Field(description="class@zone, e.g. corridor@4,3 (zone: the 2 m cell of the node)")
    structure: str
    zone: list[int] | None
    position: list[float] | None = Field(description="mean observed position [x_m, y_m]")
    visits: int


class GraphEdge(ApiModel):
    source: str
    action_deg: int = Field(description="turning action: -90, -60, -30, 0, 30, 60 or 90")
    target: str
    count: int = Field(description="transitions observed, pooled over the fleet")
    probability: float = Field(description="P(target | source, action): MLE, or Dirichlet-smoothed")


class StateGraph(ApiModel):
    map_id: str
    version: int = Field(description="map version the graph was built from")
    smoothing: float
    actions_deg: list[int]
    nodes: list[GraphNode]
    edges: list[GraphEdge]
    robots: dict[str, int] = Field(description="transitions counted per robot")


class StateSpec(ApiModel):
    """A state by id, several states, or a place: {x_m, y_m} (nearest node) or {x_m, y_m, radius_m}."""

    state: Annotated[str, Field(max_length=100)] | None = None
    states: Annotated[list[Annotated[str, Field(max_length=100)]], Field(max_length=1000)] | None = None
    x_m: Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)] | None = None
    y_m: Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)] | None = None
    radius_m: Annotated[float, Field(allow_inf_nan=False, gt=0, le=1e4)] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> Self:
        by_id = self.state is not None or self.states is not None
        by_place = self.x_m is not None or self.y_m is not None
        if by_id == by_place or (by_place and (self.x_m is None or self.y_m is None)):
            msg = "give either state / states, or x_m and y_m (and optionally radius_m)"
            raise ValueError(msg)
        if self.state is not None and self.states is not None:
            msg = "give state or states, not both"
            raise ValueError(msg)
        return self


class RouteRequest(ApiModel):
    start: StateSpec
    goal: StateSpec
    smoothing: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=100.0)] = 0.0


class RouteStep(ApiModel):
    action_deg: int
    state: str
    position: list[float] | None
    probability: float


class RouteResult(ApiModel):
    map_id: str
    version: int
    start: str
    goals: list[str]
    steps: list[RouteStep]
    probability: float = Field(description="product of the steps' transition probabilities")


# ------------------------------------------------------------------ wall lines (docs/algorithms.md §7)


class WallSegmentOut(ApiModel):
    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float
    rho_m: float = Field(description="distance of the line from the map origin (>= 0)")
    theta_rad: float = Field(description="direction of the line's normal, in [0, 2 pi)")
    cov_rho_theta: list[list[float]] = Field(description="2 x 2 covariance of (rho_m, theta_rad)")
    support: int = Field(description="sonar returns fitted")
    robot_ids: list[str]
    length_m: float


class WallLines(ApiModel):
    map_id: str
    version: int
    segments: list[WallSegmentOut]


# ------------------------------------------------------------------ live viewer (issue #8): GET .../events


class TileRef(ApiModel):
    """A global tile of the map; version: the tile's version (snapshots), None in a change record."""

    tx: int
    ty: int
    version: int | None = None


class ViewerRobot(ApiModel):
    """One robot on the map as the viewer draws it; numbers rounded (mm, 4 significant digits)."""

    robot_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    pose_covariance: list[float] | None = Field(description="row-major 3x3 covariance of (x, y, yaw)")
    footprint_radius_m: float | None = Field(
        default=None, description="the robot's footprint from its config (m); None: the viewer's robot radius")
    last_seen_unix_s: float | None
    stale: bool = Field(description="no scan for longer than the stream's stale_after_s")


class SnapshotEvent(ApiModel):
    """``snapshot`` (a new stream) or ``resync`` (the change log no longer reaches back to the client's id):
    every tile with data and its version at map version ``version``, then the stream goes on from there."""

    map_id: str
    version: int
    summary: MapSummary
    tiles: list[TileRef]
    reason: str | None = None


class TilesEvent(ApiModel):
    """``tiles``: the tiles changed by the map's change record ``version``."""

    map_id: str
    version: int
    tiles: list[TileRef]


class PosesEvent(ApiModel):
    """``poses``: robots on the map whose pose or stale state changed (all of them on a new connection);
    ``removed``: robots no longer on the map. ``version``: the map version the stream had reached."""

    map_id: str
    version: int
    robots: list[ViewerRobot]
    removed: list[str] = Field(default_factory=list)


class PlanIn(PlanRequest):
    """POST /v1/maps/{map_id}/plans: a plan request (as POST .../plan) that is also published to viewers."""

    label: Annotated[str, Field(max_length=80)] | None = None
    goal_yaw_rad: Annotated[float, Field(ge=-100.0, le=100.0, description="the heading wanted at the goal "
                                         "(the viewer's drag on the goal); published, not planned for")] | None = None


class PublishedPlan(ApiModel):
    """``plan`` event and the answer of POST /v1/maps/{map_id}/plans."""

    plan_id: str
    map_id: str
    label: str | None
    start: tuple[float, float]
    goal: tuple[float, float]
    goal_yaw_rad: float | None = None
    robot_radius_m: float
    created_unix_s: float
    plan: PlanResponse
