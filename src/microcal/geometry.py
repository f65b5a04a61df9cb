"""Rotations, rigid and similarity transforms, and homogeneous helpers.

Conventions are in docs/conventions.md: points are float64 arrays with the
coordinate last; rotations act on column vectors, ``b = R @ a``.

Examples
--------
>>> import numpy as np
>>> R = rodrigues([0.0, 0.0, np.pi / 2])
>>> np.round(R @ [1.0, 0.0, 0.0], 12)
array([0., 1., 0.])
>>> as_points([[1, 2]], 3, "X")
Traceback (most recent call last):
...
microcal.errors.InputError: X: expected an array of shape (N, 3), got shape (1, 2)
"""

from __future__ import annotations

import numpy as np

from microcal.errors import DegenerateGeometryError, InputError

__all__ = [
    "as_points",
    "skew",
    "rodrigues",
    "rodrigues_inverse",
    "euler_to_matrix",
    "matrix_to_euler",
    "rotation_between",
    "kabsch",
    "umeyama",
    "to_homogeneous",
    "from_homogeneous",
    "is_rotation",
    "hartley_normalise",
    "robust_lstsq",
]


def as_points(a, dim: int, name: str, *, allow_nan: bool = False) -> np.ndarray:
    """Validate and return ``a`` as a float64 ``(N, dim)`` array.

    Parameters
    ----------
    a : array_like
        The points. A single point of shape ``(dim,)`` becomes ``(1, dim)``.
    dim : int
        2 for image points, 3 for world points.
    name : str
        The argument's name, used in the error message.
    allow_nan : bool
        Whether NaN rows are accepted (batch use).

    Raises
    ------
    InputError
        If the shape is wrong or values are not finite.
    """
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected numbers of shape (N, {dim}), got {type(a).__name__}") from exc
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise InputError(f"{name}: expected an array of shape (N, {dim}), got shape {arr.shape}")
    if not allow_nan and not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return arr


def skew(v) -> np.ndarray:
    """Cross-product matrix ``[v]_x`` with ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues(rvec) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis times angle in radians).

    Exact to machine precision for tiny angles (series expansion below 1e-8).
    """
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta2 = float(r @ r)
    K = skew(r)
    if theta2 < 1e-16:
        return np.eye(3) + K + 0.5 * (K @ K)
    theta = np.sqrt(theta2)
    a = np.sin(theta) / theta
    b = (1.0 - np.cos(theta)) / theta2
    return np.eye(3) + a * K + b * (K @ K)


def rodrigues_inverse(R) -> np.ndarray:
    """Rotation vector of a rotation matrix (angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    cos_t = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_t)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w * (1.0 + theta**2 / 6.0)
    if np.pi - theta < 1e-4:
        # near pi: axis from the symmetric part
        B = (R + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        i = int(np.argmax(axis))
        axis = B[:, i] / np.sqrt(B[i, i])
        if axis @ w < 0:
            axis = -axis
        return axis * theta
    return w * (theta / (2.0 * np.sin(theta)))


def _axis_matrix(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    raise InputError(f"convention: unknown axis {axis!r}; use letters x, y, z")


def _check_convention(convention: str) -> str:
    conv = str(convention).lower()
    if len(conv) != 3 or any(c not in "xyz" for c in conv) or conv[0] == conv[1] or conv[1] == conv[2]:
        raise InputError(
            f"convention: expected three axis letters such as 'xyz' or 'zyx' (no axis twice in a row), got {convention!r}"
        )
    return conv


def euler_to_matrix(angles, convention: str = "xyz") -> np.ndarray:
    """Rotation from three angles (radians) about fixed axes applied in order.

    ``convention="xyz"`` rotates first about x by ``angles[0]``, then about y
    by ``angles[1]``, then about z by ``angles[2]``:
    ``R = Rz(a2) @ Ry(a1) @ Rx(a0)``. This is Q's ``R(omega, phi, kappa)``
    with ``angles = (omega, phi, kappa)``. Any other order of fixed axes is
    named the same way (``"zyx"``: ``R = Rx(a2) Ry(a1) Rz(a0)``; ``"zxz"``:
    proper Euler angles about fixed axes).
    """
    conv = _check_convention(convention)
    a = np.asarray(angles, dtype=np.float64).reshape(3)
    R = np.eye(3)
    for axis, ang in zip(conv, a):
        R = _axis_matrix(axis, ang) @ R
    return R


def matrix_to_euler(R, convention: str = "xyz") -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` (Tait–Bryan conventions only).

    Returns angles with the middle one in [-pi/2, pi/2]. At gimbal lock the
    first angle is set to zero.
    """
    conv = _check_convention(convention)
    if len(set(conv)) != 3:
        raise InputError(f"convention: matrix_to_euler supports Tait-Bryan orders (three different axes), got {convention!r}")
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    # R = A2(c) A1(b) A0(a) with fixed axes i0, i1, i2; write via intrinsic decomposition.
    i0, i1, i2 = ("xyz".index(c) for c in conv)
    # parity of the permutation
    sign = 1.0 if (i0, i1, i2) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    # For R = Rk(c) Rj(b) Ri(a) (extrinsic i, j, k): R[k, i] = -sign*sin(b)
    sb = -sign * R[i2, i0]
    sb = np.clip(sb, -1.0, 1.0)
    b = np.arcsin(sb)
    if abs(sb) < 1.0 - 1e-12:
        a = np.arctan2(sign * R[i2, i1], R[i2, i2])
        c = np.arctan2(sign * R[i1, i0], R[i0, i0])
    else:  # gimbal lock
        a = 0.0
        c = np.arctan2(-sign * R[i0, i1], R[i1, i1])
    return np.array([a, b, c])


