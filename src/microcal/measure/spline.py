"""Cubic B-spline interpolation of images at scattered points, with the
derivatives of the same interpolant.

Why not ``cv2.remap(..., INTER_CUBIC)``: OpenCV's bicubic kernel is Keys'
cubic convolution with ``a = -0.75``, which reproduces constants but not
linear ramps: on a ramp it reads up to 0.048 pixel off, periodic in the
sub-pixel phase (``tests/measure/test_spline.py``).  Image matching that
compares views sampled at different phases turns that into a position
error; in the deposit fit it was most of the volume error of large
deposits.  The interpolating cubic B-spline (coefficients by
:func:`scipy.ndimage.spline_filter`, evaluation by
:func:`scipy.ndimage.map_coordinates`) reproduces cubics exactly.

The deposit fit's gradients are the spline of the central-difference
gradients (:func:`gradient_stack`), not the spline's exact derivative,
whose response keeps rising towards the Nyquist frequency: it weights the
aliased, finest texture most, where the views disagree, and on the bench
it made the volume error of large deposits 4 x larger (0.34 % -> 1.48 %
RMS for 50 nl on one board).
"""

from __future__ import annotations

import numpy as np

__all__ = ["spline_coefficients", "gradient_stack", "stack_points", "SPLINE_PAD"]

#: Cells to pad a window by before its coefficients are computed: the
#: prefilter's response decays as 0.268 per cell, so 8 cells leave < 3e-5 of
#: a border's effect inside.
SPLINE_PAD = 8


def spline_coefficients(image: np.ndarray) -> np.ndarray:
    """The cubic B-spline coefficients of a 2-D image (float64, mirror
    border)."""
    from scipy import ndimage

    return ndimage.spline_filter(np.asarray(image, np.float64), order=3, mode="mirror")


def gradient_stack(coef: np.ndarray) -> np.ndarray:
    """``(3, H, W)`` coefficients of the image and of its central-difference
    x and y gradients (the spline is linear and shift-invariant, so the
    coefficients of a difference of shifted images are that difference of
    the coefficients; the border column or row is replicated)."""
    c = np.asarray(coef, np.float64)
    p = np.pad(c, 1, mode="edge")
    return np.stack([c, 0.5 * (p[1:-1, 2:] - p[1:-1, :-2]), 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])], axis=0)


def stack_points(stack: np.ndarray, u, v) -> np.ndarray:
    """The spline of every channel of a :func:`gradient_stack` at the points
    ``(u, v)`` (column, row; float cells): ``(N, 3)``, value and x, y
    gradients (scipy's B-spline evaluation of the coefficients, mirror
    beyond the border)."""
    from scipy import ndimage

    uv = [np.asarray(v, np.float64), np.asarray(u, np.float64)]
    return np.stack([ndimage.map_coordinates(ch, uv, order=3, prefilter=False, mode="mirror") for ch in stack],
                    axis=1)
