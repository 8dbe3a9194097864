"""A robot's reading counts in GET /v1/robots/{id}: its accounts on every map (as the mappers publish them,
services/mapper/accounting.py ``RobotAccount.to_dict``) summed into the RobotState fields."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any


def merge_accounts(per_map: Iterable[dict[str, Any]], last: dict[str, Any] | None = None) -> dict[str, Any]:
    """RobotState fields from a robot's accounts on its maps (to_dict forms, summed); ``last``: the account
    on the map the robot writes into now, which tells whether it has a localiser."""
    mapped = held_then_fused = 0
    not_mapped: dict[str, int] = {}
    for acc in per_map:
        mapped += int(acc["mapped"])
        held_then_fused += int(acc["held_then_fused"])
        for reason, n in acc["not_mapped"].items():
            not_mapped[reason] = not_mapped.get(reason, 0) + int(n)
    return {"readings_mapped": mapped, "readings_held_then_fused": held_then_fused,
            "readings_not_mapped": {r: not_mapped[r] for r in sorted(not_mapped)},
            "localiser": None if last is None else bool(last["localiser"])}
