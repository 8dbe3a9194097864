"""End to end with real processes: ``sonarmap serve`` on free loopback ports, robots over zenoh from
other processes (``sonarmap sim``) or from this one, maps fetched over HTTP and scored against the
simulator's ground truth."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.robot import RobotClient
from clients.sim.groundtruth import ground_truth
from clients.sim.worlds import get_world
from schemas.codec import decode, encode
from schemas.keys import KeySpace
from schemas.wire import Pose2D, Reject, RejectReason, RobotConfig, Scan
from schemas.zenoh_conf import zenoh_config_json5
from services.quality.scores import blank_weighted_match, occupancy_scores, weighted_match
from tests.integration.procs import run_sim, serving, wait_until
from tests.integration.test_lines_every_option import on_walls_fraction

pytestmark = pytest.mark.integration
KEYS = KeySpace()


def client_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(zenoh_config_json5("client", connect=[endpoint])))


def fetch_probabilities(srv, bbox: tuple[float, float, float, float]) -> tuple[np.ndarray, float, float, float]:
    q = ",".join(f"{v:.4f}" for v in bbox)
    status, headers, body = srv.get_bytes(f"/v1/maps/default/grid?format=npy&bbox={q}")
    assert status == 200, body[:300]
    grid = np.load(io.BytesIO(body))
    h = {k.lower(): v for k, v in headers.items()}
    return grid, float(h["x-origin-x-m"]), float(h["x-origin-y-m"]), float(h["x-resolution-m"])


def test_simulated_fleet_maps_the_room(tmp_path: Path) -> None:
    """Three simulated robots in another process; the served map must score well against truth."""
    resolution = 0.1
    with serving(tmp_path / "data", extra=["--resolution", str(resolution)]) as srv:
        result = run_sim(srv.zenoh_endpoint, "--robots", "3", "--world", "room", "--duration", "60",
                         "--rate-hz", "10", "--speedup", "6", "--seed", "3")
        assert result.returncode == 0, result.stderr[-2000:]
        assert " 0 unacked, 0 refused" in result.stdout, result.stdout
        robots = srv.get_json("/v1/robots")["robots"]
        assert {r["robot_id"] for r in robots} == {"sim1", "sim2", "sim3"}
        assert all(r["acked_seq"] == 599 and r["counts"]["accepted"] == 600 for r in robots), robots
        # The simulated P3-DX's config gives its footprint (the disc through its outermost sonar).
        assert all(r["footprint_radius_m"] == 0.26 for r in robots), robots
        assert wait_until(lambda: srv.get_json("/healthz")["mapper_lag"] == 0, 60)
        summary = srv.get_json("/v1/maps/default")
        assert summary["scans_integrated"] == 1800 and summary["robots"] == ["sim1", "sim2", "sim3"]

        world = get_world("room")
        truth = ground_truth(world, resolution)
        x0, y0 = truth.origin_x_m, truth.origin_y_m
        h, w = truth.grid.shape
        grid, ox, oy, res = fetch_probabilities(srv, (x0 + 1e-6, y0 + 1e-6, x0 + w * resolution - 1e-6,
                                                      y0 + h * resolution - 1e-6))
        assert (ox, oy, res) == pytest.approx((x0, y0, resolution))
        assert grid.shape == truth.grid.shape
        wm = weighted_match(grid, truth.grid, eps=1e-3)
        blank = blank_weighted_match(truth.grid)
        scores = occupancy_scores(grid, truth.grid)
        print(f"room map: WM {wm.value:.1f} (blank {blank:.1f}), precision {scores.precision:.3f},"
              f" recall {scores.recall:.3f}, mcc {scores.mcc:.3f}")
        # A mapper that writes nothing scores the blank map; one that inverts free and occupied
        # scores far below it. Thresholds measured with margin (see the issue note).
        # Measured with the issue-13 sensor model: WM -189 (blank -828), precision 0.56, recall 0.93, MCC 0.70
        # (before it: WM -226, precision 0.79, recall 0.73: thinner, fainter walls); exact-cell precision
        # counts a wall one cell thick at 0.1 m as half wrong.
        assert wm.value > 0.4 * blank
        assert scores.mcc > 0.6
        assert scores.precision > 0.45
        assert scores.recall > 0.5

        status, _, png = srv.get_bytes("/v1/maps/default/grid?format=png")
        assert status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_input_is_refused_while_mapping_goes_on(tmp_path: Path) -> None:
    with serving(tmp_path / "data") as srv, client_session(srv.zenoh_endpoint) as session:
        rejects: list[Reject] = []
        lock = threading.Lock()

        def on_reject(sample: zenoh.Sample) -> None:
            with lock:
                rejects.append(decode(sample.payload.to_bytes(), Reject))

        sub = session.declare_subscriber(KEYS.robot("bad1", "reject"), on_reject)
        good = RobotClient(session, RobotConfig(robot_id="good1", preset="p3dx16"), epoch=1, resend_after_s=1.0)
        pub_cfg = session.declare_publisher(KEYS.robot("bad1", "config"))
        pub = session.declare_publisher(KEYS.robot("bad1", "scan"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 10)

        def scan(seq: int, **over: object) -> bytes:
            base = json.loads(encode(Scan(robot_id="bad1", epoch=1, seq=seq, stamp_ns=1000 + seq,
                                          odom=Pose2D(x_m=0, y_m=0, yaw_rad=0), ranges_m=[1.0] * 16)))
            base.update(over)
            return json.dumps(base).encode()

        # Before its config the robot is unknown.
        pub.put(scan(0))
        assert wait_until(lambda: any(r.reason == RejectReason.UNKNOWN_ROBOT for r in rejects), 10)
        pub_cfg.put(encode(RobotConfig(robot_id="bad1", preset="p3dx16")))
        time.sleep(0.5)
        expected = {
            1: (scan(1).replace(b'"seq": 1,', b'"seq": 1'), RejectReason.MALFORMED_JSON),
            2: (scan(2, schema="sonarmap.lidar"), RejectReason.UNKNOWN_SCHEMA),
            3: (scan(3, version=9), RejectReason.UNSUPPORTED_VERSION),
            4: (scan(4).replace(b'"x_m": 0.0', b'"x_m": NaN'), RejectReason.NON_FINITE),
            5: (scan(5, ranges_m=[-1.0] * 16), RejectReason.NEGATIVE_VALUE),
            6: (scan(6, ranges_m=[9.0] * 16), RejectReason.RANGE_OUT_OF_LIMITS),
            7: (scan(7, ranges_m=[1.0] * 3), RejectReason.WRONG_RANGE_COUNT),
            8: (b"{" + b" " * 70_000 + b"}", RejectReason.OVERSIZED),
            9: (scan(9, stamp_ns=10), RejectReason.TIME_BACKWARDS),
            10: (scan(10, robot_id="good1"), RejectReason.ROBOT_ID_MISMATCH),
        }
        pub.put(scan(0))
        for k in range(200):
            good.send(Pose2D(x_m=1 + 0.05 * k, y_m=1.0, yaw_rad=0.0), [2.0] * 16, stamp_ns=10_000 + k)
            if 1 <= k <= 10:
                pub.put(expected[k][0])
        pub.put(scan(0))  # duplicate: dropped, counted
        assert good.flush(30)
        assert wait_until(lambda: len(rejects) >= 1 + len(expected), 20)
        with lock:
            reasons = [r.reason for r in rejects[1:]]
        assert sorted(reasons) == sorted(reason for _, reason in expected.values())
        bad = srv.get_json("/v1/robots/bad1")
        assert bad["counts"]["accepted"] == 1 and bad["counts"]["duplicates"] == 1
        for _, reason in expected.values():
            assert bad["counts"]["refused"].get(reason.value, 0) >= 1
        good_state = srv.get_json("/v1/robots/good1")
        assert good_state["acked_seq"] == 199 and good_state["counts"]["accepted"] == 200
        assert wait_until(lambda: srv.get_json("/v1/maps/default")["scans_integrated"] == 201, 20)
        good.close()
        sub.undeclare()


def test_restart_loses_no_acked_scan_and_replays_the_same_map(tmp_path: Path) -> None:
    data = tmp_path / "data"
    srv = serving(data)
    server = srv.__enter__()
    endpoint = server.zenoh_endpoint
    port = server.zenoh_port
    total = 300
    with client_session(endpoint) as session:
        robot = RobotClient(session, RobotConfig(robot_id="r1", preset="p3dx16"), epoch=5, resend_after_s=0.5)
        acked_before_stop = -1
        for k in range(total):
            if k == 100:
                assert robot.flush(30)
            if k == 150:
                acked_before_stop = robot.acked_seq
                srv.__exit__(None, None, None)  # the server goes away mid-stream
            if k == 250:
                srv = serving(data, zenoh_port=port)
                server = srv.__enter__()
            x = 1.0 + 0.03 * k
            robot.send(Pose2D(x_m=x, y_m=1.0 + 0.2 * np.sin(k / 10), yaw_rad=0.01 * k),
                       [1.5 + 0.5 * np.cos(k / 7 + j) for j in range(16)], stamp_ns=1_000_000 + k)
            time.sleep(0.01)
        assert acked_before_stop >= 99
        assert robot.flush(60), f"{robot.unacked} unacked after restart"
        robot.close()
    state = server.get_json("/v1/robots/r1")
    assert state["acked_seq"] == total - 1 and state["counts"]["accepted"] == total
    assert wait_until(lambda: server.get_json("/healthz")["mapper_lag"] == 0, 30)
    summary = server.get_json("/v1/maps/default")
    assert summary["scans_integrated"] == total
    _, _, before = server.get_bytes("/v1/maps/default/grid?format=npy")
    srv.__exit__(None, None, None)
    # A restart replays the journal: the same map, bit for bit.
    with serving(data, zenoh_port=port) as again:
        assert again.get_json("/v1/maps/default")["scans_integrated"] == total
        _, _, after = again.get_bytes("/v1/maps/default/grid?format=npy")
    assert np.array_equal(np.load(io.BytesIO(before)), np.load(io.BytesIO(after)))
    assert before == after


def test_sonar_and_ir_robot_over_zenoh_with_fusion_and_dynamic_layer(tmp_path: Path) -> None:
    from clients.sim.fusion_world import FusionRobot, default_crowd, fusion_office

    sim = FusionRobot("ir1", fusion_office(), 0, crowd=default_crowd(0), seed=2, map_id="f")
    # Fusion modes apply to the conventional models: this map uses halting (docs/sensor_model.md).
    extra = ["--map-model", "f=halting", "--map-fusion", "f=gated", "--dynamic-map", "f"]
    with serving(tmp_path / "data", extra=extra) as srv, client_session(srv.zenoh_endpoint) as session:
        robot = RobotClient(session, sim.config(), epoch=1)
        for _ in range(200):
            robot.send_scan(sim.next_scan())
        assert robot.flush(60) and not robot.rejects
        robot.close()
        assert wait_until(lambda: srv.get_json("/v1/maps/f")["scans_integrated"] == 200, 30)
        status, headers, body = srv.get_bytes("/v1/maps/f/dynamic?format=npy")
        assert status == 200, body[:200]
        layer = np.load(io.BytesIO(body))
        assert layer.shape[0] > 0 and float(layer.max()) > 0.5  # something moved, or was new, recently
        # The per-scan fusion path (IR, dynamic layer) feeds the wall lines as every other path does.
        lines = srv.get_json("/v1/maps/f/lines")["segments"]
        assert len(lines) >= 2 and on_walls_fraction(lines) >= 0.8, lines
        status, headers, _ = srv.get_bytes("/v1/maps/f/dynamic?format=png")
        assert status == 200 and headers["content-type"] == "image/png"
        status, headers, body = srv.get_bytes("/v1/maps/nope/dynamic")
        assert status == 404 and headers["content-type"].startswith("application/problem+json")
