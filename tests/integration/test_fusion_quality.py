"""Sonar + IR fusion on the simulated office (clients/sim/fusion_world.py), with people walking.

One simulated run (two laps of route 0, perfect motion: the subject is the sensor models) is mapped
several ways straight into TileMaps (no server): sonar only (the 16 sonars, halting model), fused
``independent`` and fused ``gated`` (services.mapper.fusion). Scores (clients.sim.fusion_world.score_map):
doorway free recall (doorway cells with p < 0.35) and wall precision (truth-occupied among the cells with
p > 0.65 within 0.2 m of a surface). A dynamic layer (services.mapper.dynamic) is fed the same scans.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from clients.sim.fusion_world import (
    FusionMasks,
    FusionRun,
    FusionScores,
    cell_centres,
    score_map,
    scoring_masks,
    simulate_run,
    truth_grid,
)
from clients.sim.groundtruth import FREE, GroundTruth
from clients.sim.world import point_segment_distance
from services.mapper.dynamic import T_DECAY_S, DynamicLayer, integrate_scan_layers
from services.mapper.fusion import FusionMode, FusionRules, SensorLayout, integrate_scan
from services.mapper.tiles import TileMap

pytestmark = pytest.mark.integration

RES = 0.05
SEED = 0
LAPS = 2.0
# Gated fusion must beat sonar only by at least this much on both scores. The doorway margin is one cell:
# the halting model alone already keeps about 96% of the doorway cells free (the rest are the cells next
# to a jamb face that its s^2/12 band claims), so fusion has little to recover there; over seeds 0-5 it
# recovers 1 to 5 of the 300 cells.
DOOR_MARGIN_CELLS = 1
WALL_MARGIN = 0.03


@dataclass(frozen=True)
class Variant:
    mode: FusionMode | None  # None: sonar only
    rules: FusionRules | None = None
    drop_ir: bool = False


VARIANTS: dict[str, Variant] = {
    "sonar only": Variant(None),
    "independent": Variant("independent"),
    "gated": Variant("gated"),
    "gated, plain 8.3 rules": Variant("gated", FusionRules(clear_ir_axis=False, truncate_ir_no_echo=False)),
    "ci": Variant("ci"),
    "gated, IR ignored (broken)": Variant("gated", drop_ir=True),
}


def build_static(run: FusionRun, v: Variant, on_scan: Callable[[int, TileMap], None] | None = None) -> TileMap:
    """The static map of ``run`` built as variant ``v``; ``on_scan(k, map)`` after each scan k."""
    a = run.arrays
    sensors = run.robot.sensors
    tm = TileMap(RES)
    if v.mode is None or v.drop_ir:
        idx = run.robot.sonar_idx
        layout = SensorLayout.from_sensors([sensors[i] for i in idx])
        mode: FusionMode = "independent" if v.mode is None else v.mode
    else:
        idx = np.arange(len(sensors))
        layout = SensorLayout.from_sensors(sensors)
        mode = v.mode
    for k in range(len(a.stamp_ns)):
        integrate_scan(tm, layout, a.true_pose[k], a.ranges_m[k, idx], mode, rules=v.rules)
        if on_scan is not None:
            on_scan(k, tm)
    return tm


def probability(tm: TileMap, truth: GroundTruth) -> np.ndarray:
    rows, cols = truth.grid.shape
    lv = tm.read_cells(0, 0, cols, rows).astype(np.float64)  # truth origin (0, 0) is cell (0, 0)
    return 1.0 / (1.0 + np.exp(-lv))


def quality_table(
    run: FusionRun, names: tuple[str, ...] = tuple(VARIANTS)
) -> tuple[GroundTruth, FusionMasks, dict[str, FusionScores]]:
    """Scores of the static maps of ``run`` built as the variants ``names``."""
    truth = truth_grid(run.world, RES)
    masks = scoring_masks(run.world, truth)
    table = {n: score_map(probability(build_static(run, VARIANTS[n]), truth), truth, masks) for n in names}
    return truth, masks, table


def format_table(table: dict[str, FusionScores]) -> str:
    head = ("map", "door free recall", "door occupied", "wall precision", "wall recall", "dark/glass recall")
    lines = ["{:28s} {:>16s} {:>13s} {:>14s} {:>11s} {:>17s}".format(*head)]
    for name, s in table.items():
        lines.append(f"{name:28s} {s.doorway_free_recall:16.3f} {s.doorway_occupied:13.3f} {s.wall_precision:14.3f} "
                     f"{s.wall_recall:11.3f} {s.blind_wall_recall:17.3f}")  # fmt: skip
    return "\n".join(lines)


def beats(fused: FusionScores, sonar: FusionScores, n_doorway: int) -> bool:
    door = round((fused.doorway_free_recall - sonar.doorway_free_recall) * n_doorway)
    return door >= DOOR_MARGIN_CELLS and fused.wall_precision >= sonar.wall_precision + WALL_MARGIN


# --- the tests -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run() -> FusionRun:
    return simulate_run(SEED, laps=LAPS)


def test_fused_maps_beat_sonar_only_on_doorways_and_walls(run: FusionRun) -> None:
    names = ("sonar only", "independent", "gated", "gated, IR ignored (broken)")
    _, masks, table = quality_table(run, names)
    n_door = int(masks.doorway.sum())
    sonar = table["sonar only"]
    report = format_table(table)
    # The scenario must show the problem fusion addresses: sonar alone misses doorway cells and smears walls.
    assert sonar.doorway_free_recall < 0.99 and sonar.wall_precision < 0.9, report
    assert beats(table["gated"], sonar, n_door), f"gated does not beat sonar only\n{report}"
    # The independent sum helps the walls as much, and the doorways no less.
    indep = table["independent"]
    assert indep.wall_precision >= sonar.wall_precision + WALL_MARGIN, report
    assert indep.doorway_free_recall >= sonar.doorway_free_recall, report
    # The margins are real: a fusion that ignores the IR readings entirely fails them.
    assert not beats(table["gated, IR ignored (broken)"], sonar, n_door), report
    # Gating (fused pairs, cleared IR axis, truncated IR no-echo rays) keeps dark and glass walls, which
    # the independent sum erodes with IR no-echo rays through them.
    assert table["gated"].blind_wall_recall >= sonar.blind_wall_recall - 0.02, report
    assert table["gated"].blind_wall_recall > table["independent"].blind_wall_recall + 0.1, report


def _far_from_walls(run: FusionRun, truth: GroundTruth, min_m: float = 0.2) -> np.ndarray:
    gx, gy = cell_centres(truth)
    free = np.flatnonzero(truth.grid == FREE)
    out = np.zeros(truth.grid.shape, dtype=bool)
    out.flat[free] = point_segment_distance(gx.flat[free], gy.flat[free], run.world.world.segments) >= min_m
    return out


def test_people_leave_no_trace_in_the_static_map_and_fade_from_the_dynamic_layer(run: FusionRun) -> None:
    truth = truth_grid(run.world, RES)
    gx, gy = cell_centres(truth)
    clear = _far_from_walls(run, truth)
    people = run.crowd.people
    swept = []
    for p in people:  # free cells (>= 0.2 m from walls) the person's disc covered at some time
        path = np.asarray(p.path)
        seg = np.hstack([path[:-1], path[1:]])
        d = point_segment_distance(gx.ravel(), gy.ravel(), seg).reshape(gx.shape)
        swept.append((d <= p.radius_m + RES) & clear)
    a = run.arrays
    stamps_s = a.stamp_ns * 1e-9
    layout = SensorLayout.from_sensors(run.robot.sensors)
    static, dyn = TileMap(RES), DynamicLayer(RES, 64)
    rows, cols = truth.grid.shape
    seen_dyn = np.zeros(len(people))  # max dynamic p on a person's disc while present
    seen_cells: list[np.ndarray | None] = [None] * len(people)
    faded = np.full(len(people), np.nan)  # max dynamic p on those cells, 3 T_d after the person left
    trace_while_present = np.zeros(len(people), dtype=int)
    for k in range(len(a.stamp_ns)):
        stamp = int(a.stamp_ns[k])
        integrate_scan_layers(static, dyn, stamp, layout, a.true_pose[k], a.ranges_m[k], "gated")
        if k % 5:
            continue
        p_dyn = p_static = None
        for j, p in enumerate(people):
            if p.present(stamps_s[k]):
                p_dyn = dyn.read_probability(0, 0, cols, rows, stamp) if p_dyn is None else p_dyn
                p_static = probability(static, truth) if p_static is None else p_static
                x, y = p.position(stamps_s[k])
                disc = (np.hypot(gx - x, gy - y) <= p.radius_m + RES) & clear
                if disc.any() and p_dyn[disc].max() > seen_dyn[j]:
                    seen_dyn[j] = p_dyn[disc].max()
                    seen_cells[j] = disc & (p_dyn > 0.8)
                trace_while_present[j] = max(trace_while_present[j], int((p_static[swept[j]] > 0.65).sum()))
            elif stamps_s[k] >= p.t_end_s + 3 * T_DECAY_S and np.isnan(faded[j]) and seen_cells[j] is not None:
                faded[j] = dyn.read_probability(0, 0, cols, rows, stamp)[seen_cells[j]].max()
    p_end = probability(static, truth)
    report = (f"dynamic while present {seen_dyn.round(3)}, 3 T_d after {faded.round(3)}, "
              f"static traces while present {trace_while_present}")  # fmt: skip
    # Every person is in the dynamic layer while there, and has faded 3 T_d after leaving: at most the clamp
    # decayed three time constants (no later evidence marks those free cells occupied).
    assert (seen_dyn > 0.9).all(), report
    bound = 1.0 / (1.0 + math.exp(-3.5 * math.exp(-3.0)))
    assert np.isfinite(faded).all() and (faded <= bound + 1e-6).all(), report
    # The static map does register people while they are there, and keeps nothing once they are gone.
    assert trace_while_present.sum() >= 10, report
    for j in range(len(people)):
        assert (p_end[swept[j]] > 0.35).sum() <= 0.01 * swept[j].sum(), f"person {j}: {report}"
