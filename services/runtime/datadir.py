"""The data directory is private: the journal and snapshots hold every robot's scans and poses.

Directories are made (and existing ones narrowed to) 0700 and files 0600, whatever the umask, so a
data dir created by an older sonarmap (0755 and 0644) is fixed at the next start.
"""

from __future__ import annotations

import os
from pathlib import Path

DIR_MODE = 0o700
FILE_MODE = 0o600


def private_dir(path: Path) -> Path:
    path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    if path.stat().st_mode & 0o777 != DIR_MODE:
        path.chmod(DIR_MODE)
    return path


def private_file(path: Path) -> None:
    """Narrow an existing file to 0600 (a missing one is fine: SQLite makes its -wal later)."""
    try:
        if path.stat().st_mode & 0o777 != FILE_MODE:
            path.chmod(FILE_MODE)
    except FileNotFoundError:
        pass


def create_private(path: Path) -> int:
    """Open path for writing (created 0600, truncated); returns the descriptor."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    os.fchmod(fd, FILE_MODE)  # an existing file keeps its mode through O_CREAT
    return fd


def atomic_write(path: Path, data: bytes) -> None:
    """Write a file so a crash leaves the old or the new content: temp file, fsync, rename, fsync dir."""
    private_dir(path.parent)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with os.fdopen(create_private(tmp), "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
