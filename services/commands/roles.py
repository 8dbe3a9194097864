"""``sonarmap ingest | mapper | api | router``: one role per process, talking only through zenoh.

Each role opens one zenoh session (peer or client, scouting off, explicit endpoints), runs until
SIGTERM or SIGINT, and stops cleanly. ``deploy/`` wires them on one host or many.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path

import zenoh

from schemas.keys import DEFAULT_PREFIX
from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN, zenoh_config_json5
from services.commands.flags import add_auth_flags, add_mapping_flags
from services.runtime.logs import setup_logging

log = logging.getLogger("sonarmap")

SubParsers = argparse._SubParsersAction


def _zenoh_flags(p: argparse.ArgumentParser, *, listen_default: list[str], connect_default: list[str]) -> None:
    p.add_argument("--zenoh-mode", choices=["peer", "client"], default="client",
                   help="zenoh session mode (default client: everything through the router; a router does "
                   "not forward between peers that do not scout each other)")
    p.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default: {', '.join(listen_default) or 'none'})")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help=f"router or peer to connect to, repeatable (default: {', '.join(connect_default) or 'none'})")
    p.add_argument("--zenoh-config", type=Path, default=None,
                   help="a zenoh JSON5 config file instead of the flags above (deploy/ has examples)")
    p.add_argument("--key-prefix", default=DEFAULT_PREFIX, help="zenoh key prefix (default sonarmap)")
    p.add_argument("--log-json", action="store_true", help="log one JSON object per line")
    p.set_defaults(listen_default=listen_default, connect_default=connect_default)


def open_session(args: argparse.Namespace) -> zenoh.Session:
    if args.zenoh_config is not None:
        return zenoh.open(zenoh.Config.from_file(str(args.zenoh_config)))
    listen = args.zenoh_listen if args.zenoh_listen is not None else args.listen_default
    connect = args.zenoh_connect if args.zenoh_connect is not None else args.connect_default
    return zenoh.open(zenoh.Config.from_json5(zenoh_config_json5(args.zenoh_mode, listen, connect)))


def wait_for_signal() -> None:
    stop = threading.Event()

    def on_signal(_sig: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop.wait(0.5):
        pass


# ---------------------------------------------------------------------------------------- router


def add_router(sub: SubParsers[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("router", help="run a zenoh router (the hub of a multi-process or multi-host deployment)",
                       description="Run a zenoh router: the hub the roles of a multi-process or multi-host "
                       "deployment connect to (deploy/README.md).")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {DEFAULT_SERVER_LISTEN}: loopback only)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to mesh with, repeatable")
    p.add_argument("--zenoh-config", type=Path, default=None, help="a zenoh JSON5 router config instead")
    p.add_argument("--log-json", action="store_true", help="log one JSON object per line")
    p.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    setup_logging(args.log_json)
    if args.zenoh_config is not None:
        conf = zenoh.Config.from_file(str(args.zenoh_config))
    else:
        conf = zenoh.Config.from_json5(zenoh_config_json5("router", args.listen or [DEFAULT_SERVER_LISTEN],
                                                          args.connect))
    session = zenoh.open(conf)
    listening = ", ".join(args.listen or [DEFAULT_SERVER_LISTEN])
    where = str(args.zenoh_config) if args.zenoh_config is not None else listening
    log.info("zenoh router up (%s)", where)
    print("sonarmap router: ready", flush=True)
    try:
        wait_for_signal()
    finally:
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0


# ---------------------------------------------------------------------------------------- ingest


def add_ingest(sub: SubParsers[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("ingest", help="run the ingest role: validation, journal, acks; publishes per map",
                       description="Run the ingest role: it validates the robots' configs and scans, journals them "
                       "durably, acks them and publishes the released observations per map for the mappers.")
    _zenoh_flags(p, listen_default=[], connect_default=[DEFAULT_SERVER_LISTEN])
    p.add_argument("--data-dir", type=Path, default=Path("sonarmap-data"),
                   help="directory of the journal (default ./sonarmap-data)")
    p.add_argument("--snapshot-every", type=float, default=60.0, metavar="S",
                   help="snapshot the validation state and release log every S seconds once the journal grew by "
                   "--snapshot-rows (0: only at shutdown; default 60); a restart replays only the rows after it")
    p.add_argument("--snapshot-rows", type=int, default=1000, help="journal rows between snapshots (default 1000)")
    p.add_argument("--no-snapshots", action="store_true", help="keep no snapshots (a restart replays the journal)")
    p.add_argument("--no-compact", action="store_true",
                   help="keep the whole journal (default: after each snapshot, drop the rows that neither this "
                   "ingest's restart nor any mapper it has heard from can still need)")
    p.add_argument("--forget-mapper", action="append", default=[], metavar="NODE_ID",
                   help="a decommissioned mapper whose last snapshot position no longer holds compaction back")
    p.set_defaults(func="services.commands.ingest:cmd_ingest")


# ---------------------------------------------------------------------------------------- mapper


def add_mapper(sub: SubParsers[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("mapper", help="run a mapper owning some maps (all by default)",
                       description="Run a mapper: it applies the ingest's observations of the maps it owns and "
                       "answers the api replicas' queries for them over zenoh.")
    _zenoh_flags(p, listen_default=[], connect_default=[DEFAULT_SERVER_LISTEN])
    p.add_argument("--maps", default="*", help="comma-separated map ids this mapper owns ('*': all; default)")
    p.add_argument("--node-id", default="mapper1", help="name of this mapper in health and logs (default mapper1)")
    p.add_argument("--data-dir", type=Path, default=Path("sonarmap-data"),
                   help="where the mapper keeps its snapshots and operator settings (contribution weights; default "
                   "./sonarmap-data)")
    p.add_argument("--snapshot-every", type=float, default=60.0, metavar="S",
                   help="snapshot the maps every S seconds once --snapshot-rows more observations were applied "
                   "(0: only at shutdown; default 60); a restart loads the newest and catches up after it")
    p.add_argument("--snapshot-rows", type=int, default=1000,
                   help="observations applied between snapshots (default 1000)")
    p.add_argument("--no-snapshots", action="store_true", help="keep no snapshots (a restart re-maps the journal)")
    add_mapping_flags(p)
    p.set_defaults(func="services.commands.mapper:cmd_mapper")


# ---------------------------------------------------------------------------------------- api


def add_api(sub: SubParsers[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("api", help="run a stateless api replica (reads mappers and the ingest over zenoh)",
                       description="Run a stateless HTTP API replica (and the viewer at /): it reads the maps from "
                       "the mappers and the robots from the ingest over zenoh.")
    _zenoh_flags(p, listen_default=[], connect_default=[DEFAULT_SERVER_LISTEN])
    p.add_argument("--http-host", default="127.0.0.1", help="HTTP bind address (default loopback only)")
    p.add_argument("--http-port", type=int, default=8080, help="HTTP port; 0 picks a free one (default 8080)")
    p.add_argument("--data-dir", type=Path, default=Path("sonarmap-data"),
                   help="where the API key store lives (default ./sonarmap-data)")
    add_auth_flags(p)
    p.set_defaults(func="services.commands.api:cmd_api")


