"""An accepted scan as the mapper receives it: journal position, the robot's config and the scan.

``scan_json`` is the scan's wire JSON as journaled, when the ingest has it: the multi-process topology
forwards those bytes to the mapper instead of encoding the scan again (services/runtime/transport.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.wire import RobotConfig, Scan


@dataclass(frozen=True)
class Observation:
    jseq: int
    robot_id: str
    map_id: str
    config: RobotConfig
    scan: Scan
    scan_json: bytes | None = None
