"""The numeric steps of the telecentric calibration with ball objects (Q Sec. III): DOF, autofocus, conic, intrinsics, offset matrix, two-ball rotation, image Jacobians and the active-motion baseline (their order on a dataset: :func:`microcal.pipeline.telecentric.calibrate_system`).

Units follow Q: um in the object space, px in the image, intrinsics and
Jacobians in px/um (see :mod:`microcal.camera.telecentric`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from microcal.camera.telecentric import ESW_THRESHOLD_PX, TelecentricCamera
from microcal.detect.ball import _roi, edge_points, edge_spread_width, segment_balls  # noqa: F401 (_roi: re-exported)
from microcal.errors import CalibrationError, DegenerateGeometryError, DetectionError, InputError
from microcal.geometry import euler_to_matrix, matrix_to_euler, rotation_between

__all__ = [
    "intrinsics_from_conic",
    "DOFResult",
    "dof_from_sweep",
    "AutofocusResult",
    "autofocus",
    "two_ball_centre",
    "OffsetResult",
    "offset_matrix",
    "two_ball_vector",
    "RotationResult",
    "rotation_between_cameras",
    "image_jacobians",
    "active_motion_jacobian",
    "TelecentricSystem",
    "TwoBallWarning",
]


class TwoBallWarning(UserWarning):
    """A two-ball vector whose depth sign cannot be trusted (|dz| below the DOF)."""


# ----------------------------------------------------------------------
# intrinsics from a ball's conic (Q Eq. 16; the conic fit itself, Q Eq. 14,
# is detection: microcal.detect.ball.fit_conic)


def intrinsics_from_conic(conic, ball_radius, *, name: str | None = None) -> tuple[float, float, float]:
    """Intrinsics ``(alpha, beta, gamma)`` of a telecentric camera from a ball's ellipse (Q Eq. 16).

    Parameters
    ----------
    conic : (6,) array_like
        ``(A, B, C, D, E, F)`` of ``A u^2 + B uv + C v^2 + D u + E v + F = 0``.
    ball_radius : float
        The ball's radius; the result is in pixels per unit of it.
    name : str, optional
        Image name for error messages.

    Returns
    -------
    alpha, beta, gamma : float

    Raises
    ------
    CalibrationError
        The conic is not an ellipse (``B^2 - 4AC >= 0``) or is imaginary.

    Examples
    --------
    A circle of radius 100 px seen of a ball of radius 200 um:

    >>> a, b, g = intrinsics_from_conic([1, 0, 1, -200, -100, 100**2 + 50**2 - 100**2], 200.0)
    >>> round(a, 6), round(b, 6), round(g, 6)
    (0.5, 0.5, -0.0)
    >>> intrinsics_from_conic([1, 3, 1, 0, 0, -1], 1.0)
    Traceback (most recent call last):
    ...
    microcal.errors.CalibrationError: conic: not an ellipse (B^2 - 4AC = 5 >= 0)
    """
    where = name or "conic"
    c = np.asarray(conic, dtype=np.float64).reshape(-1)
    if c.shape != (6,) or not np.all(np.isfinite(c)):
        raise InputError(f"{where}: expected six finite conic coefficients (A, B, C, D, E, F), got {conic!r}")
    r = float(ball_radius)
    if not r > 0:
        raise InputError(f"ball_radius: expected a positive radius, got {ball_radius!r}")
    if c[0] < 0:
        c = -c
    A, B, C, D, E, F = c
    disc = B * B - 4 * A * C
    if disc >= 0:
        raise CalibrationError(f"{where}: not an ellipse (B^2 - 4AC = {disc:.6g} >= 0)")
    rad = (C * D * D + A * E * E - B * D * E) / (4 * A * A * C - A * B * B) - F / A
    if not rad > 0:
        raise CalibrationError(f"{where}: imaginary ellipse (no real points; radicand {rad:.6g})")
    alpha = math.sqrt(rad) / r
    beta = alpha * math.sqrt(4 * A * A / (4 * A * C - B * B))
    gamma = -B * beta / (2 * A)
    return float(alpha), float(beta), float(gamma)


# ----------------------------------------------------------------------
# DOF (Q Sec. III.A) and autofocus


@dataclass
class DOFResult:
    """DOF from a focus sweep.

    ``dof_um``: Q's figure, the number of sweep positions with
    ``ESW <= threshold`` times the step.  ``dof_fit_um`` and
    ``best_focus_um``: from the model ``ESW(l) = 4 sqrt(s0^2 + c^2 (l - l0)^2)``
    fitted to the curve (beyond Q), finer than the step.
    """

    focus_um: np.ndarray
    esw_px: np.ndarray
    threshold_px: float
    dof_um: float
    dof_fit_um: float
    best_focus_um: float
    esw_min_px: float
    slope_px_per_um: float
    near_um: float
    far_um: float
    fit_rms_px: float

    def to_dict(self) -> dict:
        return {
            "focus_um": self.focus_um.tolist(),
            "esw_px": self.esw_px.tolist(),
            "threshold_px": self.threshold_px,
            "dof_um": self.dof_um,
            "dof_fit_um": self.dof_fit_um,
            "best_focus_um": self.best_focus_um,
            "esw_min_px": self.esw_min_px,
            "slope_px_per_um": self.slope_px_per_um,
            "near_um": self.near_um,
            "far_um": self.far_um,
            "fit_rms_px": self.fit_rms_px,
        }


def _fit_esw_model(l, e, threshold_px):
    l = np.asarray(l, float)
    e = np.asarray(e, float)
    ok = np.isfinite(e)
    if ok.sum() < 3:
        raise CalibrationError("focus sweep: fewer than 3 images with a measurable ESW")
    i0 = np.nanargmin(np.where(ok, e, np.nan))
    use = ok & (e <= 2.5 * threshold_px)
    if use.sum() < 3:
        use = ok
    ll, ee = l[use], e[use]
    # ESW^2 / 16 = s0^2 + c^2 (l - l0)^2  is quadratic in l: linear start
    P = np.polyfit(ll, ee**2 / 16.0, 2)
    if P[0] > 0:
        l0 = -P[1] / (2 * P[0])
        c = math.sqrt(P[0])
        s0sq = P[2] - P[0] * l0 * l0
        s0 = math.sqrt(max(s0sq, 0.01))
    else:
        l0, c, s0 = float(l[i0]), 0.01, max(float(e[i0]) / 4, 0.1)

    def res(p):
        return 4.0 * np.sqrt(p[0] ** 2 + (p[1] * (ll - p[2])) ** 2) - ee

    sol = least_squares(res, [s0, c, l0], method="lm")
    s0, c, l0 = abs(sol.x[0]), abs(sol.x[1]), sol.x[2]
    return s0, c, l0, float(np.sqrt(np.mean(sol.fun**2)))


def dof_from_sweep(focus_um, esw_px, threshold_px: float = ESW_THRESHOLD_PX) -> DOFResult:
    """DOF and best focus from ESW values along a focus sweep (Q Sec. III.A, IV.B).

    Parameters
    ----------
    focus_um : (N,) stage positions (equally spaced for Q's figure)
    esw_px : (N,) ESW at each (NaN where it could not be measured)
    threshold_px : float
        Q's Phi_t, 11.6 px.
    """
    l = np.asarray(focus_um, float)
    e = np.asarray(esw_px, float)
    if l.shape != e.shape or l.ndim != 1 or len(l) < 3:
        raise InputError(f"focus_um, esw_px: expected two equally long 1-D arrays of >= 3 values, got {l.shape}, {e.shape}")
    order = np.argsort(l)
    l, e = l[order], e[order]
    step = float(np.median(np.diff(l)))
    inside = np.isfinite(e) & (e <= threshold_px)
    dof_q = float(inside.sum() * step)
    s0, c, l0, rms = _fit_esw_model(l, e, threshold_px)
    s_t = threshold_px / 4.0
    half = math.sqrt(s_t * s_t - s0 * s0) / c if s_t > s0 else 0.0
    return DOFResult(l, e, float(threshold_px), dof_q, 2 * half, float(l0), 4 * s0, 4 * c, l0 - half, l0 + half, rms)


@dataclass
class AutofocusResult:
    """Best focus found by :func:`autofocus`."""

    best_focus_um: float
    esw_px: float
    n_images: int
    focus_um: np.ndarray
    esw_samples_px: np.ndarray

    def to_dict(self) -> dict:
        return {
            "best_focus_um": self.best_focus_um,
            "esw_px": self.esw_px,
            "n_images": self.n_images,
            "focus_um": self.focus_um.tolist(),
            "esw_samples_px": self.esw_samples_px.tolist(),
        }


def _esw_or_nan(img, name):
    try:
        return edge_spread_width(img, name=name).esw_psf_px
    except DetectionError:
        return float("nan")


def autofocus(
    move_and_grab,
    start_um: float = 0.0,
    *,
    range_um: float = 2000.0,
    coarse_step_um: float = 200.0,
    fine_step_um: float = 12.5,
    esw=None,
    threshold_px: float = ESW_THRESHOLD_PX,
) -> AutofocusResult:
    """Coarse-to-fine search for the focus position of minimum ESW on the ball's outline.

    A coarse scan over ``start_um +- range_um / 2`` at ``coarse_step_um``, then
    scans of +-2 steps around the best position with the step divided by 4
    until it is below ``fine_step_um``; finally the ESW model of
    :func:`dof_from_sweep` fitted to the samples near the minimum gives the
    best focus finer than the last step.

    Parameters
    ----------
    move_and_grab : callable(focus_um) -> image
        Moves the focus stage and returns an image.
    esw : callable(image) -> float, optional
        Sharpness measure (default: :func:`edge_spread_width`'s PSF ESW).
    """
    meas = esw or (lambda img: _esw_or_nan(img, "autofocus image"))
    seen: dict[float, float] = {}

    def at(l):
        l = float(round(l, 3))
        if l not in seen:
            seen[l] = float(meas(move_and_grab(l)))
        return seen[l]

    grid = np.arange(start_um - range_um / 2, start_um + range_um / 2 + 1e-9, coarse_step_um)
    vals = np.array([at(l) for l in grid])
    if not np.any(np.isfinite(vals)):
        raise CalibrationError("autofocus: no ball edge measurable anywhere in the search range")
    best = float(grid[np.nanargmin(vals)])
    step = coarse_step_um
    while step > fine_step_um:
        step /= 4.0
        for l in best + step * np.arange(-4, 5):
            at(l)
        ks = np.array(sorted(seen))
        vs = np.array([seen[k] for k in ks])
        best = float(ks[np.nanargmin(vs)])
    ks = np.array(sorted(seen))
    vs = np.array([seen[k] for k in ks])
    near = np.isfinite(vs) & (np.abs(ks - best) <= max(4 * step, 3 * coarse_step_um))
    try:
        s0, c, l0, _ = _fit_esw_model(ks[near], vs[near], threshold_px)
        if abs(l0 - best) < 4 * step:
            best = float(l0)
    except CalibrationError:
        pass
    return AutofocusResult(best, float(np.nanmin(vs)), len(seen), ks, vs)


# ----------------------------------------------------------------------
# ball centres


def _circle_fit(q):
    """Algebraic (Kasa) then geometric circle fit: centre (2,), radius, residuals."""
    A = np.column_stack([2 * q, np.ones(len(q))])
    b = (q**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c0 = sol[:2]
    r0 = math.sqrt(max(sol[2] + c0 @ c0, 1e-12))

    def res(p):
        return np.linalg.norm(q - p[:2], axis=1) - p[2]

    s = least_squares(res, [c0[0], c0[1], r0], method="lm")
    return s.x[:2], float(s.x[2]), s.fun


def two_ball_centre(
    image,
    K,
    radius_um: float,
    other_radius_um: float,
    *,
    name: str = "image",
    roi_px=(0.0, 0.0),
    sigma0: float = 1.0,
):
    """Image centre of one ball of the two-ball object (the one in focus).

    The outline points of the silhouette (one region: the balls touch) are
    mapped through ``K^-1`` to the orthographic plane, where each ball's
    outline is a circle of its known radius.  Each point votes for a centre
    ``q - r n`` (``n`` its outward normal); the densest vote is the ball's
    centre (the other ball's points spread over a circle of radius
    ``|r1 - r2|``).  Points on that circle, away from the other ball's
    silhouette, are kept and a circle (centre and radius free) is fitted.
    With equal radii the sharper of the two modes is taken.

    Returns
    -------
    centre_px : (2,) ndarray
    info : dict  (n_points, rms_um, radius_um fitted, sigma_px median edge width)
    """
    K = np.asarray(K, float)
    Kinv = np.linalg.inv(K)
    segment_balls(image, name=name, expect="two-ball", sigma0=sigma0)
    pts = edge_points(image, name=name, sigma0=sigma0, offset_px=roi_px, low=0.08, high=0.2)
    q = pts.uv @ Kinv.T
    nq = pts.normal @ K  # covector transform: n_q ~ K^T n_p
    nq /= np.linalg.norm(nq, axis=1, keepdims=True)

    def mode(r):
        cand = q - r * nq
        bin_um = max(r * 0.01, 2.0)
        lo = cand.min(axis=0)
        idx = np.floor((cand - lo) / bin_um).astype(int)
        keys, inv, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
        # sum counts over 3x3 neighbourhoods
        d = {tuple(k): c for k, c in zip(keys, counts)}
        best, bc = None, -1
        for k in keys:
            s = sum(d.get((k[0] + i, k[1] + j), 0) for i in (-1, 0, 1) for j in (-1, 0, 1))
            if s > bc:
                best, bc = k, s
        c = lo + (np.asarray(best) + 0.5) * bin_um
        for _ in range(3):
            near = np.linalg.norm(cand - c, axis=1) < 3 * bin_um
            if near.sum() < 3:
                break
            c = np.median(cand[near], axis=0)
        return c

    def select(c, r, c_other, r_other):
        dist = np.linalg.norm(q - c, axis=1)
        on = np.abs(dist - r) < max(0.01 * r, 6.0 / np.min(np.abs(np.diag(K))))
        if c_other is not None:
            blur_um = 4.0 * np.median(pts.sigma_px) / K[0, 0] + 20.0 / K[0, 0]
            on &= np.linalg.norm(q - c_other, axis=1) > r_other + blur_um
        return on

    r = float(radius_um)
    ro = float(other_radius_um)
    c = mode(r)
    co = mode(ro)
    if abs(r - ro) < 0.05 * max(r, ro):
        # equal radii: two modes; the first found is one of them, find the other away from it
        on1 = select(c, r, None, None)
        rest = ~on1
        cand = (q - r * nq)[rest]
        if len(cand) > 20:
            c2 = np.median(cand, axis=0)
            s1 = np.median(pts.sigma_px[on1]) if on1.any() else np.inf
            on2 = np.abs(np.linalg.norm(q - c2, axis=1) - r) < 0.01 * r
            s2 = np.median(pts.sigma_px[on2]) if on2.any() else np.inf
            if s2 < s1:
                c, co = c2, c
            else:
                co = c2
    # trust the other ball's mode only if its circle is well supported (a strongly
    # defocused ball may give Canny too few points; its mode is then noise)
    tol = max(0.01 * ro, 6.0 / np.min(np.abs(np.diag(K))))
    on_self = select(c, r, None, None)
    sup = (np.abs(np.linalg.norm(q - co, axis=1) - ro) < tol) & ~on_self
    if sup.sum() < 0.1 * 2 * np.pi * ro * float(np.min(np.abs(np.diag(K)))):
        co = None
    on = select(c, r, co, ro)
    if on.sum() < 30:
        raise DetectionError(f"{name}: only {int(on.sum())} outline points found on the ball in focus")
    # edge profiles disturbed by the other ball's blurred shadow: off in contrast or width
    a_med = np.median(pts.contrast[on])
    s_med = np.median(pts.sigma_px[on])
    on &= (np.abs(pts.contrast / a_med - 1) < 0.1) & (pts.sigma_px < 1.3 * s_med)
    if on.sum() < 30:
        raise DetectionError(f"{name}: only {int(on.sum())} clean outline points found on the ball in focus")
    idx = np.nonzero(on)[0]
    for _ in range(2):
        cc, rr, fun = _circle_fit(q[idx])
        s = 1.4826 * np.median(np.abs(fun)) + 1e-12
        idx = idx[np.abs(fun) < 4 * s]
    cc, rr, fun = _circle_fit(q[idx])
    centre_px = K @ cc
    info = {"n_points": int(len(idx)), "rms_um": float(np.sqrt(np.mean(fun**2))), "radius_um": rr, "sigma_px": float(np.median(pts.sigma_px[idx]))}
    return centre_px, info


# ----------------------------------------------------------------------
# offset matrix (Q Eq. 17)


@dataclass
class OffsetResult:
    """Image offset matrix from an offset sweep (Q Eq. 17, Sec. IV.C)."""

    offset: np.ndarray  # (2,) px/um
    constant_px: np.ndarray  # (2,)
    rms_px: np.ndarray  # (2,)
    focus_um: np.ndarray
    centres_px: np.ndarray
    residuals_px: np.ndarray

    def to_dict(self) -> dict:
        return {
            "offset_px_per_um": self.offset.tolist(),
            "constant_px": self.constant_px.tolist(),
            "rms_px": self.rms_px.tolist(),
            "focus_um": self.focus_um.tolist(),
            "centres_px": self.centres_px.tolist(),
            "offsets_px": (self.centres_px - self.centres_px[0]).tolist(),
            "residuals_px": self.residuals_px.tolist(),
        }


def offset_matrix(focus_um, centres_px) -> OffsetResult:
    """``J0 = U L^T (L L^T)^-1`` (Q Eq. 17); the offset matrix is its first column."""
    l = np.asarray(focus_um, float).reshape(-1)
    U = np.asarray(centres_px, float)
    if U.shape != (len(l), 2) or len(l) < 2:
        raise InputError(f"focus_um, centres_px: expected n >= 2 positions and (n, 2) centres, got {l.shape}, {U.shape}")
    if np.ptp(l) <= 0:
        raise DegenerateGeometryError("offset sweep: all focus positions are equal; need at least two")
    Lm = np.vstack([l, np.ones_like(l)])
    J0 = U.T @ Lm.T @ np.linalg.inv(Lm @ Lm.T)
    res = U - (J0 @ Lm).T
    dof = max(len(l) - 2, 1)
    rms = np.sqrt((res**2).sum(axis=0) / dof) if len(l) > 2 else np.zeros(2)
    return OffsetResult(J0[:, 0].copy(), J0[:, 1].copy(), rms, l, U, res)


# ----------------------------------------------------------------------
# two-ball vectors (Q Eqs. 18-19) and the rotation (Q Eqs. 20-22)


def two_ball_vector(p1_px, p2_px, l1_um, l2_um, K, offset, L_b_um, *, dof_um=None, name: str = "two-ball"):
    """3D vector from ball 1's centre to ball 2's in the camera frame (Q Eqs. 18-19).

    ``dp = p2 - p1 - offset (l2 - l1)``; ``(dx, dy) = K^-1 dp``;
    ``|dz| = sqrt(L_b^2 - dx^2 - dy^2)`` with the sign of ``l2 - l1``.
    Warns (:class:`TwoBallWarning`) where ``|dz|`` is below ``dof_um``.

    Returns
    -------
    dP_um : (3,) ndarray
    warning : str or None
    """
    dp = np.asarray(p2_px, float) - np.asarray(p1_px, float) - np.asarray(offset, float) * (float(l2_um) - float(l1_um))
    dxy = np.linalg.solve(np.asarray(K, float), dp)
    rem = L_b_um**2 - dxy @ dxy
    msg = None
    if rem < 0:
        if rem < -((0.01 * L_b_um) ** 2):
            raise CalibrationError(f"{name}: projected ball distance {math.sqrt(dxy @ dxy):.1f} um exceeds L_b = {L_b_um:.1f} um")
        rem = 0.0
    dz = math.sqrt(rem) * (1.0 if l2_um > l1_um else -1.0)
    if dof_um is not None and abs(dz) < dof_um:
        msg = f"{name}: |dz| = {abs(dz):.0f} um is below the DOF ({dof_um:.0f} um); its sign may be wrong"
        warnings.warn(msg, TwoBallWarning, stacklevel=2)
    return np.array([dxy[0], dxy[1], dz]), msg


@dataclass
class RotationResult:
    """Rotation ``R_c2_c1`` between the cameras (Q Eqs. 20-22 and beyond)."""

    R: np.ndarray
    euler_deg: np.ndarray  # omega, phi, kappa; R = Rz(kappa) Ry(phi) Rx(omega)
    E: float  # Q Eq. 21 at R
    R_kabsch: np.ndarray
    R_q: np.ndarray  # LM on Q Eqs. 21-22 from the Kabsch start
    E_q: float
    std_deg: np.ndarray  # 1-sigma of omega, phi, kappa
    angle_std_deg: float  # 1-sigma of the rotation angle (largest axis)
    rms_um: float  # RMS of |R dP1 - dP2|
    n: int
    method: str

    def to_dict(self) -> dict:
        return {
            "R_c2_c1": self.R.tolist(),
            "euler_deg": self.euler_deg.tolist(),
            "convention": "xyz",
            "E": self.E,
            "R_kabsch": self.R_kabsch.tolist(),
            "R_q": self.R_q.tolist(),
            "E_q": self.E_q,
            "std_deg": self.std_deg.tolist(),
            "angle_std_deg": self.angle_std_deg,
            "rms_um": self.rms_um,
            "n_attitudes": self.n,
            "method": self.method,
        }


def _E(R, a, b, L):
    e = np.einsum("ij,nj,ni->n", R, a, b) / (L * L) - 1.0
    return float(np.mean(e * e)), e


def rotation_between_cameras(dP1_um, dP2_um, L_b_um: float, *, method: str = "vector") -> RotationResult:
    """Rotation from camera 1 to camera 2 from n >= 3 two-ball vectors.

    1. Closed form: Kabsch on the vector pairs (beyond Q).
    2. Q's Levenberg-Marquardt on (omega, phi, kappa) minimising
       ``E = mean(((R dP1) . dP2 / L_b^2 - 1)^2)`` (Q Eqs. 21-22), from 1.
    3. (``method="vector"``, the default) LM on the full residual
       ``(R dP1 - dP2) / L_b`` (3n equations), which has a non-degenerate
       Jacobian at the solution (Q's scalar residual is quadratic in the
       angle error there), and the covariance of the angles from it.

    ``method="q"`` returns step 2's rotation.
    """
    a = np.asarray(dP1_um, float)
    b = np.asarray(dP2_um, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"dP1_um, dP2_um: expected two (n, 3) arrays, got {a.shape}, {b.shape}")
    n = len(a)
    if n < 3:
        raise DegenerateGeometryError(f"rotation: need n >= 3 two-ball attitudes (Q Sec. III.D), got {n}")
    if np.linalg.matrix_rank(a, tol=1e-6 * np.abs(a).max()) < 3:
        raise DegenerateGeometryError("rotation: the two-ball vectors are coplanar; use attitudes that span 3D")
    L = float(L_b_um)
    Rk = rotation_between(a, b)
    ang0 = matrix_to_euler(Rk, "xyz")

    def res_q(p):
        return _E(euler_to_matrix(p, "xyz"), a, b, L)[1]

    sq = least_squares(res_q, ang0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    Rq = euler_to_matrix(sq.x, "xyz")
    Eq = _E(Rq, a, b, L)[0]

    def res_v(p):
        return ((a @ euler_to_matrix(p, "xyz").T - b) / L).ravel()

    sv = least_squares(res_v, ang0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    Rv = euler_to_matrix(sv.x, "xyz")
    J = sv.jac
    dof = max(3 * n - 3, 1)
    s2 = float(sv.fun @ sv.fun) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    std = np.degrees(np.sqrt(np.abs(np.diag(cov))))
    # angle uncertainty: rotation vector covariance ~ from small-angle map at the solution
    eps = 1e-7
    G = np.zeros((3, 3))
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = eps
        dR = euler_to_matrix(sv.x + dp, "xyz") @ Rv.T
        G[:, k] = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * eps)
    covr = G @ cov @ G.T
    angle_std = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(covr).max(), 0.0))))
    if method == "vector":
        R, ang = Rv, sv.x
    elif method == "q":
        R, ang = Rq, sq.x
    else:
        raise InputError(f"method: expected 'vector' or 'q', got {method!r}")
    E = _E(R, a, b, L)[0]
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T - b) ** 2, axis=1))))
    return RotationResult(R, np.degrees(ang), E, Rk, Rq, Eq, std, angle_std, rms, n, method)


def image_jacobians(cam1_K, cam2_K, R_c2_c1) -> tuple[np.ndarray, np.ndarray]:
    """``J1 = K1 [I2 0]`` (Q Eq. 23) and ``J2 = K2 Gamma`` (Q Eq. 24), px/um."""
    K1 = np.asarray(cam1_K, float)
    K2 = np.asarray(cam2_K, float)
    R = np.asarray(R_c2_c1, float)
    return K1 @ np.eye(3)[:2], K2 @ R[:2]


def active_motion_jacobian(moves_um, centres_px, focus_um=None, offset=None):
    """Image Jacobian J' (2x3) of one camera from manipulator moves (Q Sec. IV.E baseline).

    Least squares ``p_i - p_0 - offset (l_i - l_0) = J' (M_i - M_0)`` over
    the moves ``M_i`` (commanded manipulator positions, um) and the ball's
    image centres ``p_i``; the world frame is the manipulator's.

    Returns
    -------
    J : (2, 3) ndarray
    rms_px : float
    """
    M = np.asarray(moves_um, float)
    P = np.asarray(centres_px, float)
    if M.ndim != 2 or M.shape[1] != 3 or P.shape != (len(M), 2) or len(M) < 4:
        raise InputError(f"moves_um, centres_px: expected (n, 3) and (n, 2) with n >= 4 (3 moves and the start), got {M.shape}, {P.shape}")
    dM = M[1:] - M[0]
    dp = P[1:] - P[0]
    if focus_um is not None and offset is not None:
        l = np.asarray(focus_um, float)
        dp = dp - np.outer(l[1:] - l[0], np.asarray(offset, float))
    if np.linalg.matrix_rank(dM, tol=1e-6 * np.abs(dM).max()) < 3:
        raise DegenerateGeometryError("active motion: the manipulator moves are coplanar; need moves spanning 3D")
    X, *_ = np.linalg.lstsq(dM, dp, rcond=None)
    J = X.T
    r = dp - dM @ X
    return J, float(np.sqrt(np.mean(r**2)))


# ----------------------------------------------------------------------
# the whole system


@dataclass
class TelecentricSystem:
    """A calibrated two-camera telecentric system (cameras, rotation, Jacobians, DOF).

    ``report`` keeps the intermediate results of :func:`calibrate_system`
    (JSON-able), so the figures can be redrawn from the saved file.
    """

    cameras: dict
    R_c2_c1: np.ndarray
    jacobians: dict
    dof: dict = field(default_factory=dict)
    active_jacobians: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        from microcal.io import to_jsonable

        return to_jsonable(
            {
                "model": "telecentric-system",
                "version": 1,
                "cameras": {str(k): c.to_dict() for k, c in self.cameras.items()},
                "offsets_px_per_um": {str(k): c.offset.tolist() for k, c in self.cameras.items()},
                "rotation": {"R_c2_c1": np.asarray(self.R_c2_c1).tolist(), "euler_deg": np.degrees(matrix_to_euler(self.R_c2_c1)).tolist(), "convention": "xyz"},
                "jacobians": {k: np.asarray(v).tolist() for k, v in self.jacobians.items()},
                "active_jacobians": {k: np.asarray(v).tolist() for k, v in self.active_jacobians.items()},
                "dof": self.dof,
                "report": self.report,
            }
        )

    @classmethod
    def from_dict(cls, d: dict) -> "TelecentricSystem":
        if not isinstance(d, dict) or d.get("model") != "telecentric-system":
            raise InputError("telecentric system: key 'model' must be 'telecentric-system'")
        try:
            cams = {int(k): TelecentricCamera.from_dict(v) for k, v in d["cameras"].items()}
            R = np.asarray(d["rotation"]["R_c2_c1"], float)
            jac = {k: np.asarray(v, float) for k, v in d.get("jacobians", {}).items()}
        except KeyError as exc:
            raise InputError(f"telecentric system: missing key {exc}") from exc
        aj = {k: np.asarray(v, float) for k, v in d.get("active_jacobians", {}).items()}
        return cls(cams, R, jac, d.get("dof", {}), aj, d.get("report", {}))

    def J_stack(self, which: str = "ball") -> list[np.ndarray]:
        """Jacobians in camera order (``"ball"``: J1, J2; ``"active"``: J1', J2')."""
        src = self.jacobians if which == "ball" else self.active_jacobians
        return [np.asarray(src[f"J{k}"], float) for k in sorted(int(c) for c in self.cameras)]
