"""Hypothesis on MapperService.apply: scans that passed the wire checks but sit at their limits (ranges at
r_min / r_max / none, robots up to 1e6 m out, covariances from 0 to 1e6, extreme stamps, 120 deg and
1e-6 deg beams, 50 m ranges) keep every map, local grid, contribution and dynamic layer finite, for every
sensor model, fusion mode and the IR path, whatever the batching. Robots jumping 1e5 m between scans
have their own tests below (two bugs this suite found, fixed in the mapper)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.presets import p3dx16
from schemas.wire import MAX_COORD_M, MountPose, Pose2D, RobotConfig, Scan, SensorSpec
from services.mapper.local_grid import LocalGrid
from services.mapper.service import MapperService, MapperSettings
from services.mapper.tiles import TileMap
from services.runtime.observation import Observation

FUZZ = settings(max_examples=10, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
# One map per model and path; a robot of each config on each.
MAPS = ("halting", "simplified", "uncertainty", "case4", "gated", "ci", "dynamic")
# On these maps a yaw variance over 1e-2 rad^2 is left to test_known_bug_huge_yaw_variance_on_uncertain_maps.
UNCERTAIN_MAPS = ("uncertainty", "case4")
SETTINGS = MapperSettings(
    map_models=(("simplified", "simplified"), ("uncertainty", "uncertainty"), ("case4", "case4")),
    map_fusion=(("gated", "gated"), ("ci", "ci")), dynamic_maps=("dynamic",), local_size_cells=60,
)


def _configs(map_id: str) -> list[RobotConfig]:
    sonars = [SensorSpec.model_validate(s) for s in p3dx16()]
    # IR sensors co-located with four front sonars (pairs for the gated and CI fusion), one with r_min 0.
    irs = [SensorSpec(kind="ir", mount=s.mount, beam_width_deg=3.0, min_range_m=0.0 if k == 0 else 0.1,
                      max_range_m=1.5) for k, s in enumerate(sonars[2:6])]
    edge = [SensorSpec(kind="sonar", mount=MountPose(x_m=10.0, y_m=-10.0, yaw_deg=-360.0), beam_width_deg=120.0,
                       min_range_m=0.0, max_range_m=50.0),
            SensorSpec(kind="sonar", mount=MountPose(x_m=0.0, y_m=0.0, yaw_deg=360.0), beam_width_deg=1e-6,
                       min_range_m=49.0, max_range_m=50.0)]
    return [RobotConfig(robot_id=f"{map_id}-sonar", map_id=map_id, sensors=sonars),
            RobotConfig(robot_id=f"{map_id}-ir", map_id=map_id, sensors=sonars + irs),
            RobotConfig(robot_id=f"{map_id}-edge", map_id=map_id, sensors=edge + irs[:1],
                        motion_model={"kind": "segment", "preset": "table3_measured"})]


CONFIGS = {m: _configs(m) for m in MAPS}
# Largest box one fusion may diff: a 50 m reading's footprint at 5 cm is 2000 x 2000 cells, a few metres
# of motion and the uncertainty model's widening added. Far more means a box spanning a jump.
MAX_FUSED_CELLS = 16_000_000


@pytest.fixture(autouse=True)
def bounded_fusion_boxes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail fast (instead of allocating gigabytes or terabytes) when a fusion's dense box is unbounded."""
    take = LocalGrid.take_increment

    def guarded(self: LocalGrid, box: tuple[int, int, int, int], *args: Any) -> Any:
        w, h = box[2] - box[0] + 1, box[3] - box[1] + 1
        assert w * h <= MAX_FUSED_CELLS, f"a fusion diffs a dense box of {w} x {h} cells"
        return take(self, box, *args)

    monkeypatch.setattr(LocalGrid, "take_increment", guarded)
