"""Errors of the sonarmap services; services/api/errors.py maps them to HTTP problem responses.

SonarmapError
 +-- NotFoundError          a map, robot or tile that does not exist (404)
 +-- BadRequestError        a request that can never succeed as asked (422)
 |    +-- RegionTooLargeError   a map region above the server's cell limit
 +-- UnavailableError       the service cannot answer right now (503)
 +-- StartupError           the data on disk cannot be served as it is: the server refuses to start
      +-- JournalError          the journal file is unreadable (damaged, truncated, not a journal)
"""

from __future__ import annotations


class SonarmapError(Exception):
    """Base of every error the services raise on purpose."""


class NotFoundError(SonarmapError):
    pass


class BadRequestError(SonarmapError):
    pass


class RegionTooLargeError(BadRequestError):
    pass


class UnavailableError(SonarmapError):
    pass


class StartupError(SonarmapError):
    """Raised before serving; the message says what is wrong and what the operator can do."""


class JournalError(StartupError):
    pass
