"""Issue 13's targets on real-like runs: the real mapper with its default settings against the naive
axis-only baseline of the same scans (clients/sim/scoring.py, clients/sim/naive.py; the full table is
bench/bench_real_like.py).

Seed 0 of ``multipath`` (perfect odometry: the sonar's own errors) and ``office_patrol`` (one P3-DX, 900
scans at 10 Hz, Table 3 odometry drift), at the default 0.05 m cells: F1 at least ``F1_RATIO_TARGET``
(1.5) times the naive map's, and at most ``FALSE_FREE_TARGET`` (0.03) of the observable walls read free:
the targets are reported by the bench; the test holds the default to what it reaches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from clients.sim.groundtruth import ground_truth
from clients.sim.naive import naive_map
from clients.sim.reallike import ScenarioRun, scenario
from clients.sim.scoring import MapScores, Scorer
from services.api.render import probabilities
from services.mapper.service import MapperService, MapperSettings
from services.runtime.observation import Observation
from services.quality.scores import align_to_truth

pytestmark = pytest.mark.slow

SCENARIOS, SEED = ("multipath", "office_patrol"), 0
BATCH = 64


def mapped(run: ScenarioRun, settings: MapperSettings, scorer: Scorer) -> np.ndarray:
    """The run through MapperService.apply in batches of 64, arrival order; the global map as the API reads
    it, as probabilities on the truth grid."""
    service = MapperService(settings)
    obs = [Observation(k + 1, rid, run.configs[rid].map_id, run.configs[rid], scan)
           for k, (rid, scan) in enumerate(run.scans)]  # fmt: skip
    for k in range(0, len(obs), BATCH):
        service.apply(obs[k : k + BATCH])
    (map_id,) = {c.map_id for c in run.configs.values()}
    truth = scorer.truth
    data, ox, oy, _ = service.get_map(map_id).read_region(None, 1 << 26)
    return align_to_truth(probabilities(data), ox, oy, truth.resolution_m, truth_shape=truth.grid.shape,
                          truth_origin_x_m=truth.origin_x_m, truth_origin_y_m=truth.origin_y_m,
                          truth_resolution_m=truth.resolution_m)  # fmt: skip


@dataclass(frozen=True)
class Scored:
    name: str
    naive: MapScores
    default: MapScores


def score(name: str, settings: MapperSettings) -> Scored:
    run = scenario(name, SEED)
    truth = ground_truth(run.world, settings.resolution_m, origin_xy_m=(0.0, 0.0))
    scorer = Scorer.for_run(truth, run.world, run.true_poses, run.configs)
    naive = scorer.score(naive_map(truth, run.scans, run.configs))
    return Scored(name, naive, scorer.score(mapped(run, settings, scorer)))


@pytest.fixture(scope="module", params=SCENARIOS)
def scored(request: pytest.FixtureRequest) -> Scored:
    return score(request.param, MapperSettings())  # as shipped


def test_the_maps_are_aligned_with_the_truth() -> None:
    """The mapper's grid read as the API reads it lands on the truth grid: with perfect odometry
    (multipath) and all its evidence fused ("insert"), the textbook model's occupied cells lie nearer the
    walls than the same map moved 0.5 m any way; and the naive map is a map (the yardstick is worth
    beating). Guards the alignment, which a misplaced map would fail silently."""
    run = scenario("multipath", SEED)
    settings = MapperSettings(model="simplified", anchor_policy="insert")
    truth = ground_truth(run.world, settings.resolution_m, origin_xy_m=(0.0, 0.0))
    scorer = Scorer.for_run(truth, run.world, run.true_poses, run.configs)
    p = mapped(run, settings, scorer)
    here = scorer.score(p)
    assert here.n_occupied > 1000, here
    shift = round(0.5 / settings.resolution_m)
    for d in ((shift, 0), (-shift, 0), (0, shift), (0, -shift)):
        moved = np.full_like(p, 0.5)
        src = p[max(0, -d[0]) : p.shape[0] - max(0, d[0]), max(0, -d[1]) : p.shape[1] - max(0, d[1])]
        moved[max(0, d[0]) : max(0, d[0]) + src.shape[0], max(0, d[1]) : max(0, d[1]) + src.shape[1]] = src
        assert scorer.score(moved).precision < here.precision - 0.05, d
    naive = scorer.score(naive_map(truth, run.scans, run.configs))
    assert naive.n_walls > 500 and naive.f1 > 0.5, naive


def test_default_settings_against_the_naive_baseline(scored: Scored) -> None:
    """What the default model reaches (docs/sensor_model.md, section 6), as floors a regression would cross.
    Issue 13's targets (F1_RATIO_TARGET, FALSE_FREE_TARGET) are not met: with perfect odometry (multipath) the
    default map's F1 is 1.21x the naive one's (0.84 against 0.70, so 1.5x would need F1 1.04) and it reads 19 %
    of the walls free where the naive map reads 55 %; its precision (0.83) is what the sparse prior of
    surface_per_m = 0.5 traded for recall; under odometry drift (office_patrol) both maps are bent
    the same way and score alike (F1 0.33 against 0.35; 42 % against 46 % read free). The pre-issue default
    scored 0.63x and 0.48x naive with 82 % and 83 % read free."""
    d, n = scored.default, scored.naive
    ratio = d.f1 / max(n.f1, 1e-9)
    assert ratio >= 0.85, f"F1 {d.f1:.3f} vs naive {n.f1:.3f} ({ratio:.2f}x)"
    assert d.false_free <= n.false_free, f"false-free {d.false_free:.3f} vs naive {n.false_free:.3f}"
    if scored.name == "multipath":  # perfect odometry: the sonar's own errors only
        assert ratio >= 1.15 and d.false_free <= 0.5 * n.false_free and d.precision >= 0.8, d


def test_long_echoes_skipped_by_the_ring_keep_the_walls_of_the_multipath_lobby() -> None:
    """Issue 13 point 4 on scenario (b): the opt-in long-echo rule (MapperSettings.multipath_neighbour_deg =
    45, docs/sensor_model.md §3) against the default mapper. Without it 19 % of the lobby's walls read free
    (multipath echoes clear cones through them) and a sixth of the occupied cells are phantoms beyond the
    walls; with it 1.3 % and 2 %."""
    on = score("multipath", MapperSettings(multipath_neighbour_deg=45.0)).default
    off = score("multipath", MapperSettings()).default
    assert off.false_free >= 0.1 and on.false_free <= 0.03 and on.false_free <= 0.3 * off.false_free, (on, off)
    assert on.precision >= off.precision + 0.08, (on, off)
    assert on.recall >= off.recall - 0.02, (on, off)
