"""Projection of the perspective pinhole model with its analytic Jacobians
(the one place the solvers, the evaluation and the simulator's checks share),
on the distortion kernel of :func:`microcal.camera.distortion.brown_polynomial`.

The camera is the pinhole model of docs/api.md (``x_cam = R (X - C)``,
OpenCV forward distortion on normalised coordinates, ``u = fx xd + s yd +
cx``, ``v = fy yd + cy``).  Optionally each marker is projected as the conic
outline of its circle (radius ``rho`` in the plane ``Z = const`` through the
marker) and the *centre of that ellipse* is compared with the detection
(:mod:`microcal.calibrate.conic` explains the model).  The Jacobian is
derived analytically here (checked against finite differences in
tests/camera/test_projection.py).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.camera.distortion import brown_polynomial
from microcal.camera.params import CameraState

__all__ = ["rotation_and_jr", "project_state"]


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _bmm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched product of tiny matrices (n, i, j) x (n, j, k) by broadcasting."""
    return (A[:, :, :, None] * B[:, None, :, :]).sum(2)


def _bmv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched (n, i, j) x (n, j)."""
    return (A * v[:, None, :]).sum(2)


def _distort(xy: np.ndarray, k: np.ndarray, p1: float, p2: float) -> np.ndarray:
    return brown_polynomial(xy, k, p1, p2)


def _distort_jac(xy: np.ndarray, k: np.ndarray, p1: float, p2: float) -> np.ndarray:
    return brown_polynomial(xy, k, p1, p2, 1)[1]


def _conic_correction(xy0, ap, bp, k, p1, p2) -> np.ndarray:
    """Shift of the distorted disk's area centroid from the distorted ideal
    ellipse centre: ``1/2 H : S + J S grad(log det J)`` with ``S = (a' a'^T +
    b' b'^T) / 4`` (``a', b'``: conjugate semi-diameters of the ideal
    ellipse, normalised); ``H[v, v] = f(m + v) + f(m - v) - 2 f(m)``."""
    f0 = _distort(xy0, k, p1, p2)
    J0 = _distort_jac(xy0, k, p1, p2)
    corr = np.zeros_like(f0)
    for v in (ap, bp):
        corr += 0.125 * (_distort(xy0 + v, k, p1, p2) + _distort(xy0 - v, k, p1, p2) - 2 * f0)
        dp = np.linalg.det(_distort_jac(xy0 + v, k, p1, p2))
        dm = np.linalg.det(_distort_jac(xy0 - v, k, p1, p2))
        dl = 0.5 * (np.log(dp) - np.log(dm))  # v . grad(log det J)
        corr += 0.25 * _bmv(J0, v * dl[:, None])
    return corr


def rotation_and_jr(rvecs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices and right Jacobians of SO(3) for Rodrigues vectors.

    ``R(w + d) v ~ R(w) v - R(w) [v]x Jr(w) d``.

    Parameters
    ----------
    rvecs : (M, 3) ndarray

    Returns
    -------
    R : (M, 3, 3) ndarray
    Jr : (M, 3, 3) ndarray
    """
    rvecs = np.asarray(rvecs, float).reshape(-1, 3)
    R = Rotation.from_rotvec(rvecs).as_matrix().reshape(-1, 3, 3)
    th = np.linalg.norm(rvecs, axis=1)
    W = _skew(rvecs)
    W2 = W @ W
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    Jr = np.eye(3)[None] - a[:, None, None] * W + b[:, None, None] * W2
    return R, Jr


def _conic_correction_block(xy0, ap, bp, k, p1, p2, corr) -> np.ndarray:
    """The conic correction's dependence on the lens coefficients (forward
    differences; its dependence on pose and points is second order)."""
    hstep = 1e-7
    out = np.zeros((xy0.shape[0], 2, 6))
    for i in range(6):
        kk = k.copy()
        q1, q2 = p1, p2
        if i < 4:
            kk[i] += hstep
        elif i == 4:
            q1 += hstep
        else:
            q2 += hstep
        out[:, :, i] = (_conic_correction(xy0, ap, bp, kk, q1, q2) - corr) / hstep
    return out


