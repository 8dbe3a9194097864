"""Errors of the sonarmap services; services/api/errors.py maps them to HTTP problem responses.

SonarmapError
 +-- NotFoundError          a map, robot or tile that does not exist (404)
 +-- BadRequestError        a request that can never succeed as asked (422)
 |    +-- RegionTooLargeError   a map region above the server's cell limit
 +-- UnavailableError       the service cannot answer right now (503)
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
