"""Telecentric calibration from a planar dot plate: affine intrinsics, radial (and tangential) distortion, the focus axis's offset matrix and the resolved tilt of every plate attitude.

A telecentric camera images a plate point ``X`` (plate frame, um, Z = 0) as::

    p = D(K B X_xy + b + offset * focus_um),   B = R_cam_plate[:2, :2]

(Q Eqs. 1, 3, 5 with a plate instead of balls).  ``K = [[alpha, gamma], [0,
beta]]``; ``b`` is the attitude's image translation (``u0, v0`` and the
plate's position); ``D`` adds the lens distortion about the sensor centre
``c`` on coordinates normalised by the half-diagonal ``r_c``
(``x = (p - c) / r_c``)::

    x_d = x (1 + k1 |x|^2) + [2 p1 x y + p2 (|x|^2 + 2 x^2),  p1 (|x|^2 + 2 y^2) + 2 p2 x y]

A plate at one attitude fixes only ``K B`` (4 numbers for 3 + 3 unknowns),
so at least three attitudes of different tilt are needed; the top-left
block ``B`` of a rotation is the same for a tilt and its mirror (``r13,
r23`` change sign), so the orthographic images cannot tell the tilt's sign.
The focus stage does: moving the camera by ``l`` moves the plane of best
focus by ``l tau_z``, so across focus positions the sharp band on a tilted
plate moves towards its deeper side.  The dots' blur at two or more focus
positions per attitude picks the sign (a linear least-squares fit of
``blur^2`` against the candidate depths for each sign; the better fit wins
and the ratio of the two fits is reported).

The plate images reach :func:`fit_plate` through the perspective side's
stages unchanged (:func:`microcal.pipeline.telecentric_plate.plate_view`:
dot detection and grid assignment, any planar target file the assignment
supports).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from microcal.camera.distortion import brown_polynomial
from microcal.camera.telecentric import TelecentricCamera
from microcal.errors import DegenerateGeometryError, InputError
from microcal.geometry import rotation_between

__all__ = [
    "PlateView",
    "PlatePose",
    "PlateCalibration",
    "distort_plate",
    "undistort_plate",
    "image_blur_px",
    "dot_blur_px",
    "fit_plate",
    "MIN_DOTS",
    "MIN_TILTS",
    "plate_pose",
    "PlateRelation",
    "relate_by_plate",
]

#: Fewest assigned dots one plate image must give (an affine fit plus distortion needs a spread of points).
MIN_DOTS = 12
#: Fewest distinct plate attitudes (each gives one constraint on K beyond the frontal case).
MIN_TILTS = 3
#: Two attitudes whose plate normals differ by less than this count as one tilt (degrees).
SAME_TILT_DEG = 0.2


# ----------------------------------------------------------------------
# distortion


def _centre(image_size):
    w, h = image_size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return c, float(np.hypot(*c))


def distort_plate(uv_ideal, k1, p=(0.0, 0.0), image_size=(2456, 2058)) -> np.ndarray:
    """Ideal -> observed pixels under the plate model's distortion (module docstring)."""
    c, rc = _centre(image_size)
    x = (np.asarray(uv_ideal, float) - c) / rc
    return c + rc * brown_polynomial(x, (float(k1),), float(p[0]), float(p[1]))


def undistort_plate(uv_observed, k1, p=(0.0, 0.0), image_size=(2456, 2058), iterations: int = 5) -> np.ndarray:
    """Observed -> ideal pixels (fixed-point inverse of :func:`distort_plate`)."""
    uv = np.asarray(uv_observed, float)
    est = uv.copy()
    for _ in range(iterations):
        est = est + (uv - distort_plate(est, k1, p, image_size))
    return est


# ----------------------------------------------------------------------
# blur


def _grad_mag(img, sigma0=1.0):
    import cv2

    f = cv2.GaussianBlur(np.asarray(img, np.float32), (0, 0), sigma0)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return f, np.hypot(gx, gy)


def _sigma_from(contrast, gmax, sigma0):
    """PSF sigma (px) of a blurred step of ``contrast`` whose steepest gradient is ``gmax``."""
    s2 = (contrast / (math.sqrt(2 * math.pi) * max(gmax, 1e-12))) ** 2 - sigma0**2 - 1.0 / 12.0
    return math.sqrt(max(s2, 0.0))


