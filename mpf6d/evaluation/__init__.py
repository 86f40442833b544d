"""Evaluation: pose error metrics, the LineMOD / YCB-Video / BOP protocols, BOP results CSV, reports."""
from mpf6d.evaluation.bop_csv import PoseEstimate, read_bop_results, write_bop_results
from mpf6d.evaluation.metrics import (
    add,
    add_batch,
    add_s,
    adds,
    adds_batch,
    bop_thresholds,
    linemod_accuracy,
    mspd,
    mspd_batch,
    mssd,
    mssd_batch,
    symmetry_transformations,
    under_2cm,
    vocap,
)
from mpf6d.evaluation.protocols import PROTOCOLS, ScoreResult, ground_truth_estimates, score, select_model_points
from mpf6d.evaluation.report import format_table, metrics_to_json, write_report

__all__ = [
    "PROTOCOLS",
    "PoseEstimate",
    "ScoreResult",
    "add",
    "add_batch",
    "add_s",
    "adds",
    "adds_batch",
    "bop_thresholds",
    "format_table",
    "ground_truth_estimates",
    "linemod_accuracy",
    "metrics_to_json",
    "mspd",
    "mspd_batch",
    "mssd",
    "mssd_batch",
    "read_bop_results",
    "score",
    "select_model_points",
    "symmetry_transformations",
    "under_2cm",
    "vocap",
    "write_bop_results",
    "write_report",
]
