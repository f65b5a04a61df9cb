"""The normalisation, undistortion and linear multi-view triangulation
primitives of calibrated pinhole cameras (DLT on undistorted, normalised
observations, N views per point), on the one distortion kernel of
:mod:`microcal.camera.distortion`."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.camera.distortion import Distortion, brown_polynomial
from microcal.camera.projection import project_state
from microcal.errors import ConvergenceError, InputError

__all__ = ["distort_normalised", "undistort_normalised", "normalise_pixels", "pixels_from_normalised",
           "triangulate", "triangulate_state", "remove_outline_bias"]


def _lens(k, t) -> Distortion:
    """The OpenCV-convention :class:`Distortion` of solver coefficients."""
    k = np.asarray(k, float).ravel()
    p = (np.asarray(t, float).ravel().tolist() + [0.0, 0.0])[:2]
    return Distortion(k=tuple(k[:4]), t=tuple(p), convention="opencv")


def distort_normalised(xy: np.ndarray, k, t) -> np.ndarray:
    """OpenCV forward distortion of normalised ideal points (k1..k4, p1, p2),
    :func:`~microcal.camera.distortion.brown_polynomial`."""
    p1, p2 = (np.asarray(t, float).ravel().tolist() + [0.0, 0.0])[:2]
    return brown_polynomial(xy, k, p1, p2)


def undistort_normalised(xy_obs: np.ndarray, k, t, *, tol: float = 1e-14,
                         max_iter: int = 60, on_fail: str = "nan") -> np.ndarray:
    """Invert :func:`distort_normalised` (:meth:`Distortion.undistort`).

    Parameters
    ----------
    xy_obs : (n, 2) ndarray
        Observed (distorted) normalised coordinates; NaN rows stay NaN.
    on_fail : {"nan", "raise"}
        Rows that do not converge become NaN, or raise ConvergenceError.
    """
    xy_obs = np.asarray(xy_obs, float)
    lens = _lens(k, t)
    if lens.is_identity:
        return xy_obs.copy()
    ok = np.all(np.isfinite(xy_obs), -1)
    out = np.full_like(xy_obs, np.nan)
    if ok.any():
        out[ok] = lens.undistort(xy_obs[ok], on_fail=on_fail, tol=tol, max_iter=max_iter)
    return out


def normalise_pixels(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel -> normalised (distorted) coordinates, skew removed, (n, 2)."""
    uv = np.asarray(uv, float)
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - s * y) / fx
    return np.stack([x, y], 1)


def pixels_from_normalised(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalise_pixels`: normalised -> pixel, (n, 2)."""
    xy = np.asarray(xy, float)
    return np.stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2],
                     K[1, 1] * xy[:, 1] + K[1, 2]], 1)


def triangulate(Rs: np.ndarray, Cs: np.ndarray, img: np.ndarray, pt: np.ndarray,
                xy_ideal: np.ndarray, n_points: int):
    """Linear N-view triangulation from ideal normalised observations.

    Parameters
    ----------
    Rs : (M, 3, 3) ndarray
        ``R_cam_world`` per camera.
    Cs : (M, 3) ndarray
        Projection centres (world mm).
    img, pt : (n,) int
        Camera and point index of each observation.
    xy_ideal : (n, 2) ndarray
        Undistorted normalised coordinates (NaN rows are skipped).
    n_points : int

    Returns
    -------
    X : (n_points, 3) ndarray
        NaN for points seen in fewer than two views.
    n_views : (n_points,) int
    """
    Rs = np.asarray(Rs, float).reshape(-1, 3, 3)
    Cs = np.asarray(Cs, float).reshape(-1, 3)
    img = np.asarray(img, int)
    pt = np.asarray(pt, int)
    xy = np.asarray(xy_ideal, float)
    if not (len(img) == len(pt) == len(xy)):
        raise InputError("triangulate: img, pt and xy differ in length")
    ok = np.all(np.isfinite(xy), 1)
    img, pt, xy = img[ok], pt[ok], xy[ok]
    # centre the world on the cameras for conditioning
    c0 = Cs.mean(0)
    P = np.concatenate([Rs, -np.einsum("mij,mj->mi", Rs, Cs - c0)[:, :, None]], 2)  # (M,3,4)
    Pi = P[img]
    r1 = xy[:, 0:1] * Pi[:, 2] - Pi[:, 0]
    r2 = xy[:, 1:2] * Pi[:, 2] - Pi[:, 1]
    A = np.zeros((n_points, 4, 4))
    np.add.at(A, pt, r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :])
    nview = np.bincount(pt, minlength=n_points)
    X = np.full((n_points, 3), np.nan)
    good = nview >= 2
    if np.any(good):
        w, V = np.linalg.eigh(A[good])
        h = V[:, :, 0]
        X[good] = h[:, :3] / h[:, 3:4] + c0
    return X, nview


def triangulate_state(state, img, pt, uv, n_points: int, rho=None, iterations: int = 3):
    """Triangulate from pixel observations with the cameras of a
    :class:`microcal.camera.params.CameraState` (distortion removed first).

    ``rho`` (per point, mm; 0 = plain point): the observations are the
    centres of circles' image outlines (the conic model of
    :mod:`microcal.calibrate.conic`), not projected centres.  Their bias
    (outline centre minus projected centre, up to 0.06 px under the 10 mm
    lens) is then predicted at the current points and removed, and the
    points triangulated again, ``iterations`` times (the bias changes by
    ~1e-4 px per um of point motion, so two rounds settle it)."""
    Rs = Rotation.from_rotvec(np.asarray(state.rvecs).reshape(-1, 3)).as_matrix().reshape(-1, 3, 3)

    def tri(u):
        xy = undistort_normalised(normalise_pixels(u, state.K), state.k, state.t)
        return triangulate(Rs, state.C, img, pt, xy, n_points)

    return remove_outline_bias(tri, lambda i, P, r: project_state(state, i, P, r),
                               img, pt, uv, rho, iterations)


def remove_outline_bias(tri, project, img, pt, uv, rho, iterations: int = 3):
    """``X = tri(uv)``, then ``iterations`` rounds of: predict each outline
    centre's bias ``project(img, X, rho) - project(img, X, None)`` at the
    current points, subtract it from ``uv``, triangulate again.  ``rho``
    None or all 0: the plain triangulation."""
    uv = np.asarray(uv, float)
    X, nview = tri(uv)
    if rho is None or not np.any(np.asarray(rho) > 0):
        return X, nview
    rho = np.asarray(rho, float)
    img = np.asarray(img, int)
    pt = np.asarray(pt, int)
    for _ in range(int(iterations)):
        ok = np.all(np.isfinite(X[pt]), 1) & (rho[pt] > 0)
        if not ok.any():
            break
        bias = np.zeros_like(uv)
        bias[ok] = project(img[ok], X[pt[ok]], rho[pt[ok]]) - project(img[ok], X[pt[ok]], None)
        X, nview = tri(uv - bias)
    return X, nview