def is_rotation(R, tol: float = 1e-9) -> bool:
    """True when ``R`` is orthonormal with determinant +1 within ``tol``."""
    R = np.asarray(R, dtype=np.float64)
    return R.shape == (3, 3) and np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol


def _proper_rotation(H: np.ndarray) -> np.ndarray:
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    return Vt.T @ D @ U.T


def rotation_between(a, b, weights=None) -> np.ndarray:
    """Least-squares rotation ``R`` with ``b_i ~ R a_i`` (Kabsch on vectors).

    Parameters
    ----------
    a, b : (N, 3) array_like
        Vector pairs (not centred: these are directions or relative vectors).
    weights : (N,) array_like, optional

    Raises
    ------
    DegenerateGeometryError
        Fewer than two non-parallel vectors.
    """
    A, B = _point_pairs(a, b, "a", "b")
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=np.float64)
    H = (A * w[:, None]).T @ B
    if np.linalg.matrix_rank(H, tol=1e-12 * max(1.0, np.abs(H).max())) < 2:
        raise DegenerateGeometryError("rotation_between: the vectors span fewer than two directions; need two non-parallel vectors")
    return _proper_rotation(H)


def _point_pairs(a, b, na: str, nb: str) -> tuple[np.ndarray, np.ndarray]:
    """Two (N, 3) point sets of the same shape (InputError naming them)."""
    A = as_points(a, 3, na)
    B = as_points(b, 3, nb)
    if A.shape != B.shape:
        raise InputError(f"{na} and {nb}: shapes differ, {A.shape} vs {B.shape}")
    return A, B


def kabsch(A, B, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Rigid alignment ``B_i ~ R A_i + t`` in the least-squares sense.

    Returns
    -------
    R : (3, 3) ndarray
    t : (3,) ndarray
    """
    s, R, t = umeyama(A, B, with_scale=False, weights=weights)
    return R, t


def umeyama(A, B, with_scale: bool = True, weights=None) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity alignment ``B_i ~ s R A_i + t`` (Umeyama 1991).

    Raises
    ------
    DegenerateGeometryError
        Fewer than three non-collinear points.
    """
    A, B = _point_pairs(A, B, "A", "B")
    if len(A) < 3:
        raise DegenerateGeometryError(f"alignment needs at least 3 points, got {len(A)}")
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ma = w @ A
    mb = w @ B
    Ac = A - ma
    Bc = B - mb
    H = (Ac * w[:, None]).T @ Bc
    sv = np.linalg.svd(H, compute_uv=False)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        raise DegenerateGeometryError("alignment: the points are collinear; need three non-collinear points")
    R = _proper_rotation(H)
    if with_scale:
        var_a = float(w @ np.sum(Ac**2, axis=1))
        s = float(np.trace(R @ H)) / var_a
    else:
        s = 1.0
    t = mb - s * R @ ma
    return s, R, t


def to_homogeneous(x) -> np.ndarray:
    """Append a 1 to the last axis."""
    x = np.asarray(x, dtype=np.float64)
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def from_homogeneous(x) -> np.ndarray:
    """Divide by the last coordinate and drop it."""
    x = np.asarray(x, dtype=np.float64)
    return x[..., :-1] / x[..., -1:]


def _normaliser(x: np.ndarray) -> np.ndarray:
    """Hartley's similarity: centroid to the origin, mean distance sqrt(dim)."""
    d = x.shape[1]
    c = x.mean(0)
    s = np.sqrt(d) / max(np.mean(np.linalg.norm(x - c, axis=1)), 1e-300)
    T = np.eye(d + 1)
    T[:d, :d] *= s
    T[:d, d] = -s * c
    return T


def hartley_normalise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hartley normalisation of (N, d) points: the similarity ``T`` and the
    normalised points in homogeneous form (N, d + 1), ``(T @ [x, 1]^T)^T``."""
    T = _normaliser(x)
    return T, (T @ np.c_[x, np.ones(len(x))].T).T


def robust_lstsq(A, z, *, weights=None, rounds: int = 3, k: float = 3.0, min_points: int = 1, start=None,
                 floor: float = 1e-7) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares ``A coef ~ z`` with rejection: ``rounds`` times, fit
    the kept rows (weighted by ``weights`` when given), then keep the rows
    whose residual is within ``k`` robust sigmas (1.4826 x the kept rows'
    median absolute residual, plus ``floor``).  Stops early when fewer than
    ``min_points`` rows are kept.

    Returns ``(coef, keep, sigma)``: the last fit, the rows its rejection
    kept and its sigma (``start`` or zeros, all rows and inf when no round
    ran).

    >>> x = np.arange(20.0)
    >>> z = 2.0 + 0.5 * x + 0.01 * np.cos(3 * x)
    >>> z[7] += 5.0
    >>> coef, keep, _ = robust_lstsq(np.c_[np.ones(20), x], z)
    >>> np.round(coef, 2), np.flatnonzero(~keep).tolist()
    (array([2. , 0.5]), [7])
    """
    A = np.asarray(A, float)
    z = np.asarray(z, float)
    keep = np.ones(len(z), bool)
    coef = np.zeros(A.shape[1]) if start is None else np.asarray(start, float)
    s = float("inf")
    for _ in range(rounds):
        if keep.sum() < min_points:
            break
        if weights is None:
            coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        else:
            sw = np.sqrt(np.asarray(weights, float)[keep])
            coef, *_ = np.linalg.lstsq(A[keep] * sw[:, None], z[keep] * sw, rcond=None)
        r = z - A @ coef
        s = 1.4826 * float(np.median(np.abs(r[keep]))) + floor
        keep = np.abs(r) < k * s
    return coef, keep, s
