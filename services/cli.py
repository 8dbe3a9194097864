"""``sonarmap`` command line: one subcommand per runnable, every flag documented in --help."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from schemas.keys import DEFAULT_PREFIX
from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN
from services.errors import StartupError
from services.logs import setup_logging

if TYPE_CHECKING:
    from services.mapper.service import MapperSettings

log = logging.getLogger("sonarmap")


def _add_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("serve", help="run ingest, mapper and api in one process (optionally with a simulated fleet)",
                       description="Run the embedded server: zenoh ingest with a durable journal, the jitted "
                       "Bayesian mapper and the REST API, on one zenoh session. On start the journal is "
                       "replayed, so maps survive restarts.")
    p.add_argument("--http-host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1: loopback only)")
    p.add_argument("--http-port", type=int, default=8080, help="HTTP port; 0 picks a free one (default 8080)")
    p.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint to listen on, repeatable (default {DEFAULT_SERVER_LISTEN})")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint (router or peer) to connect to, repeatable")
    p.add_argument("--data-dir", type=Path, default=Path("sonarmap-data"),
                   help="directory of the journal (default ./sonarmap-data)")
    add_mapping_flags(p)
    p.add_argument("--simulate", type=int, default=0, metavar="N", help="also drive N simulated robots (default 0)")
    p.add_argument("--world", default="office", help="world of the simulated robots: office, room, min1997_g1, "
                   "min1997_g2 (default office)")
    p.add_argument("--sim-rate", type=float, default=10.0, help="scan rate of each simulated robot in Hz (default 10)")
    p.add_argument("--seed", type=int, default=1, help="seed of the simulated fleet (default 1)")
    p.add_argument("--sim-robot-prefix", default=None, metavar="PREFIX",
                   help="the simulated robots' ids are PREFIX1, PREFIX2, ... (default: sim-xxxxxx- with 6 random hex "
                   "digits per run, so two fleets never take over each other's robot ids)")
    p.add_argument("--key-prefix", default=DEFAULT_PREFIX, help="zenoh key prefix (default sonarmap)")
    p.add_argument("--status-every", type=float, default=10.0, help="seconds between status lines (default 10)")
    p.add_argument("--log-json", action="store_true", help="log one JSON object per line")
    add_auth_flags(p)
    p.add_argument("--snapshot-every", type=float, default=60.0, metavar="S",
                   help="snapshot the maps every S seconds once the journal grew by --snapshot-rows (0: only at "
                   "shutdown; default 60); a restart loads the newest and replays the journal after it")
    p.add_argument("--snapshot-rows", type=int, default=1000, help="journal rows between snapshots (default 1000)")
    p.add_argument("--no-snapshot-on-shutdown", action="store_true", help="do not snapshot when stopping")
    p.set_defaults(func=cmd_serve)


def add_mapping_flags(p: argparse.ArgumentParser) -> None:
    """The mapper's flags, shared by ``serve`` and ``mapper``."""
    p.add_argument("--resolution", type=float, default=0.05, help="cell size of new maps in metres (default 0.05)")
    p.add_argument("--model", choices=MODELS, default="uncertainty",
                   help="sensor model of new maps: uncertainty (Min et al. 1997: the halting model spread over "
                   "each reading's pose error; equal to halting at zero covariance), halting (the conventional "
                   "Bayesian update, exact O(N) per beam), simplified (log-odds baseline), case4 (the paper's "
                   "widened baseline); docs/sensor_model.md (default uncertainty)")
    p.add_argument("--map-model", action="append", default=[], metavar="MAP_ID=MODEL",
                   help="model of one map, overriding --model, repeatable (e.g. lab=uncertainty)")
    p.add_argument("--fusion", choices=FUSIONS, default="independent",
                   help="sonar + IR fusion of new maps: independent (evidence summed in log-odds), gated "
                   "(co-located readings passing the gate fused before one update), ci (covariance "
                   "intersection); gated and ci apply to halting and simplified maps, the uncertainty-aware "
                   "ones take IR readings independently (default independent)")
    p.add_argument("--map-fusion", action="append", default=[], metavar="MAP_ID=MODE",
                   help="fusion mode of one map, repeatable")
    p.add_argument("--dynamic-map", action="append", default=[], metavar="MAP_ID",
                   help="keep the short-term dynamic layer (moving obstacles) for this map ('*': all)")
    p.add_argument("--ordering", choices=["hard", "soft", "soft_pblk"], default="hard",
                   help="cell ordering of the uncertainty model (default hard: it scored best, see docs)")
    p.add_argument("--local-resolution", type=float, default=None,
                   help="cell size of the robots' local grids in metres (default: the map's; e.g. 0.02 as in "
                   "the papers for close-range work, with a map resolution that is a multiple of it)")
    p.add_argument("--local-size", type=int, default=200, help="local grid window in cells (default 200)")
    p.add_argument("--anchor-policy", choices=["auto", "hold", "insert"], default="auto",
                   help="evidence whose anchor pose is more uncertain than half a cell (docs/algorithms.md §10.4): "
                   "hold it in the local grid until the pose is certain again, insert it anyway, or auto: hold it "
                   "for robots with a localiser (a pose_covariance in their last 30 s) and insert it for "
                   "odometry-only robots, whose pose never becomes certain again (default auto; maps with the "
                   "uncertainty model account for the pose error per reading)")


