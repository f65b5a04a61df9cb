"""Direct linear transformation (H Eq. 17) with Hartley normalisation and the
decomposition of the projection matrix P into K, R and C (H Eq. 2).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from microcal.errors import DegenerateGeometryError, InputError
from microcal.geometry import hartley_normalise

__all__ = ["dlt", "decompose_projection", "check_geometry", "homography"]

_PLANAR_TOL = 1e-4


def _as(a, dim, name):
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != dim:
        raise InputError(f"{name}: expected an (N, {dim}) array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or inf")
    return a


def check_geometry(xyz: np.ndarray, *, need_3d: bool = True, min_points: int = 6,
                   what: str = "points") -> None:
    """Raise DegenerateGeometryError when points cannot fix a projection.

    Parameters
    ----------
    xyz : (N, 3) ndarray
    need_3d : bool
        Also reject planar sets (a DLT needs non-coplanar points).
    min_points : int
    what : str
        Name used in the message (e.g. the image path).
    """
    n = xyz.shape[0]
    if n < min_points:
        raise DegenerateGeometryError(
            f"{what}: too few points ({n}; a DLT needs at least {min_points})"
        )
    sv = np.linalg.svd(xyz - xyz.mean(0), compute_uv=False)
    if sv[0] <= 0 or sv[1] / sv[0] < _PLANAR_TOL:
        raise DegenerateGeometryError(f"{what}: the {n} points are collinear")
    if need_3d and sv[2] / sv[0] < _PLANAR_TOL:
        raise DegenerateGeometryError(
            f"{what}: the {n} points are planar; a 3D DLT needs points off one plane "
            "(use a planar method: mc with homography start, zhang or sc2d)"
        )


def dlt(uv, xyz, *, what: str = "points") -> np.ndarray:
    """Projection matrix from 2D-3D correspondences by the normalised DLT.

    Solves ``A p = 0`` (H Eq. 17, the two independent rows per point with
    ``w = 1``) by SVD after Hartley normalisation of both point sets.

    Parameters
    ----------
    uv : (N, 2) array
        Image points (px), ideally with distortion removed.
    xyz : (N, 3) array
        World points (mm), not all on one plane.
    what : str
        Name of the data for error messages.

    Returns
    -------
    P : (3, 4) ndarray
        Scaled so that ``||P[2, :3]|| = 1`` and points lie in front
        (positive depth).

    Raises
    ------
    DegenerateGeometryError
        Too few (< 6), collinear or planar points.

    Examples
    --------
    >>> import numpy as np
    >>> dlt(np.zeros((4, 2)), np.zeros((4, 3)))
    Traceback (most recent call last):
    ...
    microcal.errors.DegenerateGeometryError: points: too few points (4; a DLT needs at least 6)
    """
    uv = _as(uv, 2, "uv")
    xyz = _as(xyz, 3, "xyz")
    if uv.shape[0] != xyz.shape[0]:
        raise InputError(f"uv, xyz: different lengths {uv.shape[0]} and {xyz.shape[0]}")
    check_geometry(xyz, what=what)
    su = np.linalg.svd(uv - uv.mean(0), compute_uv=False)
    if su[1] / su[0] < _PLANAR_TOL:
        raise DegenerateGeometryError(f"{what}: the image points are collinear")
    T, x = hartley_normalise(uv)
    U, X = hartley_normalise(xyz)
    n = len(uv)
    A = np.zeros((2 * n, 12))
    z = np.zeros((n, 4))
    u, v, w = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    A[0::2] = np.hstack([z, -w * X, v * X])
    A[1::2] = np.hstack([w * X, z, -u * X])
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    if s[-2] <= 1e-12 * s[0]:
        raise DegenerateGeometryError(f"{what}: the DLT system has a rank deficiency")
    Pn = Vt[-1].reshape(3, 4)
    P = np.linalg.inv(T) @ Pn @ U
    P = P / np.linalg.norm(P[2, :3])
    depth = (P @ np.c_[xyz, np.ones(n)].T)[2]
    if np.median(depth) < 0:
        P = -P
    return P


def decompose_projection(P) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split ``P = K R [I | -C]`` (H Eq. 2) by RQ decomposition.

    Returns
    -------
    K : (3, 3) ndarray
        Upper triangular, positive diagonal, ``K[2, 2] = 1``.
    R : (3, 3) ndarray
        Proper rotation ``R_cam_world``.
    C : (3,) ndarray
        Projection centre (world mm).
    """
    P = np.asarray(P, float)
    if P.shape != (3, 4) or not np.all(np.isfinite(P)):
        raise InputError(f"P: expected a finite (3, 4) matrix, got shape {P.shape}")
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-300:
        raise DegenerateGeometryError("P: the left 3x3 block is singular (camera at infinity)")
    if np.linalg.det(M) < 0:
        P = -P
        M = -M
    C = -np.linalg.solve(M, P[:, 3])
    K, R = scipy.linalg.rq(M)
    D = np.diag(np.sign(np.diag(K)))
    K = K @ D
    R = D @ R
    if np.linalg.det(R) < 0:  # cannot happen with det(M) > 0 and K > 0
        R = -R
        K = -K
    K = K / K[2, 2]
    return K, R, C


def homography(xy, uv) -> np.ndarray:
    """Normalised-DLT homography ``uv ~ H [x, y, 1]`` of a planar target.

    Raises
    ------
    DegenerateGeometryError
        Fewer than 4 points or collinear points.
    """
    xy = _as(xy, 2, "xy")
    uv = _as(uv, 2, "uv")
    if len(xy) < 4:
        raise DegenerateGeometryError(f"homography: too few points ({len(xy)}; need 4)")
    sv = np.linalg.svd(xy - xy.mean(0), compute_uv=False)
    if sv[1] / sv[0] < _PLANAR_TOL:
        raise DegenerateGeometryError("homography: the target points are collinear")
    T1, a = hartley_normalise(xy)
    T2, b = hartley_normalise(uv)
    n = len(xy)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:3] = a
    A[0::2, 6:9] = -b[:, 0:1] * a
    A[1::2, 3:6] = a
    A[1::2, 6:9] = -b[:, 1:2] * a
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    H = np.linalg.inv(T2) @ Vt[-1].reshape(3, 3) @ T1
    return H / H[2, 2]
