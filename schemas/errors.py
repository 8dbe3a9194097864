"""Errors of the schemas package.

WireError
    A robot message could not be decoded or is not a valid instance of its schema. Carries the
    RejectReason to send back and whatever (epoch, seq) could be read from the payload.
"""

from __future__ import annotations

from schemas.wire import RejectReason


class WireError(ValueError):
    def __init__(self, reason: RejectReason, detail: str, *, epoch: int | None = None, seq: int | None = None):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail[:500]
        self.epoch = epoch
        self.seq = seq
