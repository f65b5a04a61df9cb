"""Solder-paste inspection: a fused height map and the print program ->
per-deposit volume, height, area, centroid offset and flags
(:mod:`microcal.inspect.deposits`)."""

from microcal.inspect.deposits import (FLAG_MEANINGS, FLAGS, DepositResult, Thresholds, add_calibration_uncertainty,
                                       add_stage_uncertainty, apply_cap_fit, flags_under, measure_deposits, summary)

__all__ = ["FLAGS", "FLAG_MEANINGS", "DepositResult", "Thresholds", "add_calibration_uncertainty",
           "add_stage_uncertainty", "apply_cap_fit", "flags_under", "measure_deposits", "summary"]