def add_auth_flags(p: argparse.ArgumentParser) -> None:
    """HTTP authentication flags, shared by ``serve`` and ``api``."""
    p.add_argument("--api-keys", type=Path, default=None, metavar="FILE",
                   help="API key store (hashed keys with scopes read, plan, admin; default DATA_DIR/api-keys.json, "
                   "created with one admin key printed once). Manage it with 'sonarmap keys'")
    p.add_argument("--open-read", action="store_true",
                   help="let requests without a key read (GET); plans and writes still need a key")


def mapper_settings(args: argparse.Namespace) -> MapperSettings:
    from services.mapper.service import MapperSettings

    return MapperSettings(
        resolution_m=args.resolution, model=args.model,
        map_models=_per_map(args.map_model, MODELS, "--map-model"),  # type: ignore[arg-type]
        ordering=args.ordering, fusion=args.fusion,
        map_fusion=_per_map(args.map_fusion, FUSIONS, "--map-fusion"),  # type: ignore[arg-type]
        dynamic_maps=tuple(args.dynamic_map), local_resolution_m=args.local_resolution,
        local_size_cells=args.local_size, anchor_policy=args.anchor_policy,
    )


def _add_sim(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="drive simulated robots against a running server over zenoh",
                       description="Simulated robots with sonar rings and odometry error, publishing "
                       "configs and scans like a real fleet (acks, resends).")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint of the server or router (default {DEFAULT_SERVER_LISTEN})")
    p.add_argument("--robots", type=int, default=3, help="number of robots (default 3)")
    p.add_argument("--world", default="office", help="office, room, min1997_g1, min1997_g2 (default office)")
    p.add_argument("--map-id", default="default", help="map the robots write into (default 'default')")
    p.add_argument("--rate-hz", type=float, default=10.0, help="scans per second per robot (default 10)")
    p.add_argument("--speed", type=float, default=0.4,
                   help="robot speed in m/s (with --navigate-to: its top speed; default 0.4)")
    p.add_argument("--preset", default="p3dx16", choices=["p3dx16", "ring24"],
                   help="sonar ring: p3dx16 (the Pioneer 3-DX's 16 sonars) or ring24 (24 in a 0.3 m circle); "
                   "default p3dx16")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many simulated seconds, then wait for the acks (default: run)")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="simulated seconds per wall-clock second (default 1: real time)")
    p.add_argument("--seed", type=int, default=1, help="seed (robots, odometry error and sonar noise; default 1)")
    p.add_argument("--robot-prefix", default=None,
                   help="robot ids are PREFIX1, PREFIX2, ... (default: sim-xxxxxx- with 6 random hex digits per run, "
                   "so two runs never take over each other's robot ids; with --secure: the ids its configs were "
                   "made for, so give the prefix)")
    localisation = p.add_mutually_exclusive_group()
    localisation.add_argument("--localised", dest="dead_reckoning", action="store_false",
                              help="robots with a localiser: they report localised poses (truth plus 1 cm / 0.14 deg "
                              "noise) with pose_covariance (the default)")
    localisation.add_argument("--dead-reckoning", "--odometry-only", dest="dead_reckoning", action="store_true",
                              help="robots without a localiser: they report their drifting odometry (Min et al. "
                              "Table 1 error) and no pose_covariance, so the uncertainty features (growing "
                              "ellipses, the uncertainty model's spread) can be seen; --odometry-only is the old name")
    p.set_defaults(dead_reckoning=False)
    p.add_argument("--key-prefix", default=DEFAULT_PREFIX, help="zenoh key prefix (default sonarmap)")
    p.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="a directory written by `sonarmap secure-config`: each robot connects with its own "
                   "robots/<id>/zenoh.json5 (identity and router address) instead of --connect")
    p.add_argument("--navigate-to", metavar="X,Y", default=None,
                   help="navigation while mapping: robots start with an empty map at the --start poses and drive to "
                   "X,Y (map metres) with the server's /plan and /steer; --duration bounds the run (default 240 "
                   "simulated s); exit status 0 only if every robot reaches the goal without touching a wall")
    p.add_argument("--start", action="append", default=[], metavar="X,Y,YAW_DEG",
                   help="with --navigate-to: a start pose, repeatable (default the Kang & Jin starts, moved to the "
                   "nearest free poses of the office world: 4.5,0.85,120 and 6.0,1.0,150)")
    p.add_argument("--api-url", default="http://127.0.0.1:8080",
                   help="with --navigate-to: the server's HTTP API (default http://127.0.0.1:8080)")
    p.add_argument("--api-key", default=None, help="with --navigate-to: an API key with the read and plan scopes")
    p.set_defaults(func=cmd_sim)


