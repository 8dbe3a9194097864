"""The long-echo rule (MapperSettings.multipath_neighbour_deg, opt-in; docs/sensor_model.md §3): a sonar echo
more than ``multipath_step_m`` longer than the echo of a sonar whose axis lies within ``multipath_neighbour_deg``
of its own, in the same scan, is skipped as specular or multipath and counted so.

The jitted rule is checked against a plain twin; through the mapper, a scan with the rule on gives the map
of the same scan with those readings sent as no echo and the rule off, bit for bit.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from clients.sim.robot import SimRobot
from schemas.wire import MountPose, RobotConfig, Scan, SensorSpec
from services.commands.flags import add_mapping_flags
from services.commands.mapper import mapper_settings
from services.mapper.scan_prep import mark_long_echoes, sonar_neighbours
from services.mapper.sensor_model import SonarModelParams
from services.mapper.service import MapperService, MapperSettings
from services.runtime.errors import BadRequestError
from services.runtime.observation import Observation

RULE = {"multipath_neighbour_deg": 45.0}  # the rule as docs/sensor_model.md measures it


def plain_long_echoes(ranges: list[float], yaw_deg: list[float], sonar: list[bool], within_deg: float,
                      step_m: float) -> list[bool]:  # fmt: skip
    """Which readings the rule skips, written out: every pair, every angle folded into [0, 180]."""
    out = []
    for k, rk in enumerate(ranges):
        hit = False
        if sonar[k] and math.isfinite(rk):
            for j, rj in enumerate(ranges):
                turn = abs((yaw_deg[j] - yaw_deg[k] + 180.0) % 360.0 - 180.0)
                if j != k and sonar[j] and math.isfinite(rj) and turn <= within_deg and rj < rk - step_m:
                    hit = True
        out.append(hit)
    return out


def test_the_jitted_rule_matches_its_plain_twin() -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        m = int(rng.integers(1, 17))
        yaw = rng.uniform(-360.0, 360.0, m)
        sonar = rng.random(m) < 0.85
        ranges = rng.uniform(0.1, 5.0, m)
        ranges[rng.random(m) < 0.2] = np.nan
        within, step = float(rng.uniform(0.0, 90.0)), float(rng.uniform(0.05, 2.0))
        expected = plain_long_echoes(list(ranges), list(yaw), list(sonar), within, step)
        got = ranges.copy()
        n = mark_long_echoes(got, sonar_neighbours(np.radians(yaw), sonar, math.radians(within)), step)
        assert n == sum(expected)
        assert np.array_equal(np.isnan(got), np.isnan(ranges) | np.array(expected, dtype=bool))
        keep = ~np.isnan(got)
        assert np.array_equal(got[keep], ranges[keep])


def test_every_echo_is_judged_on_the_ranges_as_they_came() -> None:
    # 1 m, 2 m, 3 m on three neighbouring axes: 2 m is skipped for the 1 m echo, and 3 m is skipped too,
    # for the 2 m echo it still compares with (not for a NaN that skipping the 2 m one would leave).
    nb = sonar_neighbours(np.radians([0.0, 20.0, 40.0]), np.ones(3, dtype=bool), math.radians(25.0))
    assert nb.tolist() == [[False, True, False], [True, False, True], [False, True, False]]
    ranges = np.array([1.0, 2.0, 3.0])
    assert mark_long_echoes(ranges, nb, 0.5) == 2
    assert ranges[0] == 1.0 and np.isnan(ranges[1:]).all()
    # The wrap at 180 deg: -170 and 170 are 20 deg apart; IR rangers are never compared.
    nb = sonar_neighbours(np.radians([-170.0, 170.0, 175.0]), np.array([True, True, False]), math.radians(25.0))
    assert nb.tolist() == [[False, True, False], [True, False, False], [False, False, False]]


def ring_config(yaws_deg: list[float]) -> RobotConfig:
    sensors = [SensorSpec(kind="sonar", mount=MountPose(x_m=0.1 * math.cos(math.radians(y)),
                                                        y_m=0.1 * math.sin(math.radians(y)), yaw_deg=y),
                          beam_width_deg=30.0, min_range_m=0.15, max_range_m=5.0) for y in yaws_deg]  # fmt: skip
    return RobotConfig(robot_id="r1", map_id="m", sensors=sensors)


def scans(config: RobotConfig, ranges: list[float | None], n: int = 6) -> list[Observation]:
    """A robot driving 0.2 m a scan along +x, the same ranges each time."""
    out = []
    for k in range(n):
        scan = Scan(robot_id="r1", epoch=1, seq=k, stamp_ns=10**9 + k * 10**8,
                    odom={"x_m": 0.2 * k, "y_m": 0.0, "yaw_rad": 0.0}, ranges_m=ranges)  # fmt: skip
        out.append(Observation(k + 1, "r1", "m", config, scan))
    return out


def not_mapped(service: MapperService) -> dict[str, int]:
    accounts, _ = service.robot_accounts("r1")
    return dict(accounts["m"]["not_mapped"])  # type: ignore[call-overload]


@pytest.mark.parametrize("model", ["uncertainty", "halting"])
def test_a_long_echo_between_nearer_neighbours_maps_as_no_echo(model: str) -> None:
    config = ring_config([-40.0, -20.0, 0.0, 20.0, 40.0, 90.0])
    # The 0 deg echo is 2.2 m longer than its neighbours': skipped. The 90 deg one has no neighbour.
    ring = [1.2, 1.1, 3.3, 1.15, 1.3, 4.5]
    ruled = MapperService(MapperSettings(model=model, **RULE))  # type: ignore[arg-type]
    ruled.apply(scans(config, ring))
    plain = MapperService(MapperSettings(model=model, multipath_neighbour_deg=0.0))  # type: ignore[arg-type]
    plain.apply(scans(config, [1.2, 1.1, None, 1.15, 1.3, 4.5]))
    assert ruled.get_map("m").tiles.digest() == plain.get_map("m").tiles.digest()
    assert not_mapped(ruled).get("multipath") == 6
    assert not_mapped(plain).get("no_echo") == 6 and "multipath" not in not_mapped(plain)
    # Off, the long echo is mapped: the map differs, nothing is counted as multipath.
    off = MapperService(MapperSettings(model=model, multipath_neighbour_deg=0.0))  # type: ignore[arg-type]
    off.apply(scans(config, ring))
    assert off.get_map("m").tiles.digest() != ruled.get_map("m").tiles.digest()
    assert "multipath" not in not_mapped(off)


def test_echoes_without_neighbours_or_within_the_step_are_kept() -> None:
    config = ring_config([0.0, 90.0, 180.0, -90.0])  # a sparse ring: no axes within 45 deg
    service = MapperService(MapperSettings(**RULE))
    service.apply(scans(config, [0.5, 4.0, 0.6, 3.0]))
    assert "multipath" not in not_mapped(service)
    close = MapperService(MapperSettings(**RULE))  # neighbours, but 0.4 m apart: within the step
    close.apply(scans(ring_config([0.0, 20.0]), [1.0, 1.4]))
    assert "multipath" not in not_mapped(close)


def test_with_no_echo_free_the_rule_is_off() -> None:
    """With no_echo="free" a skipped echo would read as free space to the free range: the rule stays off."""
    settings = MapperSettings(params=SonarModelParams(no_echo="free"), **RULE)
    assert not settings.multipath_rule and MapperSettings(**RULE).multipath_rule
    assert not MapperSettings().multipath_rule  # off by default
    service = MapperService(settings)
    service.apply(scans(ring_config([-20.0, 0.0, 20.0]), [1.0, 3.0, 1.0]))
    assert "multipath" not in not_mapped(service)


def test_a_p3dx_in_the_office_skips_some_echoes_and_says_so() -> None:
    sim = SimRobot("r1", "office", route=0, sensors="p3dx16", map_id="m", seed=3)
    config = sim.config()
    obs = [Observation(k + 1, "r1", "m", config, sim.next_scan()) for k in range(120)]
    service = MapperService(MapperSettings(**RULE))
    service.apply(obs)
    echoes = sum(r is not None for o in obs for r in o.scan.ranges_m)
    skipped = not_mapped(service).get("multipath", 0)
    assert 0.05 * echoes < skipped < 0.5 * echoes  # docs/sensor_model.md: about a third
    default = MapperService()
    default.apply(obs)
    assert "multipath" not in not_mapped(default)


@pytest.mark.parametrize(("field", "value"), [("multipath_neighbour_deg", -1.0), ("multipath_neighbour_deg", 181.0),
                                              ("multipath_step_m", 0.0), ("multipath_step_m", math.inf)])
def test_bad_settings_are_refused(field: str, value: float) -> None:
    with pytest.raises(BadRequestError, match=field):
        MapperSettings(**{field: value})  # type: ignore[arg-type]


def test_the_flags_reach_the_settings() -> None:
    p = argparse.ArgumentParser()
    add_mapping_flags(p)
    default = mapper_settings(p.parse_args([]))
    assert (default.multipath_neighbour_deg, default.multipath_step_m, default.multipath_rule) == (0.0, 0.5, False)
    on = mapper_settings(p.parse_args(["--multipath-neighbour-deg", "45", "--multipath-step-m", "1.5"]))
    assert (on.multipath_neighbour_deg, on.multipath_step_m, on.multipath_rule) == (45.0, 1.5, True)
    # A value out of range stops the command with the setting's message, not a traceback.
    with pytest.raises(SystemExit, match="multipath_neighbour_deg must be within"):
        mapper_settings(p.parse_args(["--multipath-neighbour-deg", "-5"]))
