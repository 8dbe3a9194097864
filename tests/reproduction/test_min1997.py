"""Reproduction of [S1] Table 2 / Fig. 6 / Fig. 7 on the synthetic scenario (docs/algorithms.md §5.3, 5.4).

Checks 1-4 of docs/algorithms.md §5.4 over ``N_SEEDS`` seeds on G1 and G2; check 5 (Case 3 against
Case 4) is printed, not asserted. Also the harness itself: common random numbers, the curves, the
command line's JSON and PNG output.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from services.reproduce import min1997, plots
from services.reproduce.min1997 import GRID_COLS, GRID_ROWS, Summary, blank_wm, reproduce, run_case, simulate

# 24 seeds x 2 geometries x 4 cases: about 25 s warm on 2 cores (plus ~11 s of numba compiling when cold).
N_SEEDS = 24
GEOMETRIES = ("G1", "G2")


# -- PNG reading (enough to validate what plots.py writes) ------------------------------------------
def read_png(data: bytes) -> np.ndarray:
    """Decode an 8-bit RGB or grey, non-interlaced, filter-0 PNG into (h, w, c) uint8; assert validity."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(body, zlib.crc32(kind)) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        pos += 12 + length
    assert chunks[0][0] == b"IHDR" and chunks[-1][0] == b"IEND"
    w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert depth == 8 and colour in (0, 2) and interlace == 0
    c = 3 if colour == 2 else 1
    raw = zlib.decompress(b"".join(b for k, b in chunks if k == b"IDAT"))
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, 1 + w * c)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(h, w, c)


# -- the whole reproduction, shared by the 5.4 checks --------------------------------------------------
@pytest.fixture(scope="module")
def summary() -> Summary:
    return reproduce(N_SEEDS, GEOMETRIES, "hard")


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_case1_beats_blank_map_by_half(geometry: str) -> None:
    # 5.4 check 1 (deterministic: no motion error; the sonar noise of seed 0).
    blank = blank_wm(geometry)
    assert round(blank, 1) == {"G1": -301.4, "G2": -298.8}[geometry]
    wm = run_case(geometry, 1, 0).wm
    assert wm > blank + 0.5 * abs(blank), (wm, blank)


@pytest.mark.slow
@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_error_hurts_in_every_seed(summary: Summary, geometry: str) -> None:
    # 5.4 check 2.
    s = summary[geometry]
    one, two = s.per_seed(1), s.per_seed(2)
    assert all(a > b for a, b in zip(one, two, strict=True)), (one, two)


@pytest.mark.slow
@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_compensation_helps(summary: Summary, geometry: str) -> None:
    # 5.4 check 3.
    s = summary[geometry]
    wins = s.count_greater(3, 2)
    assert wins is not None and wins >= math.ceil(0.75 * len(s.seeds)), (s.per_seed(3), s.per_seed(2))
    assert s.median(3) > s.median(2)


@pytest.mark.slow
@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_gap_closure(summary: Summary, geometry: str) -> None:
    # 5.4 check 4.
    s = summary[geometry]
    assert s.median_gap_closure >= 0.5, s.gap_closures()


@pytest.mark.slow
def test_report_case3_against_case4(summary: Summary, capsys: pytest.CaptureFixture[str]) -> None:
    # 5.4 check 5: reported, never asserted (docs/algorithms.md §3.9: the order of Cases 3 and 4 is not robust).
    with capsys.disabled():
        print("\n" + min1997.format_table(summary))
        for g, s in summary.geometries.items():
            print(f"{g}: Case 3 > Case 4 in {s.count_greater(3, 4)}/{len(s.seeds)} seeds "
                  f"(median {s.median(3):.1f} vs {s.median(4):.1f})")  # fmt: skip
    for s in summary.geometries.values():
        assert s.count_greater(3, 4) is not None
        assert all(math.isfinite(v) for v in s.per_seed(4))


# -- the harness -------------------------------------------------------------------------------------
def test_common_random_numbers() -> None:
    with_error = simulate.__wrapped__("G1", 3, motion_error=True)
    again = simulate.__wrapped__("G1", 3, motion_error=True)
    no_error = simulate.__wrapped__("G1", 3, motion_error=False)
    np.testing.assert_array_equal(with_error.true_pose, again.true_pose)
    np.testing.assert_array_equal(with_error.ranges_m, again.ranges_m)
    # 196 firings at every 0.25 m of the 48.75 m route; dead reckoning = the commanded path in both.
    assert with_error.odom.shape == (196, 3) and not with_error.collided
    assert with_error.distance_m[-1] == pytest.approx(48.75)
    np.testing.assert_allclose(with_error.odom, no_error.odom, atol=1e-9)
    np.testing.assert_allclose(no_error.true_pose, no_error.odom, atol=1e-9)
    assert np.abs(with_error.true_pose[:, :2] - with_error.odom[:, :2]).max() > 0.02
    # The first firing is at the start pose, before any error: the same ranges (same noise draws).
    np.testing.assert_array_equal(with_error.ranges_m[0], no_error.ranges_m[0])
    other_seed = simulate.__wrapped__("G1", 4, motion_error=True)
    assert not np.array_equal(other_seed.true_pose, with_error.true_pose)


