"""The maps of the real mapper on data that looks like a real robot's, against a naive baseline measured in
the same run (issue 13).

For each scenario of clients/sim/reallike (``SCENARIOS``: sparse P3-DX room, office patrol, multipath, ...),
seed, resolution and model: the scenario's scans, robots interleaved in arrival order, go through the real
mapper (``MapperService(MapperSettings(resolution_m=..., model=...)).apply`` in batches of 64, as the server
batches them); the whole global map is read as the API reads it (``MapState.read_region``, clamped log-odds),
turned into probabilities and aligned with the ground truth (origin (0, 0), clients/sim/groundtruth.py), and
scored with clients/sim/scoring.py: occupied precision within 0.2 m of a true surface, recall of the
observable walls within 0.2 m, F1, false-free share (observable walls read p < 0.35) and coverage. The naive
axis-only baseline (clients/sim/naive.py) is built from the same scans on the same grid and scored the same
way. Models: ``default`` is ``MapperSettings()`` as shipped (at each resolution); the others name
``MapperSettings(model=...)``; ``truth_poses`` (opt-in) is the default mapper fed every scan at the robot's
true pose while the naive map keeps the odometry: the bound on what correcting the drift could buy;
``long_echo_rule`` (opt-in) the default mapper with ``multipath_neighbour_deg=45``. Figures
are medians over seeds; ``F1/naive`` is the median of the per-seed ratios.

Targets (issue 13), judged on the ``default`` model at each resolution measured: F1 >= 1.5 x the naive F1
in every scenario, and false-free share <= 0.03 in every scenario.

    .venv/bin/python bench/bench_real_like.py [--scenarios a,b] [--seeds 0,1] [--models default,simplified]
                                              [--resolutions 0.05,0.1] [--json FILE] [--png DIR]
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients.sim.groundtruth import EXCLUDED, FREE, OCCUPIED, GroundTruth, ground_truth
from clients.sim.naive import naive_logodds, probabilities
from clients.sim.reallike import SCENARIOS, ScenarioRun, scenario
from clients.sim.scoring import F1_RATIO_TARGET, FALSE_FREE_TARGET, MapScores, Scorer
from schemas.wire import Pose2D
from services.api.render import encode_png_grey, grey_shades
from services.mapper.service import MapperService, MapperSettings
from services.quality.scores import align_to_truth
from services.runtime.observation import Observation

MODELS = ("default", "halting", "simplified", "uncertainty", "case4")
# Opt-in row: the default mapper fed each scan at the robot's TRUE pose (the naive baseline keeps the
# odometry): what a perfect localiser would give, the bound on what correcting drift can buy.
TRUTH_POSES = "truth_poses"
# Opt-in row: the default mapper with the long-echo rule on (MapperSettings.multipath_neighbour_deg = 45,
# docs/sensor_model.md §3).
LONG_ECHO_RULE = "long_echo_rule"
RESOLUTIONS_M = (0.05, 0.10)
SEEDS = (0, 1, 2)
BATCH = 64


def settings_for(model: str, resolution_m: float) -> MapperSettings:
    """``default``: MapperSettings() as shipped at that resolution; else that model with the defaults."""
    base = replace(MapperSettings(), resolution_m=resolution_m)
    if model == LONG_ECHO_RULE:
        return replace(base, multipath_neighbour_deg=45.0)
    return base if model == "default" else replace(base, model=model)  # type: ignore[arg-type]


def truth_pose_observations(run: ScenarioRun) -> list[Observation]:
    """The run's scans with ``odom`` replaced by the true pose at each firing (``TRUTH_POSES``)."""
    seen = dict.fromkeys(run.configs, 0)
    out = []
    for k, (rid, scan) in enumerate(run.scans):
        x, y, yaw = (float(v) for v in run.true_poses[rid][seen[rid]])
        seen[rid] += 1
        odom = Pose2D(x_m=x, y_m=y, yaw_rad=math.atan2(math.sin(yaw), math.cos(yaw)))
        cfg = run.configs[rid]
        out.append(Observation(k + 1, rid, cfg.map_id, cfg, scan.model_copy(update={"odom": odom})))
    return out


def observations(run: ScenarioRun) -> list[Observation]:
    """The run's scans as the mapper receives them: journal positions 1, 2, ... in arrival order."""
    return [Observation(k + 1, rid, run.configs[rid].map_id, run.configs[rid], scan)
            for k, (rid, scan) in enumerate(run.scans)]  # fmt: skip


