"""The API key store: bearer secrets of 256 random bits, kept only as their SHA-256 (a slow password
hash buys nothing for secrets of that entropy), with an id, scopes and a rate limit each.

No web framework here: ``sonarmap keys`` and the servers' start-up load it without importing FastAPI.

A store loaded from a file follows it: ``verify`` looks at the file's modification at most once every
``RELOAD_EVERY_S`` and reloads it when it changed, so ``sonarmap keys revoke`` (or create) takes effect
on a running server within about a second, without a restart. A file that cannot be read or parsed
keeps the keys loaded before (and is logged), so a half-edited file never opens or closes the door.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

ScopeName = Literal["read", "plan", "admin"]
SCOPES: tuple[ScopeName, ...] = ("read", "plan", "admin")
KEY_PREFIX = "smk_"
RELOAD_EVERY_S = 1.0

log = logging.getLogger("sonarmap.keys")


@dataclass(frozen=True)
class ApiKey:
    key_id: str
    sha256: str
    scopes: tuple[ScopeName, ...]
    rate_per_s: float = 50.0
    burst: int = 100


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def new_key(key_id: str, scopes: tuple[ScopeName, ...], rate_per_s: float = 50.0, burst: int = 100
            ) -> tuple[str, ApiKey]:
    """(secret, record): the secret is shown once; only the record is stored."""
    bad = [s for s in scopes if s not in SCOPES]
    if bad or not scopes:
        msg = f"scopes must be a non-empty subset of {SCOPES}, got {scopes}"
        raise ValueError(msg)
    if not (math.isfinite(rate_per_s) and rate_per_s > 0 and burst >= 1):
        msg = "rate_per_s must be > 0 and burst >= 1"
        raise ValueError(msg)
    secret = KEY_PREFIX + secrets.token_urlsafe(32)
    return secret, ApiKey(key_id, _digest(secret), tuple(scopes), float(rate_per_s), int(burst))


class KeyStore:
    """API keys from a JSON file (``{"keys": [{"id", "sha256", "scopes", "rate_per_s", "burst"}]}``)."""

    def __init__(self, keys: list[ApiKey] | None = None, path: Path | None = None) -> None:
        self._by_digest = {k.sha256: k for k in keys or []}
        self.path = path  # followed by verify (None: a store in memory only)
        self._stamp = _stamp(path) if path is not None else None
        self._checked_s = time.monotonic()
        self._reload_lock = threading.Lock()

    @staticmethod
    def _read(path: Path) -> list[ApiKey]:
        data = json.loads(path.read_text())
        return [ApiKey(str(k["id"]), str(k["sha256"]), tuple(k["scopes"]), float(k.get("rate_per_s", 50.0)),
                       int(k.get("burst", 100))) for k in data["keys"]]

    @classmethod
    def load(cls, path: Path) -> KeyStore:
        stamp = _stamp(path)
        store = cls(cls._read(path), path)
        store._stamp = stamp
        return store

    def refresh(self, *, force: bool = False) -> bool:
        """Reload the file if it changed since the last look (looked at once per RELOAD_EVERY_S unless
        ``force``); True if the keys were replaced."""
        path = self.path
        if path is None:
            return False
        now = time.monotonic()
        with self._reload_lock:
            if not force and now - self._checked_s < RELOAD_EVERY_S:
                return False
            self._checked_s = now
            stamp = _stamp(path)
            if stamp == self._stamp:
                return False
            try:
                keys = self._read(path)
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("API key file %s unreadable (%s): keeping the %d keys loaded before", path, exc,
                            len(self._by_digest))  # fmt: skip
                return False
            self._stamp = stamp
            self._by_digest = {k.sha256: k for k in keys}
            log.info("API key file %s changed: %d keys loaded", path, len(keys))
            return True

    def save(self, path: Path) -> None:
        data = {"keys": [{"id": k.key_id, "sha256": k.sha256, "scopes": list(k.scopes), "rate_per_s": k.rate_per_s,
                          "burst": k.burst} for k in sorted(self._by_digest.values(), key=lambda k: k.key_id)]}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)

    def add(self, key: ApiKey) -> None:
        if any(k.key_id == key.key_id for k in self._by_digest.values()):
            msg = f"a key with id {key.key_id!r} exists"
            raise ValueError(msg)
        self._by_digest[key.sha256] = key

    def revoke(self, key_id: str) -> bool:
        for digest, k in list(self._by_digest.items()):
            if k.key_id == key_id:
                del self._by_digest[digest]
                return True
        return False

    def records(self) -> list[ApiKey]:
        return sorted(self._by_digest.values(), key=lambda k: k.key_id)

    def verify(self, secret: str) -> ApiKey | None:
        self.refresh()
        digest = _digest(secret)
        key = self._by_digest.get(digest)
        return key if key is not None and hmac.compare_digest(key.sha256, digest) else None


def _stamp(path: Path) -> tuple[int, int, int] | None:
    """What tells a changed file: (mtime ns, size, inode); None when it is missing."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size, st.st_ino


def ensure_store(path: Path) -> tuple[KeyStore, str | None]:
    """The store at path; if there is none, one with a new admin key, whose secret is returned (once)."""
    if path.exists():
        return KeyStore.load(path), None
    # The operator's key: every scope and a rate fit for a fleet's planners sharing it until they get
    # their own keys (sonarmap keys create).
    secret, key = new_key("admin", SCOPES, rate_per_s=1000.0, burst=2000)
    store = KeyStore([key])
    store.save(path)
    return KeyStore.load(path), secret