def project_state(
    state: CameraState,
    img: np.ndarray,
    X: np.ndarray,
    rho: np.ndarray | None = None,
    jac: bool = False,
):
    """Project world points seen by images ``img`` with the cameras of ``state``.

    Parameters
    ----------
    state : CameraState
    img : (n,) int
        Image index of each observation.
    X : (n, 3) ndarray
        World points in mm.
    rho : (n,) ndarray or None
        Circle radius (mm) per observation for the conic model; 0 or None
        gives the projection of the point itself.
    jac : bool
        Also return the Jacobian blocks.

    Returns
    -------
    uv : (n, 2) ndarray
    blocks : dict, only if ``jac``
        ``"intrinsics"`` (n, 2, 5) [fx, fy, cx, cy, s], ``"distortion"``
        (n, 2, 6) [k1..k4, p1, p2], ``"pose"`` (n, 2, 6) [rvec, C],
        ``"points"`` (n, 2, 3).
    """
    img = np.asarray(img, int)
    X = np.asarray(X, float)
    n = X.shape[0]
    Rm, Jr = rotation_and_jr(state.rvecs)
    R = Rm[img]
    d = X - state.C[img]
    c = _bmv(R, d)
    if rho is None:
        rho = np.zeros(n)
    rho = np.asarray(rho, float)
    a = rho[:, None] * R[:, :, 0]
    b = rho[:, None] * R[:, :, 1]
    # centre of the projected circle outline (pole of the line at infinity
    # of the dual conic a a^T + b b^T - c c^T); rho = 0 gives -c c_z
    m = a * a[:, 2:3] + b * b[:, 2:3] - c * c[:, 2:3]
    mz = m[:, 2]
    x = m[:, 0] / mz
    y = m[:, 1] / mz
    k = np.zeros(4)
    k[: state.k.size] = state.k
    p1, p2 = (state.t if state.t.size == 2 else np.zeros(2))
    xy0 = np.stack([x, y], 1)
    res = brown_polynomial(xy0, k, p1, p2, 2 if jac else 0)
    xyd = res[0] if jac else res
    xd, yd = xyd[:, 0], xyd[:, 1]
    conic_dist = bool(np.any(rho)) and (bool(np.any(k)) or bool(p1) or bool(p2))
    if conic_dist:
        # second order of the distortion across the outline (see
        # microcal.calibrate.conic): area centroid of the distorted disk
        cz = c[:, 2:3]
        ap = (a[:, :2] * cz - c[:, :2] * a[:, 2:3]) / cz**2
        bp = (b[:, :2] * cz - c[:, :2] * b[:, 2:3]) / cz**2
        corr = _conic_correction(xy0, ap, bp, k, p1, p2)
        xd = xd + corr[:, 0]
        yd = yd + corr[:, 1]
    fx, fy, cx, cy, s = state.intrinsics
    uv = np.stack([fx * xd + s * yd + cx, fy * yd + cy], -1)
    if not jac:
        return uv
    Dxy, Jdd = res[1], res[2]  # d(xd, yd)/d(x, y) and /d(k1..k4, p1, p2)
    Jint = np.zeros((n, 2, 5))
    Jint[:, 0, 0] = xd
    Jint[:, 1, 1] = yd
    Jint[:, 0, 2] = 1
    Jint[:, 1, 3] = 1
    Jint[:, 0, 4] = yd
    if conic_dist:
        Jdd += _conic_correction_block(xy0, ap, bp, k, p1, p2, corr)
    # A = [[fx, s], [0, fy]]: d uv / d (xd, yd); all products below are
    # written out elementwise (tiny matrices: einsum/matmul are slow here)
    Jdist = np.empty_like(Jdd)
    Jdist[:, 0] = fx * Jdd[:, 0] + s * Jdd[:, 1]
    Jdist[:, 1] = fy * Jdd[:, 1]
    AD = np.empty((n, 2, 2))
    AD[:, 0] = fx * Dxy[:, 0] + s * Dxy[:, 1]
    AD[:, 1] = fy * Dxy[:, 1]
    G = np.empty((n, 2, 3))  # d uv / d m
    G[:, :, 0] = AD[:, :, 0] / mz[:, None]
    G[:, :, 1] = AD[:, :, 1] / mz[:, None]
    G[:, :, 2] = -(AD[:, :, 0] * x[:, None] + AD[:, :, 1] * y[:, None]) / mz[:, None]
    dm_dX = -(c[:, 2, None, None] * R + c[:, :, None] * R[:, 2:3, :])
    Jpts = _bmm(G, dm_dX)  # = (G dm/dc) R
    JrI = Jr[img]
    if not np.any(rho):
        # d uv/dw = (G dm/dc) (-R [d]x Jr) = -(Jpts [d]x) Jr, rows v [d]x = (v x d)
        Jw = -_bmm(np.cross(Jpts, d[:, None, :]), JrI)
    else:
        # d c / d w = -R [d]x Jr ; columns k: -R (d x Jr[:, k])
        dc_dw = np.empty((n, 3, 3))
        for kcol in range(3):
            dc_dw[:, :, kcol] = -_bmv(R, np.cross(d, JrI[:, :, kcol]))
        # dm = dm/dc dc + dm/da da + dm/db db with
        # dm/dc V = -(c_z V + c V[2]), dm/da V = a_z V + a V[2]
        dm_dw = -(c[:, 2, None, None] * dc_dw + c[:, :, None] * dc_dw[:, 2:3, :])
        # per image: -R [e]x Jr for e = e1, e2, times rho
        e1 = np.array([1.0, 0.0, 0.0])
        e2 = np.array([0.0, 1.0, 0.0])
        Ra = -Rm @ _skew(e1)[None] @ Jr
        Rb = -Rm @ _skew(e2)[None] @ Jr
        da_dw = rho[:, None, None] * Ra[img]
        db_dw = rho[:, None, None] * Rb[img]
        dm_dw += a[:, 2, None, None] * da_dw + a[:, :, None] * da_dw[:, 2:3, :]
        dm_dw += b[:, 2, None, None] * db_dw + b[:, :, None] * db_dw[:, 2:3, :]
        Jw = _bmm(G, dm_dw)
    Jpose = np.concatenate([Jw, -Jpts], axis=2)
    return uv, {"intrinsics": Jint, "distortion": Jdist, "pose": Jpose, "points": Jpts}