def image_blur_px(image, sigma0: float = 1.0) -> float:
    """Edge spread width 4 sigma (px) of the sharpest edges in the image.

    ``sigma`` from the contrast (2nd to 98th percentile) and the steepest
    gradients (the 99.9th percentile) of a blurred step, after the
    smoothing ``sigma0`` and the pixel's 1/12; a quick focus check before
    detection.
    """
    f, g = _grad_mag(image, sigma0)
    lo, hi = np.percentile(f[::2, ::2], [2, 98])
    return 4.0 * _sigma_from(hi - lo, float(np.percentile(g[::2, ::2], 99.9)), sigma0)


def dot_blur_px(image, uv, radius_px: float, sigma0: float = 1.0) -> np.ndarray:
    """PSF sigma (px) at each dot's edge: contrast over the steepest gradients in a window around it.

    Returns
    -------
    (N,) ndarray; NaN for a dot whose window leaves the image.
    """
    img = np.asarray(image)
    h, w = img.shape[:2]
    half = int(math.ceil(1.4 * radius_px + 4))
    out = np.full(len(uv), np.nan)
    for i, (u, v) in enumerate(np.asarray(uv, float)):
        x0, y0 = int(round(u)) - half, int(round(v)) - half
        if x0 < 0 or y0 < 0 or x0 + 2 * half + 1 > w or y0 + 2 * half + 1 > h:
            continue
        pf, pg = _grad_mag(img[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1], sigma0)
        pg = pg[2:-2, 2:-2].ravel()
        lo, hi = np.percentile(pf, [2, 98])
        top = np.partition(pg, pg.size - max(8, pg.size // 100))[-max(8, pg.size // 100) :]
        out[i] = _sigma_from(float(hi - lo), float(np.mean(top)), sigma0)
    return out


# ----------------------------------------------------------------------
# views


@dataclass(frozen=True)
class PlateView:
    """One plate image's correspondences.

    Attributes
    ----------
    name : str
    attitude : int
        Plate attitude (images of one attitude differ only in focus position).
    focus_um : float
    uv : (N, 2) ndarray
        Observed dot centres, px.
    xy_um : (N, 2) ndarray
        Nominal plate coordinates, um.
    blur_px : (N,) ndarray
        PSF sigma at each dot (NaN where unknown).
    """

    name: str
    attitude: int
    focus_um: float
    uv: np.ndarray
    xy_um: np.ndarray
    blur_px: np.ndarray


# ----------------------------------------------------------------------
# the fit


@dataclass(frozen=True)
class PlatePose:
    """One plate attitude: rotation camera <- plate (sign resolved where possible) and image translation."""

    attitude: int
    R_cam_plate: np.ndarray
    b_px: np.ndarray
    tilt_deg: float
    sign_resolved: bool
    sign_fit_ratio: float
    n_focus: int

    def to_dict(self) -> dict:
        return {
            "attitude": self.attitude,
            "R_cam_plate": self.R_cam_plate.tolist(),
            "b_px": self.b_px.tolist(),
            "tilt_deg": self.tilt_deg,
            "tilt_sign_resolved": self.sign_resolved,
            "tilt_sign_fit_ratio": self.sign_fit_ratio,
            "n_focus_positions": self.n_focus,
        }


@dataclass
class PlateCalibration:
    """Result of :func:`fit_plate` (scipy-like: solution, residuals, covariance, status, message)."""

    alpha: float
    beta: float
    gamma: float
    k1: float
    p: np.ndarray
    offset: np.ndarray
    poses: list
    std: dict
    cov: np.ndarray
    rms_px: float
    n_points: int
    image_size: tuple
    tangential: bool
    success: bool
    message: str
    residuals_px: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.alpha, self.gamma], [0.0, self.beta]])

    def camera(self, u0=None, v0=None, R=None) -> TelecentricCamera:
        """The calibrated camera (``u0, v0`` default: the sensor centre; ``R`` default: identity)."""
        c, _ = _centre(self.image_size)
        return TelecentricCamera(
            self.alpha, self.beta, self.gamma, c[0] if u0 is None else u0, c[1] if v0 is None else v0, np.eye(3) if R is None else R, self.offset, self.image_size
        )

    def undistort(self, uv) -> np.ndarray:
        """Observed -> ideal pixels with this calibration's distortion."""
        return undistort_plate(uv, self.k1, self.p, self.image_size)

    def to_dict(self) -> dict:
        return {
            "model": "telecentric-plate-calibration",
            "version": 1,
            "alpha": self.alpha,
            "beta": self.beta,
            "gamma": self.gamma,
            "distortion": {"convention": "radial k1 + tangential p1, p2 about the sensor centre, on coordinates / half-diagonal", "k": [self.k1], "t": self.p.tolist()},
            "offset_px_per_um": self.offset.tolist(),
            "std": self.std,
            "rms_px": self.rms_px,
            "n_points": self.n_points,
            "image_size": list(self.image_size),
            "poses": [q.to_dict() for q in self.poses],
            "tilt_signs_resolved": int(sum(q.sign_resolved for q in self.poses)),
            "success": self.success,
            "message": self.message,
            "units": {"alpha": "px/um", "beta": "px/um", "gamma": "px/um", "offset_px_per_um": "px/um"},
        }


