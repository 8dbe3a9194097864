"""Every robot is mapped with the defaults, and what is not mapped is counted per robot and reason (issue 13).

The anchor policy ``auto`` (default) inserts the evidence of an odometry-only robot, whose pose never
becomes certain again, and holds that of a robot with a localiser while its pose is uncertain; the
accounts (services/mapper/accounting.py) count each reading once: mapped, or not and why.
"""

from __future__ import annotations

import logging
import math

import pytest

from clients.sim.robot import SimRobot
from services.mapper.map_state import MapState
from services.mapper.service import MapperService, MapperSettings
from services.runtime.observation import Observation

LOCALISED = (0.01, 0.0025)
# A localiser that has lost track: 10 cm and 1 deg, far over half a 5 cm cell at the window's edge.
LOST = [0.1**2, 0.0, 0.0, 0.0, 0.1**2, 0.0, 0.0, 0.0, math.radians(1.0) ** 2]


def drive(n: int, *, localised: bool = False, seed: int = 4) -> list[Observation]:
    """A P3-DX driving the office world's first route (16 m straight along y = 7 m in 400 scans)."""
    sim = SimRobot("r1", "office", route=0, sensors="p3dx16", map_id="m", seed=seed,
                   localiser_sigma=LOCALISED if localised else None)
    config = sim.config()
    return [Observation(k + 1, "r1", "m", config, sim.next_scan()) for k in range(n)]


def halting(**kw: object) -> MapperService:
    # A conventional map: there the anchor policy decides (the uncertainty model spreads the pose error).
    return MapperService(MapperSettings(model="halting", **kw))  # type: ignore[arg-type]


def account(service: MapperService) -> dict[str, object]:
    accounts, current = service.robot_accounts("r1")
    assert current == "m"
    return accounts["m"]


def total_readings(obs: list[Observation]) -> int:
    return sum(len(o.scan.ranges_m) for o in obs)


def x_extent_m(service: MapperService) -> tuple[float, float]:
    b = service.get_map("m").summary().bounds
    return b.x_min_m, b.x_max_m


def balanced(service: MapperService, obs: list[Observation]) -> None:
    """Every reading is counted once: mapped, skipped for a reason, or held (and maybe fused later)."""
    acc = service.get_map("m").accounts["r1"]
    assert acc.mapped + sum(acc.not_mapped.values()) - acc.held_then_fused == total_readings(obs)
    assert acc.not_mapped["held"] == acc.held + acc.held_then_fused


def test_odometry_only_robot_is_mapped_over_its_whole_path_by_default() -> None:
    obs = drive(400)
    assert all(o.scan.pose_covariance is None for o in obs)
    start_x, end_x = obs[0].scan.odom.x_m, obs[-1].scan.odom.x_m
    assert end_x - start_x > 15.0  # a 16 m run

    auto, hold = halting(), halting(anchor_policy="hold")
    assert auto.settings.anchor_policy == "auto"
    auto.apply(obs)
    hold.apply(obs)
    # auto: its evidence reaches the map along the whole path (the sonars see 5 m ahead of its end).
    x0, x1 = x_extent_m(auto)
    assert x0 <= start_x and x1 >= end_x
    acc = account(auto)
    assert acc["localiser"] is False and "held" not in acc["not_mapped"]
    assert acc["mapped"] > 0.35 * total_readings(obs)
    assert auto.get_map("m").fusions_uncertain > 0  # inserted although over half a cell (10.4)
    # hold: only the first few metres, until its covariance passed half a cell; the rest is held, and says so.
    hx1 = x_extent_m(hold)[1]
    assert hx1 - start_x < 0.4 * (end_x - start_x)
    held = account(hold)
    assert held["not_mapped"]["held"] > 4 * held["mapped"]
    assert held["held_then_fused"] == 0
    balanced(auto, obs)
    balanced(hold, obs)
    # The skips both share: the same readings, the same reasons.
    for reason in ("rate_limit", "no_echo"):
        assert acc["not_mapped"][reason] == held["not_mapped"][reason] > 0


