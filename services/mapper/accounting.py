"""What became of each robot's readings on a map: mapped, or not and why (issue 13).

A reading is one range of one sensor in one scan. The mapper counts it once, when it decides, per map and
robot, so the counts are a function of the observations in order: a replay, a batching and a snapshot
restore all give the same counts (the account is pickled with its map). Reasons a reading does not reach
the global map:

- ``rate_limit``: its sensor moved less than a cell and turned less than 5 deg since its last used reading
  (docs/algorithms.md §2.6: not independent evidence);
- ``repeated_pose``: the same, at exactly the pose of the robot's previous scan (it stands still);
- ``no_echo``: a sonar no-echo reading, which the sensor model skips (``no_echo="skip"``);
- ``multipath``: a sonar echo more than ``MapperSettings.multipath_step_m`` longer than the echo of a sonar
  within ``multipath_neighbour_deg`` of its axis in the same scan, taken as specular or multipath
  (docs/sensor_model.md §3);
- ``too_uncertain``: the pose is too uncertain for the uncertainty-aware update (its 90% ellipse or
  heading sigma over the mapper's limits);
- ``held``: integrated into the robot's local grid but held there by the anchor policy (10.4: the anchor
  more uncertain than half a cell); ``held_then_fused`` counts those that reached the map later.

A scan's integrated readings are mapped or held as its scan decides (the per-scan semantics of the
fusion: a scan whose evidence is not held also lets in everything held before), whichever scans the
mapper happened to integrate and fuse together.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

NotMappedReason = Literal["rate_limit", "repeated_pose", "no_echo", "multipath", "too_uncertain", "held"]
REASONS: tuple[NotMappedReason, ...] = ("rate_limit", "repeated_pose", "no_echo", "multipath", "too_uncertain", "held")


def _zeros() -> dict[str, int]:
    return dict.fromkeys(REASONS, 0)


@dataclass
class RobotAccount:
    """One robot's readings on one map (mutated by the mapper thread under the map's lock)."""

    not_mapped: dict[str, int] = field(default_factory=_zeros)
    mapped: int = 0  # reached the global map (at their scan's fusion, or later after being held)
    held_then_fused: int = 0
    held: int = 0  # in the local grid, held by the anchor policy now
    last_odom: tuple[float, float, float] | None = None
    # The newest scan that carried a pose_covariance (the robot's localiser): its epoch and stamp.
    localiser_epoch: int | None = None
    localiser_stamp_ns: int = 0
    localiser: bool = False  # the last scan's verdict of has_localiser

    def skip(self, reason: NotMappedReason, n: int) -> None:
        if n:
            # .get: an account restored from a snapshot older than a reason has no entry for it.
            self.not_mapped[reason] = self.not_mapped.get(reason, 0) + n

    def integrated(self, n: int, *, held: bool) -> int:
        """A scan's ``n`` readings integrated into the local grid: held there, or fused into the map with
        everything held before; returns how many held readings that let in."""
        if held:
            self.not_mapped["held"] += n
            self.held += n
            return 0
        was_held = self.held
        self.mapped += n + was_held
        self.held_then_fused += was_held
        self.held = 0
        return was_held

    def repeated_pose(self, odom: tuple[float, float, float]) -> bool:
        """True if the robot reports exactly the pose of its previous scan on this map (remembers this one)."""
        same = self.last_odom == odom
        self.last_odom = odom
        return same

    def note_localiser(self, epoch: int, stamp_ns: int, has_covariance: bool, timeout_ns: int) -> bool:
        """Whether the robot has a localiser at this scan: it sent a pose_covariance in this scan, or in an
        earlier one of the same boot epoch at most ``timeout_ns`` earlier on its own clock. Depends on the
        observations only (stamps, not the wall clock), so a replay decides the same."""
        if has_covariance:
            self.localiser_epoch, self.localiser_stamp_ns = epoch, stamp_ns
        self.localiser = (self.localiser_epoch == epoch
                          and 0 <= stamp_ns - self.localiser_stamp_ns <= timeout_ns)
        return self.localiser

    def to_dict(self) -> dict[str, Any]:
        """The API's view (plain JSON types; zero reasons left out)."""
        return {"mapped": self.mapped, "held_then_fused": self.held_then_fused, "localiser": self.localiser,
                "not_mapped": {r: n for r, n in self.not_mapped.items() if n}}
