"""``sonarmap mapper``: the mapper role's process (its flags: services/commands/roles.py ``add_mapper``), and the mapper
settings from the mapping flags (services/commands/flags.py), which ``serve`` shares."""

from __future__ import annotations

import argparse
import logging

from schemas.keys import KeySpace
from services.commands.flags import FUSIONS, MODELS, per_map_values
from services.commands.roles import open_session, wait_for_signal
from services.mapper.service import MapperSettings
from services.runtime.errors import BadRequestError
from services.runtime.logs import setup_logging

log = logging.getLogger("sonarmap")


def mapper_settings(args: argparse.Namespace) -> MapperSettings:
    """The mapper's settings from its flags; a value out of range stops the command with its message, not a
    traceback."""
    try:
        return MapperSettings(
            resolution_m=args.resolution, model=args.model,
            map_models=per_map_values(args.map_model, MODELS, "--map-model"),  # type: ignore[arg-type]
            ordering=args.ordering, fusion=args.fusion,
            map_fusion=per_map_values(args.map_fusion, FUSIONS, "--map-fusion"),  # type: ignore[arg-type]
            dynamic_maps=tuple(args.dynamic_map), local_resolution_m=args.local_resolution,
            local_size_cells=args.local_size, anchor_policy=args.anchor_policy,
            multipath_neighbour_deg=args.multipath_neighbour_deg, multipath_step_m=args.multipath_step_m,
        )
    except BadRequestError as error:
        raise SystemExit(f"sonarmap: {error}") from None


def cmd_mapper(args: argparse.Namespace) -> int:
    from services.mapper.node import MapperNode
    from services.runtime.datadir import private_dir
    from services.runtime.heap import settle_heap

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
    settle_heap()
    print("sonarmap mapper: ready", flush=True)
    try:
        wait_for_signal()
    finally:
        node.stop()
        session.close()  # type: ignore[no-untyped-call]
        log.info("stopped")
    return 0
