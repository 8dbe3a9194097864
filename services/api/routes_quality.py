"""POST /v1/maps/{map_id}/quality: score a stored map against an uploaded ground-truth grid."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Body, Query

from schemas.api import Problem, QualityReport
from services.api.deps import BackendDep, MapIdPath
from services.api.render import probabilities
from services.quality.scores import blank_weighted_match, occupancy_scores, weighted_match
from services.quality.truth_io import TruthFormat, decode_truth
from services.runtime.errors import BadRequestError

router = APIRouter(prefix="/v1/maps", tags=["quality"])


@router.post(
    "/{map_id}/quality",
    response_model=QualityReport,
    summary="Score the map against a ground-truth grid (request body: the file)",
    responses={404: {"model": Problem}, 413: {"model": Problem}, 422: {"model": Problem}},
)
def post_quality(
    *,
    map_id: MapIdPath,
    backend: BackendDep,
    resolution_m: Annotated[float, Query(gt=0.0, le=10.0, allow_inf_nan=False, description="truth cell size")],
    origin_x_m: Annotated[float, Query(ge=-1e6, le=1e6, allow_inf_nan=False, description="lower-left x")] = 0.0,
    origin_y_m: Annotated[float, Query(ge=-1e6, le=1e6, allow_inf_nan=False, description="lower-left y")] = 0.0,
    fmt: Annotated[TruthFormat, Query(alias="format", description="npy | pgm | png")] = "npy",
    eps: Annotated[float, Query(gt=0.0, lt=0.5, allow_inf_nan=False)] = 1e-3,
    occ_thresh: Annotated[float, Query(gt=0.5, lt=1.0, allow_inf_nan=False)] = 0.65,
    body: Annotated[bytes, Body(media_type="application/octet-stream")] = b"",
) -> QualityReport:
    """Body: the ground truth as `.npy` (int8 1 occupied / 0 free / -1 excluded, or probabilities;
    row 0 at the lowest y), or a Nav2-style PGM/PNG (top row = highest y; dark = occupied).
    The map is read over the truth's extent; its resolution must equal the truth's."""
    # A plain def route: FastAPI reads the body, then decoding and scoring run in the threadpool.
    truth = decode_truth(body, fmt)
    summary = backend.map_summary(map_id)
    if abs(summary.resolution_m - resolution_m) > 1e-9 * resolution_m:
        msg = f"truth resolution {resolution_m} m differs from the map's {summary.resolution_m} m"
        raise BadRequestError(msg)
    h, w = truth.shape
    # Cell centres of the truth, shrunk by half a cell, so the map read covers exactly h x w cells.
    half = 0.5 * resolution_m
    bbox = (origin_x_m + half, origin_y_m + half, origin_x_m + w * resolution_m - half,
            origin_y_m + h * resolution_m - half)
    region = backend.read_region(map_id, bbox)
    p = probabilities(region.log_odds).astype(np.float64)
    p[region.log_odds == 0.0] = 0.5
    if p.shape != truth.shape:
        msg = "the truth's origin is not on the map's cell grid"
        raise BadRequestError(msg)
    wm = weighted_match(p, truth, eps=eps)
    scores = occupancy_scores(p, truth, occ_thresh=occ_thresh)
    return QualityReport(
        map_id=map_id, map_version=region.version, resolution_m=resolution_m, origin_x_m=region.origin_x_m,
        origin_y_m=region.origin_y_m, width=w, height=h, eps=eps, weighted_match=wm.value,
        match_occupied=wm.match_occ, match_empty=wm.match_empty, n_occupied=wm.n_occ, n_empty=wm.n_empty,
        blank_weighted_match=blank_weighted_match(truth), precision=scores.precision, recall=scores.recall,
        f1=scores.f1, mcc=scores.mcc, occ_thresh=occ_thresh, coverage=scores.coverage,
    )
