"""The implementations of the ``sonarmap`` subcommands other than the roles (services/commands/cli.py builds their
parsers; each is imported only when its subcommand runs)."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import threading
import time

from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN
from services.runtime.logs import setup_logging

log = logging.getLogger("sonarmap")


def cmd_serve(args: argparse.Namespace) -> int:
    from services.commands.mapper import mapper_settings
    from services.embedded.server import EmbeddedServer
    from services.embedded.settings import ServerSettings

    settings = ServerSettings(
        http_host=args.http_host, http_port=args.http_port,
        zenoh_listen=tuple(args.zenoh_listen or [DEFAULT_SERVER_LISTEN]),
        zenoh_connect=tuple(args.zenoh_connect), data_dir=args.data_dir, key_prefix=args.key_prefix,
        mapper=mapper_settings(args), simulate=args.simulate, world=args.world,
        sim_rate_hz=args.sim_rate, sim_seed=args.seed, sim_robot_prefix=args.sim_robot_prefix,
        status_every_s=args.status_every, log_json=args.log_json,
        api_keys_path=args.api_keys, open_read=args.open_read, snapshot_every_s=args.snapshot_every,
        snapshot_min_rows=args.snapshot_rows, snapshot_on_shutdown=not args.no_snapshot_on_shutdown,
    )
    setup_logging(settings.log_json)
    server = EmbeddedServer(settings)

    from services.runtime.heap import settle_heap
    from services.runtime.progress import Progress

    bar = Progress("journal replay (entries)")

    def progress(done: int, total: int) -> None:
        if total:
            bar.update(done, total)

    server.start_services(progress)
    if bar.done:
        bar.close()
    http = server.make_http()
    fleet = None

    def announce() -> None:
        nonlocal fleet
        deadline = time.monotonic() + 60.0
        while not http.started and not http.should_exit and time.monotonic() < deadline:
            time.sleep(0.05)
        port = server.bound_port()
        if port is None:
            return
        base = f"http://{settings.http_host}:{port}"
        print(f"sonarmap: API listening on {base} (viewer at {base}/, OpenAPI at {base}/docs)", flush=True)
        if settings.simulate > 0:
            from clients.fleet import Fleet, FleetSettings, run_robot_prefix

            prefix = settings.sim_robot_prefix if settings.sim_robot_prefix is not None else run_robot_prefix()
            print(f"sonarmap: simulating robots {prefix}1..{prefix}{settings.simulate}", flush=True)
            fleet = Fleet(FleetSettings(connect=(settings.zenoh_listen[0],), robots=settings.simulate,
                                        world=settings.world, rate_hz=settings.sim_rate_hz, seed=settings.sim_seed,
                                        key_prefix=settings.key_prefix, robot_prefix=prefix))
            fleet.start()

    threading.Thread(target=announce, name="announce", daemon=True).start()
    threading.Thread(target=server.run_status, name="status", daemon=True).start()

    def on_sigterm(_sig: int, _frame: object) -> None:
        # uvicorn handles SIGTERM for a graceful HTTP shutdown and then re-raises it against the
        # handler found at start: this one, so the services below are stopped cleanly too.
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    settle_heap()  # after the replay and the app: what start-up built is not visited again
    try:
        http.run()
    finally:
        if fleet is not None:
            fleet.stop()
        server.stop_services()
        log.info("stopped")
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from clients.fleet import Fleet, FleetSettings, run_robot_prefix

    setup_logging(False)
    if args.robot_prefix is None:
        if args.secure is not None:
            raise SystemExit("sonarmap sim: --secure needs --robot-prefix (the robot ids its configs were made for)")
        args.robot_prefix = run_robot_prefix()
    if args.navigate_to is not None:
        if args.secure is not None:
            raise SystemExit("sonarmap sim: --secure drives a plain fleet; --navigate-to connects with --connect")
        if args.dead_reckoning:
            raise SystemExit("sonarmap sim: --navigate-to drives localised robots (the planner needs their poses)")
        return _cmd_navigate(args)
    print(f"sonarmap sim: robots {args.robot_prefix}1..{args.robot_prefix}{args.robots} "
          f"({'dead reckoning' if args.dead_reckoning else 'localised'})", flush=True)
    fleet = Fleet(FleetSettings(connect=tuple(args.connect or [DEFAULT_SERVER_LISTEN]), robots=args.robots,
                                world=args.world, map_id=args.map_id, rate_hz=args.rate_hz, speed_m_s=args.speed,
                                seed=args.seed, duration_s=args.duration, preset=args.preset,
                                key_prefix=args.key_prefix, robot_prefix=args.robot_prefix,
                                speedup=args.speedup, secure_dir=args.secure,
                                localiser_sigma=None if args.dead_reckoning else FleetSettings.localiser_sigma))
    try:
        with contextlib.suppress(KeyboardInterrupt):
            fleet.run()
    except FileNotFoundError as error:  # --secure without a config for one of the robots
        raise SystemExit(f"sonarmap sim: {error}") from None
    unacked = sum(c.unacked for c in fleet.clients)
    refused = sum(len(c.rejects) for c in fleet.clients)
    print(f"sonarmap sim: sent {fleet.sent} scans, {unacked} unacked, {refused} refused", flush=True)
    return 0


def _cmd_navigate(args: argparse.Namespace) -> int:
    import math

    from clients.sim.navigate import DEFAULT_STARTS, NavSettings, parse_floats, run_navigation

    try:
        goal = parse_floats(args.navigate_to, 2, "--navigate-to")
        starts = tuple((x, y, math.radians(yaw)) for x, y, yaw in (parse_floats(s, 3, "--start") for s in args.start))
    except ValueError as error:
        raise SystemExit(str(error)) from None
    settings = NavSettings(connect=tuple(args.connect or [DEFAULT_SERVER_LISTEN]), api_url=args.api_url,
                           api_key=args.api_key,
                           goal_xy_m=(goal[0], goal[1]), starts=starts or DEFAULT_STARTS, world=args.world,
                           map_id=args.map_id, rate_hz=args.rate_hz, max_speed_m_s=args.speed,
                           speedup=args.speedup, duration_s=args.duration or 240.0, seed=args.seed,
                           preset=args.preset, key_prefix=args.key_prefix, robot_prefix=args.robot_prefix)
    try:
        print(f"sonarmap sim: robots {args.robot_prefix}1..{args.robot_prefix}{len(settings.starts)} driving to "
              f"({goal[0]:.2f}, {goal[1]:.2f}) for at most {settings.duration_s:.0f} simulated s", flush=True)
        results = run_navigation(settings, lambda line: print(f"sonarmap sim: {line}", flush=True))
    except ValueError as error:  # a start pose too close to a wall of the world
        raise SystemExit(str(error)) from None
    for result in results:
        print(f"sonarmap sim: {result.summary()}", flush=True)
    return 0 if all(r.reached and not r.collided for r in results) else 1


def cmd_import(args: argparse.Namespace) -> int:
    from clients.ros.bag_reader import ReadSettings
    from clients.ros.import_cli import ImportSettings, main, parse_topics

    setup_logging(False)
    if not args.window_ms > 0:
        raise SystemExit("sonarmap import: --window-ms must be positive")
    settings = ImportSettings(
        bags=tuple(args.bags), connect=tuple(args.connect or [DEFAULT_SERVER_LISTEN]), map_id=args.map_id,
        robot_id=args.robot_id, key_prefix=args.key_prefix, window_ns=int(args.window_ms * 1e6),
        read=ReadSettings(range_topics=parse_topics(args.range_topics), odom_topic=args.odom_topic,
                          base_frame=args.base_frame),
        zenoh_config=args.zenoh_config, api_url=args.api_url, api_key=args.api_key,
    )
    return main(settings, lambda line: print(f"sonarmap import: {line}", flush=True))


def cmd_ros2_bridge(args: argparse.Namespace) -> int:
    import os

    from clients.ros.bridge import BridgeSettings
    from clients.ros.bridge_cli import BridgeCliSettings, main
    from clients.ros.cdr import Distro
    from clients.ros.import_cli import parse_topics
    from clients.ros.live import LiveSettings
    from clients.ros.zenoh_keys import KeyLayout

    setup_logging(False)
    if not args.window_ms > 0 or not args.status_every > 0:
        raise SystemExit("sonarmap ros2-bridge: --window-ms and --status-every must be positive")
    if not args.idle_close_ms > args.window_ms:
        raise SystemExit("sonarmap ros2-bridge: --idle-close-ms must be longer than --window-ms")
    if args.map_every < 1.0:
        raise SystemExit("sonarmap ros2-bridge: --map-every is 1 s at least")
    domain = args.domain_id if args.domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    keys = KeyLayout(args.layout, namespace=args.namespace, domain_id=domain, bridge_namespace=args.bridge_namespace)
    distro: Distro = args.distro or ("jazzy" if args.layout == "rmw_zenoh" else "humble")
    bridge = BridgeSettings(
        robot_id=args.robot_id, keys=keys, map_id=args.map_id, range_topics=parse_topics(args.range_topics),
        odom_topic=args.odom_topic, tf_static_topic=args.tf_static_topic, distro=distro, key_prefix=args.key_prefix,
        live=LiveSettings(base_frame=args.base_frame, window_ns=int(args.window_ms * 1e6),
                          idle_close_s=args.idle_close_ms / 1000.0),
    )
    settings = BridgeCliSettings(
        bridge=bridge, connect=tuple(args.connect or [DEFAULT_SERVER_LISTEN]), zenoh_config=args.zenoh_config,
        ros_connect=tuple(args.ros_connect), ros_zenoh_config=args.ros_zenoh_config, publish_map=args.publish_map,
        map_topic=args.map_topic, api_url=args.api_url or "http://127.0.0.1:8080", api_key=args.api_key,
        map_every_s=args.map_every, status_every_s=args.status_every,
    )
    stop = threading.Event()

    def on_signal(_sig: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return main(settings, lambda line: print(f"sonarmap ros2-bridge: {line}", flush=True), stop)


def cmd_schema(args: argparse.Namespace) -> int:
    from schemas.wire import SCHEMA_OF_KIND, wire_json_schema

    names = [args.name] if args.name else list(SCHEMA_OF_KIND)
    out = {name: wire_json_schema(SCHEMA_OF_KIND[name]) for name in names}
    print(json.dumps(out if len(out) > 1 else out[names[0]], indent=2))
    return 0


def cmd_groundtruth(args: argparse.Namespace) -> int:
    from clients.sim.groundtruth import ground_truth
    from clients.sim.worlds import get_world

    truth = ground_truth(get_world(args.world), args.resolution)
    truth.save_npy(args.out.with_suffix(".npy"))
    truth.save_pgm(args.out.with_suffix(".pgm"))
    print(f"wrote {args.out.with_suffix('.npy')} and {args.out.with_suffix('.pgm')} (+ sidecars)")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from services.reproduce.min1997 import main as reproduce_min1997

    return int(reproduce_min1997(list(args.args)))
