"""Simulated scenarios that look like real sonar robot logs (issue 13, item 3).

``scenario(name, seed)`` gives a ``ScenarioRun``: the world (ground truth: clients.sim.groundtruth
``ground_truth(run.world, resolution_m)``), each robot's ``RobotConfig``, the wire scans in arrival order
and the true pose at each scan. ``run_scenario`` also gives what produced each reading (direct echo,
vertex, multipath, spurious, ...). The physics and its figures: ``physics``; the worlds: ``rooms``; the
scenarios and their measured shares of multipath and spurious readings: ``scenarios``.
"""

from clients.sim.reallike.physics import REALLIKE_MAX_INCIDENCE_DEG, as_logged, reallike_motion, reallike_sonar
from clients.sim.reallike.scenarios import (
    SCENARIOS,
    ScenarioResult,
    ScenarioRun,
    crosstalk,
    multipath,
    office_patrol,
    run_scenario,
    scenario,
    sparse_room,
)

__all__ = [
    "REALLIKE_MAX_INCIDENCE_DEG",
    "SCENARIOS",
    "ScenarioResult",
    "ScenarioRun",
    "as_logged",
    "crosstalk",
    "multipath",
    "office_patrol",
    "reallike_motion",
    "reallike_sonar",
    "run_scenario",
    "scenario",
    "sparse_room",
]
