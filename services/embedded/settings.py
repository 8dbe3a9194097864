"""Server settings, built once at the edge (cli.py) and passed down; nothing reads os.environ."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from schemas.keys import DEFAULT_PREFIX
from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN
from services.mapper.service import MapperSettings


@dataclass(frozen=True)
class ServerSettings:
    http_host: str = "127.0.0.1"
    http_port: int = 8080
    zenoh_listen: tuple[str, ...] = (DEFAULT_SERVER_LISTEN,)
    zenoh_connect: tuple[str, ...] = ()
    data_dir: Path = field(default_factory=lambda: Path("sonarmap-data"))
    key_prefix: str = DEFAULT_PREFIX
    mapper: MapperSettings = field(default_factory=MapperSettings)
    simulate: int = 0
    world: str = "office"
    sim_rate_hz: float = 10.0
    sim_seed: int = 1
    # Robot ids of the simulated fleet are PREFIX1, PREFIX2, ...; None: a prefix of its own per run.
    sim_robot_prefix: str | None = None
    status_every_s: float = 10.0
    log_json: bool = False
    # API keys (services/api/auth.py): default <data-dir>/api-keys.json, created with an admin key.
    api_keys_path: Path | None = None
    # Requests without a key may read (GET); writes and plans still need a key with the scope.
    open_read: bool = False
    # Snapshots (services/embedded/snapshot.py): every this many seconds once the journal grew by min_rows, and
    # at shutdown; 0 turns the schedule off.
    snapshot_every_s: float = 60.0
    snapshot_min_rows: int = 1000
    snapshot_on_shutdown: bool = True

    @property
    def keys_path(self) -> Path:
        return self.api_keys_path if self.api_keys_path is not None else self.data_dir / "api-keys.json"

    @property
    def snapshot_dir(self) -> Path:
        return self.data_dir / "snapshots"

    @property
    def journal_path(self) -> Path:
        return self.data_dir / "journal.sqlite3"
