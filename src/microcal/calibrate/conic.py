"""The conic marker model: where the centre of a circular marker's image
lies, as opposed to the projection of the circle's centre (beyond H).

A detector measures the centre of each dot's image outline (an ellipse
fit).  Under perspective the image of a circle is an ellipse whose centre
is *not* the projection of the circle's centre; with distortion the outline
is bent as well.  The calibration can therefore compare like with like:

- The circle of radius ``rho`` around ``X`` in the plane ``Z = X_z``
  (normal along world Z) is ``X + rho (cos t e1 + sin t e2)``.  In the
  camera frame it is ``c + a cos t + b sin t`` with ``c = R (X - C)``,
  ``a = rho R e1``, ``b = rho R e2``: the image of the unit circle under
  the homography ``H = [a b c]``.  Its dual conic is
  ``Q* = a a^T + b b^T - c c^T`` and the ellipse centre, the pole of the
  line at infinity, is ``m = Q* e3 = a a_z + b b_z - c c_z`` (homogeneous).
- Distortion is applied to that ideal ellipse centre: a local
  linearisation of the distortion around the marker maps the ideal ellipse
  to an ellipse with the mapped centre (an affine map keeps centres); the
  second-order term, about ``rho_px^2 * d2(distortion)``, is below 1e-3 px
  for the presets (measured in tests/calibrate/test_conic.py against
  sampled, distorted outlines).

:func:`microcal.camera.projection.project_state` evaluates this model (and
its analytic Jacobian) when given radii; ``calibrate(..., conic=True)``
uses it.  This module gives the stand-alone functions: the predicted
centre, the bias against the projected centre, and a sampled-outline
reference.
"""

from __future__ import annotations

import numpy as np

from microcal.camera.params import CameraState
from microcal.camera.projection import project_state

__all__ = ["ellipse_centre_px", "centre_bias_px", "sampled_outline_centre_px"]


def ellipse_centre_px(state: CameraState, img, X, rho) -> np.ndarray:
    """Image centre (px) of each marker's projected circle outline.

    Parameters
    ----------
    state : CameraState
    img : (n,) int
    X : (n, 3) ndarray
        Circle centres (mm), circles in planes ``Z = const``.
    rho : (n,) ndarray
        Circle radii (mm).
    """
    return project_state(state, img, np.asarray(X, float), np.asarray(rho, float))


def centre_bias_px(state: CameraState, img, X, rho) -> np.ndarray:
    """Outline centre minus projected centre (px), per marker: the bias the
    conic model removes."""
    X = np.asarray(X, float)
    return ellipse_centre_px(state, img, X, rho) - project_state(state, img, X)


def sampled_outline_centre_px(state: CameraState, j: int, X, rho, n: int = 720) -> np.ndarray:
    """Reference: project ``n`` boundary points of each circle (with
    distortion) and take the centre of the least-squares ellipse through
    them (direct conic fit).

    Returns
    -------
    (m, 2) ndarray
    """
    X = np.atleast_2d(np.asarray(X, float))
    rho = np.broadcast_to(np.asarray(rho, float), (len(X),))
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    out = np.empty((len(X), 2))
    for i, (x0, r) in enumerate(zip(X, rho)):
        P = x0[None] + r * np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], 1)
        uv = project_state(state, np.full(n, j), P)
        c = uv.mean(0)
        u, v = (uv - c).T
        A = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], 1)
        _, _, Vt = np.linalg.svd(A, full_matrices=False)
        a, b, cc, d, e, _ = Vt[-1]
        M = np.array([[2 * a, b], [b, 2 * cc]])
        out[i] = c + np.linalg.solve(M, [-d, -e])
    return out
