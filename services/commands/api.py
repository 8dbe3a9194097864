"""``sonarmap api``: a stateless api replica's process (its flags: services/commands/roles.py ``add_api``)."""

from __future__ import annotations

import argparse
import logging
import threading

from schemas.keys import KeySpace
from services.commands.roles import open_session
from services.runtime.logs import setup_logging

log = logging.getLogger("sonarmap")


def cmd_api(args: argparse.Namespace) -> int:
    import uvicorn

    from services.api.app import ApiSettings, create_app
    from services.api.auth import AuthSettings, ensure_store
    from services.api.remote_backend import RemoteBackend
    from services.runtime.heap import settle_heap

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
    settle_heap()
    try:
        server.run()
    finally:
        backend.close()
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0
