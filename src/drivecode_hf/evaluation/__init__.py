"""Evaluation: the fixed answer format (`answers`), the paper's metrics (`metrics`, pure numpy), comparisons between
arms and training seeds (`comparison`) and table cells (`report`)."""

from .answers import ANSWER_DECIMALS, N_WAYPOINTS, ParsedAnswer, format_answer, parse_answer, parse_answers
from .metrics import (
    accuracy_within,
    bootstrap_ci,
    bucket_by_magnitude,
    bucket_by_sign,
    evaluate_predictions,
    heading_deg,
    heading_error,
    mae,
    normalised_l2,
    paired_bootstrap,
    point_l2,
    rmse,
    text_metrics,
    tokenize,
)

__all__ = [
    "ANSWER_DECIMALS",
    "N_WAYPOINTS",
    "ParsedAnswer",
    "accuracy_within",
    "bootstrap_ci",
    "bucket_by_magnitude",
    "bucket_by_sign",
    "evaluate_predictions",
    "format_answer",
    "heading_deg",
    "heading_error",
    "mae",
    "normalised_l2",
    "paired_bootstrap",
    "parse_answer",
    "parse_answers",
    "point_l2",
    "rmse",
    "text_metrics",
    "tokenize",
]
