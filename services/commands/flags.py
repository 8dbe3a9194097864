"""Flags shared by several subcommands (``serve`` and the roles), and their parsing helpers.

Kept apart from the commands so the parser, which every ``sonarmap`` process builds, imports no role.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from schemas.models import FUSION_MODES, ORDERINGS, SENSOR_MODEL_NAMES, SENSOR_MODELS

MODELS: list[str] = list(SENSOR_MODEL_NAMES)


FUSIONS: list[str] = list(FUSION_MODES)


def add_mapping_flags(p: argparse.ArgumentParser) -> None:
    """The mapper's flags, shared by ``serve`` and ``mapper``."""
    p.add_argument("--resolution", type=float, default=0.05, help="cell size of new maps in metres (default 0.05)")
    p.add_argument("--model", choices=MODELS, default="uncertainty",
                   help="sensor model of new maps: "
                   + ", ".join(f"{m.name} ({m.summary})" for m in SENSOR_MODELS.values())
                   + "; docs/sensor_model.md (default uncertainty)")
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
    p.add_argument("--ordering", choices=ORDERINGS, default="hard",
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
    p.add_argument("--multipath-neighbour-deg", type=float, default=0.0, metavar="DEG",
                   help="skip a sonar echo as specular or multipath when a sonar whose axis lies within DEG of "
                   "its own heard an echo more than --multipath-step-m nearer in the same scan (counted as "
                   "multipath). 45 reads far fewer walls free where smooth walls bounce the sound, but it also "
                   "skips echoes through doorways (docs/sensor_model.md §3; default 0: off)")
    p.add_argument("--multipath-step-m", type=float, default=0.5, metavar="M",
                   help="how much longer than its neighbour's an echo must be to be skipped (default 0.5)")


def add_auth_flags(p: argparse.ArgumentParser) -> None:
    """HTTP authentication flags, shared by ``serve`` and ``api``."""
    p.add_argument("--api-keys", type=Path, default=None, metavar="FILE",
                   help="API key store (hashed keys with scopes read, plan, admin; default DATA_DIR/api-keys.json, "
                   "created with one admin key printed once). Manage it with 'sonarmap keys'")
    p.add_argument("--open-read", action="store_true",
                   help="let requests without a key read (GET); plans and writes still need a key")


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


def per_map_values(items: list[str], choices: list[str], flag: str) -> tuple[tuple[str, str], ...]:
    """``MAP_ID=VALUE`` flag values as pairs, each VALUE one of ``choices`` (SystemExit naming ``flag`` if not)."""
    out = []
    for item in items:
        map_id, sep, value = item.partition("=")
        if not sep or value not in choices or not map_id:
            msg = f"{flag} wants MAP_ID=VALUE with VALUE one of {', '.join(choices)}, got {item!r}"
            raise SystemExit(msg)
        out.append((map_id, value))
    return tuple(out)
