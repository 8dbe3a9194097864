"""Ground-truth occupancy grids rasterised exactly from a world's geometry.

Grid ``[row = y, col = x]`` int8, cell (row r, col c) covering
``[ox + c s, ox + (c+1) s) x [oy + r s, oy + (r+1) s)`` (schemas/grid.py):

- ``1``  occupied: a surface passes through the cell, i.e. 0 < solid area fraction < 1;
- ``0``  free: the cell lies entirely in free space;
- ``-1`` excluded: the cell lies entirely inside a solid (or outside the world's bounds).

The solid fraction is computed exactly with shapely (area of the cell's intersection with the free
space), only for the cells whose box meets a surface; the rest are classified by their centre.
Fractions within 1e-9 of 0 or 1 count as 0 or 1, to absorb floating-point round-off.

Files: ``.npy`` + JSON sidecar (exact round trip), and PGM + YAML in the style of Nav2's
map_server (free 254, occupied 0, excluded 205; first image row = highest y).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.strtree import STRtree

from clients.sim.world import World

OCCUPIED, FREE, EXCLUDED = 1, 0, -1
PGM_FREE, PGM_OCCUPIED, PGM_EXCLUDED = 254, 0, 205
_FRACTION_TOL = 1e-9
_SIDECAR_SCHEMA = "sonarmap.ground_truth"


@dataclass(frozen=True)
class GroundTruth:
    """An ideal map: ``grid`` ``(rows, cols) int8`` with origin (lower-left corner of cell [0, 0])."""

    grid: np.ndarray
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    world: str = ""

    @property
    def n_occupied(self) -> int:
        return int(np.count_nonzero(self.grid == OCCUPIED))

    @property
    def n_free(self) -> int:
        return int(np.count_nonzero(self.grid == FREE))

    @property
    def n_excluded(self) -> int:
        return int(np.count_nonzero(self.grid == EXCLUDED))

    def _meta(self) -> dict[str, object]:
        return {
            "schema": _SIDECAR_SCHEMA,
            "version": 1,
            "world": self.world,
            "origin_x_m": self.origin_x_m,
            "origin_y_m": self.origin_y_m,
            "resolution_m": self.resolution_m,
            "rows": int(self.grid.shape[0]),
            "cols": int(self.grid.shape[1]),
            "values": {"occupied": OCCUPIED, "free": FREE, "excluded": EXCLUDED},
        }

    def save_npy(self, path: str | Path) -> tuple[Path, Path]:
        """Write ``<stem>.npy`` and the JSON sidecar ``<stem>.json``; return both paths."""
        npy = Path(path).with_suffix(".npy")
        side = npy.with_suffix(".json")
        np.save(npy, self.grid.astype(np.int8), allow_pickle=False)
        side.write_text(json.dumps(self._meta(), indent=2) + "\n")
        return npy, side

    @classmethod
    def load_npy(cls, path: str | Path) -> GroundTruth:
        npy = Path(path).with_suffix(".npy")
        meta = json.loads(npy.with_suffix(".json").read_text())
        if meta.get("schema") != _SIDECAR_SCHEMA:
            msg = f"{npy}: sidecar schema is {meta.get('schema')!r}, expected {_SIDECAR_SCHEMA!r}"
            raise ValueError(msg)
        grid = np.load(npy, allow_pickle=False).astype(np.int8)
        return cls(
            grid, float(meta["origin_x_m"]), float(meta["origin_y_m"]), float(meta["resolution_m"]),
            str(meta.get("world", "")),
        )  # fmt: skip

    def save_pgm(self, path: str | Path) -> tuple[Path, Path]:
        """Write ``<stem>.pgm`` (binary P5) and ``<stem>.yaml`` for Nav2's map_server (trinary)."""
        pgm = Path(path).with_suffix(".pgm")
        yml = pgm.with_suffix(".yaml")
        img: np.ndarray = np.full(self.grid.shape, PGM_EXCLUDED, dtype=np.uint8)
        img[self.grid == FREE] = PGM_FREE
        img[self.grid == OCCUPIED] = PGM_OCCUPIED
        rows, cols = int(img.shape[0]), int(img.shape[1])
        pgm.write_bytes(f"P5\n{cols} {rows}\n255\n".encode("ascii") + img[::-1].tobytes())
        yml.write_text(
            f"image: {pgm.name}\n"
            "mode: trinary\n"
            f"resolution: {self.resolution_m!r}\n"
            f"origin: [{self.origin_x_m!r}, {self.origin_y_m!r}, 0.0]\n"
            "negate: 0\n"
            "occupied_thresh: 0.65\n"
            "free_thresh: 0.196\n"
        )
        return pgm, yml

    @classmethod
    def load_pgm(cls, path: str | Path) -> GroundTruth:
        """Read a map written by ``save_pgm`` (its YAML and P5 image) back."""
        yml = Path(path).with_suffix(".yaml")
        meta: dict[str, str] = {}
        for line in yml.read_text().splitlines():
            key, _, value = line.partition(":")
            meta[key.strip()] = value.strip()
        origin = [float(v) for v in meta["origin"].strip("[]").split(",")]
        data = (yml.parent / meta["image"]).read_bytes()
        tokens = data.split(maxsplit=4)
        if tokens[0] != b"P5" or int(tokens[3]) != 255:
            msg = f"{yml}: image is not an 8-bit binary PGM"
            raise ValueError(msg)
        cols, rows = int(tokens[1]), int(tokens[2])
        img = np.frombuffer(data[len(data) - rows * cols :], dtype=np.uint8).reshape(rows, cols)[::-1]
        grid = np.full(img.shape, EXCLUDED, dtype=np.int8)
        grid[img == PGM_FREE] = FREE
        grid[img == PGM_OCCUPIED] = OCCUPIED
        return cls(grid, origin[0], origin[1], float(meta["resolution"]))


