"""``sonarmap`` command line: one subcommand per runnable, every flag documented in --help.

This module only builds the parser. Each subcommand names its implementation as ``"module:function"``
(in services/commands/: run.py, ingest.py, mapper.py, api.py, ...), which ``main`` imports once the
subcommand is known: ``sonarmap ingest`` loads the ingest's modules, never the
mapper's numba kernels or the api's FastAPI (tests/unit/test_import_rules.py).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from schemas.keys import DEFAULT_PREFIX
from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN
from services.commands.flags import FUSIONS, MODELS, add_auth_flags, add_mapping_flags, add_robot_access_flags
from services.runtime.errors import StartupError

__all__ = ["FUSIONS", "MODELS", "SWITCH_INTERVAL_S", "build_parser", "main"]


def _command(func: str | Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """A subcommand's implementation: a callable, or ``"module:function"`` imported now."""
    if callable(func):
        return func
    module, _, name = func.partition(":")
    return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]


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
    p.set_defaults(func="services.commands.run:cmd_serve")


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
    p.set_defaults(func="services.commands.run:cmd_sim")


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
    p.set_defaults(func="services.commands.run:cmd_import")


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
    p.add_argument("--idle-close-ms", type=float, default=150.0,
                   help="close a firing that misses sensors when no reading came for this many ms of wall time "
                   "(longer than --window-ms; raise it on a loaded host or a bursty link; default 150)")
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
    p.set_defaults(func="services.commands.run:cmd_ros2_bridge")


def _add_schema(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("schema", help="print the JSON Schemas of the wire messages",
                       description="Print the JSON Schema of every wire message (or one: config, scan, ack, reject).")
    p.add_argument("name", nargs="?", choices=["config", "scan", "ack", "reject"], help="one message only")
    p.set_defaults(func="services.commands.run:cmd_schema")


def _add_groundtruth(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("groundtruth", help="export a simulator world's ground-truth grid (npy + PGM/YAML)",
                       description="Write a simulator world's ground-truth occupancy grid as OUT.npy (0 free, 1 "
                       "occupied) and OUT.pgm with its YAML sidecar (a ROS map_server map), to score served maps.")
    p.add_argument("--world", default="office", help="office, room, min1997_g1, min1997_g2 (default office)")
    p.add_argument("--resolution", type=float, default=0.05, help="cell size in metres (default 0.05)")
    p.add_argument("--out", type=Path, required=True, help="output path without extension")
    p.set_defaults(func="services.commands.run:cmd_groundtruth")


def _add_reproduce(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("reproduce", help="reproduce a source paper's experiment (min1997)",
                       description="Reproduce a paper's simulation. min1997: the four cases of Min, Cho, Lee "
                       "& Park (1997) on the synthetic scenario, G1 and G2; run 'sonarmap reproduce min1997 "
                       "--help' for its options (--seeds N, --geometry, --ordering, --json, --out DIR).")
    p.add_argument("paper", choices=["min1997"], help="which reproduction")
    p.add_argument("args", nargs=argparse.REMAINDER, help="options of the reproduction")
    p.set_defaults(func="services.commands.run:cmd_reproduce")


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
    from services.commands.roles import add_api, add_ingest, add_mapper, add_router

    add_ingest(sub)
    add_mapper(sub)
    add_api(sub)
    add_router(sub)
    from services.commands.keys import add_keys
    from services.commands.launch import add_topology
    from services.commands.status import add_status

    add_topology(sub)
    add_status(sub)
    add_keys(sub)
    from services.commands.secure_config import add_secure_config

    add_secure_config(sub)
    return parser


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
        return int(_command(args.func)(args))
    except KeyboardInterrupt:
        return 130
    except StartupError as error:
        # The data on disk cannot be served as it is: say what and what to do, without a traceback.
        logging.getLogger("sonarmap").error("refusing to start: %s", error)
        print(f"sonarmap: refusing to start: {error}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
