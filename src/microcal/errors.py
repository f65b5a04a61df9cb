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


class LimitError(InputError):
    """An input asks for more than a resource limit allows (image pixels,
    markers, file size, nesting depth); the message names the limit and how
    to raise it (:mod:`microcal.limits`)."""


class OutputError(InputError):
    """An output path would overwrite an existing file or one of the
    command's own inputs, or is not a regular file."""


class ResultCheckError(CalibrationError):
    """A result failed its own sanity checks (non-finite or implausible
    residuals, a solver at its iteration limit, a camera that does not
    belong to the images); nothing was written as a success."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (SIGINT: exit 130, SIGTERM: exit 143).

    A subclass of KeyboardInterrupt so every clean-up path that handles
    Ctrl-C (temporary files, worker pools, dask clusters) handles SIGTERM
    the same way.
    """

    def __init__(self, signum: int = 2):
        super().__init__(signum)
        self.signum = int(signum)
        self.exit_code = 128 + self.signum
