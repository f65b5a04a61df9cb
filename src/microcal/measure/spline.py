"""Cubic B-spline interpolation of images at scattered points, with the
derivatives of the same interpolant.

Why not ``cv2.remap(..., INTER_CUBIC)``: OpenCV's bicubic kernel is Keys'
cubic convolution with ``a = -0.75``, which reproduces constants but not
linear ramps: on a ramp it reads up to 0.048 pixel off, periodic in the
sub-pixel phase (``tests/measure/test_spline.py``).  Image matching that
compares views sampled at different phases turns that into a position
error; in the deposit fit it was most of the volume error of large
deposits.  The interpolating cubic B-spline (coefficients by
:func:`scipy.ndimage.spline_filter`) reproduces cubics exactly, and its
analytic derivatives are the exact gradients of the interpolant (a
consistent Jacobian for Gauss-Newton).

The deposit fit takes its Jacobian not from those exact derivatives but
from the spline of the central-difference gradients
(:func:`gradient_stack`), whose response falls off towards the Nyquist
frequency: the exact derivative weights the aliased, finest texture most,
where the views disagree, and on the bench it doubled the volume error of
large deposits (0.34 % -> 1.48 % RMS for 50 nl on one board).
"""

from __future__ import annotations

import numpy as np

__all__ = ["spline_coefficients", "spline_points", "gradient_stack", "stack_points", "SPLINE_PAD"]

#: Cells to pad a window by before its coefficients are computed: the
#: prefilter's response decays as 0.268 per cell, so 8 cells leave < 3e-5 of
#: a border's effect inside.
SPLINE_PAD = 8


def spline_coefficients(image: np.ndarray) -> np.ndarray:
    """The cubic B-spline coefficients of a 2-D image (float64, mirror
    border)."""
    from scipy import ndimage

    return ndimage.spline_filter(np.asarray(image, np.float64), order=3, mode="mirror")


def _basis(t: np.ndarray):
    """Cubic B-spline weights of the four taps at offsets -1, 0, 1, 2 and
    their derivatives, for fractional positions ``t`` in [0, 1)."""
    s = 1.0 - t
    t2 = t * t
    t3 = t2 * t
    w = np.stack([s * s * s / 6.0, (3 * t3 - 6 * t2 + 4) / 6.0, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0, t3 / 6.0], 1)
    d = np.stack([-0.5 * s * s, 0.5 * (3 * t2 - 4 * t), 0.5 * (-3 * t2 + 2 * t + 1), 0.5 * t2], 1)
    return w, d


def _taps(shape, u, v):
    """Flat indices ``(N, 16)`` of the 4 x 4 coefficients around each point
    (clamped to the interior: one cell on the low side, two on the high
    side) and the column and row weights and their derivatives."""
    H, W = shape[:2]
    u = np.clip(np.asarray(u, np.float64), 1.0, W - 2.000001)
    v = np.clip(np.asarray(v, np.float64), 1.0, H - 2.000001)
    iu = np.floor(u).astype(np.intp)
    iv = np.floor(v).astype(np.intp)
    wu, du = _basis(u - iu)
    wv, dv = _basis(v - iv)
    off = (np.arange(4)[:, None] * W + np.arange(4)[None, :]).ravel()
    return ((iv - 1) * W + (iu - 1))[:, None] + off[None, :], wu, du, wv, dv


def spline_points(coef: np.ndarray, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values and x, y derivatives (per cell) of the spline of ``coef`` at
    the points ``(u, v)`` (column, row; float cells).  Points are clamped to
    the interior (one cell from the border on the low side, two on the high
    side)."""
    idx, wu, du, wv, dv = _taps(coef.shape, u, v)
    C = coef.ravel()[idx].reshape(-1, 4, 4)   # (N, row tap, column tap)
    rows = np.einsum("nij,nj->ni", C, wu)
    rows_d = np.einsum("nij,nj->ni", C, du)
    return (np.einsum("ni,ni->n", rows, wv), np.einsum("ni,ni->n", rows_d, wv),
            np.einsum("ni,ni->n", rows, dv))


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
    ``(u, v)``: ``(N, 3)``, value and x, y gradients (scipy's B-spline
    evaluation of the coefficients, mirror beyond the border; the same
    arithmetic as :func:`spline_points`, about twice as fast as a gather in
    numpy)."""
    from scipy import ndimage

    uv = [np.asarray(v, np.float64), np.asarray(u, np.float64)]
    return np.stack([ndimage.map_coordinates(ch, uv, order=3, prefilter=False, mode="mirror") for ch in stack],
                    axis=1)
