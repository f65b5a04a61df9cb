"""The calibrated camera rig as a value (:class:`CalibrationResult`: one
intrinsics set, a pose per image, uncertainty, solver record and the
observations it was fitted to) with its camera-model JSON; the
observations themselves are :class:`microcal.camera.observations.Correspondences`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.camera.distortion import Distortion
from microcal.camera.params import CameraState
from microcal.camera.pinhole import PinholeCamera
from microcal.errors import CalibrationError, InputError

__all__ = ["CalibrationResult", "CAMERA_JSON_VERSION", "camera_json_from_v1"]

#: version of the camera model JSON written by :meth:`CalibrationResult.to_dict`
CAMERA_JSON_VERSION = 2


# --------------------------------------------------------------------------- result
@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """A calibrated normal-case camera (one intrinsics set, a pose per image).

    Attributes
    ----------
    method, lens : str
    image_size : (width, height)
    K : (3, 3) ndarray
    k : tuple
        Radial coefficients, OpenCV forward convention, normalised.
    t : tuple
        Tangential ``(p1, p2)`` (OpenCV order).
    R : list of (3, 3) ndarray
        ``R_cam_world`` per image.
    C : list of (3,) ndarray
        Projection centre per image (world mm).
    paths : list of str
    repro_error_px : dict
        ``{"mean", "rms"}`` over all observations (px).
    per_image_rms_px : list of float
    std : dict
        Standard deviation of every free parameter (by name).
    bundle : BundleResult or None
        The final solve (covariance, log, status).
    field_ids, field_xyz : ndarray or None
        The (corrected) field coordinates used in the final solve.
    history : list of dict
        One entry per outer iteration (MCCo).
    stage_xy_mm : list or None
        Stage moves per image when known.
    status, message : solver status and message; ``success``.
    per_image : list of dict or None
        H's SC: every image has its own ``{"K", "k", "t", "std"}``; ``K``,
        ``k``, ``t`` above are then those of the first image.
    std_field_fixed : dict or None
        MCCo: the last solve's own std (corrected field taken as exact).
    nfev, sigma0 : int, float or None
        Solver evaluations and a-posteriori residual sd (px) when they are
        not the ``bundle``'s (MCCo's std comes from a separate linearisation).
    covariance_json : dict or None
        ``{"names", "matrix"}`` read from a file (no ``bundle`` then).
    zhang : dict or None
        The Zhang baseline's chessboard calibration (``n_views``,
        ``repro_error_px``, ``per_image_rms_px``) when the poses were placed
        on the field by resection.

    The value is frozen: a method builds it once (``dataclasses.replace``
    derives a changed copy).
    """

    method: str
    lens: str
    image_size: tuple
    K: np.ndarray
    k: tuple
    t: tuple
    R: list
    C: list
    paths: list
    repro_error_px: dict
    per_image_rms_px: list
    std: dict = field(default_factory=dict)
    bundle: Any = None
    field_ids: np.ndarray | None = None
    field_xyz: np.ndarray | None = None
    history: list = field(default_factory=list)
    stage_xy_mm: list | None = None
    use_stage: bool = False
    conic: bool = False
    status: int = 1
    message: str = ""
    success: bool = True
    time_s: float = 0.0
    per_image: list | None = None
    std_field_fixed: dict | None = None
    nfev: int | None = None
    sigma0: float | None = None
    covariance_json: dict | None = None
    zhang: dict | None = None
    #: The imaging blur measured on the calibration images' dot rims by
    #: depth (``microcal.pipeline.blur``; camera.json key ``blur``).
    blur: dict | None = None

    @property
    def intrinsics(self) -> dict:
        """``{"fx", "fy", "cx", "cy", "s"}`` in px."""
        K = self.K
        return {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                "cy": float(K[1, 2]), "s": float(K[0, 1])}

    def state(self) -> CameraState:
        """The cameras as a :class:`CameraState` (for projection/triangulation)."""
        n_k = len(self.k)
        return CameraState(
            np.array([self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.K[0, 1]]),
            np.array(self.k, float).reshape(n_k), np.array(self.t, float),
            np.array([Rotation.from_matrix(R).as_rotvec() for R in self.R]).reshape(-1, 3),
            np.array(self.C, float).reshape(-1, 3),
        )

    def opencv_distortion(self) -> np.ndarray:
        """OpenCV ``(k1, k2, p1, p2, k3[, k4, k5, k6])``; k4 needs the rational slot
        and is only exact when it is 0 (OpenCV's k4 is a denominator term)."""
        k = list(self.k) + [0.0] * (4 - len(self.k))
        if abs(k[3]) > 0:
            raise CalibrationError("opencv: a k4 (r^8) term has no OpenCV equivalent")
        return np.array([k[0], k[1], self.t[0], self.t[1], k[2]])

    def camera(self, j: int = 0):
        """``microcal.camera.PinholeCamera`` of image ``j``."""
        i = self.intrinsics
        return PinholeCamera(
            fx=i["fx"], fy=i["fy"], cx=i["cx"], cy=i["cy"], s=i["s"],
            distortion=Distortion(k=tuple(self.k), t=tuple(self.t), convention="opencv"),
            R=np.asarray(self.R[j]), C=np.asarray(self.C[j]), image_size=tuple(self.image_size),
        )

    def to_dict(self) -> dict:
        """Camera model JSON (docs/api.md), plus uncertainty and solver info."""
        b = self.bundle
        d: dict = {
            "model": "pinhole",
            "version": CAMERA_JSON_VERSION,
            "method": self.method,
            "lens": self.lens,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K).tolist(),
            "distortion": {"convention": "opencv", "k": [float(x) for x in self.k],
                           "t": [float(x) for x in self.t]},
            "poses": [
                {"path": p, "R_cam_world": np.asarray(R).tolist(), "C_world": np.asarray(C).tolist(),
                 **({"stage_xy_mm": list(self.stage_xy_mm[j])}
                    if self.stage_xy_mm is not None and self.stage_xy_mm[j] is not None else {}),
                 "rms_px": float(self.per_image_rms_px[j]),
                 **({"K": np.asarray(self.per_image[j]["K"]).tolist(),
                     "distortion": {"convention": "opencv",
                                    "k": [float(x) for x in self.per_image[j]["k"]],
                                    "t": [float(x) for x in self.per_image[j]["t"]]},
                     "std": self.per_image[j].get("std", {})} if self.per_image else {})}
                for j, (p, R, C) in enumerate(zip(self.paths, self.R, self.C))
            ],
            "repro_error_px": dict(self.repro_error_px),
            "std": dict(self.std),
            "use_stage": bool(self.use_stage),
            "conic": bool(self.conic),
            "solver": {"status": int(self.status), "message": self.message,
                       "success": bool(self.success), "time_s": float(self.time_s),
                       "nfev": int(self.nfev if self.nfev is not None else (b.nfev if b else 0)),
                       "sigma0_px": (float(self.sigma0) if self.sigma0 is not None
                                     else float(b.sigma0) if b else None)},
            "history": self.history,
        }
        if self.std_field_fixed:
            d["std_field_fixed"] = dict(self.std_field_fixed)
        if self.zhang is not None:
            d["zhang"] = dict(self.zhang)
        if self.blur is not None:
            d["blur"] = dict(self.blur)
        if b is not None and b.covariance is not None:
            names = b.layout.free_names()
            keep = [i for i, n in enumerate(names) if not n.startswith("point")]
            d["covariance"] = {"names": [names[i] for i in keep],
                               "matrix": b.covariance[np.ix_(keep, keep)].tolist()}
        elif self.covariance_json is not None:
            d["covariance"] = self.covariance_json
        if self.field_xyz is not None:
            d["field"] = {"ids": [int(i) for i in self.field_ids],
                          "xyz": np.asarray(self.field_xyz).tolist()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationResult":
        """Read a camera model written by :meth:`to_dict`, of this version or
        of version 1 (:func:`camera_json_from_v1`), or any pinhole JSON with
        ``K``, ``distortion`` (opencv convention) and ``poses``."""
        if not isinstance(d, dict):
            raise InputError(f"camera: expected a JSON object, got {type(d).__name__}")
        if d.get("model") != "pinhole":
            raise InputError(f"camera: expected model 'pinhole', got {d.get('model')!r}")
        version = d.get("version", 1)
        if version == 1:
            d = camera_json_from_v1(d)
        elif version != CAMERA_JSON_VERSION:
            raise InputError(f"camera: version: expected 1 or {CAMERA_JSON_VERSION}, got {version!r}")
        try:
            dist = d["distortion"]
            if dist.get("convention", "opencv") != "opencv":
                raise InputError("camera: only the 'opencv' distortion convention is read here")
            poses = d["poses"]
            st = [p.get("stage_xy_mm") for p in poses]
            per_image = None
            if all("K" in p for p in poses):
                per_image = [{"K": np.array(p["K"], float), "k": tuple(p["distortion"]["k"]),
                              "t": tuple(p["distortion"]["t"]), "std": p.get("std", {})}
                             for p in poses]
            field_d = d.get("field")
            return cls(
                method=d.get("method", "unknown"), lens=d.get("lens", "unknown"),
                image_size=tuple(d["image_size"]), K=np.array(d["K"], float),
                k=tuple(dist.get("k", ())), t=tuple(dist.get("t", (0.0, 0.0))),
                R=[np.array(p["R_cam_world"], float) for p in poses],
                C=[np.array(p["C_world"], float) for p in poses],
                paths=[p.get("path", f"image{j}") for j, p in enumerate(poses)],
                repro_error_px=d.get("repro_error_px", {}),
                per_image_rms_px=[p.get("rms_px", float("nan")) for p in poses],
                std=d.get("std", {}),
                stage_xy_mm=None if all(s is None for s in st) else st,
                use_stage=bool(d.get("use_stage", False)),
                conic=bool(d.get("conic", False)),
                per_image=per_image,
                covariance_json=d.get("covariance"),
                sigma0=(d.get("solver") or {}).get("sigma0_px"),
                std_field_fixed=d.get("std_field_fixed"),
                zhang=d.get("zhang"),
                blur=d.get("blur"),
                field_ids=None if field_d is None else np.array(field_d["ids"], int),
                field_xyz=None if field_d is None else np.array(field_d["xyz"], float),
            )
        except KeyError as e:
            raise InputError(f"camera: missing key {e}") from None


#: version 1 named the principal distances cx, cy and the principal point
#: hx, hy (H's c and h); version 2 uses the ecosystem's fx, fy, cx, cy
_V1_NAMES = {"cx": "fx", "cy": "fy", "hx": "cx", "hy": "cy"}


def _v1_name(name: str) -> str:
    return _V1_NAMES.get(name, name)


def _v1_std(std):
    return {_v1_name(k): v for k, v in std.items()} if isinstance(std, dict) else std


def camera_json_from_v1(d: dict) -> dict:
    """A version-1 camera model JSON as version 2 (a new dict).

    Version 1 named the intrinsics in H's notation (``cx, cy`` the
    principal distances, ``hx, hy`` the principal point) in ``std``,
    ``std_field_fixed``, the per-pose ``std`` and the covariance's ``names``,
    and the poses ``R`` and ``C``; version 2 names them ``fx, fy, cx, cy``
    and ``R_cam_world``, ``C_world``.  ``K`` is the same matrix in both.

    Examples
    --------
    >>> v1 = {"model": "pinhole", "version": 1, "std": {"cx": 0.5, "hx": 0.1},
    ...       "poses": [{"path": "a.png", "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "C": [0, 0, 9]}]}
    >>> v2 = camera_json_from_v1(v1)
    >>> v2["version"], v2["std"], sorted(v2["poses"][0])
    (2, {'fx': 0.5, 'cx': 0.1}, ['C_world', 'R_cam_world', 'path'])
    """
    out = dict(d)
    out["version"] = CAMERA_JSON_VERSION
    if "std" in d:
        out["std"] = _v1_std(d["std"])
    if "std_field_fixed" in d:
        out["std_field_fixed"] = _v1_std(d["std_field_fixed"])
    cov = d.get("covariance")
    if isinstance(cov, dict) and "names" in cov:
        out["covariance"] = {**cov, "names": [_v1_name(n) for n in cov["names"]]}
    poses = []
    for p in d.get("poses") or []:
        q = {k: v for k, v in p.items() if k not in ("R", "C")}
        if "R" in p:
            q["R_cam_world"] = p["R"]
        if "C" in p:
            q["C_world"] = p["C"]
        if "std" in p:
            q["std"] = _v1_std(p["std"])
        poses.append(q)
    if "poses" in d:
        out["poses"] = poses
    return out
