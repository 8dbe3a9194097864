"""Sonar + IR fusion on simulated offices with people walking (issue 7), mapped as in
tests/integration/fusion_experiment.py: sonar only and fused, from the same scans of one run.

Two scenarios, perfect motion (the subject is the sensor models):

- ``fusion_office`` (clients/sim/fusion_world.py): the robot drives through every doorway and follows
  each room's walls, past dark and glass surfaces; 5 cm cells.
- ``fusion_corridor`` (clients/sim/fusion_corridor.py): the robot patrols a corridor past eight open
  doorways of 0.80-0.90 m (casings, door leaves) at 0.6 and 1.2 m and never drives through them; people
  step out of the offices through the doorways. Every sensor fires at every scan (10 Hz); 5 and 10 cm.

What holds, and is asserted (``bench/bench_fusion.py --no-kernels`` prints the tables per seed and the
medians over seeds 0-4):

- Fused maps (independent, gated, ci) have better walls than sonar only by margins that a fusion which
  ignores the IR, trusts an IR variance 100x too large, or gates nothing fails; the last two make the walls
  worse than sonar alone (wall precision, corridor medians: sonar 0.875 / 0.780 at 5 / 10 cm, gated
  0.908 / 0.803, IR variance x100 0.835 / 0.744, gate passing all 0.848 / 0.776).
- Doorways: sonar alone keeps most doorway cells free. In the corridor it narrows each doorway by about
  one cell beside a jamb: recall 0.947 at 5 cm, 0.878 at 10 cm (medians). Fusion keeps doorways at least
  as free and adds little: gated +0.011 / +0.000, independent +0.019 / +0.011. Why: the IR sees through a
  doorway only from within about 0.65 m of the wall (0.8 m range, 0.15 m wall); from there the 30 deg
  cone fits through a 0.8 m gap for half a metre of travel, and the halting model's empty region clears
  the gap; the cells the sonar loses sit beside the jambs, where a co-located sonar echo makes the gated
  planner truncate the IR's no-echo ray (case 4, the dark-wall rule). So issue 7's "the wide beam closes
  doorways, IR fused opens them" is not shown by this simulation, and the test does not claim it. (With
  the P3-DX's own timing, sonars in turn and the IR every 40 ms, fusion gains +0.03 / +0.09 on doorways,
  but +0.03 / +0.01 once the rate limit of ALGORITHMS.md 2.6 drops the repeated IR readings: the gain was
  the same cells counted again.)
- People leave no trace in the static map once gone (no cell they crossed ends occupied; in the corridor
  and doorways every such cell ends as in the same run without people), and appear in the dynamic layer
  while present, fading after.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from clients.sim.fusion_corridor import in_corridor, simulate_corridor
from clients.sim.fusion_world import FusionRun, FusionScores, cell_centres, simulate_run, truth_grid
from clients.sim.groundtruth import FREE, GroundTruth
from clients.sim.people import Crowd
from clients.sim.world import point_segment_distance
from services.mapper.dynamic import DYNAMIC_L_MAX, T_DECAY_S, DynamicLayer, integrate_scan_layers
from services.mapper.fusion import SensorLayout
from services.mapper.tiles import TileMap
from tests.integration.fusion_experiment import (
    BROKEN,
    FUSED,
    VARIANTS,
    build_static,
    format_table,
    probability,
    quality_table,
)

pytestmark = pytest.mark.integration

SEED = 0
LAPS = 2.0
CORRIDOR_LAPS = 2.25  # about 185 s: the last person leaves by about 85 s, and fades for 3 T_d = 90 s
# Fused walls beat sonar only by at least this much (seed 0). Over seeds 0-4 the fused maps' margins are
# corridor +0.020 to +0.053 at 5 cm and +0.020 to +0.038 at 10 cm (office, seed 0: +0.07 to +0.09); the
# broken fusions' are +0.000 (IR ignored), -0.028 to -0.053 (IR variance x100, gate passing all, 5 cm) and
# -0.041 to +0.004 (10 cm).
OFFICE_WALL_MARGIN = 0.03
CORRIDOR_WALL_MARGIN = 0.01
# Doorway cells a fused map may lose against sonar only (a cell or two of noise out of 90-380).
DOOR_SLACK_CELLS = 1


def _check_fused_and_broken(
    table: dict[str, FusionScores], n_door: int, wall_margin: float, fused: tuple[str, ...] = FUSED
) -> None:
    sonar = table["sonar only"]
    report = format_table(table)

    def walls_beat(s: FusionScores) -> bool:
        return s.wall_precision >= sonar.wall_precision + wall_margin

    for name in fused:
        s = table[name]
        assert walls_beat(s), f"{name}: walls not better than sonar only by {wall_margin}\n{report}"
        lost = round((sonar.doorway_free_recall - s.doorway_free_recall) * n_door)
        assert lost <= DOOR_SLACK_CELLS, f"{name}: {lost} doorway cells fewer free than sonar only\n{report}"
    for name in BROKEN:
        assert not walls_beat(table[name]), f"{name} passes the wall margin\n{report}"


@pytest.fixture(scope="module")
def office_run() -> FusionRun:
    return simulate_run(SEED, laps=LAPS)


@pytest.fixture(scope="module")
def corridor_run() -> FusionRun:
    return simulate_corridor(SEED, laps=CORRIDOR_LAPS, timing="all")


def test_office_fused_walls_beat_sonar_only_by_a_margin_broken_fusions_fail(office_run: FusionRun) -> None:
    fused = ("independent", "gated")
    _, masks, table = quality_table(office_run, 0.05, ("sonar only", *fused, *BROKEN))
    n_door = int(masks.doorway.sum())
    _check_fused_and_broken(table, n_door, OFFICE_WALL_MARGIN, fused)
    report = format_table(table)
    # Driving through the doorways, the sonar alone keeps about 96% of the doorway cells free; gating gives
    # back one to five of the rest (seeds 0-5), the cells beside a jamb face.
    gained = round((table["gated"].doorway_free_recall - table["sonar only"].doorway_free_recall) * n_door)
    assert gained >= 1, report
    # Gating (fused pairs, cleared IR axis, truncated IR no-echo rays) keeps dark and glass walls, which
    # the independent sum erodes with IR no-echo rays through them.
    assert table["gated"].blind_wall_recall >= table["sonar only"].blind_wall_recall - 0.02, report
    assert table["gated"].blind_wall_recall > table["independent"].blind_wall_recall + 0.1, report


@pytest.mark.parametrize("res_m", [0.05, 0.1])
def test_corridor_sonar_narrows_doorways_little_and_fusion_helps_walls(corridor_run: FusionRun, res_m: float) -> None:
    _, masks, table = quality_table(corridor_run, res_m, ("sonar only", *FUSED, *BROKEN))
    n_door = int(masks.doorway.sum())
    sonar = table["sonar only"]
    report = format_table(table)
    # The scenario's sonar-only map does lose doorway cells beside the jambs, most at 10 cm ...
    assert sonar.doorway_free_recall < (0.98 if res_m < 0.075 else 0.92), report
    # ... which fusion does not give back (module docstring); it does not lose any either, and the walls gain.
    _check_fused_and_broken(table, n_door, CORRIDOR_WALL_MARGIN)


# --- people --------------------------------------------------------------------------------------------


def _clear_cells(run: FusionRun, truth: GroundTruth, min_m: float = 0.2) -> np.ndarray:
    """Truth-free cells at least ``min_m`` from every surface."""
    gx, gy = cell_centres(truth)
    free = np.flatnonzero(truth.grid == FREE)
    out = np.zeros(truth.grid.shape, dtype=bool)
    out.flat[free] = point_segment_distance(gx.flat[free], gy.flat[free], run.world.world.segments) >= min_m
    return out


def _state(p: np.ndarray) -> np.ndarray:
    return np.asarray(np.digitize(p, [0.35, 0.65]))  # 0 free, 1 unknown, 2 occupied


def _check_people(
    run: FusionRun, reference: FusionRun | None, res_m: float, strict: Callable[[np.ndarray, np.ndarray], np.ndarray]
) -> None:
    """People in ``run``: in the dynamic layer while present, faded three T_d after leaving; at the end no
    trace in the static map on the cells they crossed: none occupied that is not so in ``reference`` (the
    same run without people; None: all free), and inside ``strict(x, y)`` at most 1% in another state."""
    truth = truth_grid(run.world, res_m)
    gx, gy = cell_centres(truth)
    clear = _clear_cells(run, truth)
    people = run.crowd.people
    swept = []  # cells the person's disc covered at some time
    for p in people:
        path = np.asarray(p.path)
        seg = np.hstack([path[:-1], path[1:]])
        swept.append((point_segment_distance(gx.ravel(), gy.ravel(), seg).reshape(gx.shape) <= p.radius_m + res_m)
                     & clear)  # fmt: skip
    a = run.arrays
    stamps_s = a.stamp_ns * 1e-9
    layout = SensorLayout.from_sensors(run.robot.sensors)
    static, dyn = TileMap(res_m), DynamicLayer(res_m, 64)
    rows, cols = truth.grid.shape
    seen_dyn = np.zeros(len(people))  # max dynamic p on a person's disc while present
    seen_cells = [np.zeros(truth.grid.shape, dtype=bool) for _ in people]
    faded = np.full(len(people), np.nan)  # max dynamic p on those cells, 3 T_d after the person left
    trace_while_present = np.zeros(len(people), dtype=int)
    for k in range(len(a.stamp_ns)):
        stamp = int(a.stamp_ns[k])
        integrate_scan_layers(static, dyn, stamp, layout, a.true_pose[k], a.ranges_m[k], "gated")
        if k % 5:
            continue
        here = [j for j, p in enumerate(people) if p.present(stamps_s[k])]
        gone = [j for j, p in enumerate(people)
                if stamps_s[k] >= p.t_end_s + 3 * T_DECAY_S and np.isnan(faded[j]) and seen_cells[j].any()]  # fmt: skip
        if not (here or gone):
            continue
        p_dyn = dyn.read_probability(0, 0, cols, rows, stamp)
        p_static = probability(static, truth)
        for j in here:
            x, y = people[j].position(stamps_s[k])
            disc = (np.hypot(gx - x, gy - y) <= people[j].radius_m + res_m) & clear
            if disc.any():
                seen_dyn[j] = max(seen_dyn[j], p_dyn[disc].max())
                seen_cells[j] |= disc & (p_dyn > 0.8)
            trace_while_present[j] = max(trace_while_present[j], int((p_static[swept[j]] > 0.65).sum()))
        for j in gone:
            faded[j] = p_dyn[seen_cells[j]].max()
    state_end = _state(probability(static, truth))
    if reference is None:
        state_ref = np.zeros_like(state_end)
    else:
        state_ref = _state(probability(build_static(reference, VARIANTS["gated"], res_m), truth))
    near = strict(gx, gy)
    differ = np.array([(state_end[s & near] != state_ref[s & near]).sum() for s in swept])
    n_near = np.array([(s & near).sum() for s in swept])
    differ_out = np.array([(state_end[s & ~near] != state_ref[s & ~near]).sum() for s in swept])
    occupied = np.array([((state_end[s] == 2) & (state_ref[s] != 2)).sum() for s in swept])
    report = (f"dynamic while present {seen_dyn.round(3)}, 3 T_d after {faded.round(3)}, static traces while "
              f"present {trace_while_present}; at the end, of the cells crossed, occupied {occupied}, not as "
              f"{'free' if reference is None else 'without people'} {differ} of {n_near} (elsewhere {differ_out} "
              f"of {[int(s.sum()) for s in swept] - n_near})")  # fmt: skip
    # Every person is in the dynamic layer while there, and has faded 3 T_d after leaving: at most the clamp
    # decayed three time constants (no later evidence marks those free cells occupied).
    assert (seen_dyn > 0.9).all(), report
    bound = 1.0 / (1.0 + math.exp(-DYNAMIC_L_MAX * math.exp(-3.0)))
    assert np.isfinite(faded).all() and (faded <= bound + 1e-6).all(), report
    # The static map registers people while they are there, and keeps nothing of them once they are gone.
    assert trace_while_present.sum() >= 10, report
    assert occupied.sum() == 0, report
    assert (differ <= 0.01 * n_near).all(), report


def test_office_people_leave_no_trace_in_the_static_map_and_fade_from_the_dynamic_layer(office_run: FusionRun) -> None:
    _check_people(office_run, None, 0.05, lambda x, _: np.ones(np.shape(x), dtype=bool))


def test_corridor_people_through_doorways_leave_no_trace_and_show_in_the_dynamic_layer(
    corridor_run: FusionRun,
) -> None:
    reference = simulate_corridor(SEED, laps=CORRIDOR_LAPS, timing="all", crowd=Crowd())
    # Offices are seen only through their doorways: a cell where someone stood 1.2 m inside may end less
    # sure than without people (never occupied); the corridor and the doorways must end as without people.
    _check_people(corridor_run, reference, 0.05, in_corridor)
