"""Camera models + features -> 3D points and the error figures:
linear N-view triangulation and the glass-field reconstruction error
(H Sec. 2.6) with its predicted uncertainty.  (Telecentric vector
measurement: :mod:`microcal.measure.telecentric`, its own module.)

Public surface: :func:`triangulate`, :func:`triangulate_state`,
:func:`evaluate_reconstruction`, :func:`recon_statistics`.
"""

from microcal.measure.triangulate import (distort_normalised, triangulate, triangulate_state,
                                          undistort_normalised)

__all__ = ["triangulate", "triangulate_state", "distort_normalised", "undistort_normalised",
           "evaluate_reconstruction", "recon_statistics"]


def __getattr__(name):
    # evaluate imports calibrate, which imports measure.triangulate: load lazily
    if name in ("evaluate_reconstruction", "recon_statistics"):
        from microcal.measure import evaluate

        return getattr(evaluate, name)
    raise AttributeError(name)