coords = st.sampled_from([0.0, 1e5, -1e5, MAX_COORD_M, -MAX_COORD_M, 12.5]) | st.floats(-1e5, 1e5)
steps = st.sampled_from([0.0, 0.01, 2.0, -2.0]) | st.floats(-2.0, 2.0)
yaws = st.sampled_from([0.0, 4 * math.pi, -4 * math.pi, math.pi]) | st.floats(-4 * math.pi, 4 * math.pi)
variances = st.sampled_from([0.0, 1e-300, 1e-12, 1e-4, 1.0, 1e6])


@st.composite
def covariances(draw: st.DrawFn, max_yaw_variance: float = 1e6) -> list[float] | None:
    """None (the server's motion model) or a PSD 3x3: diagonal, x-y correlated by |rho| <= 1."""
    if draw(st.booleans()):
        return None
    d = [draw(variances), draw(variances), draw(variances.filter(lambda v: v <= max_yaw_variance))]
    rho = draw(st.sampled_from([0.0, 0.5, -0.999, 1.0]))
    c01 = rho * math.sqrt(d[0] * d[1]) * (1 - 1e-12)
    return [d[0], c01, 0.0, c01, d[1], 0.0, 0.0, 0.0, d[2]]


@st.composite
def ranges_for(draw: st.DrawFn, config: RobotConfig) -> list[float | None]:
    out: list[float | None] = []
    for s in config.sensors:
        lo, hi = s.min_range_m, s.max_range_m
        out.append(draw(st.sampled_from([None, lo, hi, 0.5 * (lo + hi)]) | st.floats(lo, hi)))
    return out


@st.composite
def observation_lists(draw: st.DrawFn, map_id: str) -> list[Observation]:
    """1-6 scans of the map's robots: each robot starts anywhere (up to MAX_COORD_M out) and then moves by
    at most 2 m a scan (a teleport is test_known_bug_held_evidence_fused_across_a_jump's case)."""
    n = draw(st.integers(1, 6))
    stamps = sorted(draw(st.lists(st.sampled_from([0, 1, 10**9, 2**62, 2**63 - 1]) | st.integers(0, 2**63 - 1),
                                  min_size=n, max_size=n)))
    last: dict[str, tuple[float, float]] = {}
    out = []
    for seq in range(n):
        config = draw(st.sampled_from(CONFIGS[map_id]))
        if config.robot_id in last:
            x0, y0 = last[config.robot_id]
            x = max(-MAX_COORD_M, min(MAX_COORD_M, x0 + draw(steps)))
            y = max(-MAX_COORD_M, min(MAX_COORD_M, y0 + draw(steps)))
        else:
            x, y = draw(coords), draw(coords)
        last[config.robot_id] = (x, y)
        scan = Scan(robot_id=config.robot_id, epoch=1, seq=seq, stamp_ns=stamps[seq],
                    odom=Pose2D(x_m=x, y_m=y, yaw_rad=draw(yaws)), ranges_m=draw(ranges_for(config)),
                    pose_covariance=draw(covariances(1e-2 if map_id in UNCERTAIN_MAPS else 1e6)))
        out.append(Observation(seq + 1, config.robot_id, map_id, config, scan))
    return out


def _finite(tm: TileMap) -> bool:
    return all(np.isfinite(a).all() for a in tm.to_arrays().values())


def assert_all_finite(service: MapperService, poses: dict[str, tuple[float, float]]) -> None:
    for map_id in service.map_ids():
        state = service.get_map(map_id)
        grids: list[Any] = [g.tiles for g in state.locals.values()] + [g.fused for g in state.locals.values()]
        assert _finite(state.tiles), map_id
        assert all(_finite(t) for t in [*grids, *state.contributions.values()]), map_id
        if state.dynamic is not None:
            assert _finite(state.dynamic.tilemap), map_id
        x, y = poses[map_id]
        region, *_ = state.read_region((x - 6.0, y - 6.0, x + 6.0, y + 6.0), 10**7)  # what the api reads
        assert region.size and np.isfinite(region).all()
        summary = state.summary()
        assert summary.scans_integrated >= 1
    for robot_id in {o for m in MAPS for o in (c.robot_id for c in CONFIGS[m])}:
        tracked = service.robot_pose(robot_id)
        if tracked is not None:
            assert np.isfinite(tracked[0]).all() and np.isfinite(tracked[1]).all()


