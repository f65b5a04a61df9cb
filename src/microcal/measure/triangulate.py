"""Former home of the triangulation primitives, kept so older imports
resolve; they live in :mod:`microcal.camera.triangulate`."""

from microcal.camera.triangulate import (distort_normalised, normalise_pixels, remove_outline_bias,
                                         triangulate, triangulate_state, undistort_normalised)

__all__ = ["distort_normalised", "undistort_normalised", "normalise_pixels",
           "triangulate", "triangulate_state", "remove_outline_bias"]
