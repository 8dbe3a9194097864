"""``sonarmap import BAG...``: map recorded ROS bags through the normal robot protocol.

The bags are read and grouped first (clients/ros/bag_reader.py, firings.py), then sent by a RobotClient:
the config, then one scan per firing with the epoch derived from the bags' content, seq 0, 1, ... So the
server journals, acks and deduplicates them like live scans, and importing the same bags again adds
nothing. The client keeps at most ``window`` scans unacked (resending what stays unacked).
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from pydantic import ValidationError

from clients.robot import RobotClient
from clients.ros.bag_reader import BagContents, ReadSettings, read_bags
from clients.ros.firings import DEFAULT_WINDOW_NS, Plan, plan_firings
from schemas.keys import ID_PATTERN, KeySpace
from schemas.wire import Pose2D, RobotConfig
from schemas.zenoh_conf import zenoh_config_json5

Say = Callable[[str], None]


@dataclass(frozen=True)
class ImportSettings:
    bags: tuple[Path, ...]
    connect: tuple[str, ...]
    map_id: str = "default"
    robot_id: str | None = None  # None: from the first bag's name
    key_prefix: str = "sonarmap"
    read: ReadSettings = field(default_factory=ReadSettings)
    window_ns: int = DEFAULT_WINDOW_NS
    unacked_window: int = 5000
    # Give up when the ack does not move for this long (the server is gone or refuses everything).
    stall_timeout_s: float = 60.0
    resend_after_s: float = 2.0
    zenoh_config: Path | None = None  # the robot's own zenoh.json5 (secured router), instead of ``connect``
    api_url: str | None = None  # with it, the server's account of the robot is read back and printed
    api_key: str | None = None  # HTTP only: a key with the read scope


@dataclass
class ImportSummary:
    messages_read: int = 0
    firings: int = 0
    sent: int = 0
    acked: int = 0
    unacked: int = 0
    refused: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)
    nulls: Counter[str] = field(default_factory=Counter)
    reordered: int = 0
    epoch: int = 0
    read_s: float = 0.0
    send_s: float = 0.0
    stalled: str | None = None  # why sending stopped early (no server, no acks)

    def lines(self) -> list[str]:
        def counts(c: Counter[str]) -> str:
            return ", ".join(f"{k} {v}" for k, v in sorted(c.items()) if v) or "none"
        rate = self.messages_read / self.read_s if self.read_s > 0 else 0.0
        return [
            f"messages read {self.messages_read} in {self.read_s:.1f} s ({rate:,.0f} msg/s); epoch {self.epoch}",
            f"firings {self.firings}: sent {self.sent}, acked {self.acked}, unacked {self.unacked}, "
            f"refused {sum(self.refused.values())} ({counts(self.refused)})",
            f"skipped: {counts(self.skipped)}",
            f"readings sent as no echo: {counts(self.nulls)}; readings out of stamp order (sorted): {self.reordered}",
        ]


def default_robot_id(bag: Path) -> str:
    """``bag-<name>``, the bag's name cut to the id pattern (a robot id is a zenoh key chunk)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", bag.name.removesuffix(".bag").removesuffix(".mcap").removesuffix(".db3"))
    robot_id = f"bag-{stem}"[:64]
    return robot_id if re.fullmatch(ID_PATTERN, robot_id) else "bag"


def read_plan(settings: ImportSettings, say: Say) -> tuple[BagContents, Plan]:
    """Read and group the bags (BagError if one cannot be read)."""
    def progress(done: int, total: int) -> None:
        elapsed = max(time.monotonic() - started, 1e-9)
        say(f"reading {done}/{total} messages ({done / elapsed:,.0f} msg/s)")
    started = time.monotonic()
    contents = read_bags(settings.bags, settings.read, progress)
    return contents, plan_firings(contents, settings.read, settings.window_ns)


def send_plan(plan: Plan, config: RobotConfig, epoch: int, settings: ImportSettings, *, say: Say,
              summary: ImportSummary) -> None:
    where = str(settings.zenoh_config) if settings.zenoh_config is not None else ", ".join(settings.connect)
    try:
        conf = zenoh.Config.from_file(str(settings.zenoh_config)) if settings.zenoh_config is not None \
            else zenoh.Config.from_json5(zenoh_config_json5("client", connect=list(settings.connect)))
        session = zenoh.open(conf)
    except (zenoh.ZError, OSError) as error:
        msg = f"cannot connect to {where}: {error}"
        raise ImportStalledError(msg) from None
    with session:
        client = RobotClient(session, config, keys=KeySpace(settings.key_prefix), epoch=epoch,
                             outbox_capacity=settings.unacked_window + 1, resend_after_s=settings.resend_after_s)
        try:
            next_report = time.monotonic() + 1.0
            for firing in plan.firings:
                _wait_below(client, settings.unacked_window, settings.stall_timeout_s)
                client.send(Pose2D(x_m=firing.pose.x_m, y_m=firing.pose.y_m, yaw_rad=firing.pose.yaw_rad),
                            firing.ranges_m, firing.stamp_ns, firing.covariance)
                summary.sent += 1
                if summary.sent == 1:
                    # The config and the first scan may race to the server (a scan before the config is
                    # refused unknown_robot and resent 2 s later): let the first ack show it knows us.
                    _wait_below(client, 1, settings.stall_timeout_s)
                if time.monotonic() >= next_report:
                    say(f"sent {summary.sent}/{len(plan.firings)} firings, acked up to seq {client.acked_seq}")
                    next_report = time.monotonic() + 1.0
            _wait_below(client, 1, settings.stall_timeout_s)
        except ImportStalledError as error:
            summary.stalled = str(error)
        finally:
            summary.unacked = client.unacked
            for reject in client.rejects:
                summary.refused[reject.reason.value] += 1
            summary.acked = summary.sent - summary.unacked - sum(summary.refused.values())
            client.close()