def test_robot_with_a_localiser_is_held_while_lost_then_fused_under_auto() -> None:
    obs = drive(300, localised=True)
    lost = [Observation(o.jseq, o.robot_id, o.map_id, o.config, o.scan.model_copy(update={"pose_covariance": LOST}))
            if 100 <= k < 160 else o for k, o in enumerate(obs)]
    service = halting()
    service.apply(lost[:160])
    acc = service.get_map("m").accounts["r1"]
    assert acc.localiser and acc.held > 0 and acc.held_then_fused == 0  # held while lost
    balanced(service, lost[:160])
    service.apply(lost[160:])
    # Certain again: everything held is in the map now.
    assert acc.held == 0 and acc.held_then_fused == acc.not_mapped["held"] > 0
    assert service.get_map("m").locals["r1"].held is None
    balanced(service, lost)
    # The same stream under insert fuses the same evidence, only earlier: the same readings are mapped.
    inserted = halting(anchor_policy="insert")
    inserted.apply(lost)
    assert account(inserted)["mapped"] == account(service)["mapped"]


def test_a_localiser_that_goes_silent_counts_as_odometry_only_after_the_timeout() -> None:
    obs = drive(450, localised=True)
    # The localiser stops after 50 scans (5 s): odometry grows the covariance from its last report.
    silent = [o if k < 50 else Observation(o.jseq, o.robot_id, o.map_id, o.config,
                                           o.scan.model_copy(update={"pose_covariance": None}))
              for k, o in enumerate(obs)]
    service = halting(localiser_timeout_s=30.0)
    service.apply(silent[:300])  # 25 s of silence: still a localiser, its uncertain evidence held
    acc = service.get_map("m").accounts["r1"]
    assert acc.localiser and acc.held > 0
    service.apply(silent[300:])  # 40 s: odometry only now; what was held goes in with the rest
    assert not acc.localiser and acc.held == 0 and acc.held_then_fused > 0
    balanced(service, silent)
    assert x_extent_m(service)[1] >= silent[-1].scan.odom.x_m


def test_counts_per_reason_rate_limit_repeated_pose_no_echo() -> None:
    first = drive(1)[0]
    # Two sonars hear nothing (null: no echo within range).
    first = Observation(1, "r1", "m", first.config,
                        first.scan.model_copy(update={"ranges_m": [*first.scan.ranges_m[:-2], None, None]}))
    echoes = sum(r is not None for r in first.scan.ranges_m)
    silent = len(first.scan.ranges_m) - echoes
    assert echoes and silent == 2
    standing = [Observation(k + 1, "r1", "m", first.config, first.scan.model_copy(update={"seq": k}))
                for k in range(20)]
    service = halting()
    service.apply(standing)
    acc = account(service)
    assert acc["mapped"] == echoes
    assert acc["not_mapped"] == {"repeated_pose": 19 * echoes, "no_echo": 20 * silent}
    # Creeping forward 1 cm a scan: the rate limit (docs/algorithms.md §2.6), not a repeated pose.
    creeping = [Observation(k + 1, "r1", "m", first.config, first.scan.model_copy(update={
        "seq": k, "stamp_ns": first.scan.stamp_ns + k * 10**8,
        "odom": first.scan.odom.model_copy(update={"x_m": first.scan.odom.x_m + 0.01 * k})})) for k in range(20)]
    slow = halting()
    slow.apply(creeping)
    counts = account(slow)["not_mapped"]
    assert counts["rate_limit"] > 10 * echoes and "repeated_pose" not in counts
    assert account(slow)["mapped"] + counts["rate_limit"] == 20 * echoes
    assert service.integrator.readings_skipped == 19 * echoes + 20 * silent  # the global counter agrees


def test_too_uncertain_readings_are_counted_per_robot() -> None:
    obs = drive(80)
    strict = MapperService(MapperSettings(model="uncertainty", max_position_ellipse_m=1e-6))
    strict.apply(obs)
    acc = account(strict)
    assert acc["not_mapped"]["too_uncertain"] == strict.integrator.readings_too_uncertain > 0
    assert "held" not in acc["not_mapped"]  # the uncertainty model's anchor is certain: nothing is held
    balanced(strict, obs)


