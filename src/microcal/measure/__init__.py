"""Camera models + features -> 3D points and the error figures:
linear N-view triangulation and the glass-field reconstruction error
(H Sec. 2.6) with its predicted uncertainty.  (Telecentric vector
measurement: :mod:`microcal.measure.telecentric`, its own module.)

Public surface: :func:`triangulate`, :func:`triangulate_state`,
:func:`evaluate_reconstruction`, :func:`recon_statistics` (the
triangulation primitives belong to :mod:`microcal.camera.triangulate`).
"""

from microcal.camera.triangulate import (distort_normalised, triangulate, triangulate_state,
                                         undistort_normalised)
from microcal.measure.evaluate import evaluate_reconstruction, recon_statistics

__all__ = ["triangulate", "triangulate_state", "distort_normalised", "undistort_normalised",
           "evaluate_reconstruction", "recon_statistics"]
