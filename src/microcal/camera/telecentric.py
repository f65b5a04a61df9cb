"""The telecentric camera model of Q Sec. II.A: affine intrinsics, attitude and focus-stage image offset.

Units follow Q: object coordinates in micrometres (``_um``), intrinsics
``alpha, beta, gamma`` in pixels per micrometre, the image offset ``delta``
(Q Eq. 5) in pixels per micrometre of focus-stage travel.  The projection of
a point ``X_um`` (world frame) seen with the focus stage at ``focus_um`` is::

    p = K @ (R @ X)[:2] + (u0, v0) + offset * focus_um,   K = [[alpha, gamma], [0, beta]]

(Q Eqs. 3 and 5; the translation ``t`` of Q Eq. 3 is absorbed in ``u0, v0``
because a telecentric camera has no projection centre).  ``R`` is
``R_cam_world``; in a two-camera system the world frame is camera 1's frame
at focus position 0 (Q Sec. III.D), so camera 1 has ``R = I``.
See docs/conventions.md for pixel axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from microcal.errors import InputError

__all__ = ["TelecentricCamera", "ESW_THRESHOLD_PX"]

#: Q Sec. IV.B: the maximum acceptable blur circle, 40 um on the CCD = 11.6 px
#: of edge spread width; the depth of field is where the ESW stays below it.
ESW_THRESHOLD_PX = 11.6


def _as_matrix(R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"R: expected a finite 3x3 rotation matrix, got shape {R.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError("R: not a rotation matrix (R^T R != I or det < 0)")
    return R


@dataclass(frozen=True)
class TelecentricCamera:
    """Telecentric camera (Q Eqs. 1-5).

    Parameters
    ----------
    alpha, beta : float
        Scale factors in px/um (Q Eq. 1).
    gamma : float
        Skew in px/um (Q Eq. 1).
    u0, v0 : float
        Image of the world origin at focus position 0, in px.
    R : (3, 3) ndarray
        ``R_cam_world``.
    offset : (2,) ndarray
        Image offset matrix ``[delta1, delta2]`` in px/um of focus travel
        (Q Eq. 5).
    image_size : (int, int)
        ``(width, height)`` in pixels.
    """

    alpha: float
    beta: float
    gamma: float = 0.0
    u0: float = 0.0
    v0: float = 0.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    image_size: tuple[int, int] = (2456, 2058)

    def __post_init__(self):
        for name in ("alpha", "beta", "gamma", "u0", "v0"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise InputError(f"{name}: expected a finite number, got {v!r}")
            object.__setattr__(self, name, v)
        if self.alpha <= 0 or self.beta <= 0:
            raise InputError(f"alpha, beta: expected positive scale factors, got {self.alpha}, {self.beta}")
        R = _as_matrix(self.R)
        R.setflags(write=False)
        object.__setattr__(self, "R", R)
        off = np.asarray(self.offset, dtype=np.float64).reshape(-1)
        if off.shape != (2,) or not np.all(np.isfinite(off)):
            raise InputError(f"offset: expected two finite numbers [delta1, delta2] in px/um, got {self.offset!r}")
        off.setflags(write=False)
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    # ------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """The 2x2 affine intrinsics ``[[alpha, gamma], [0, beta]]`` (px/um)."""
        return np.array([[self.alpha, self.gamma], [0.0, self.beta]])

    @property
    def J(self) -> np.ndarray:
        """Image Jacobian ``K @ R[:2]`` (2x3, px/um), Q Eq. 4."""
        return self.K @ self.R[:2]

    @property
    def focus_axis(self) -> np.ndarray:
        """Unit direction of the focus stage's travel in this camera's frame.

        From ``offset = -K tau[:2]`` (a camera moved by ``l tau`` sees a fixed
        point shifted by ``-K tau[:2] l``), with ``tau_z > 0`` (Q Sec. III.D:
        the focus axis points along the optical axis).
        """
        t = -np.linalg.solve(self.K, self.offset)
        n2 = float(t @ t)
        if n2 >= 1.0:
            raise InputError("offset: larger than the intrinsics allow for a focus axis (|K^-1 offset| >= 1)")
        return np.array([t[0], t[1], np.sqrt(1.0 - n2)])

    def project(self, X_um, focus_um=0.0) -> np.ndarray:
        """Image points of world points ``X_um`` (..., 3) with the stage at ``focus_um``.

        Returns
        -------
        (..., 2) ndarray in px.
        """
        X = np.asarray(X_um, dtype=np.float64)
        if X.shape[-1] != 3:
            raise InputError(f"X_um: expected (..., 3) points, got shape {X.shape}")
        xy = X @ self.R[:2].T
        uv = xy @ self.K.T + np.array([self.u0, self.v0])
        f = np.asarray(focus_um, dtype=np.float64)
        return uv + f[..., None] * self.offset if f.ndim else uv + float(f) * self.offset

    def depth(self, X_um, focus_um=0.0) -> np.ndarray:
        """Signed distance (um) of points from the focus plane along the optical axis.

        The focus plane at ``focus_um = 0`` passes through the world origin;
        moving the stage by ``l`` moves it by ``l * focus_axis``.
        """
        X = np.asarray(X_um, dtype=np.float64)
        z = X @ self.R[2]
        return z - np.asarray(focus_um, dtype=np.float64) * self.focus_axis[2]

    def focus_for(self, X_um) -> float:
        """Stage position that puts the point ``X_um`` on the focus plane."""
        return float(np.asarray(X_um, dtype=np.float64) @ self.R[2] / self.focus_axis[2])

    def with_(self, **changes) -> "TelecentricCamera":
        """A copy with some fields changed."""
        d = {k: getattr(self, k) for k in ("alpha", "beta", "gamma", "u0", "v0", "R", "offset", "image_size")}
        d.update(changes)
        return TelecentricCamera(**d)

    def to_dict(self) -> dict:
        """JSON-able dict with ``"model": "telecentric", "version": 1``."""
        return {
            "model": "telecentric",
            "version": 1,
            "alpha": self.alpha,
            "beta": self.beta,
            "gamma": self.gamma,
            "u0": self.u0,
            "v0": self.v0,
            "R": self.R.tolist(),
            "offset": self.offset.tolist(),
            "image_size": list(self.image_size),
            "units": {"alpha": "px/um", "beta": "px/um", "gamma": "px/um", "u0": "px", "v0": "px", "offset": "px/um"},
        }

    @classmethod
    def from_dict(cls, d: dict) -> "TelecentricCamera":
        """Inverse of :meth:`to_dict`; ``InputError`` naming a missing or bad key."""
        if not isinstance(d, dict):
            raise InputError(f"telecentric camera: expected an object, got {type(d).__name__}")
        if d.get("model") != "telecentric":
            raise InputError(f"telecentric camera: key 'model' must be 'telecentric', got {d.get('model')!r}")
        for k in ("alpha", "beta"):
            if k not in d:
                raise InputError(f"telecentric camera: missing key {k!r}")
        return cls(
            alpha=d["alpha"],
            beta=d["beta"],
            gamma=d.get("gamma", 0.0),
            u0=d.get("u0", 0.0),
            v0=d.get("v0", 0.0),
            R=np.asarray(d.get("R", np.eye(3)), dtype=np.float64),
            offset=np.asarray(d.get("offset", [0.0, 0.0]), dtype=np.float64),
            image_size=tuple(d.get("image_size", (2456, 2058))),
        )