def _add_import(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("import", help="map recorded ROS bags (.bag, ROS 2 sqlite3 or mcap) through a running server",
                       description="Read sensor_msgs/Range, nav_msgs/Odometry and /tf, /tf_static from ROS 1 and ROS 2 "
                       "bags (rosbags, no ROS install), group the readings into firings (readings within --window-ms "
                       "of a firing's first) with the pose interpolated at each firing, and send them like a robot "
                       "(config, scans with epoch and seq, acks, resends). The epoch comes from the bags' content: "
                       "importing the same bags again adds nothing. Exit status 0 when every firing is acked or "
                       "refused, 1 when some stay unacked, 2 for a bag that cannot be read.")
    p.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                   help="bag files (several: one recording, in time order)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint of the server or router (default {DEFAULT_SERVER_LISTEN})")
    p.add_argument("--map-id", default="default", help="map the bag's robot writes into (default 'default')")
    p.add_argument("--robot-id", default=None, help="robot id (default bag-NAME, from the first bag's file name)")
    p.add_argument("--range-topics", action="append", metavar="T1,T2",
                   help="sensor_msgs/Range topics to map (default: every Range topic in the bag)")
    p.add_argument("--odom-topic", default=None,
                   help="nav_msgs/Odometry topic of the pose (default: the one with the most messages)")
    p.add_argument("--base-frame", default="base_link", help="the robot's frame in tf (default base_link)")
    p.add_argument("--window-ms", type=float, default=50.0,
                   help="readings within this many ms of a firing's first reading belong to it (default 50)")
    p.add_argument("--key-prefix", default=DEFAULT_PREFIX, help="zenoh key prefix (default sonarmap)")
    add_robot_access_flags(p, "the import")
    p.set_defaults(func=cmd_import)


def add_robot_access_flags(p: argparse.ArgumentParser, who: str) -> None:
    """How a robot gets in on a secured deployment: its zenoh identity, and an HTTP key to read maps."""
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="the robot's zenoh client config (robots/<id>/zenoh.json5 from `sonarmap secure-config`: "
                   "router address, user and password, or certificate), used instead of --connect; it is what "
                   "lets the robot publish its config and scans on a secured router")
    p.add_argument("--api-url", default=None, metavar="URL",
                   help=f"the server's HTTP API, which {who} reads (default http://127.0.0.1:8080 for the bridge; "
                   "the import reads nothing unless given)")
    p.add_argument("--api-key", default=None, metavar="KEY",
                   help="an HTTP API key with the read scope (`sonarmap keys create --scopes read`); HTTP only, "
                   "it plays no part in zenoh")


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


