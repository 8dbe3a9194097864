"""The mapper's settings: model, resolution, fusion, local grids, anchor policy, limits (one frozen dataclass,
shared by ``sonarmap serve`` and ``sonarmap mapper``; services/commands/mapper.py builds it from the flags)."""

from __future__ import annotations

from dataclasses import dataclass, field

from schemas.models import FusionMode, OrderingName, SensorModelName
from services.mapper.assembly import AnchorPolicy, resolution_factor
from services.mapper.sensor_model import SonarModelParams
from services.runtime.errors import BadRequestError


@dataclass(frozen=True)
class MapperSettings:
    resolution_m: float = 0.05
    model: SensorModelName = "uncertainty"
    params: SonarModelParams = field(default_factory=SonarModelParams)
    # Rate limit of docs/algorithms.md §2.6: readings of a sensor that has not moved a cell or turned 5 deg
    # since its last integrated reading are not independent evidence; skip them.
    min_move_cells: float = 1.0
    min_turn_deg: float = 5.0
    queue_capacity: int = 100_000
    # Observations the mapper thread takes from its queue at once, at most (it takes only what is queued, so
    # batches stay small while it keeps up). Under load a robot's scans of one batch share one kernel call and
    # one fusion: at 188 robots, 2,048 against 512 took the mapper from 515 to 481 us a scan, and its time holding
    # the GIL from 274 to 235 us (bench/bench_stages.py --batch; assembly 81 to 35 us). The map does not depend
    # on it (docs/performance.md). The map's lock is held for a batch: about 1 s at most on this 2-core machine.
    batch_max: int = 2048
    # Robots' kernel calls of one batch run on this many threads (each writes its own local grid; the
    # kernels release the GIL). 1: all on the mapper thread.
    integrate_threads: int = 2
    # Per-map model overrides (map_id -> model); other maps use ``model``.
    map_models: tuple[tuple[str, SensorModelName], ...] = ()
    # Cell ordering of the uncertainty-aware update (docs/algorithms.md §3.9: hard scored best).
    ordering: OrderingName = "hard"
    # A reading whose sensor position is this uncertain (90% semi-major axis) carries too little
    # information for its cost (the expanded footprint grows with it): skip it.
    max_position_ellipse_m: float = 1.0
    max_heading_sigma_rad: float = 0.5
    # Odometry-only robots on uncertainty-aware maps: each reading is spread over the pose error
    # accumulated since the robot's reference pose, which moves on once that error's 90% ellipse passes
    # ref_ellipse_m or its heading sigma ref_heading_sigma_deg (docs/sensor_model.md: the error of the
    # reference itself is common to all the readings taken from it, so it moves them together).
    ref_ellipse_m: float = 0.15
    ref_heading_sigma_deg: float = 3.0
    # Long echoes and the ring (docs/sensor_model.md §3), opt-in: a sonar echo more than multipath_step_m
    # longer than the echo of a sonar whose axis lies within multipath_neighbour_deg of its own, in the same
    # scan, is taken as specular or multipath and skipped (reason "multipath"). 0 deg (the default): off,
    # because it also skips the echoes through doorways; off as well with params.no_echo == "free", where a
    # skipped echo would read as free space. 45 deg suits multipath-heavy places (smooth walls, glass).
    multipath_neighbour_deg: float = 0.0
    multipath_step_m: float = 0.5
    # Sonar + IR fusion of docs/algorithms.md §8.4 (robots with IR sensors): independent evidence summed in
    # log-odds, or co-located pairs passing the gate fused first ("gated"; "ci": covariance intersection).
    fusion: FusionMode = "independent"
    map_fusion: tuple[tuple[str, FusionMode], ...] = ()
    # Keep the short-term dynamic layer of 8.4 (never fused into the static map) for these maps
    # ("*": every map). It costs a second pass over each scan's footprint.
    dynamic_maps: tuple[str, ...] = ()
    # Local robot-centred grids (docs/algorithms.md §10): window size and cell size (None: the map's).
    local_size_cells: int = 200
    local_resolution_m: float | None = None
    # 10.4: what to do with evidence whose anchor is more uncertain than half a cell: "auto" holds it for
    # robots with a localiser (they will report a certain pose again) and inserts it for odometry-only
    # robots (held, their evidence would never reach the map); "hold" and "insert" do so for every robot.
    anchor_policy: AnchorPolicy = "auto"
    # A robot has a localiser while its last pose_covariance is at most this old on its own clock (same
    # boot epoch): robot time, not the wall clock, so a replay decides the same.
    localiser_timeout_s: float = 30.0
    # Initial per-map weights of robots' contributions (map_id, robot_id, weight); 0 removes one.
    contribution_weights: tuple[tuple[str, str, float], ...] = ()

    @property
    def local_res_m(self) -> float:
        return self.local_resolution_m if self.local_resolution_m is not None else self.resolution_m

    def __post_init__(self) -> None:
        resolution_factor(self.resolution_m, self.local_res_m)  # refuse a bad pair at start, not per map
        if not 1 <= self.integrate_threads <= 64:
            msg = f"integrate_threads must be within [1, 64], got {self.integrate_threads}"
            raise BadRequestError(msg)
        if not 0.0 <= self.multipath_neighbour_deg <= 180.0:
            msg = f"multipath_neighbour_deg must be within [0, 180], got {self.multipath_neighbour_deg}"
            raise BadRequestError(msg)
        if not 0.0 < self.multipath_step_m <= 100.0:
            msg = f"multipath_step_m must be within (0, 100], got {self.multipath_step_m}"
            raise BadRequestError(msg)
        if not 20 <= self.local_size_cells <= 4000:
            msg = f"local_size_cells must be within [20, 4000], got {self.local_size_cells}"
            raise BadRequestError(msg)

    @property
    def multipath_rule(self) -> bool:
        """Whether long echoes are checked against their neighbours (``multipath_neighbour_deg``)."""
        return self.multipath_neighbour_deg > 0.0 and self.params.no_echo == "skip"

    def model_for(self, map_id: str) -> SensorModelName:
        return dict(self.map_models).get(map_id, self.model)

    def fusion_for(self, map_id: str) -> FusionMode:
        return dict(self.map_fusion).get(map_id, self.fusion)

    def dynamic_for(self, map_id: str) -> bool:
        return "*" in self.dynamic_maps or map_id in self.dynamic_maps