def _affine(xy, uv):
    """uv = M xy + b by linear least squares: M (2, 2), b (2,)."""
    X = np.column_stack([xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(X, uv, rcond=None)
    return sol[:2].T, sol[2]


def _normal_from_B(B):
    """The plate normal's in-plane part ``(r31, r32)`` of a rotation whose top-left block is ``B`` (one of its two signs)."""
    M = np.eye(2) - B.T @ B
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return math.sqrt(max(w[-1], 0.0)) * V[:, -1]


def _rotation_from_B(B):
    v = _normal_from_B(B)
    C = np.array([[B[0, 0], B[0, 1]], [B[1, 0], B[1, 1]], [v[0], v[1]]])
    U, _, Vt = np.linalg.svd(C, full_matrices=False)
    C = U @ Vt
    R = np.column_stack([C, np.cross(C[:, 0], C[:, 1])])
    return R


def _upper_factor(S):
    """Upper-triangular K with positive diagonal and K K^T = S (2x2 SPD)."""
    d = math.sqrt(S[1, 1])
    g = S[0, 1] / d
    a = math.sqrt(max(S[0, 0] - g * g, 1e-30))
    return np.array([[a, g], [0.0, d]])


def fit_plate(views, image_size=(2456, 2058), *, tangential: bool = False, tau_z: float = 1.0, name: str = "plate") -> PlateCalibration:
    """Fit K, distortion, offset matrix and attitudes to plate views; resolve each attitude's tilt sign.

    Parameters
    ----------
    views : sequence of PlateView
        At least :data:`MIN_TILTS` attitudes of different tilt; two or more
        focus positions per attitude to resolve its tilt sign and to give
        the offset matrix.
    image_size : (width, height)
    tangential : bool
        Also fit the tangential terms ``p1, p2``.
    tau_z : float
        Focus axis's component along the optical axis (``cos`` of its small
        angle; 1 is exact to 1e-4 for Q's offsets).

    Raises
    ------
    DegenerateGeometryError
        All views at one tilt (intrinsics and tilt sign undetermined), or no
        attitude with two focus positions (no offset matrix, no sign).
    """
    views = list(views)
    if not views:
        raise InputError(f"{name}: no plate images")
    atts = sorted({v.attitude for v in views})
    K0, bs, rv0, n_focus = _start(views, atts, name)
    x, idx, n_g, sol, cov, std = _bundle(views, atts, K0, bs, rv0, image_size, tangential, name)
    poses = _poses(x, idx, views, atts, n_focus, tau_z)
    resid = sol.fun.reshape(-1, 2)
    msg = sol.message if sol.success else f"plate fit did not converge: {sol.message}"
    return PlateCalibration(
        float(x[0]), float(x[1]), float(x[2]), float(x[5]), np.asarray(x[6:8] if tangential else [0.0, 0.0], float), x[3:5].copy(),
        poses, std, cov[:n_g, :n_g], float(np.sqrt(np.mean(resid**2))), len(resid), tuple(image_size), tangential, bool(sol.success), str(msg), resid,
    )


def _start(views, atts, name):
    """Linear start (per-view affine, K from the mean ``M M^T``, tilts from ``I - B^T B``) and the geometry checks."""
    Ms, bs = {}, {}
    for a in atts:
        fits = [_affine(v.xy_um, v.uv) for v in views if v.attitude == a]
        Ms[a] = np.mean([f[0] for f in fits], axis=0)
        bs[a] = np.mean([f[1] for f in fits], axis=0)
    K0 = _upper_factor(np.mean([Ms[a] @ Ms[a].T for a in atts], axis=0))
    Bs = {a: np.linalg.solve(K0, Ms[a]) for a in atts}
    n_tilts = _tilt_count([Bs[a] for a in atts])
    if len(atts) < MIN_TILTS or n_tilts < MIN_TILTS:
        raise DegenerateGeometryError(
            f"{name}: the plate images show {n_tilts} distinct tilt(s) ({len(atts)} attitude(s)); the intrinsics and the tilt sign "
            f"cannot be resolved: image the plate at >= {MIN_TILTS} different tilts of a few degrees, each at >= 2 focus positions"
        )
    n_focus = {a: len({round(v.focus_um, 3) for v in views if v.attitude == a}) for a in atts}
    if max(n_focus.values()) < 2:
        raise DegenerateGeometryError(
            f"{name}: every plate attitude was imaged at one focus position; the offset matrix and the tilt sign need >= 2 focus positions per attitude"
        )
    rv0 = {a: Rotation.from_matrix(_rotation_from_B(Bs[a])).as_rotvec() for a in atts}
    return K0, bs, rv0, n_focus


def _bundle(views, atts, K0, bs, rv0, image_size, tangential, name):
    """Least squares over ``[alpha, beta, gamma, delta1, delta2, k1, (p1, p2)]`` + per attitude ``[rotvec, b]``; covariance of the result."""
    n_g = 6 + (2 if tangential else 0)
    idx = {a: n_g + 5 * i for i, a in enumerate(atts)}
    x0 = np.zeros(n_g + 5 * len(atts))
    x0[:3] = K0[0, 0], K0[1, 1], K0[0, 1]
    for a in atts:
        x0[idx[a] : idx[a] + 3] = rv0[a]
        x0[idx[a] + 3 : idx[a] + 5] = bs[a]
    pairs = [(v, idx[v.attitude]) for v in views]

    def res(x):
        K = np.array([[x[0], x[2]], [0.0, x[1]]])
        out = []
        for v, j in pairs:
            R = Rotation.from_rotvec(x[j : j + 3]).as_matrix()
            p = v.xy_um @ (K @ R[:2, :2]).T + x[j + 3 : j + 5] + x[3:5] * v.focus_um
            out.append((distort_plate(p, x[5], x[6:8] if tangential else (0.0, 0.0), image_size) - v.uv).ravel())
        return np.concatenate(out)

    sol = least_squares(res, x0, method="lm", x_scale="jac")
    r = sol.fun
    s2 = float(r @ r) / max(r.size - sol.x.size, 1)
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
    except np.linalg.LinAlgError as exc:
        raise DegenerateGeometryError(f"{name}: the plate fit is singular ({exc}); use more tilts or more dots") from None
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    names = ["alpha", "beta", "gamma", "offset_1", "offset_2", "k1"] + (["p1", "p2"] if tangential else [])
    return sol.x, idx, n_g, sol, cov, {k: float(sd[i]) for i, k in enumerate(names)}


def _poses(x, idx, views, atts, n_focus, tau_z):
    """Each attitude's rotation with its tilt sign chosen by the blur (:func:`_tilt_sign`)."""
    poses = []
    for a in atts:
        j = idx[a]
        R = Rotation.from_rotvec(x[j : j + 3]).as_matrix()
        ratio, sgn = _tilt_sign(R, [v for v in views if v.attitude == a], tau_z)
        if sgn < 0:
            R = np.diag([-1.0, -1.0, 1.0]) @ R @ np.diag([-1.0, -1.0, 1.0])  # r13, r23, r31, r32 -> -, top-left kept
        tilt = float(np.degrees(np.arccos(np.clip(abs(R[2, 2]), 0, 1))))  # from facing the camera, either side
        poses.append(PlatePose(a, R, x[j + 3 : j + 5].copy(), tilt, bool(ratio >= SIGN_RATIO), float(ratio), n_focus[a]))
    return poses


#: A tilt sign counts as resolved when the wrong sign's blur fit has at least this many times the residual of the right one.
SIGN_RATIO = 2.0


def _tilt_count(Bs) -> int:
    """Distinct tilts among top-left blocks: plate normals (up to the mirror sign) more than SAME_TILT_DEG apart."""
    ns = []
    for B in Bs:
        v = _normal_from_B(B)
        v = v * (1.0 if v[np.argmax(np.abs(v))] >= 0 else -1.0)
        n = np.array([v[0], v[1], math.sqrt(max(1 - v @ v, 0.0))])
        if all(np.degrees(np.arccos(np.clip(n @ m, -1, 1))) >= SAME_TILT_DEG for m in ns):
            ns.append(n)
    return len(ns)


def _blur_samples(R, views):
    """Each dot's height along the optical axis under the attitude ``R``
    (um), its image's focus position (um) and its squared blur (px^2), over
    all ``views`` (dots without a blur figure left out)."""
    z, l, b = [], [], []
    for v in views:
        ok = np.isfinite(v.blur_px)
        z.append(v.xy_um[ok] @ R[2, :2])
        l.append(np.full(ok.sum(), v.focus_um))
        b.append(v.blur_px[ok] ** 2)
    return tuple(np.concatenate(q) for q in (z, l, b))


def _tilt_sign(R, views, tau_z):
    """(fit ratio, sign) for one attitude: ``blur^2 = c0 + c1 w + c2 w^2`` with ``w = s z - tau_z l``."""
    z, l, b = _blur_samples(R, views)
    if len({round(q, 3) for q in l}) < 2 or len(b) < 6:
        return 1.0, 1
    rss = {}
    for s in (1, -1):
        w = s * z - tau_z * l
        X = np.column_stack([np.ones_like(w), w, w * w])
        coef, *_ = np.linalg.lstsq(X, b, rcond=None)
        e = b - X @ coef
        rss[s] = float(e @ e)
    best = min(rss, key=rss.get)
    ratio = rss[-best] / max(rss[best], 1e-300)
    return float(ratio), best


# ----------------------------------------------------------------------
# two cameras through one plate


def plate_pose(views, K, offset, *, undistort=None, tau_z: float = 1.0, name: str = "plate") -> tuple[PlatePose, float]:
    """Pose of one plate attitude seen by a calibrated camera, and its depth from focus.

    Parameters
    ----------
    views : sequence of PlateView
        One attitude of the plate at two or more focus positions.
    K : (2, 2) array_like
        The camera's affine intrinsics (px/um).
    offset : (2,) array_like
        The camera's offset matrix (px/um of focus travel).
    undistort : callable, optional
        Observed -> ideal pixels (the camera's distortion).
    tau_z : float
        As :func:`fit_plate`.

    Returns
    -------
    pose : PlatePose
        ``R_cam_plate`` with the tilt sign chosen by the blur, ``b_px`` the
        image of the plate origin at focus position 0.
    depth_um : float
        Depth of the plate origin in the camera frame at focus position 0:
        the vertex of the dots' ``blur^2`` parabola across the focus
        positions (depth from focus, as coarse as the blur's measurement).

    Raises
    ------
    DegenerateGeometryError
        Fewer than two focus positions, or a blur that does not change
        across them (no sign, no depth).
    """
    views = list(views)
    K = np.asarray(K, float)
    off = np.asarray(offset, float)
    if len({round(v.focus_um, 3) for v in views}) < 2:
        raise DegenerateGeometryError(f"{name}: the plate was imaged at one focus position; its tilt sign and depth need >= 2 focus positions")
    und = undistort or (lambda uv: uv)
    obs = [(v.xy_um, und(v.uv) - off * v.focus_um) for v in views]
    M, b0 = _affine(np.vstack([o[0] for o in obs]), np.vstack([o[1] for o in obs]))
    rv0 = Rotation.from_matrix(_rotation_from_B(np.linalg.solve(K, M))).as_rotvec()

    def res(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return np.concatenate([(xy @ (K @ R[:2, :2]).T + x[3:5] - p).ravel() for xy, p in obs])

    sol = least_squares(res, np.concatenate([rv0, b0]), method="lm", x_scale="jac")
    R = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    ratio, sgn = _tilt_sign(R, views, tau_z)
    if sgn < 0:
        R = np.diag([-1.0, -1.0, 1.0]) @ R @ np.diag([-1.0, -1.0, 1.0])
    tilt = float(np.degrees(np.arccos(np.clip(abs(R[2, 2]), 0, 1))))
    pose = PlatePose(int(views[0].attitude), R, sol.x[3:5].copy(), tilt, bool(ratio >= SIGN_RATIO), float(ratio), len({round(v.focus_um, 3) for v in views}))
    return pose, _depth_from_focus(R, views, tau_z, name)


def _depth_from_focus(R, views, tau_z, name):
    """Depth of the plate origin at focus 0: ``blur^2 = c0 + c1 w + c2 w^2``, ``w = z - tau_z l``, in focus at ``w = -depth``."""
    z, l, b = _blur_samples(R, views)
    w = z - tau_z * l
    X = np.column_stack([np.ones_like(w), w, w * w])
    coef, *_ = np.linalg.lstsq(X, b, rcond=None)
    if len(w) < 6 or not coef[2] > 0:
        raise DegenerateGeometryError(f"{name}: the dots' blur does not change across the focus positions; the plate's depth cannot be found (use focus positions further apart)")
    return float(coef[1] / (2.0 * coef[2]))


@dataclass(frozen=True)
class PlateRelation:
    """Two telecentric cameras related through one plate both see at once.

    ``x_cam2 = R_c2_c1 x_cam1 + t_c2_c1_um``, each camera frame with its
    origin at the point that images at the sensor centre on the focus plane
    of focus position 0.  The rotation is fully observable (each camera's
    plate pose, tilt signs from the blur).  Of the translation only the
    component along the cameras' common image direction (perpendicular to
    both optical axes) comes from image positions; the components along the
    optical axes are the telecentric depth ambiguity: an orthographic image
    does not see along its axis, so they come only from depth from focus
    (the blur's vertex, tens of um), and ``t_parts_um`` names them.
    """

    R_c2_c1: np.ndarray
    angle_rms_deg: float
    angle_se_deg: float
    t_c2_c1_um: np.ndarray
    t_parts_um: dict
    axes_c2: dict
    poses: list
    n_poses: int
    symmetric_alternative_deg: float = float("nan")

    def to_dict(self) -> dict:
        return {
            "model": "telecentric-plate-relation",
            "version": 1,
            "R_c2_c1": self.R_c2_c1.tolist(),
            "angle_rms_deg": self.angle_rms_deg,
            "angle_se_deg": self.angle_se_deg,
            "t_c2_c1_um": self.t_c2_c1_um.tolist(),
            "t_parts_um": self.t_parts_um,
            "axes_c2": {k: v.tolist() for k, v in self.axes_c2.items()},
            "observable": {
                "rotation": "yes",
                "t along the common axis": "yes, from image positions",
                "t along camera 1's axis": "only from camera 1's depth from focus",
                "t along camera 2's axis": "only from camera 2's depth from focus",
            },
            "poses": self.poses,
            "n_poses": self.n_poses,
            "symmetric_alternative_spread_deg": self.symmetric_alternative_deg,
        }


def relate_by_plate(poses1, poses2, K1, K2, centre_xy_um, image_size=(2456, 2058), *, symmetry_deg=(0.0, 180.0), name: str = "shared plate") -> PlateRelation:
    """Rotation and translation between two cameras from plate poses both saw.

    A grid's ids are assigned up to its symmetry (a rectangular grid: a
    half turn about its centre, each camera choosing the turn that puts the
    grid's +X closest to its image +u), so camera 2's pose of a plate is
    known up to a rotation about the plate normal by one of
    ``symmetry_deg``.  The choice is the one that makes ``R_c2_c1`` the same
    for every pose: two or more poses whose plate normals differ by a few
    degrees tell the choices apart (a half turn about normals ``theta``
    apart differs by a rotation of ``2 theta``).  Positions are those of the
    plate's centre of symmetry, which no choice moves.

    Parameters
    ----------
    poses1, poses2 : sequence of (PlatePose, depth_um)
        :func:`plate_pose` of each shared plate pose in camera 1 and in
        camera 2, in the same order.
    K1, K2 : (2, 2) array_like
        The cameras' intrinsics.
    centre_xy_um : (2,) array_like
        The plate's centre of symmetry in plate coordinates (um).
    image_size : (width, height)
        The sensor centre is each camera frame's lateral origin.
    symmetry_deg : sequence of float
        The in-plane rotations that map the grid onto itself.

    Raises
    ------
    DegenerateGeometryError
        Fewer than two poses, poses whose normals do not tell the symmetric
        choices apart, or a pose whose tilt sign is unresolved in a camera.
    """
    if len(poses1) != len(poses2) or len(poses1) < 2:
        raise DegenerateGeometryError(f"{name}: need the same >= 2 plate poses (of different tilt) in both cameras, got {len(poses1)} and {len(poses2)}")
    for (q1, _), (q2, _) in zip(poses1, poses2):
        if not (q1.sign_resolved and q2.sign_resolved):
            raise DegenerateGeometryError(f"{name}: the tilt sign of plate pose {q1.attitude} is unresolved in a camera; image it at focus positions further apart")
    turns = [Rotation.from_rotvec([0.0, 0.0, math.radians(a)]).as_matrix() for a in symmetry_deg]
    R2s, spread = _symmetric_choice([q.R_cam_plate for q, _ in poses1], [q.R_cam_plate for q, _ in poses2], turns, name)
    a = np.vstack([q.R_cam_plate.T for q, _ in poses1])  # plate axes in camera 1
    b = np.vstack([R.T for R in R2s])
    R = rotation_between(a, b)
    ang = np.array([_angle_deg(R2 @ q1.R_cam_plate.T @ R.T) for (q1, _), R2 in zip(poses1, R2s)])
    c, _ = _centre(image_size)
    m = np.asarray(centre_xy_um, float)

    def centre(q, d, K):
        return np.append(np.linalg.solve(np.asarray(K, float), q.b_px - c) + q.R_cam_plate[:2, :2] @ m, d + q.R_cam_plate[2, :2] @ m)

    ts = [centre(q2, d2, K2) - R @ centre(q1, d1, K1) for (q1, d1), (q2, d2) in zip(poses1, poses2)]
    t = np.mean(ts, axis=0)
    ez = np.array([0.0, 0.0, 1.0])
    common = np.cross(R @ ez, ez)  # perpendicular to both axes, in camera 2
    if np.linalg.norm(common) < 1e-6:
        raise DegenerateGeometryError(f"{name}: the cameras' optical axes are parallel; a shared plate relates them only up to a translation along the axis")
    common /= np.linalg.norm(common)
    axes = {"common": common, "camera 1's depth": np.cross(ez, common), "camera 2's depth": ez}
    parts = {k: float(t @ v) for k, v in axes.items()}
    poses = [
        {"pose": q1.attitude, "R_cam1_plate": q1.R_cam_plate.tolist(), "R_cam2_plate": R2.tolist(), "depth_cam1_um": d1, "depth_cam2_um": d2,
         "sign_fit_ratio": [q1.sign_fit_ratio, q2.sign_fit_ratio], "angle_from_mean_deg": float(x)}
        for (q1, d1), (q2, d2), R2, x in zip(poses1, poses2, R2s, ang)
    ]
    n = len(ang)
    rms = float(np.sqrt(np.mean(ang**2)))
    return PlateRelation(R, rms, rms / math.sqrt(n - 1), t, parts, axes, poses, n, spread)


#: The symmetric choice of :func:`relate_by_plate` must fit at least this many times better than the next one.
SYMMETRY_MARGIN = 10.0


def _symmetric_choice(R1s, R2s, turns, name):
    """Camera 2's poses turned by the grid symmetries so ``R2 R1^T`` agrees over the poses; and the next choice's spread (deg)."""
    best = []
    for T0 in turns:
        ref = R2s[0] @ T0 @ R1s[0].T
        chosen, cost = [R2s[0] @ T0], 0.0
        for R1, R2 in zip(R1s[1:], R2s[1:]):
            e, T = min((_angle_deg(R2 @ T @ R1.T @ ref.T), i) for i, T in enumerate(turns))
            chosen.append(R2 @ turns[T])
            cost += e * e
        best.append((math.sqrt(cost / (len(R1s) - 1)), chosen))
    best.sort(key=lambda x: x[0])
    others = [x[0] for x in best[1:]]
    if others and others[0] < SYMMETRY_MARGIN * max(best[0][0], 1e-3):
        raise DegenerateGeometryError(
            f"{name}: the plate poses' normals are too alike to tell the grid's symmetric orientations apart "
            f"(spread {best[0][0]:.3f} deg against {others[0]:.3f} deg); tilt the plate by a few degrees more between poses"
        )
    return best[0][1], (others[0] if others else float("nan"))


def _angle_deg(R) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