def test_pose_covariance_follows_the_segment_model() -> None:
    # docs/algorithms.md §1.4: C = D^2 C_M per straight segment, turns separate segments (not one mixed arc).
    from services.mapper.pose import C_MOVE_SIM, C_TURN_SIM

    traj = simulate("G1", 0, motion_error=True)
    c = min1997.robot_covariances(traj)
    np.testing.assert_array_equal(c[0], np.zeros((3, 3)))
    # Firing 13 ends the first segment (3.25 m heading +x): exactly 3.25^2 C_M,move.
    np.testing.assert_allclose(c[13], 3.25**2 * C_MOVE_SIM, atol=1e-15)
    # Firing 14: a 90 deg turn in place, then 0.25 m heading +y.
    turn = (math.pi / 2) ** 2 * C_TURN_SIM[2, 2]
    assert c[14][2, 2] == pytest.approx(3.25**2 * C_MOVE_SIM[2, 2] + turn)
    # Along the travel (world y): 0.25^2 of the x error; across it (world x): the lateral error plus
    # the heading lever arm of 0.25 m.
    assert c[14][1, 1] == pytest.approx(3.25**2 * C_MOVE_SIM[1, 1] + 0.25**2 * C_MOVE_SIM[0, 0])
    assert c[14][0, 0] == pytest.approx(3.25**2 * C_MOVE_SIM[0, 0] + 0.25**2 * (C_MOVE_SIM[1, 1] + turn))
    assert c[14][0, 2] == pytest.approx(-0.25 * turn)
    # Sensor covariances: the heading lever arm of the 0.3 m ring adds to the position variance.
    s = min1997.sensor_covariances("G1", 0)
    assert s.shape == (196, 24, 3, 3)
    assert (np.trace(s[-1, :, :2, :2], axis1=1, axis2=2) > np.trace(c[-1][:2, :2])).any()
    np.testing.assert_allclose(s[-1, :, 2, 2], c[-1][2, 2])


def test_run_case_result_shape_and_determinism() -> None:
    a = run_case("G2", 2, 1, record_every_m=2.0)
    b = run_case("G2", 2, 1, record_every_m=2.0)
    assert a.wm == b.wm and a.wm < 0
    assert a.prob.shape == (GRID_ROWS, GRID_COLS) == (44, 28)
    assert ((a.prob > 0) & (a.prob < 1)).all()
    assert a.distance_m[0] == 0.0 and a.distance_m[-1] == pytest.approx(48.75)
    np.testing.assert_allclose(np.diff(a.distance_m[:-1]), 2.0)
    assert a.wm_curve.shape == a.distance_m.shape and a.wm_curve[-1] == pytest.approx(a.wm)
    assert a.match.eps == 1e-3 and (a.match.n_occ, a.match.n_empty) == (178, 929)
    with pytest.raises(ValueError, match="case"):
        run_case("G1", 5, 0)
    with pytest.raises(ValueError, match="geometry"):
        run_case("G3", 1, 0)
    with pytest.raises(ValueError, match="ordering"):
        run_case("G1", 3, 0, ordering="fuzzy")


def test_gap_closure_definition() -> None:
    assert min1997.gap_closure(-100.0, -200.0, -150.0) == pytest.approx(0.5)
    assert math.isnan(min1997.gap_closure(-200.0, -100.0, -150.0))
    assert min1997.PAPER_GAP_CLOSURE == pytest.approx(0.826, abs=1e-3)


def test_png_encoder_round_trip() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (13, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(read_png(plots.encode_png_rgb(img)), img)
    with pytest.raises(ValueError, match="uint8"):
        plots.encode_png_rgb(np.zeros((3, 3), np.uint8))
    # Every glyph is 7 x 5.
    assert all(g.shape == (7, 5) for g in plots.GLYPHS.values())


@pytest.mark.slow
def test_command_line_json_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = min1997.main(["--seeds", "2", "--geometry", "G1", "--json", "--out", str(tmp_path)])
    out = capsys.readouterr()
    assert rc == 0
    doc = json.loads(out.out)
    assert set(doc) == {"G1"}
    g1 = doc["G1"]
    assert set(g1["cases"]) == {"1", "2", "3", "4"}
    for case in g1["cases"].values():
        assert len(case["per_seed"]) == 2
        assert case["median"] == pytest.approx(float(np.median(case["per_seed"])), abs=1e-3)
    assert g1["blank"] == pytest.approx(-301.4, abs=0.05)
    assert isinstance(g1["median_gap_closure"], float) and len(g1["gap_closure"]) == 2
    assert set(g1["counts"]) >= {"case1_gt_case2", "case3_gt_case2", "case3_gt_case4"}
    assert g1["seeds"] == [0, 1] and g1["eps"] == 1e-3 and g1["ordering"] == "hard"
    # Progress on stderr: periodic plain lines (not a terminal), the last one at 8 of 8 case runs.
    progress = [ln for ln in out.err.splitlines() if ln.startswith("reproduce min1997")]
    assert progress and "8/8" in progress[-1] and "100.0%" in progress[-1]
    pngs = (("min1997_wm_vs_distance_G1.png", 600, 400), ("min1997_maps_G1.png", 1000, 400))
    for name, min_w, min_h in pngs:
        data = (tmp_path / name).read_bytes()
        assert 2_000 < len(data) < 2_000_000
        img = read_png(data)
        assert img.shape[1] >= min_w and img.shape[0] >= min_h
        assert len(np.unique(img.reshape(-1, img.shape[2]), axis=0)) > 5  # not blank
    # The table form.
    assert min1997.main(["--seeds", "1", "--geometry", "G1", "--out", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    assert "median" in table and "gap" in table and "min1997_maps_G1.png" in table
