"""Correspondences -> perspective camera models: DLT (H Eq. 17), SC, MC,
MCCo (H Sec. 2.5.3-2.5.5), MCCo-joint, the conic marker model, and the Zhang
and SC2D baselines.  See docs/calibration.md.  (The telecentric
calibration, :mod:`microcal.calibrate.telecentric`, is its own module.)

Public surface: :func:`calibrate`, :class:`CalibrationResult`,
:func:`resect`, :func:`detect_chessboard`, :data:`METHODS`,
:data:`LENS_MODELS`, :class:`ParamLayout`, :func:`solve_bundle`,
:func:`decompose_projection` (the DLT itself: ``microcal.calibrate.dlt.dlt``).
"""

from microcal.calibrate.bundle import BundleResult, Observations, project_state, solve_bundle
from microcal.calibrate.dlt import decompose_projection, homography
from microcal.calibrate.methods import (METHODS, CalibrationResult, Correspondences, as_correspondences, calibrate,
                                        detect_chessboard, resect)
from microcal.camera.params import LENS_MODELS, CameraState, ParamLayout

__all__ = [
    "METHODS", "LENS_MODELS", "CalibrationResult", "Correspondences", "as_correspondences", "calibrate", "resect",
    "detect_chessboard", "ParamLayout", "CameraState", "solve_bundle", "BundleResult",
    "Observations", "project_state", "decompose_projection", "homography",
]
