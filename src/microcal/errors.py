"""The one exception family every user-facing error of microcal belongs to.

The CLI turns any :class:`MicrocalError` into one line on stderr and exit
code 2.  Messages say what was wrong and, where it helps, what to do.
"""

from __future__ import annotations


class MicrocalError(Exception):
    """Base of every error a user can cause (bad input, bad geometry, ...)."""

    exit_code = 2


class InputError(MicrocalError):
    """A file, argument or array given by the user is missing or malformed."""


class DetectionError(MicrocalError):
    """Markers, balls or edges could not be found in an image."""


class CorrespondenceError(MicrocalError):
    """Detected markers could not be assigned to target coordinates safely."""


class DegenerateGeometryError(MicrocalError):
    """The geometry does not determine the quantity asked for (planar,
    collinear, too few points, rank deficient)."""


class ConvergenceError(MicrocalError):
    """An iteration (distortion inversion, solver) did not converge."""


class CalibrationError(MicrocalError):
    """A calibration could not be computed from the data given."""
