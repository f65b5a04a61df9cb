"""The perspective (pinhole + Brown–Conrady) camera: projection with analytic
Jacobians, back-projection to rays, P = K R [I | -C] and its RQ decomposition.

Conventions (docs/conventions.md): ``x_cam = R (X - C)``,
``x_n = x_cam[:2] / x_cam[2]``, ``x_d = distortion.distort(x_n)``,
``u = fx x_d + s y_d + cx``, ``v = fy y_d + cy`` (H Eqs. 2–3 with H's
``c_x, c_y, h_x, h_y`` named ``fx, fy, cx, cy``).

Jacobian blocks of :meth:`PinholeCamera.project_jacobian` (all ``(N, 2, k)``):

- ``"intrinsics"``: ``[fx, fy, cx, cy, s]``
- ``"distortion"``: ``[k1, k2, k3, k4, t1, t2]`` of the camera's own
  convention (for ``"undistort"`` the forward map is the iterated inverse;
  its derivative comes from the implicit function theorem)
- ``"pose"``: ``[w1, w2, w3, C_X, C_Y, C_Z]`` where ``w`` is a rotation
  vector applied **on the left** at ``w = 0``: the perturbed camera has
  ``R' = rodrigues(w) @ R`` (see :meth:`PinholeCamera.with_pose_delta`), and
  ``C`` is the projection centre itself.  So ``d x_cam / d w = -[x_cam]_x``.
- ``"points"``: ``[X, Y, Z]``.

Examples
--------
>>> import numpy as np
>>> cam = PinholeCamera(fx=2600.0, fy=2600.0, cx=1024.0, cy=1024.0,
...                     R=np.diag([1.0, -1.0, -1.0]), C=[0.0, 0.0, 20.0])
>>> cam.project([[1.0, 1.0, 0.0]])               # 20 mm below the camera
array([[1154.,  894.]])
>>> o, d = cam.backproject([[1154.0, 894.0]])
>>> X = o + d * (-o[:, 2:] / d[:, 2:])          # the ray meets Z = 0 at
>>> np.round(X, 9) + 0.0
array([[1., 1., 0.]])
>>> cam.project([[0.0, 0.0, 30.0]])              # behind the camera
Traceback (most recent call last):
...
microcal.errors.InputError: X: 1 of 1 point(s) lie behind the camera (z_cam <= 0), first at index 0; use on_fail='nan' for NaN rows
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from microcal.camera.distortion import Distortion
from microcal.errors import DegenerateGeometryError, InputError
from microcal.geometry import as_points, is_rotation, rodrigues

__all__ = ["INTRINSIC_NAMES", "POSE_NAMES", "PinholeCamera"]

#: Column order of the "intrinsics" Jacobian block.
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "s")
#: Column order of the "pose" Jacobian block (left rotation perturbation, centre).
POSE_NAMES = ("w1", "w2", "w3", "C_X", "C_Y", "C_Z")

_ROT_TOL = 1e-6


def _finite(v: Any, name: str, positive: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {v!r}") from None
    if not np.isfinite(f) or (positive and f <= 0):
        kind = "a positive finite" if positive else "a finite"
        raise InputError(f"{name}: expected {kind} number, got {v!r}")
    return f


def _matrix(v: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a numeric array of shape {shape}") from None
    if a.shape != shape:
        raise InputError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return a


def _image_size(v: Any, name: str = "image_size") -> tuple[int, int]:
    try:
        w, h = v
        wi, hi = int(w), int(h)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected (width, height), got {v!r}") from None
    if wi != w or hi != h or wi <= 0 or hi <= 0:
        raise InputError(f"{name}: expected two positive integers (width, height), got {v!r}")
    return wi, hi


def _check_on_fail(on_fail: str) -> None:
    if on_fail not in ("raise", "nan"):
        raise InputError(f"on_fail: expected 'raise' or 'nan', got {on_fail!r}")


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Central perspective camera with Brown–Conrady distortion (H Sec. 2.3).

    Parameters
    ----------
    fx, fy : float
        Principal distances in px (H Eq. 3: c_x, c_y), positive.
    cx, cy : float
        Principal point in px (H's h_x, h_y).  The names are the ecosystem's
        (OpenCV, mrcal, COLMAP); docs/conventions.md maps them to H's.
    s : float
        Skew (K[0, 1]).
    distortion : Distortion
        On normalised coordinates, either convention.
    R : (3, 3) array_like
        ``R_cam_world`` (a proper rotation).
    C : (3,) array_like
        Projection centre in world coordinates, mm.
    image_size : (width, height)

    Notes
    -----
    ``R`` and ``C`` are stored as read-only float64 arrays; equality compares
    every field exactly.  Note that ``cv2.projectPoints`` ignores skew.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    s: float = 0.0
    distortion: Distortion = Distortion()
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    C: np.ndarray = field(default_factory=lambda: np.zeros(3))
    image_size: tuple[int, int] = (2048, 2048)

    def __post_init__(self) -> None:
        object.__setattr__(self, "fx", _finite(self.fx, "fx", positive=True))
        object.__setattr__(self, "fy", _finite(self.fy, "fy", positive=True))
        object.__setattr__(self, "cx", _finite(self.cx, "cx"))
        object.__setattr__(self, "cy", _finite(self.cy, "cy"))
        object.__setattr__(self, "s", _finite(self.s, "s"))
        if not isinstance(self.distortion, Distortion):
            raise InputError(
                f"distortion: expected a Distortion, got {type(self.distortion).__name__}"
            )
        R = _matrix(self.R, (3, 3), "R")
        if not is_rotation(R, tol=_ROT_TOL):
            raise InputError("R: not a proper rotation (R.T R != I or det(R) != +1)")
        C = _matrix(self.C, (3,), "C")
        R.flags.writeable = False
        C.flags.writeable = False
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "image_size", _image_size(self.image_size))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PinholeCamera):
            return NotImplemented
        return (
            (self.fx, self.fy, self.cx, self.cy, self.s) == (other.fx, other.fy, other.cx, other.cy, other.s)
            and self.distortion == other.distortion
            and np.array_equal(self.R, other.R)
            and np.array_equal(self.C, other.C)
            and self.image_size == other.image_size
        )

    __hash__ = None  # type: ignore[assignment]

    def __reduce__(self):
        # rebuild through __init__ so that R and C come back validated and read-only
        return (PinholeCamera, (self.fx, self.fy, self.cx, self.cy, self.s, self.distortion,
                                self.R, self.C, self.image_size))

    # -- derived matrices -------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """Calibration matrix (H Eq. 3)."""
        return np.array([[self.fx, self.s, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def t_cam_world(self) -> np.ndarray:
        """Translation ``t_cam_world = -R C`` (``x_cam = R X + t_cam_world``)."""
        return -self.R @ self.C

    @property
    def P(self) -> np.ndarray:
        """Projection matrix ``K R [I | -C]`` (3, 4) (H Eq. 2), without distortion."""
        return self.K @ np.hstack([self.R, self.t_cam_world[:, None]])

    @property
    def intrinsics(self) -> np.ndarray:
        """``[fx, fy, cx, cy, s]`` (order of the "intrinsics" Jacobian block)."""
        return np.array([self.fx, self.fy, self.cx, self.cy, self.s])

    # -- new cameras --------------------------------------------------------
    def with_pose(self, R: Any, C: Any) -> "PinholeCamera":
        """Same intrinsics and distortion, new pose."""
        return self._replace(R=R, C=C)

    def moved(self, dx: float, dy: float, dz: float = 0.0) -> "PinholeCamera":
        """The camera after a stage move: ``C + (dx, dy, dz)`` mm, R unchanged."""
        d = np.array([_finite(dx, "dx"), _finite(dy, "dy"), _finite(dz, "dz")])
        return self._replace(C=self.C + d)

    def with_pose_delta(self, w: Any, dC: Any = (0.0, 0.0, 0.0)) -> "PinholeCamera":
        """Apply the "pose" Jacobian's parameters: ``R' = rodrigues(w) @ R``, ``C' = C + dC``."""
        w = _matrix(w, (3,), "w")
        dC = _matrix(dC, (3,), "dC")
        Rn = rodrigues(w) @ self.R
        u, _, vt = np.linalg.svd(Rn)  # re-orthonormalise against rounding drift
        return self._replace(R=u @ vt, C=self.C + dC)

    def with_intrinsics(self, params: Any) -> "PinholeCamera":
        """New ``[fx, fy, cx, cy, s]``."""
        p = _matrix(params, (5,), "params")
        return self._replace(fx=p[0], fy=p[1], cx=p[2], cy=p[3], s=p[4])

    def with_distortion(self, distortion: Distortion) -> "PinholeCamera":
        """Same camera, other distortion."""
        return self._replace(distortion=distortion)

    def _replace(self, **kw: Any) -> "PinholeCamera":
        args = dict(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, s=self.s,
                    distortion=self.distortion, R=self.R, C=self.C, image_size=self.image_size)
        args.update(kw)
        return PinholeCamera(**args)

    # -- pixel <-> normalised ---------------------------------------------------
    def pixel_to_normalised(self, uv: Any) -> np.ndarray:
        """(N, 2) px -> (N, 2) normalised (skew removed), no distortion change."""
        uv = as_points(uv, 2, "uv")
        y = (uv[:, 1] - self.cy) / self.fy
        x = (uv[:, 0] - self.cx - self.s * y) / self.fx
        return np.stack([x, y], axis=-1)

    def normalised_to_pixel(self, xy: Any) -> np.ndarray:
        """(N, 2) normalised -> (N, 2) px (NaN rows pass through)."""
        xy = as_points(xy, 2, "xy", allow_nan=True)
        return np.stack([self.fx * xy[:, 0] + self.s * xy[:, 1] + self.cx,
                         self.fy * xy[:, 1] + self.cy], axis=-1)

    def undistort_points(self, uv: Any, *, on_fail: str = "raise") -> np.ndarray:
        """Observed px -> ideal (distortion-free) px, (N, 2)."""
        xn = self.distortion.undistort(self.pixel_to_normalised(uv), on_fail=on_fail)
        return self.normalised_to_pixel(xn)

    def distort_points(self, uv_ideal: Any, *, on_fail: str = "raise") -> np.ndarray:
        """Ideal px -> observed px, (N, 2)."""
        xd = self.distortion.distort(self.pixel_to_normalised(uv_ideal), on_fail=on_fail)
        return self.normalised_to_pixel(xd)

    # -- projection ---------------------------------------------------------------
    def _cam(self, X: Any, on_fail: str) -> tuple[np.ndarray, np.ndarray]:
        _check_on_fail(on_fail)
        X = as_points(X, 3, "X")
        xc = (X - self.C) @ self.R.T
        front = xc[:, 2] > 0
        if not front.all() and on_fail == "raise":
            bad = np.flatnonzero(~front)
            raise InputError(
                f"X: {bad.size} of {len(X)} point(s) lie behind the camera (z_cam <= 0), "
                f"first at index {int(bad[0])}; use on_fail='nan' for NaN rows"
            )
        return xc, front

    def project_normalised(self, X: Any, *, on_fail: str = "raise") -> np.ndarray:
        """(N, 3) world -> (N, 2) ideal normalised coordinates (no distortion)."""
        xc, front = self._cam(X, on_fail)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = xc[:, :2] / xc[:, 2:3]
        xn[~front] = np.nan
        return xn

    def project(self, X: Any, *, on_fail: str = "raise") -> np.ndarray:
        """(N, 3) world mm -> (N, 2) observed px, with distortion.

        ``on_fail="nan"`` gives NaN rows for points behind the camera or where
        the iterated distortion (``"undistort"`` convention) does not converge.
        """
        xn = self.project_normalised(X, on_fail=on_fail)
        ok = np.all(np.isfinite(xn), axis=-1)
        xd = np.full_like(xn, np.nan)
        if ok.any():
            xd[ok] = self.distortion.distort(xn[ok], on_fail=on_fail)
        return self.normalised_to_pixel(xd)

    def project_jacobian(self, X: Any, *, on_fail: str = "raise") -> tuple[np.ndarray, dict]:
        """Projection and its analytic Jacobians.

        Returns
        -------
        uv : (N, 2) ndarray
        J : dict
            ``"intrinsics"`` (N, 2, 5), ``"distortion"`` (N, 2, 6),
            ``"pose"`` (N, 2, 6), ``"points"`` (N, 2, 3); column orders in the
            module docstring.  Rows of failed points are NaN (``on_fail="nan"``).
        """
        xc, front = self._cam(X, on_fail)
        n = len(xc)
        uv = np.full((n, 2), np.nan)
        J = {
            "intrinsics": np.full((n, 2, 5), np.nan),
            "distortion": np.full((n, 2, 6), np.nan),
            "pose": np.full((n, 2, 6), np.nan),
            "points": np.full((n, 2, 3), np.nan),
        }
        if not front.any():
            return uv, J
        xf = xc[front]
        z = xf[:, 2]
        xn = xf[:, :2] / z[:, None]
        xd, jd_xy, jd_p = self.distortion.distort_jacobian(xn, on_fail=on_fail)
        ok = np.all(np.isfinite(xd), axis=-1)
        idx = np.flatnonzero(front)[ok]
        xf, z, xd, jd_xy, jd_p = xf[ok], z[ok], xd[ok], jd_xy[ok], jd_p[ok]
        m = len(idx)
        M = np.array([[self.fx, self.s], [0.0, self.fy]])
        uv[idx] = xd @ M.T + [self.cx, self.cy]
        ji = np.zeros((m, 2, 5))
        ji[:, 0, 0] = xd[:, 0]
        ji[:, 1, 1] = xd[:, 1]
        ji[:, 0, 2] = 1.0
        ji[:, 1, 3] = 1.0
        ji[:, 0, 4] = xd[:, 1]
        J["intrinsics"][idx] = ji
        J["distortion"][idx] = np.einsum("ij,njk->nik", M, jd_p)
        jn = np.zeros((m, 2, 3))
        jn[:, 0, 0] = 1.0 / z
        jn[:, 1, 1] = 1.0 / z
        jn[:, 0, 2] = -xf[:, 0] / z ** 2
        jn[:, 1, 2] = -xf[:, 1] / z ** 2
        A = np.einsum("ij,njk,nkl->nil", M, jd_xy, jn)      # d uv / d x_cam
        jp = A @ self.R                                    # d uv / d X
        J["points"][idx] = jp
        ms = np.zeros((m, 3, 3))                           # d x_cam / d w = -[x_cam]_x
        ms[:, 0, 1], ms[:, 0, 2] = xf[:, 2], -xf[:, 1]
        ms[:, 1, 0], ms[:, 1, 2] = -xf[:, 2], xf[:, 0]
        ms[:, 2, 0], ms[:, 2, 1] = xf[:, 1], -xf[:, 0]
        J["pose"][idx, :, :3] = A @ ms
        J["pose"][idx, :, 3:] = -jp
        return uv, J

    def backproject(self, uv: Any, *, on_fail: str = "raise") -> tuple[np.ndarray, np.ndarray]:
        """Pixels -> world rays with distortion removed.

        Returns
        -------
        origins : (N, 3) ndarray
            The projection centre C for every ray.
        directions : (N, 3) ndarray
            Unit vectors in world coordinates, pointing into the scene
            (positive z_cam).  NaN rows where the undistortion fails with
            ``on_fail="nan"``.
        """
        xn = self.distortion.undistort(self.pixel_to_normalised(uv), on_fail=on_fail)
        d = np.concatenate([xn, np.ones((len(xn), 1))], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.tile(self.C, (len(d), 1)), d @ self.R

    # -- P decomposition -------------------------------------------------------------
    @classmethod
    def from_P(cls, P: Any, image_size: Any, distortion: Distortion | None = None) -> "PinholeCamera":
        """K, R, C from a 3x4 projection matrix by RQ decomposition.

        K gets a positive diagonal and ``K[2, 2] = 1``, R gets ``det(R) = +1``
        (P and -P are the same camera), ``C = -M^-1 p4``.
        """
        P = _matrix(P, (3, 4), "P")
        M = P[:, :3]
        scale = np.abs(M).max()
        if scale == 0 or abs(np.linalg.det(M / scale)) < 1e-12:
            raise DegenerateGeometryError("P: the left 3x3 block is singular; not a finite camera")
        if np.linalg.det(M) < 0:
            P = -P
            M = -M
        Kq, Rq = scipy.linalg.rq(M)
        sg = np.sign(np.diag(Kq))
        sg[sg == 0] = 1.0
        K = Kq * sg[None, :]
        R = sg[:, None] * Rq
        K = K / K[2, 2]
        C = -np.linalg.solve(M, P[:, 3])
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], s=K[0, 1],
                   distortion=distortion if distortion is not None else Distortion(),
                   R=R, C=C, image_size=image_size)

    # -- serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict:
        """``{"model": "pinhole", "version": 1, "image_size", "K", "distortion", "R", "C"}``."""
        return {
            "model": "pinhole",
            "version": 1,
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "distortion": self.distortion.to_dict(),
            "R": self.R.tolist(),
            "C": self.C.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Any, *, pose: int | None = None) -> "PinholeCamera":
        """Inverse of :meth:`to_dict`; InputError names the missing or malformed key.

        ``R`` and ``C`` default to identity and zeros when absent.  A
        calibration model with ``"poses": [{"R_cam_world", "C_world", ...}]``
        (version 2; ``"R", "C"`` in version 1) instead gives the pose
        numbered ``pose``.
        """
        if not isinstance(d, dict):
            raise InputError(f"camera model: expected a JSON object, got {type(d).__name__}")
        for key in ("model", "version", "image_size", "K", "distortion"):
            if key not in d:
                raise InputError(f"camera model: missing key {key!r}")
        if d["model"] != "pinhole":
            raise InputError(f"model: expected 'pinhole', got {d['model']!r}")
        # version 2 is the calibration rig's file (poses R_cam_world, C_world)
        versions = (1,) if pose is None else (1, 2)
        if d["version"] not in versions or isinstance(d["version"], bool):
            raise InputError(f"version: expected {' or '.join(map(str, versions))}, got {d['version']!r}")
        size = _image_size(d["image_size"], "image_size")
        K = _matrix(d["K"], (3, 3), "K")
        if K[2, 2] == 0:
            raise InputError("K: K[2][2] must be non-zero")
        K = K / K[2, 2]
        if abs(K[1, 0]) > 1e-12 * abs(K[1, 1]) or abs(K[2, 0]) > 1e-12 or abs(K[2, 1]) > 1e-12:
            raise InputError("K: expected an upper-triangular calibration matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError("K: principal distances K[0][0], K[1][1] must be positive")
        dist = Distortion.from_dict(d["distortion"], where="distortion")
        src: Any = d
        where = ""
        if pose is not None:
            poses = d.get("poses")
            if not isinstance(poses, list) or not isinstance(pose, (int, np.integer)) \
                    or not 0 <= pose < len(poses):
                raise InputError(f"poses: no pose number {pose!r} in the model")
            src, where = poses[int(pose)], f"poses[{int(pose)}]."
            if not isinstance(src, dict):
                raise InputError(f"{where[:-1]}: expected an object with R and C")
        rk = "R_cam_world" if "R_cam_world" in src else "R"
        ck = "C_world" if "C_world" in src else "C"
        R = _matrix(src[rk], (3, 3), where + rk) if rk in src else np.eye(3)
        C = _matrix(src[ck], (3,), where + ck) if ck in src else np.zeros(3)
        if not is_rotation(R, tol=_ROT_TOL):
            raise InputError(f"{where}R: not a proper rotation (R.T R != I or det(R) != +1)")
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], s=K[0, 1],
                   distortion=dist, R=R, C=C, image_size=size)
