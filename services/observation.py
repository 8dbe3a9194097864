"""An accepted scan as the mapper receives it: journal position, the robot's config and the scan."""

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
