"""The sonar-only vs fused mapping experiment shared by tests/integration/test_fusion_quality.py and
bench/bench_fusion.py.

A simulated run (clients/sim/fusion_world.py, fusion_corridor.py) is mapped several ways straight into
TileMaps with services.mapper.sensor_fusion.integrate_scan, one scan after the other (no server: for one robot
the mapper's assembled global map is this direct update). Every reading is integrated, or with
``rate_limit`` only those of docs/algorithms.md §2.6: a sensor's reading counts if the sensor has moved a cell
or turned 5 deg since its last counted one (a sonar with no echo is not counted, as the mapper's
per-sensor path does). Every variant reads the same scans: "sonar only" the 16 sonar columns, the fused
ones all 24. Scores are
clients.sim.fusion_world.score_map: doorway free recall (doorway cells with p < 0.35) and wall precision
(truth-occupied among the cells with p > 0.65 within 0.2 m of a surface).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np

from clients.sim.fusion_world import FusionMasks, FusionRun, FusionScores, score_map, scoring_masks, truth_grid
from clients.sim.groundtruth import GroundTruth
from schemas.models import FusionMode
from services.mapper.sensor_fusion import FusionRules, SensorLayout, integrate_scan
from services.mapper.tiles import TileMap
from services.mapper.update import Model, sensor_world_poses


@dataclass(frozen=True)
class Variant:
    mode: FusionMode | None  # None: sonar only
    rules: FusionRules | None = None
    drop_ir: bool = False
    sonar_model: Model = "halting"


VARIANTS: dict[str, Variant] = {
    "sonar only": Variant(None),
    "independent": Variant("independent"),
    "gated": Variant("gated"),
    "gated, plain 8.3 rules": Variant("gated", FusionRules(clear_ir_axis=False, truncate_ir_no_echo=False)),
    "ci": Variant("ci"),
    # The conventional cone model of docs/algorithms.md §2.5 in place of the halting model, for comparison.
    "conventional: sonar only": Variant(None, sonar_model="simplified"),
    "conventional: independent": Variant("independent", sonar_model="simplified"),
    "conventional: gated": Variant("gated", sonar_model="simplified"),
    # Broken fusions the test's margins must reject.
    "broken: IR ignored": Variant("gated", drop_ir=True),
    "broken: IR variance x100": Variant("gated", FusionRules(ir_sigma_scale=10.0)),
    "broken: gate passes all": Variant("gated", FusionRules(chi2=math.inf)),
}
FUSED = ("independent", "gated", "ci")
CONVENTIONAL = tuple(n for n in VARIANTS if n.startswith("conventional"))
BROKEN = tuple(n for n in VARIANTS if n.startswith("broken"))


def fresh_readings(run: FusionRun, res_m: float, min_turn_deg: float = 5.0) -> np.ndarray:
    """``(n_scans, n_sensors) bool``: the readings the rate limit of 2.6 counts (module docstring)."""
    a = run.arrays
    layout = SensorLayout.from_sensors(run.robot.sensors)
    sonar = np.array([k == "sonar" for k in layout.kinds])
    last = np.full((layout.n, 3), np.nan)
    out = np.zeros(a.ranges_m.shape, dtype=bool)
    for k in range(len(a.stamp_ns)):
        p = sensor_world_poses(a.true_pose[k], layout.mounts)
        moved = np.hypot(p[:, 0] - last[:, 0], p[:, 1] - last[:, 1])
        turned = np.abs(np.remainder(p[:, 2] - last[:, 2] + math.pi, 2.0 * math.pi) - math.pi)
        use = np.isnan(moved) | (moved >= res_m) | (turned >= math.radians(min_turn_deg))
        use &= ~(sonar & np.isnan(a.ranges_m[k]))
        last[use] = p[use]
        out[k] = use
    return out


def build_static(
    run: FusionRun, v: Variant, res_m: float, on_scan: Callable[[int, TileMap], None] | None = None,
    *, rate_limit: bool = False,
) -> TileMap:  # fmt: skip
    """The static map of ``run`` built as variant ``v`` on ``res_m`` cells; ``on_scan(k, map)`` after scan k."""
    a = run.arrays
    sensors = run.robot.sensors
    tm = TileMap(res_m)
    base = run.robot.sonar_idx if v.mode is None or v.drop_ir else np.arange(len(sensors))
    mode: FusionMode = "independent" if v.mode is None else v.mode
    fresh = fresh_readings(run, res_m) if rate_limit else np.ones(a.ranges_m.shape, dtype=bool)
    layouts: dict[bytes, SensorLayout] = {}
    for k in range(len(a.stamp_ns)):
        idx = base[fresh[k, base]]
        if idx.size:
            key = idx.tobytes()
            if key not in layouts:
                layouts[key] = SensorLayout.from_sensors([sensors[i] for i in idx])
            integrate_scan(tm, layouts[key], a.true_pose[k], a.ranges_m[k, idx], mode, rules=v.rules,
                           sonar_model=v.sonar_model)  # fmt: skip
        if on_scan is not None:
            on_scan(k, tm)
    return tm


def probability(tm: TileMap, truth: GroundTruth) -> np.ndarray:
    """p(occupied) ``(rows, cols)`` of ``tm`` on the cells of ``truth`` (origin (0, 0) is cell (0, 0))."""
    rows, cols = truth.grid.shape
    lv = tm.read_cells(0, 0, cols, rows).astype(np.float64)
    return 1.0 / (1.0 + np.exp(-lv))


def quality_table(
    run: FusionRun, res_m: float, names: Sequence[str] = tuple(VARIANTS), *, rate_limit: bool = False
) -> tuple[GroundTruth, FusionMasks, dict[str, FusionScores]]:
    """Scores of the static maps of ``run`` built as the variants ``names`` on ``res_m`` cells."""
    truth = truth_grid(run.world, res_m)
    masks = scoring_masks(run.world, truth)
    table = {}
    for n in names:
        p = probability(build_static(run, VARIANTS[n], res_m, rate_limit=rate_limit), truth)
        table[n] = score_map(p, truth, masks)
    return truth, masks, table


def median_table(tables: Sequence[dict[str, FusionScores]]) -> dict[str, FusionScores]:
    """Score by score, the median over ``tables`` (the same variants in each)."""
    names = list(tables[0])
    return {n: FusionScores(*(statistics.median(getattr(t[n], f.name) for t in tables) for f in fields(FusionScores)))
            for n in names}  # fmt: skip


def format_table(table: dict[str, FusionScores], sonar: str = "sonar only") -> str:
    """One line per variant; the last two columns are the differences to ``sonar`` (if in the table)."""
    head = ("map", "door free recall", "door occupied", "wall precision", "wall recall", "dark/glass recall",
            "d door", "d wall")  # fmt: skip
    lines = ["{:26s} {:>16s} {:>13s} {:>14s} {:>11s} {:>17s} {:>7s} {:>7s}".format(*head)]
    ref = table.get(sonar)
    for name, s in table.items():
        dd = f"{s.doorway_free_recall - ref.doorway_free_recall:+7.3f}" if ref else ""
        dw = f"{s.wall_precision - ref.wall_precision:+7.3f}" if ref else ""
        lines.append(f"{name:26s} {s.doorway_free_recall:16.3f} {s.doorway_occupied:13.3f} {s.wall_precision:14.3f} "
                     f"{s.wall_recall:11.3f} {s.blind_wall_recall:17.3f} {dd} {dw}")  # fmt: skip
    return "\n".join(lines)