def _add_ros2_bridge(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("ros2-bridge", help="map a live ROS 2 robot whose topics are on zenoh (zenoh-bridge-ros2dds, "
                       "rmw_zenoh), and publish the map back as nav_msgs/OccupancyGrid",
                       description="Subscribe to a ROS 2 robot's sensor_msgs/Range, nav_msgs/Odometry and /tf_static "
                       "as zenoh-bridge-ros2dds or rmw_zenoh carry them, decode the CDR with rosbags, group the "
                       "readings into firings like `sonarmap import` and send them like a robot (config with the "
                       "mounts from /tf_static, scans with epoch and seq, acks, resends); publish the server's map "
                       "on the layout's /map key (and answer queries for the latest). Key layouts: docs/ros2.md. "
                       "Runs until SIGINT or SIGTERM; exit status 0, 2 for a bad id or zenoh config.")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint of the server or router (default {DEFAULT_SERVER_LISTEN})")
    p.add_argument("--robot-id", required=True, help="the robot's id on the server")
    p.add_argument("--map-id", default="default", help="map the robot writes into (default 'default')")
    p.add_argument("--layout", choices=["ros2dds", "rmw_zenoh"], default="ros2dds",
                   help="how the topics are keyed: zenoh-bridge-ros2dds (topic /ns/scan is key ns/scan) or rmw_zenoh "
                   "(<domain>/<name>/<type>/<hash>); default ros2dds")
    p.add_argument("--namespace", default="/", help="ROS namespace relative topic names are resolved in (default /)")
    p.add_argument("--domain-id", type=int, default=None,
                   help="rmw_zenoh: the ROS_DOMAIN_ID (default $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--bridge-namespace", default="/",
                   help="ros2dds: the zenoh-bridge-ros2dds `namespace` setting, prefixed to every key (default /)")
    p.add_argument("--range-topics", action="append", metavar="T1,T2",
                   help="sensor_msgs/Range topics, `*` and `**` chunks allowed (default: every Range topic with "
                   "rmw_zenoh, whose keys name the type; sonar/** with ros2dds, whose keys do not)")
    p.add_argument("--odom-topic", default="odom", help="nav_msgs/Odometry topic of the pose (default odom)")
    p.add_argument("--tf-static-topic", default="/tf_static", help="the static transforms (default /tf_static)")
    p.add_argument("--base-frame", default="base_link", help="the robot's frame in tf (default base_link)")
    p.add_argument("--window-ms", type=float, default=50.0,
                   help="readings within this many ms of a firing's first reading belong to it (default 50)")
    p.add_argument("--distro", choices=["humble", "jazzy"], default=None,
                   help="message definitions tried first (both are tried: Jazzy's Range has a variance field) and, "
                   "for rmw_zenoh, the type hash of the /map key: humble writes TypeHashNotSupported (default jazzy "
                   "for rmw_zenoh, humble for ros2dds)")
    p.add_argument("--ros-connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint of the robot's ROS side when it is not the server's zenoh network "
                   "(a secured router lets a robot's identity read no ROS topic), repeatable")
    p.add_argument("--ros-zenoh-config", type=Path, default=None, metavar="FILE",
                   help="zenoh config of the ROS side's session, instead of --ros-connect")
    p.add_argument("--no-publish-map", dest="publish_map", action="store_false",
                   help="do not publish the map back (default: publish it)")
    p.add_argument("--map-topic", default="map", help="topic the map is published on (default map)")
    p.add_argument("--map-every", type=float, default=1.0, metavar="S",
                   help="seconds between polls of the map over HTTP, 1 at least (default 1)")
    p.add_argument("--status-every", type=float, default=10.0, help="seconds between summary lines (default 10)")
    p.add_argument("--key-prefix", default=DEFAULT_PREFIX, help="zenoh key prefix (default sonarmap)")
    add_robot_access_flags(p, "the bridge")
    p.set_defaults(func=cmd_ros2_bridge)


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
    if args.map_every < 1.0:
        raise SystemExit("sonarmap ros2-bridge: --map-every is 1 s at least")
    domain = args.domain_id if args.domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    keys = KeyLayout(args.layout, namespace=args.namespace, domain_id=domain, bridge_namespace=args.bridge_namespace)
    distro: Distro = args.distro or ("jazzy" if args.layout == "rmw_zenoh" else "humble")
    bridge = BridgeSettings(
        robot_id=args.robot_id, keys=keys, map_id=args.map_id, range_topics=parse_topics(args.range_topics),
        odom_topic=args.odom_topic, tf_static_topic=args.tf_static_topic, distro=distro, key_prefix=args.key_prefix,
        live=LiveSettings(base_frame=args.base_frame, window_ns=int(args.window_ms * 1e6)),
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


def _add_schema(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("schema", help="print the JSON Schemas of the wire messages",
                       description="Print the JSON Schema of every wire message (or one: config, scan, ack, reject).")
    p.add_argument("name", nargs="?", choices=["config", "scan", "ack", "reject"], help="one message only")
    p.set_defaults(func=cmd_schema)


def _add_groundtruth(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("groundtruth", help="export a simulator world's ground-truth grid (npy + PGM/YAML)",
                       description="Write a simulator world's ground-truth occupancy grid as OUT.npy (0 free, 1 "
                       "occupied) and OUT.pgm with its YAML sidecar (a ROS map_server map), to score served maps.")
    p.add_argument("--world", default="office", help="office, room, min1997_g1, min1997_g2 (default office)")
    p.add_argument("--resolution", type=float, default=0.05, help="cell size in metres (default 0.05)")
    p.add_argument("--out", type=Path, required=True, help="output path without extension")
    p.set_defaults(func=cmd_groundtruth)


MODELS = ["halting", "simplified", "uncertainty", "case4"]
FUSIONS = ["independent", "gated", "ci"]


def _add_reproduce(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("reproduce", help="reproduce a source paper's experiment (min1997)",
                       description="Reproduce a paper's simulation. min1997: the four cases of Min, Cho, Lee "
                       "& Park (1997) on the synthetic scenario, G1 and G2; run 'sonarmap reproduce min1997 "
                       "--help' for its options (--seeds N, --geometry, --ordering, --json, --out DIR).")
    p.add_argument("paper", choices=["min1997"], help="which reproduction")
    p.add_argument("args", nargs=argparse.REMAINDER, help="options of the reproduction")
    p.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from services.reproduce.min1997 import main as reproduce_min1997

    return int(reproduce_min1997(list(args.args)))


def _per_map(items: list[str], choices: list[str], flag: str) -> tuple[tuple[str, str], ...]:
    out = []
    for item in items:
        map_id, sep, value = item.partition("=")
        if not sep or value not in choices or not map_id:
            msg = f"{flag} wants MAP_ID=VALUE with VALUE one of {', '.join(choices)}, got {item!r}"
            raise SystemExit(msg)
        out.append((map_id, value))
    return tuple(out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sonarmap",
        description="sonarmap: mapping server for fleets of sonar robots (zenoh in, occupancy maps out over HTTP).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_serve(sub)
    _add_sim(sub)
    _add_import(sub)
    _add_ros2_bridge(sub)
    _add_schema(sub)
    _add_groundtruth(sub)
    _add_reproduce(sub)
    from services.roles import add_api, add_ingest, add_mapper, add_router

    add_ingest(sub)
    add_mapper(sub)
    add_api(sub)
    add_router(sub)
    from services.keys_cli import add_keys
    from services.status import add_status
    from services.topology import add_topology

    add_topology(sub)
    add_status(sub)
    add_keys(sub)
    from services.zenoh_security import add_secure_config

    add_secure_config(sub)
    return parser


def cmd_serve(args: argparse.Namespace) -> int:
    from services.server import EmbeddedServer
    from services.settings import ServerSettings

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

    from services.progress import Progress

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


# The server's threads (zenoh callbacks, ingest, mapper, HTTP) share the GIL, and the mapper releases it
# for every jitted kernel call of some tens of microseconds. With Python's default 5 ms switch interval
# it then waits up to 5 ms to get it back from a busy ingest. At 2,000 scans/s in one process
# (bench/bench_e2e.py --switch-interval, medians of 3 runs) publish-to-map p50/p99 were 378/1019 ms at
# 5 ms, 150/613 ms at 1 ms, 160/700 ms at 0.2 ms.
SWITCH_INTERVAL_S = 0.001


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130
    except StartupError as error:
        # The data on disk cannot be served as it is: say what and what to do, without a traceback.
        logging.getLogger("sonarmap").error("refusing to start: %s", error)
        print(f"sonarmap: refusing to start: {error}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