def test_accounts_are_deterministic_and_survive_snapshots() -> None:
    obs = drive(300, localised=True)
    obs = [Observation(o.jseq, o.robot_id, o.map_id, o.config, o.scan.model_copy(update={"pose_covariance": LOST}))
           if 100 <= k < 160 else o for k, o in enumerate(obs)]
    whole = halting()
    whole.apply(obs)
    batched = halting()
    for k in range(0, 150, 37):
        batched.apply(obs[k : min(k + 37, 150)])
    restored = halting()
    restored.restore_bytes(batched.snapshot_bytes())
    restored.apply(obs[150:])
    assert restored.get_map("m").tiles.digest() == whole.get_map("m").tiles.digest()
    assert account(restored) == account(whole)
    assert account(whole)["held_then_fused"] > 0
    # A snapshot's policy is not the map's: a restart with another policy applies it from then on.
    inserting = halting(anchor_policy="insert")
    inserting.restore_bytes(batched.snapshot_bytes())
    assert inserting.get_map("m").anchor_policy == "insert"


def test_a_map_pickled_before_the_accounts_existed_restores_without_them() -> None:
    service = halting()
    service.apply(drive(20))
    state = service.get_map("m").__getstate__()
    del state["accounts"]
    old = MapState.__new__(MapState)
    old.__setstate__(state)
    assert old.accounts == {} and old.published_account("r1") is None


def test_each_reason_is_logged_once_per_robot(caplog: pytest.LogCaptureFixture) -> None:
    obs = drive(400)
    with caplog.at_level(logging.INFO, logger="sonarmap.mapper"):
        hold = halting(anchor_policy="hold")
        for k in range(0, len(obs), 50):
            hold.apply(obs[k : k + 50])
    messages = [r.getMessage() for r in caplog.records]
    assert sum("readings skipped by the rate limit" in m for m in messages) == 1
    held = [m for m in messages if "readings held in its local grid" in m]
    assert len(held) == 1 and "sends no pose_covariance" in held[0] and held[0].startswith("robot r1:")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="sonarmap.mapper"):
        halting().apply(obs)
    messages = [r.getMessage() for r in caplog.records]
    assert sum("readings fused although its pose is uncertain" in m for m in messages) == 1
    assert not any("held" in m for m in messages)


def test_readings_on_the_per_scan_fusion_path_are_counted() -> None:
    from clients.sim.fusion_world import FusionRobot, default_crowd, fusion_office

    robot = FusionRobot("ir1", fusion_office(), 0, crowd=default_crowd(0), seed=1, map_id="f")
    config = robot.config()
    obs = [Observation(k + 1, "ir1", "f", config, robot.next_scan()) for k in range(120)]
    service = MapperService(MapperSettings(model="halting", dynamic_maps=("f",)))
    service.apply(obs)
    acc = service.get_map("f").accounts["ir1"]
    assert acc.mapped > 0 and acc.not_mapped["rate_limit"] + acc.not_mapped["repeated_pose"] > 0
    assert acc.mapped + sum(acc.not_mapped.values()) - acc.held_then_fused == total_readings(obs)


def test_robot_route_and_metrics_show_the_counts() -> None:
    from prometheus_client.parser import text_string_to_metric_families

    from schemas.api import IngestCounts, RobotState
    from services.api.accounts import merge_accounts
    from services.api.app import ApiSettings, create_app
    from services.api.memory_backend import MemoryBackend
    from tests.asgi import open_client

    service = halting(anchor_policy="hold")
    obs = drive(200)
    service.apply(obs)
    accounts, current = service.robot_accounts("r1")
    fields = merge_accounts(accounts.values(), accounts[current])  # as the backends build them
    backend = MemoryBackend()
    backend.add_robot(RobotState(robot_id="r1", map_id="m", sensors=16, epoch=1, last_seq=199, acked_seq=199,
                                 last_stamp_ns=1, last_pose=None, last_seen_unix_s=None,
                                 counts=IngestCounts(accepted=200), **fields))
    with open_client(create_app(ApiSettings(), backend)) as client:
        state = RobotState.model_validate_json(client.get("/v1/robots/r1").content)
        metrics = client.get("/metrics").text
    assert state.localiser is False and state.readings_not_mapped["held"] > 0
    assert state.readings_mapped + sum(state.readings_not_mapped.values()) == total_readings(obs)
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for f in text_string_to_metric_families(metrics) for s in f.samples}
    for reason, n in state.readings_not_mapped.items():
        assert samples[("sonarmap_readings_not_mapped_total", (("reason", reason), ("robot", "r1")))] == n
    assert samples[("sonarmap_readings_mapped_total", (("robot", "r1"),))] == state.readings_mapped
    assert samples[("sonarmap_readings_held_then_fused_total", (("robot", "r1"),))] == 0