def mapper_logodds(
    run: ScenarioRun, obs: list[Observation], settings: MapperSettings, truth: GroundTruth
) -> np.ndarray:
    """The global map the real mapper makes of the run, as clamped log-odds ``(rows, cols)`` on the truth grid
    (0 where the map has nothing)."""
    map_ids = {c.map_id for c in run.configs.values()}
    if len(map_ids) != 1:
        msg = f"scenario {run.name}: robots on several maps {sorted(map_ids)}; one map is scored"
        raise ValueError(msg)
    service = MapperService(settings)
    for k in range(0, len(obs), BATCH):
        service.apply(obs[k : k + BATCH])
    state = service.get_map(map_ids.pop())
    rows, cols = truth.grid.shape
    s = truth.resolution_m
    bbox = (truth.origin_x_m, truth.origin_y_m, truth.origin_x_m + cols * s, truth.origin_y_m + rows * s)
    data, ox, oy, _ = state.read_region(bbox, rows * cols + 4 * (rows + cols) + 16)
    return align_to_truth(data, ox, oy, s, truth_shape=(rows, cols), truth_origin_x_m=truth.origin_x_m,
                          truth_origin_y_m=truth.origin_y_m, truth_resolution_m=s, fill=0.0)  # fmt: skip


def truth_shades(truth: GroundTruth, scorer: Scorer) -> np.ndarray:
    """Image rows (+y up) of the truth: observable walls black, walls no sensor saw grey, free white."""
    img = np.full(truth.grid.shape, 205, dtype=np.uint8)
    img[truth.grid == FREE] = 254
    img[truth.grid == OCCUPIED] = 150
    img[scorer.observable.walls] = 0
    img[truth.grid == EXCLUDED] = 205
    return np.ascontiguousarray(img[::-1])


def side_by_side(images: list[np.ndarray], gap: int = 6) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    parts = []
    for k, im in enumerate(images):
        if k:
            parts.append(np.full((h, gap), 90, dtype=np.uint8))
        pad = np.full((h, im.shape[1]), 205, dtype=np.uint8)
        pad[: im.shape[0]] = im
        parts.append(pad)
    return np.hstack(parts)


@dataclass
class Result:
    scenario: str
    seed: int
    resolution_m: float
    model: str
    scores: MapScores
    seconds: float


def run_one(name: str, seed: int, resolutions: list[float], models: list[str], png: Path | None) -> list[Result]:
    t0 = time.perf_counter()
    run = scenario(name, seed)
    t_sim = time.perf_counter() - t0
    obs = observations(run)
    out = []
    for res in resolutions:
        t0 = time.perf_counter()
        truth = ground_truth(run.world, res, origin_xy_m=(0.0, 0.0))
        scorer = Scorer.for_run(truth, run.world, run.true_poses, run.configs)
        t_truth = time.perf_counter() - t0
        t0 = time.perf_counter()
        naive = naive_logodds(truth, run.scans, run.configs)
        out.append(Result(name, seed, res, "naive", scorer.score(probabilities(naive)), time.perf_counter() - t0))
        panels = {}
        for model in models:
            t0 = time.perf_counter()
            if model == TRUTH_POSES:
                logodds = mapper_logodds(run, truth_pose_observations(run), settings_for("default", res), truth)
            else:
                logodds = mapper_logodds(run, obs, settings_for(model, res), truth)
            out.append(Result(name, seed, res, model, scorer.score(probabilities(logodds)), time.perf_counter() - t0))
            panels[model] = logodds
        print(f"  {name} seed {seed} {res * 100:.0f} cm: {len(run.scans)} scans of {len(run.configs)} robot(s) "
              f"(simulated in {t_sim:.1f} s), {scorer.observable.walls.sum()} observable wall cells of "
              f"{truth.n_occupied}; truth + observable {t_truth:.1f} s, maps "
              f"{sum(r.seconds for r in out if r.resolution_m == res and r.model != 'naive'):.1f} s", flush=True)
        if png is not None:
            png.mkdir(parents=True, exist_ok=True)
            for model, logodds in panels.items():
                img = side_by_side([grey_shades(logodds), grey_shades(naive), truth_shades(truth, scorer)])
                (png / f"{name}_seed{seed}_{res * 100:.0f}cm_{model}.png").write_bytes(encode_png_grey(img))
    return out


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else math.nan


