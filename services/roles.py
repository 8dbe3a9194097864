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

from schemas.keys import DEFAULT_PREFIX, KeySpace
from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN, zenoh_config_json5
from services.logs import setup_logging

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
    p.set_defaults(func=cmd_ingest)


def cmd_ingest(args: argparse.Namespace) -> int:
    from services.ingest.journal import Journal
    from services.ingest.node import IngestNode

    setup_logging(args.log_json)
    session = open_session(args)
    journal = Journal(args.data_dir / "journal.sqlite3")
    node = IngestNode(session, KeySpace(args.key_prefix), journal,
                      snapshot_dir=None if args.no_snapshots else args.data_dir / "snapshots-ingest",
                      snapshot_every_s=args.snapshot_every, snapshot_min_rows=args.snapshot_rows,
                      compact=not args.no_compact, forget_mappers=tuple(args.forget_mapper))  # fmt: skip
    replayed = node.start()
    log.info("ingest up: %s%d journal entries replayed, maps %s",
             f"snapshot at journal position {node.restored_jseq} loaded, " if node.restored_jseq else "", replayed,
             node.releases.counts())  # fmt: skip
    print("sonarmap ingest: ready", flush=True)
    try:
        wait_for_signal()
    finally:
        node.stop()
        journal.close()
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0


# ---------------------------------------------------------------------------------------- mapper


def add_mapper(sub: SubParsers[argparse.ArgumentParser]) -> None:
    from services.cli import add_mapping_flags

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
    p.set_defaults(func=cmd_mapper)


def cmd_mapper(args: argparse.Namespace) -> int:
    from services.cli import mapper_settings
    from services.datadir import private_dir
    from services.mapper.node import MapperNode

    setup_logging(args.log_json)
    private_dir(args.data_dir)  # its snapshots hold the maps: 0700, as the ingest's and the server's
    session = open_session(args)
    owned = tuple(m.strip() for m in args.maps.split(",") if m.strip()) or ("*",)
    node = MapperNode(session, KeySpace(args.key_prefix), mapper_settings(args), owned, args.node_id,
                      weights_path=args.data_dir / f"contribution-weights-{args.node_id}.json",
                      snapshot_dir=None if args.no_snapshots else args.data_dir / f"snapshots-{args.node_id}",
                      snapshot_every_s=args.snapshot_every, snapshot_min_obs=args.snapshot_rows)  # fmt: skip
    node.start()
    log.info("mapper %s up, owning %s%s", args.node_id, ", ".join(owned),
             f" (from a snapshot of {node.restored_from} observations)" if node.restored_from else "")
    print("sonarmap mapper: ready", flush=True)
    try:
        wait_for_signal()
    finally:
        node.stop()
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0


# ---------------------------------------------------------------------------------------- api


def add_api(sub: SubParsers[argparse.ArgumentParser]) -> None:
    from services.cli import add_auth_flags

    p = sub.add_parser("api", help="run a stateless api replica (reads mappers and the ingest over zenoh)",
                       description="Run a stateless HTTP API replica (and the viewer at /): it reads the maps from "
                       "the mappers and the robots from the ingest over zenoh.")
    _zenoh_flags(p, listen_default=[], connect_default=[DEFAULT_SERVER_LISTEN])
    p.add_argument("--http-host", default="127.0.0.1", help="HTTP bind address (default loopback only)")
    p.add_argument("--http-port", type=int, default=8080, help="HTTP port; 0 picks a free one (default 8080)")
    p.add_argument("--data-dir", type=Path, default=Path("sonarmap-data"),
                   help="where the API key store lives (default ./sonarmap-data)")
    add_auth_flags(p)
    p.set_defaults(func=cmd_api)


def cmd_api(args: argparse.Namespace) -> int:
    import uvicorn

    from services.api.app import ApiSettings, create_app
    from services.api.auth import AuthSettings, ensure_store
    from services.api.remote_backend import RemoteBackend

    setup_logging(args.log_json)
    session = open_session(args)
    backend = RemoteBackend(session, KeySpace(args.key_prefix))
    keys_path = args.api_keys if args.api_keys is not None else args.data_dir / "api-keys.json"
    store, secret = ensure_store(keys_path)
    if secret is not None:
        print(f"sonarmap api: created {keys_path} with an admin API key (shown once): {secret}", flush=True)
    app = create_app(ApiSettings(auth=AuthSettings(store, open_read=args.open_read)), backend)
    config = uvicorn.Config(app, host=args.http_host, port=args.http_port, log_config=None, access_log=False)
    server = uvicorn.Server(config)

    def announce() -> None:
        for _ in range(1200):
            if server.started:
                port = next(int(s.getsockname()[1]) for srv in server.servers for s in srv.sockets)
                base = f"http://{args.http_host}:{port}"
                print(f"sonarmap api: listening on {base} (viewer at {base}/, OpenAPI at {base}/docs)", flush=True)
                return
            if server.should_exit:
                return
            threading.Event().wait(0.05)

    threading.Thread(target=announce, daemon=True).start()
    try:
        server.run()
    finally:
        backend.close()
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0
