"""Hypothesis on the grid update wrappers: valid readings keep a TileMap finite; NaN, inf, negative or
out-of-limit readings raise BadRequestError and leave the map bit for bit as it was."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.runtime.errors import BadRequestError
from services.mapper.kernels_ir import IRModelParams, integrate_cleared, integrate_fused, integrate_ir
from services.mapper.sensor_model import MAX_BEAM_WIDTH_RAD, SonarModelParams
from services.mapper.tiles import TileMap
from services.mapper.update import MAX_COORD_CELLS, MAX_REACH_CELLS, integrate_readings
from services.mapper.update_uncertain import integrate_readings_uncertain

RES_M = 0.1
REACH_M = MAX_REACH_CELLS * RES_M
FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
PARAMS = {"skip": SonarModelParams(), "free": SonarModelParams(no_echo="free")}


def is_finite_map(tm: TileMap) -> bool:
    return all(np.isfinite(arr).all() for arr in tm.to_arrays().values())


def fingerprint(tm: TileMap) -> tuple[Any, ...]:
    return tm.digest(), tm.n_tiles, tm.touched_cell_bounds()


@st.composite
def valid_readings(draw: st.DrawFn, max_n: int = 6) -> dict[str, np.ndarray]:
    """(n,) readings within every limit, with the edge values (range 0, at r_min, at r_max, tiny beams)."""
    n = draw(st.integers(1, max_n))
    coord = st.floats(-1e5, 1e5) | st.sampled_from([0.0, -0.0, 1e5, -1e5, 12.34])
    yaw = st.floats(-100.0, 100.0) | st.sampled_from([0.0, math.pi, -math.pi, 4 * math.pi])
    poses = np.array([[draw(coord), draw(coord), draw(yaw)] for _ in range(n)])
    beam = np.array([draw(st.floats(1e-9, MAX_BEAM_WIDTH_RAD) | st.just(MAX_BEAM_WIDTH_RAD)) for _ in range(n)])
    rmax = np.array([draw(st.floats(0.2, 8.0) | st.just(8.0)) for _ in range(n)])
    rmin = np.array([draw(st.floats(0.0, 0.15) | st.just(0.0)) for _ in range(n)])
    ranges = np.array([draw(st.floats(0.0, 1.5 * r) | st.sampled_from([0.0, lo, r, 1.5 * r, 1e300]))
                       for lo, r in zip(rmin, rmax, strict=True)])
    echo = np.array([draw(st.booleans()) for _ in range(n)])
    ranges = np.where(echo, ranges, np.nan)  # no echo: the range is ignored and may be NaN
    return {"poses": poses, "ranges": ranges, "echo": echo, "beam": beam, "rmin": rmin, "rmax": rmax}


def psd_covs(n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(n, 3, 3))
    return scale * (a @ a.transpose(0, 2, 1))


def sonar(tm: TileMap, model: str, r: dict[str, Any], params: SonarModelParams, covs: Any = None) -> int:
    if model in ("halting", "simplified"):
        return integrate_readings(tm, model, r["poses"], r["ranges"], r["echo"], r["beam"], r["rmin"], r["rmax"],
                                  params)  # type: ignore[arg-type]
    if covs is None:
        covs = np.zeros((len(r["poses"]), 3, 3))
    return integrate_readings_uncertain(tm, model, r["poses"], covs, r["ranges"], r["echo"], r["beam"], r["rmin"],
                                        r["rmax"], params)  # type: ignore[arg-type]


def ir(tm: TileMap, r: dict[str, Any]) -> int:
    return integrate_ir(tm, r["poses"], r["ranges"], r["echo"], r["rmax"], IRModelParams())


SONAR_MODELS = ["halting", "simplified", "uncertainty", "case4"]


@FUZZ
@given(r=valid_readings(), model=st.sampled_from(SONAR_MODELS), no_echo=st.sampled_from(["skip", "free"]),
       cov_scale=st.sampled_from([0.0, 1e-300, 1e-12, 1e-4, 1e-2]), seed=st.integers(0, 2**32 - 1))
def test_valid_readings_keep_the_map_finite(r: dict[str, np.ndarray], model: str, no_echo: str, cov_scale: float,
                                            seed: int) -> None:
    tm = TileMap(RES_M)
    covs = psd_covs(len(r["poses"]), cov_scale, np.random.default_rng(seed))
    for _ in range(3):  # repeated evidence saturates at +-l_max, never overflows
        assert sonar(tm, model, r, PARAMS[no_echo], covs) >= 0
    assert ir(tm, r) >= 0
    assert is_finite_map(tm)


# Values every reading must refuse, by field (a no-echo reading's range is ignored, so ranges are
# corrupted only where echo is True).
BAD = {
    "poses": [math.nan, math.inf, -math.inf, 1e20, -1e300, 2.0 * MAX_COORD_CELLS * RES_M],
    "ranges": [math.nan, math.inf, -math.inf, -1e-300, -1.0, -1e300],
    "beam": [math.nan, math.inf, -math.inf, 0.0, -0.1, MAX_BEAM_WIDTH_RAD * (1 + 1e-12), 1e300],
    "rmin": [math.nan, math.inf, -math.inf, -1e-300, -1.0, 9.0],
    "rmax": [math.nan, math.inf, -math.inf, 0.0, -1.0, REACH_M * 1.0001, 1e300],
    "echo": [2, -1],
}


@st.composite
def corrupted(draw: st.DrawFn) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], str]:
    base = draw(valid_readings())
    bad = {k: v.copy() for k, v in base.items()}
    field = draw(st.sampled_from(sorted(BAD)))
    n = len(base["poses"])
    k = draw(st.integers(0, n - 1))
    value = draw(st.sampled_from(BAD[field]))
    if field == "poses":
        # A huge yaw is only an angle; a huge position is refused.
        bad["poses"][k, draw(st.integers(0, 2 if math.isnan(value) or math.isinf(value) else 1))] = value
    elif field == "echo":
        bad["echo"] = base["echo"].astype(np.int64)
        bad["echo"][k] = value
    else:
        if field == "ranges":
            bad["echo"][k] = True
        bad[field][k] = value
    return base, bad, field


@FUZZ
@given(case=corrupted(), model=st.sampled_from(SONAR_MODELS))
def test_refused_sonar_readings_leave_the_map_unchanged(
    case: tuple[dict[str, np.ndarray], dict[str, np.ndarray], str], model: str
) -> None:
    base, bad, _ = case
    tm = TileMap(RES_M)
    sonar(tm, "halting", base, PARAMS["skip"])  # some data to corrupt
    before = fingerprint(tm)
    with pytest.raises(BadRequestError):
        sonar(tm, model, bad, PARAMS["skip"])
    assert fingerprint(tm) == before and is_finite_map(tm)


@FUZZ
@given(case=corrupted())
def test_refused_ir_readings_leave_the_map_unchanged(
    case: tuple[dict[str, np.ndarray], dict[str, np.ndarray], str],
) -> None:
    base, bad, field = case
    if field in ("beam", "rmin") or (field == "rmax" and bad["rmax"].min() > 0 and np.isfinite(bad["rmax"]).all()
                                     and bad["rmax"].max() <= REACH_M):
        return  # IR readings have no beam width or minimum range; an r_max within reach is valid
    tm = TileMap(RES_M)
    ir(tm, base)
    before = fingerprint(tm)
    with pytest.raises(BadRequestError):
        ir(tm, bad)
    assert fingerprint(tm) == before


@FUZZ
@given(r=valid_readings(), model=st.sampled_from(["uncertainty", "case4"]),
       bad=st.sampled_from(["nan", "inf", "asymmetric", "negative", "huge", "shape"]), seed=st.integers(0, 2**32 - 1))
def test_refused_covariances_leave_the_map_unchanged(r: dict[str, np.ndarray], model: str, bad: str,
                                                     seed: int) -> None:
    n = len(r["poses"])
    covs = psd_covs(n, 1e-3, np.random.default_rng(seed))
    k = seed % n
    if bad == "nan":
        covs[k, 1, 1] = math.nan
    elif bad == "inf":
        covs[k, 0, 2] = covs[k, 2, 0] = math.inf
    elif bad == "asymmetric":
        covs[k, 0, 1] += 1.0
    elif bad == "negative":
        covs[k] = -np.eye(3)
    elif bad == "huge":
        covs[k] = 1e12 * np.eye(3)
        r = {**r, "echo": np.ones(n, bool), "ranges": np.minimum(np.nan_to_num(r["ranges"]), r["rmax"] / 2)}
    else:
        covs = covs[:, :2, :2]
    tm = TileMap(RES_M)
    sonar(tm, "halting", r, PARAMS["skip"])
    before = fingerprint(tm)
    with pytest.raises(BadRequestError):
        sonar(tm, model, r, PARAMS["skip"], covs)
    assert fingerprint(tm) == before


@pytest.mark.parametrize("coord", [1e13, 1e15, 1e17, 1e20, 1e300, -1.7976931348623157e308])
@pytest.mark.parametrize("writer", ["halting", "simplified", "uncertainty", "case4", "ir", "fused", "cleared"])
def test_regression_far_sensor_positions_are_refused_before_writing(coord: float, writer: str) -> None:
    # Found while fuzzing: finite but huge positions passed the checks; their cell indices overflowed
    # int64 (numpy raised ValueError "negative dimensions", the IR kernel wrote a tile at -2^63) or lost
    # float64 precision (empty tiles allocated, updates dropped). They are now refused as bad input.
    tm = TileMap(RES_M)
    base = {"poses": np.array([[1.0, 2.0, 0.3]]), "ranges": np.array([2.0]), "echo": np.array([True]),
            "beam": np.array([0.5]), "rmin": np.array([0.1]), "rmax": np.array([5.0])}
    sonar(tm, "halting", base, PARAMS["skip"])
    before = fingerprint(tm)
    far = {**base, "poses": np.array([[coord, -coord, 0.3]])}
    with pytest.raises(BadRequestError, match="sensor_poses"):
        if writer == "ir":
            ir(tm, far)
        elif writer == "fused":
            integrate_fused(tm, far["poses"], [2.0], [0.05], 0.5, 0.1, 0.1, 5.0, PARAMS["skip"])
        elif writer == "cleared":
            integrate_cleared(tm, far["poses"], [2.0], 0.5, 0.1, 1.0, 0.1, 5.0, PARAMS["skip"])
        else:
            sonar(tm, writer, far, PARAMS["skip"])
    assert fingerprint(tm) == before


def test_positions_at_the_coordinate_limit_are_integrated() -> None:
    edge = MAX_COORD_CELLS * RES_M * (1 - 1e-12)
    tm = TileMap(RES_M)
    r = {"poses": np.array([[edge, -edge, 0.3]]), "ranges": np.array([2.0]), "echo": np.array([True]),
         "beam": np.array([0.5]), "rmin": np.array([0.1]), "rmax": np.array([5.0])}
    assert sonar(tm, "halting", r, PARAMS["skip"]) > 0
    assert ir(tm, r) > 0 and is_finite_map(tm)


def test_regression_huge_echo_range_on_the_uncertain_wrapper_warns_nothing() -> None:
    # Found by the fuzzer: an echo at 1e300 m is valid (at or beyond r_max: no echo), but the footprint
    # check of integrate_readings_uncertain squared it: "overflow encountered in square" (an error here).
    tm = TileMap(RES_M)
    r = {"poses": np.array([[1.0, 2.0, 0.3]]), "ranges": np.array([1e300]), "echo": np.array([True]),
         "beam": np.array([0.5]), "rmin": np.array([0.1]), "rmax": np.array([5.0])}
    for model in ("uncertainty", "case4"):
        assert sonar(tm, model, r, PARAMS["skip"], np.full((1, 3, 3), 1e-4) * np.eye(3)) == 0
    assert tm.n_tiles == 0
