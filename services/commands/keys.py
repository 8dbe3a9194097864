"""``sonarmap keys``: manage the API key store (create prints the secret once; the file keeps hashes)."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.runtime.api_keys import SCOPES, KeyStore, new_key


def add_keys(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("keys", help="create, list and revoke HTTP API keys (scopes read, plan, admin)",
                       description="Manage the hashed HTTP API key store: create a key (its secret is printed "
                       "once), list key ids and scopes, revoke a key.")
    p.add_argument("--file", type=Path, default=Path("sonarmap-data/api-keys.json"),
                   help="the key store (default sonarmap-data/api-keys.json)")
    ops = p.add_subparsers(dest="op", required=True, metavar="OP")
    create = ops.add_parser("create", help="add a key and print its secret (shown once)")
    create.add_argument("--id", required=True, help="a name for the key (for revoking, logs and rate limits)")
    create.add_argument("--scopes", default="read", help=f"comma-separated subset of {','.join(SCOPES)} (default read)")
    create.add_argument("--rate", type=float, default=50.0, help="requests per second allowed (default 50)")
    create.add_argument("--burst", type=int, default=100, help="requests allowed at once (default 100)")
    ops.add_parser("list", help="list key ids and scopes")
    revoke = ops.add_parser("revoke", help="remove a key")
    revoke.add_argument("key_id")
    p.set_defaults(func=cmd_keys)


def cmd_keys(args: argparse.Namespace) -> int:
    store = KeyStore.load(args.file) if args.file.exists() else KeyStore()
    if args.op == "list":
        for k in store.records():
            print(f"{k.key_id}\t{','.join(k.scopes)}\t{k.rate_per_s:g}/s burst {k.burst}")
        return 0
    if args.op == "revoke":
        if not store.revoke(args.key_id):
            print(f"no key {args.key_id!r} in {args.file}")
            return 1
        store.save(args.file)
        print(f"revoked {args.key_id} (running servers follow the file: refused within about a second)")
        return 0
    scopes = tuple(s.strip() for s in args.scopes.split(",") if s.strip())
    try:
        secret, key = new_key(args.id, scopes, args.rate, args.burst)
        store.add(key)
    except ValueError as exc:
        print(f"sonarmap keys: {exc}")
        return 2
    store.save(args.file)
    print(secret)
    return 0