def ground_truth(
    world: World,
    resolution_m: float,
    origin_xy_m: tuple[float, float] | None = None,
    shape: tuple[int, int] | None = None,
) -> GroundTruth:
    """Exact ground truth of ``world`` on a grid of ``resolution_m`` cells.

    ``origin_xy_m`` defaults to the lower-left corner of the world's bounds and ``shape`` (rows, cols)
    to the smallest grid covering the bounds.
    """
    if not resolution_m > 0:
        msg = f"resolution_m must be positive, got {resolution_m}"
        raise ValueError(msg)
    bx0, by0, bx1, by1 = world.bounds
    ox, oy = (bx0, by0) if origin_xy_m is None else (float(origin_xy_m[0]), float(origin_xy_m[1]))
    if shape is None:
        shape = (
            max(1, math.ceil((by1 - oy) / resolution_m - 1e-9)),
            max(1, math.ceil((bx1 - ox) / resolution_m - 1e-9)),
        )
    rows, cols = shape
    s = resolution_m
    cx = ox + (np.arange(cols) + 0.5) * s
    cy = oy + (np.arange(rows) + 0.5) * s
    gx, gy = np.meshgrid(cx, cy)
    grid = np.where(world.is_free(gx, gy), FREE, EXCLUDED).astype(np.int8)

    # Candidate cells: those whose box meets a surface.
    x_edges = ox + np.arange(cols + 1) * s
    y_edges = oy + np.arange(rows + 1) * s
    boxes = shapely.box(x_edges[None, :-1], y_edges[:-1, None], x_edges[None, 1:], y_edges[1:, None]).ravel()
    seg = world.segments
    lines = shapely.linestrings(np.stack([seg[:, :2], seg[:, 2:]], axis=1))
    _, cell_idx = STRtree(boxes).query(lines, predicate="intersects")
    cand = np.unique(cell_idx)
    if cand.size:
        free_area = shapely.area(shapely.intersection(boxes[cand], world.free_space))
        frac_solid = 1.0 - free_area / shapely.area(boxes[cand])
        value = np.where(
            frac_solid <= _FRACTION_TOL, FREE, np.where(frac_solid >= 1.0 - _FRACTION_TOL, EXCLUDED, OCCUPIED)
        )
        grid.flat[cand] = value.astype(np.int8)
    return GroundTruth(grid, ox, oy, s, world.name)


rasterize = ground_truth
