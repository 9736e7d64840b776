"""Chamfer-distance AP evaluation (MapTR / ScalableMap protocol), numpy and shapely only (no torch)."""

from scalablemap.evaluation.chamfer import (
    DEFAULT_BANDS,
    DEFAULT_THRESHOLDS,
    chamfer_distances,
    evaluate,
    greedy_tpfp,
    pair_scores,
    resample_polylines,
    voc_area_ap,
)
from scalablemap.evaluation.predictions import (
    PredictionFileError,
    parse_prediction_line,
    read_predictions,
    write_predictions,
)

__all__ = [
    "DEFAULT_BANDS",
    "DEFAULT_THRESHOLDS",
    "PredictionFileError",
    "chamfer_distances",
    "evaluate",
    "greedy_tpfp",
    "pair_scores",
    "parse_prediction_line",
    "read_predictions",
    "resample_polylines",
    "voc_area_ap",
    "write_predictions",
]