def summarise(results: list[Result]) -> list[dict[str, Any]]:
    """One row per (scenario, resolution, model): medians over seeds, the F1 ratio to the same seed's naive."""
    naive = {(r.scenario, r.seed, r.resolution_m): r.scores.f1 for r in results if r.model == "naive"}
    order = {name: k for k, name in enumerate(dict.fromkeys(r.scenario for r in results))}
    rank = {m: k for k, m in enumerate(("naive", *MODELS, TRUTH_POSES, LONG_ECHO_RULE))}
    keys = sorted({(r.scenario, r.resolution_m, r.model) for r in results},
                  key=lambda k: (order[k[0]], k[1], rank[k[2]]))  # fmt: skip
    rows = []
    for scen, res, model in keys:
        group = [r for r in results if (r.scenario, r.resolution_m, r.model) == (scen, res, model)]
        ratios = [r.scores.f1 / naive[(scen, r.seed, res)] if naive[(scen, r.seed, res)] > 0 else math.nan
                  for r in group]  # fmt: skip
        row: dict[str, Any] = {"scenario": scen, "resolution_m": res, "model": model,
                               "seeds": [r.seed for r in group]}  # fmt: skip
        for f in ("precision", "recall", "f1", "false_free", "coverage"):
            row[f] = _median([getattr(r.scores, f) for r in group])
        row["f1_ratio"] = _median(ratios)
        row["n_walls"] = _median([r.scores.n_walls for r in group])
        rows.append(row)
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    head = f"{'model':<14} {'res m':>5} {'prec':>6} {'recall':>6} {'F1':>6} {'f-free':>6} {'cover':>6} {'F1/naive':>8}"
    for scen in dict.fromkeys(r["scenario"] for r in rows):
        sub = [r for r in rows if r["scenario"] == scen]
        walls = ", ".join(f"{r['n_walls']:.0f} at {r['resolution_m']:.2f} m" for r in sub if r["model"] == "naive")
        print(f"\n== {scen} (medians over seeds {sub[0]['seeds']}; observable wall cells {walls})")
        print(head)
        print("-" * len(head))
        for r in sub:
            print(f"{r['model']:<14} {r['resolution_m']:5.2f} {r['precision']:6.3f} {r['recall']:6.3f} {r['f1']:6.3f} "
                  f"{r['false_free']:6.3f} {r['coverage']:6.3f} {r['f1_ratio']:7.2f}x")


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets on the default model, one verdict per target and resolution."""
    out = []
    for res in sorted({r["resolution_m"] for r in rows if r["model"] == "default"}):
        sub = [r for r in rows if r["model"] == "default" and r["resolution_m"] == res]
        for name, field, ok in (
            (f"F1 >= {F1_RATIO_TARGET}x naive", "f1_ratio", lambda v: v >= F1_RATIO_TARGET),
            (f"false-free <= {FALSE_FREE_TARGET}", "false_free", lambda v: v <= FALSE_FREE_TARGET),
        ):
            values = {r["scenario"]: r[field] for r in sub}
            out.append({"target": name, "resolution_m": res, "values": values,
                        "pass": all(ok(v) for v in values.values())})  # fmt: skip
    return out


def print_targets(verdicts: list[dict[str, Any]]) -> None:
    print()
    for v in verdicts:
        vals = ", ".join(f"{k} {x:.3f}" for k, x in v["values"].items())
        print(f"{'PASS' if v['pass'] else 'FAIL'}  {v['target']} in every scenario, default settings, "
              f"{v['resolution_m']:.2f} m: {vals}")
    if not verdicts:
        print("no verdict: the default model was not run (--models)")


def _finite(doc: Any) -> Any:
    """``doc`` with NaN (a ratio to a naive F1 of 0) as null: JSON has no NaN."""
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    if isinstance(doc, dict):
        return {k: _finite(v) for k, v in doc.items()}
    if isinstance(doc, list | tuple):
        return [_finite(v) for v in doc]
    return doc


def _csv(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated (default: all)")
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    ap.add_argument("--models", default=",".join(MODELS),
                    help=f"of {', '.join(MODELS)}, and {TRUTH_POSES} (the default mapper at the true poses) and "
                    f"{LONG_ECHO_RULE} (the default mapper with the long-echo rule on)")
    ap.add_argument("--resolutions", default=",".join(map(str, RESOLUTIONS_M)), help="metres")
    ap.add_argument("--json", type=Path, default=None, help="also write results and verdicts as JSON")
    ap.add_argument("--png", type=Path, default=None, help="write map | naive | truth images to this folder")
    args = ap.parse_args(argv)
    names, models = _csv(args.scenarios), _csv(args.models)
    for n in names:
        if n not in SCENARIOS:
            ap.error(f"unknown scenario {n!r}; known: {', '.join(SCENARIOS)}")
    for m in models:
        if m not in (*MODELS, TRUTH_POSES, LONG_ECHO_RULE):
            ap.error(f"unknown model {m!r}; known: {', '.join(MODELS)}")
    seeds = [int(v) for v in _csv(args.seeds)]
    resolutions = [float(v) for v in _csv(args.resolutions)]
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    print(f"real-like maps vs the naive axis-only baseline; NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}, "
          f"scenarios {names}, seeds {seeds}, models {models}, resolutions {resolutions}")
    t0 = time.perf_counter()
    results = [r for n in names for seed in seeds for r in run_one(n, seed, resolutions, models, args.png)]
    rows = summarise(results)
    print_table(rows)
    verdicts = targets(rows)
    print_targets(verdicts)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s (numba compiles on first use)")
    if args.json is not None:
        doc = {"results": [{**{k: v for k, v in asdict(r).items() if k != "scores"}, **asdict(r.scores)}
                           for r in results], "summary": rows, "targets": verdicts}  # fmt: skip
        args.json.write_text(json.dumps(_finite(doc), indent=1, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
