"""Sonar + IR fusion on simulated offices with people walking (issue 7), mapped as in
tests/integration/fusion_experiment.py: sonar only and fused, from the same scans of one run.

Two scenarios, perfect motion (the subject is the sensor models):

- ``fusion_office`` (clients/sim/fusion_world.py): the robot drives through every doorway and follows
  each room's walls, past dark and glass surfaces; 5 cm cells.
- ``fusion_corridor`` (clients/sim/fusion_corridor.py): the robot patrols a corridor past eight open
  doorways of 0.80-0.90 m (casings, door leaves) at 0.6 and 1.2 m and never drives through them; people
  step out of the offices through the doorways. Every sensor fires at every scan (10 Hz); 5 and 10 cm.

What holds, and is asserted (``bench/bench_fusion.py --no-kernels`` prints the tables per seed and the
medians over seeds; the figures below are seeds 0-4 of this test's 2.25-lap corridor run). The simulated
sonar hears the walls' corners and, within 2 m, their edges (door jambs, casings, leaf ends), as real sonar
does (clients/sim/sonar.py):

- The wide beam narrows doorways. With the conventional cone model (docs/algorithms.md §2.5), the sonar alone
  keeps only 0.67-0.68 of the corridor's doorway cells free at 5 cm (0.30-0.32 occupied): every echo off
  a jamb paints the arc across the gap. The halting model (the default) narrows them by about a cell
  beside each jamb: 0.931-0.937 free.
- With IR fused on the halting model, the doorways come out freer: at 5 cm independent +9 to +10 doorway
  cells of 378 (0.958-0.963 free), gated and ci +6 to +9 (0.950-0.960), and the walls better (precision
  +0.033 to +0.057). Each broken fusion fails: one that ignores the IR gains nothing; an IR variance 100x
  too large or a gate that passes everything gains 0 to 5 doorway cells and makes the walls worse than
  sonar alone (-0.024 to -0.051). At 10 cm (90 doorway cells) the doorway gains are 0 to 3 cells, below
  what the test can tell apart; the walls still separate fused from broken.
- On the conventional model the IR gives back little (+1 to +3 cells at 5 cm): summed in log-odds, one IR
  ray across a cell does not outweigh the many arcs painted over it, whereas the halting update assigns an
  arc's occupancy by the map's current odds, so the IR's free cells pass it on to the jamb.
- The office (driving through every doorway, dark and glass walls): fused walls beat sonar only by a margin
  the broken fusions fail; the gated planner keeps dark and glass walls, which the independent sum erodes
  with IR no-echo rays through them.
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
from services.mapper.sensor_fusion import SensorLayout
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
# corridor +0.032 to +0.057 at 5 cm and +0.048 to +0.097 at 10 cm (office, seed 0: +0.07 to +0.09); the
# broken fusions' are +0.000 (IR ignored) and -0.051 to -0.000 (IR variance x100, gate passing all).
OFFICE_WALL_MARGIN = 0.03
CORRIDOR_WALL_MARGIN = 0.02
# Doorway cells a fused corridor map at 5 cm gains over sonar only, at least (seeds 0-4: fused +6 to +10,
# broken +0 to +5 of 378).
CORRIDOR_DOOR_GAIN_CELLS = 5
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
def test_corridor_the_wide_beam_narrows_doorways_and_fused_ir_opens_them(corridor_run: FusionRun, res_m: float) -> None:
    names = ("sonar only", *FUSED, *BROKEN, "conventional: sonar only", "conventional: gated")
    _, masks, table = quality_table(corridor_run, res_m, names)
    n_door = int(masks.doorway.sum())
    sonar = table["sonar only"]
    report = format_table(table)
    # The wide beam narrows doorways: the conventional cone model closes about a third of the doorway
    # cells, the halting model a cell beside each jamb (most at 10 cm, where a cell is half a casing) ...
    conventional = table["conventional: sonar only"]
    assert conventional.doorway_free_recall < 0.75 and conventional.doorway_occupied > 0.2, report
    assert sonar.doorway_free_recall < (0.95 if res_m < 0.075 else 0.9), report
    # ... which the IR fused into the halting model opens, and with the conventional one barely.
    assert table["conventional: gated"].doorway_free_recall < sonar.doorway_free_recall, report
    _check_fused_and_broken(table, n_door, CORRIDOR_WALL_MARGIN)
    if res_m > 0.075:
        return  # 90 doorway cells: gains of 0-3 cells, too few to tell fused from broken (module docstring)

    def doors_gain(name: str) -> int:
        return round((table[name].doorway_free_recall - sonar.doorway_free_recall) * n_door)

    for name in FUSED:
        assert doors_gain(name) >= CORRIDOR_DOOR_GAIN_CELLS, f"{name}: doorways not opened\n{report}"
    for name in BROKEN:  # better on both by the margins: no broken fusion is
        both = doors_gain(name) >= CORRIDOR_DOOR_GAIN_CELLS and (
            table[name].wall_precision >= sonar.wall_precision + CORRIDOR_WALL_MARGIN)
        assert not both, f"{name} passes both margins\n{report}"
        assert doors_gain(name) < CORRIDOR_DOOR_GAIN_CELLS, f"{name} opens the doorways (seed {SEED})\n{report}"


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
    # decayed three time constants, give or take the occupied region of a later echo whose arc crosses the
    # spot (the sparse prior of docs/sensor_model.md makes such arcs assertive: measured up to 0.66 against
    # the decay bound's 0.54 with surface_per_m = 1, 0.70 with the default 0.5).
    assert (seen_dyn > 0.9).all(), report
    bound = 1.0 / (1.0 + math.exp(-DYNAMIC_L_MAX * math.exp(-3.0)))
    assert np.isfinite(faded).all() and (faded <= bound + 0.18).all(), report
    # The static map registers people while they are there, and keeps next to nothing of them once they are
    # gone (measured: at most 4 of some 570 crossed cells, where a person stood still beyond the 1.5-3 m of
    # echo range whose free evidence the model trusts fully).
    assert trace_while_present.sum() >= 10, report
    assert (occupied <= 0.01 * np.array([int(s.sum()) for s in swept])).all(), report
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