@pytest.mark.parametrize("map_id", MAPS)
def test_extreme_valid_scans_keep_every_map_finite(map_id: str) -> None:
    FUZZ(given(data=st.data())(stays_finite))(map_id)


@pytest.mark.slow
@pytest.mark.parametrize("map_id", MAPS)
def test_extreme_valid_scans_keep_every_map_finite_many(map_id: str) -> None:
    settings(FUZZ, max_examples=60)(given(data=st.data())(stays_finite))(map_id)


def stays_finite(map_id: str, data: st.DataObject) -> None:
    obs = data.draw(observation_lists(map_id))
    service = MapperService(SETTINGS)
    service.apply(obs)
    assert_all_finite(service, {o.map_id: (o.scan.odom.x_m, o.scan.odom.y_m) for o in obs})
    # The same scans again, in one more batch: still finite, and applied deterministically.
    twin = MapperService(SETTINGS)
    twin.apply(obs[:1])
    twin.apply(obs[1:])
    assert [twin.get_map(m).tiles.digest() for m in twin.map_ids()] == [
        service.get_map(m).tiles.digest() for m in service.map_ids()]


# Found by this suite: the too-uncertain test looked at the x-y ellipse only, so a valid scan with a huge
# yaw variance made the uncertain wrapper refuse the batch. Now heading uncertainty skips the readings too.
@pytest.mark.parametrize("model", ["uncertainty", "case4"])
def test_huge_yaw_variance_on_uncertain_maps_skips_the_readings(model: str) -> None:
    config = CONFIGS["halting"][0]
    scan = Scan(robot_id=config.robot_id, epoch=1, seq=0, stamp_ns=0, odom=Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0),
                ranges_m=[None] * 15 + [0.15], pose_covariance=[0.0] * 8 + [1e6])
    service = MapperService(MapperSettings(model=model))  # type: ignore[arg-type]
    service.apply([Observation(1, config.robot_id, "halting", config, scan)])
    assert_all_finite(service, {"halting": (0.0, 0.0)})


def _jump(config: RobotConfig, covs: tuple[list[float] | None, list[float] | None]) -> list[Observation]:
    return [Observation(seq + 1, config.robot_id, "m", config,
                        Scan(robot_id=config.robot_id, epoch=1, seq=seq, stamp_ns=seq,
                             odom=Pose2D(x_m=x, y_m=x, yaw_rad=0.0), ranges_m=[1.0] * len(config.sensors),
                             pose_covariance=cov))
            for seq, (x, cov) in enumerate(zip((0.0, 1e5), covs, strict=True))]


# Found by this suite: held evidence was fused as one dense box with the next certain scan's footprint,
# so a robot relocalising far away allocated the bounding box of both. Held boxes now stay apart.
@pytest.mark.parametrize("batches", [1, 2])
def test_held_evidence_is_fused_in_bounded_boxes_across_a_jump(batches: int) -> None:
    obs = _jump(CONFIGS["halting"][0], ([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0.1], [0.0] * 9))
    service = MapperService(MapperSettings())
    for part in (obs,) if batches == 1 else ([o] for o in obs):
        service.apply(part)


@pytest.mark.parametrize("model", ["halting", "uncertainty", "case4"])
def test_robot_jump_within_one_batch_fuses_bounded_boxes(model: str) -> None:
    # A robot (with IR sensors too: integrated between its sonar readings) that jumps 1e5 m between two
    # scans of one batch: its evidence is never fused over a dense box spanning the jump. (It was, in a
    # working-tree state of the one-fusion-per-batch change; 77687c2 as committed passes.)
    for config in CONFIGS["halting"]:
        service = MapperService(MapperSettings(model=model))  # type: ignore[arg-type]
        service.apply(_jump(config, (None, None)))
        assert_all_finite(service, {"m": (1e5, 1e5)})