class ImportStalledError(RuntimeError):
    """The server acked nothing for ``stall_timeout_s``."""


def _wait_below(client: RobotClient, limit: int, stall_timeout_s: float) -> None:
    """Block until fewer than ``limit`` scans are unacked; raise if the ack stops moving."""
    while (unacked := client.unacked) >= limit:
        # Any progress (one fewer unacked) restarts the stall clock.
        if not client.wait_unacked_below(unacked, stall_timeout_s):
            msg = f"{unacked} scans unacked and no ack for {stall_timeout_s:.0f} s: is the server running?"
            raise ImportStalledError(msg)


class ImportConfigError(ValueError):
    """The robot's config cannot be built (a bad --robot-id or --map-id, more sensors than the wire takes)."""


def run_import(settings: ImportSettings, say: Say) -> ImportSummary:
    """Read, group and send; return the summary. Raises BagError, ImportConfigError, ImportStalledError."""
    for name, value in (("--robot-id", settings.robot_id), ("--map-id", settings.map_id)):
        if value is not None and not re.fullmatch(ID_PATTERN, value):
            msg = f"{name} {value!r} is not an id ([A-Za-z0-9][A-Za-z0-9_.-]{{0,63}})"
            raise ImportConfigError(msg)
    summary = ImportSummary()
    started = time.monotonic()
    contents, plan = read_plan(settings, say)
    summary.read_s = time.monotonic() - started
    summary.messages_read = contents.messages_read
    summary.epoch = contents.epoch
    summary.skipped = contents.skipped + plan.skipped
    summary.nulls = plan.nulls
    summary.reordered = plan.reordered
    summary.firings = len(plan.firings)
    say(f"range topics {', '.join(contents.range_topics) or '(none)'}; pose from {plan.pose_source}; "
        f"{len(plan.sensors)} sensors" + (f"; no tf to {settings.read.base_frame} for frames "
                                          f"{', '.join(plan.unknown_frames)}" if plan.unknown_frames else ""))
    if contents.not_read:
        say("not read: " + ", ".join(f"{name} {n}" for name, n in sorted(contents.not_read.items())))
    if not plan.sensors or not plan.firings:
        say("nothing to send (no sensor with a mount, or no firing with a pose)")
        return summary
    robot_id = settings.robot_id or default_robot_id(settings.bags[0])
    try:
        config = RobotConfig(robot_id=robot_id, map_id=settings.map_id, sensors=plan.sensors)
    except ValidationError as error:
        msg = f"no robot config from the bag's {len(plan.sensors)} sensors: {error.errors()[0]['msg']}"
        raise ImportConfigError(msg) from None
    started = time.monotonic()
    send_plan(plan, config, contents.epoch, settings, say=say, summary=summary)
    summary.send_s = time.monotonic() - started
    return summary


def main(settings: ImportSettings, say: Say) -> int:
    """The command: 0 when every firing is acked or refused, 1 when some stay unacked (no server, no acks),
    2 for an unreadable bag or a bad id."""
    from clients.ros.errors import BagError

    try:
        summary = run_import(settings, say)
    except (BagError, ImportConfigError) as error:
        say(f"error: {error}")
        return 2
    except ImportStalledError as error:  # the server cannot be reached at all
        say(f"error: {error}")
        return 1
    if summary.stalled is not None:
        say(f"error: stopped sending: {summary.stalled}")
    for line in summary.lines():
        say(line)
    if settings.api_url is not None and summary.sent:
        say(server_account(settings))
    return 0 if summary.unacked == 0 and summary.stalled is None else 1


def server_account(settings: ImportSettings) -> str:
    """What the server says it did with the robot's scans (GET /v1/robots/{id}, the read scope)."""
    from clients.planner import ApiError, PlannerClient

    assert settings.api_url is not None
    robot_id = settings.robot_id or default_robot_id(settings.bags[0])
    try:
        state = PlannerClient(settings.api_url, api_key=settings.api_key).robot(robot_id)
    except ApiError as error:
        return f"server account of {robot_id}: not read ({error})"
    except OSError as error:  # URLError, a refused connection, a timeout
        return f"server account of {robot_id}: not read ({settings.api_url}: {error})"
    c = state.counts
    refused = ", ".join(f"{k} {v}" for k, v in sorted(c.refused.items())) or "none"
    return f"server account of {robot_id}: accepted {c.accepted}, duplicates {c.duplicates}, refused {refused}"


def parse_topics(values: Sequence[str] | None) -> tuple[str, ...] | None:
    """``--range-topics /a,/b`` (repeatable) into a tuple, None when not given."""
    if not values:
        return None
    return tuple(t for v in values for t in v.split(",") if t)
