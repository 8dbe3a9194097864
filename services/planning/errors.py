"""Errors of path planning; each derives from the services.runtime.errors class whose HTTP status it should get.

SonarmapError (services.runtime.errors)
 +-- BadRequestError (422)
 |    +-- PlanningRequestError     a planning request that cannot succeed (vfh.py raises it as is)
 |         +-- OutsideMapError     start or goal outside the costmap
 |         +-- StartBlockedError   start cell impassable (inscribed, lethal or forbidden unknown)
 |         +-- GoalBlockedError    goal cell impassable
 |         +-- NoPathError         start and goal passable but not connected
 +-- UnavailableError (503)
      +-- PlanTimeoutError         the expansion limit or the time limit ran out first
      +-- PlannerBusyError         the server runs as many plans and costmap builds as it allows already

NoPathError is a 422 like the other request errors: on the costmap given the request cannot succeed (a
changed map is a new request). PlanTimeoutError is a 503: the planner gave up on its budget, not on the
request; a larger budget, or a later retry on a less loaded server, may succeed.
"""

from __future__ import annotations

from typing import Literal

from services.runtime.errors import BadRequestError, UnavailableError


class PlanningRequestError(BadRequestError):
    """A plan request that cannot succeed on this costmap."""


class OutsideMapError(PlanningRequestError):
    pass


class StartBlockedError(PlanningRequestError):
    pass


class GoalBlockedError(PlanningRequestError):
    pass


class NoPathError(PlanningRequestError):
    def __init__(self, msg: str, expansions: int) -> None:
        super().__init__(msg)
        self.expansions = expansions


class PlanTimeoutError(UnavailableError):
    """The search stopped on ``limit`` ("expansions" or "time") after ``expansions`` in ``elapsed_s``."""

    def __init__(self, msg: str, limit: Literal["expansions", "time"], expansions: int, elapsed_s: float) -> None:
        super().__init__(msg)
        self.limit: Literal["expansions", "time"] = limit
        self.expansions = expansions
        self.elapsed_s = elapsed_s


class PlannerBusyError(UnavailableError):
    """Each large plan holds a costmap and the search's arrays (about 210 MB for 4000 x 4000 cells):
    beyond ``max_concurrent`` at once the request is refused, with Retry-After, rather than queued."""

    problem_kind = "planner-busy"
