"""The calibration methods selectable by name (H Sec. 2.5.3-2.5.5 and the
baselines): ``dlt``, ``sc``, ``mc``, ``mcco``, ``mcco-joint``, ``zhang``,
``sc2d``, and the :class:`CalibrationResult` they return.

Every method except ``dlt`` and ``zhang`` is a least-squares problem solved
by :func:`microcal.calibrate.bundle.solve_bundle` over a vector laid out by
:class:`microcal.calibrate.params.ParamLayout`.

Examples
--------
>>> calibrate([], "mc", image_size=(2048, 2048))
Traceback (most recent call last):
...
microcal.errors.InputError: correspondences: no images given
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.calibrate.bundle import BundleResult, Observations, project_state, solve_bundle
from microcal.calibrate.dlt import check_geometry, decompose_projection, dlt, homography
from microcal.calibrate.params import CameraState, ParamLayout, lens_spec
from microcal.errors import CalibrationError, DegenerateGeometryError, InputError

__all__ = [
    "METHODS",
    "View",
    "as_views",
    "CalibrationResult",
    "calibrate",
    "resect",
    "detect_chessboard",
]

METHODS = ("dlt", "sc", "mc", "mcco", "mcco-joint", "zhang", "sc2d")


# --------------------------------------------------------------------------- input
@dataclass
class View:
    """The correspondences of one image, as the calibration sees them.

    Attributes
    ----------
    path : str
    ids : (n,) int
    uv : (n, 2) float
        Observed image points (px).
    uv_corr : (n, 2) float or None
        Pre-corrected image points (start values only).
    xyz : (n, 3) float
        Field coordinates (mm).
    kind : (n,) str or None
    diameter_mm : (n,) float or None
        Circle diameter per point (conic model).
    stage_xy_mm : (2,) or None
    """

    path: str
    ids: np.ndarray
    uv: np.ndarray
    xyz: np.ndarray
    uv_corr: np.ndarray | None = None
    kind: np.ndarray | None = None
    diameter_mm: np.ndarray | None = None
    stage_xy_mm: tuple | None = None


def _view_from_dict(d: dict, i: int) -> View:
    pts = d.get("points")
    if pts is None:
        raise InputError(f"correspondences[{i}]: missing key 'points'")
    path = str(d.get("path", f"image{i}"))
    if len(pts) == 0:
        return View(path, np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)))
    try:
        ids = np.array([p["id"] for p in pts], int)
        uv = np.array([[p["u"], p["v"]] for p in pts], float)
        xyz = np.array([[p["X"], p["Y"], p["Z"]] for p in pts], float)
    except KeyError as e:
        raise InputError(f"correspondences[{i}] ({path}): point lacks key {e}") from None
    uvc = None
    if all("u_corr" in p and p["u_corr"] is not None for p in pts):
        uvc = np.array([[p["u_corr"], p["v_corr"]] for p in pts], float)
    kind = np.array([p.get("kind", "dot") for p in pts]) if any("kind" in p for p in pts) else None
    dia = None
    if all("diameter_mm" in p for p in pts):
        dia = np.array([p["diameter_mm"] for p in pts], float)
    st = d.get("stage_xy_mm")
    return View(path, ids, uv, xyz, uvc, kind, dia, None if st is None else tuple(st))


def as_views(correspondences: Any) -> list[View]:
    """Normalise the accepted inputs to a list of :class:`View`.

    Accepts a list of :class:`View`, of ``microcal.correspond.Correspondences``
    objects (attributes ``ids, uv, uv_corrected, xyz, kind``), of dicts
    ``{"path", "points": [{"id", "u", "v", "X", "Y", "Z", ["u_corr", "v_corr"]}]}``
    or the whole ``{"images": [...]}`` document of ``microcal correspond``.
    """
    if isinstance(correspondences, dict) and "images" in correspondences:
        correspondences = correspondences["images"]
    if correspondences is None or len(correspondences) == 0:
        raise InputError("correspondences: no images given")
    out = []
    for i, c in enumerate(correspondences):
        if isinstance(c, View):
            out.append(c)
        elif isinstance(c, dict):
            out.append(_view_from_dict(c, i))
        elif hasattr(c, "uv") and hasattr(c, "xyz"):
            uvc = getattr(c, "uv_corrected", None)
            out.append(View(
                str(getattr(c, "path", None) or f"image{i}"),
                np.asarray(getattr(c, "ids", np.arange(len(c.uv))), int),
                np.asarray(c.uv, float).reshape(-1, 2), np.asarray(c.xyz, float).reshape(-1, 3),
                None if uvc is None else np.asarray(uvc, float).reshape(-1, 2),
                None if getattr(c, "kind", None) is None else np.asarray(c.kind),
                getattr(c, "diameter_mm", None),
                getattr(c, "stage_xy_mm", None),
            ))
        else:
            raise InputError(f"correspondences[{i}]: expected a dict or Correspondences, got {type(c).__name__}")
    for v in out:
        if len(v.ids) != len(v.uv) or len(v.uv) != len(v.xyz):
            raise InputError(f"{v.path}: ids, uv and xyz differ in length")
        if len(np.unique(v.ids)) != len(v.ids):
            raise InputError(f"{v.path}: a marker id occurs twice")
    return out


def _point_table(views: list[View], diameters: dict | None = None):
    """Union of ids over views -> (ids, xyz, rho, Observations indices)."""
    all_ids = np.unique(np.concatenate([v.ids for v in views]))
    xyz = np.full((len(all_ids), 3), np.nan)
    rho = np.zeros(len(all_ids))
    img, pt, uv = [], [], []
    for j, v in enumerate(views):
        p = np.searchsorted(all_ids, v.ids)
        new = np.isnan(xyz[p, 0])
        xyz[p[new]] = v.xyz[new]
        if v.diameter_mm is not None:
            rho[p] = 0.5 * np.asarray(v.diameter_mm, float)
        if v.kind is not None:
            rho[p[np.asarray(v.kind) != "dot"]] = 0.0
        img.append(np.full(len(p), j))
        pt.append(p)
        uv.append(v.uv)
    if diameters:
        for i, pid in enumerate(all_ids):
            if pid in diameters:
                rho[i] = 0.5 * diameters[pid]
    return all_ids, xyz, rho, np.concatenate(img), np.concatenate(pt), np.concatenate(uv)


# --------------------------------------------------------------------------- result
@dataclass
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
    bundle: BundleResult | None = None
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

    @property
    def intrinsics(self) -> dict:
        """``{"cx", "cy", "hx", "hy", "s"}`` in px."""
        K = self.K
        return {"cx": float(K[0, 0]), "cy": float(K[1, 1]), "hx": float(K[0, 2]),
                "hy": float(K[1, 2]), "s": float(K[0, 1])}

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
        from microcal.camera.distortion import Distortion
        from microcal.camera.pinhole import PinholeCamera

        i = self.intrinsics
        return PinholeCamera(
            cx=i["cx"], cy=i["cy"], hx=i["hx"], hy=i["hy"], s=i["s"],
            distortion=Distortion(k=tuple(self.k), t=tuple(self.t), convention="opencv"),
            R=np.asarray(self.R[j]), C=np.asarray(self.C[j]), image_size=tuple(self.image_size),
        )

    def to_dict(self) -> dict:
        """Camera model JSON of docs/calibration.md (plus uncertainty and solver info)."""
        b = self.bundle
        d: dict = {
            "model": "pinhole",
            "version": 1,
            "method": self.method,
            "lens": self.lens,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K).tolist(),
            "distortion": {"convention": "opencv", "k": [float(x) for x in self.k],
                           "t": [float(x) for x in self.t]},
            "poses": [
                {"path": p, "R": np.asarray(R).tolist(), "C": np.asarray(C).tolist(),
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
                       "nfev": int(getattr(self, "_nfev", None) or (b.nfev if b else 0)),
                       "sigma0_px": float(getattr(self, "_sigma0", None) or b.sigma0) if b else None},
            "history": self.history,
        }
        if getattr(self, "std_field_fixed", None):
            d["std_field_fixed"] = dict(self.std_field_fixed)
        if b is not None and b.covariance is not None:
            names = b.layout.free_names()
            keep = [i for i, n in enumerate(names) if not n.startswith("point")]
            d["covariance"] = {"names": [names[i] for i in keep],
                               "matrix": b.covariance[np.ix_(keep, keep)].tolist()}
        elif getattr(self, "_covariance_json", None) is not None:
            d["covariance"] = self._covariance_json
        if self.field_xyz is not None:
            d["field"] = {"ids": [int(i) for i in self.field_ids],
                          "xyz": np.asarray(self.field_xyz).tolist()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationResult":
        """Read a camera model written by :meth:`to_dict` (or any pinhole JSON
        with ``K``, ``distortion`` (opencv convention) and ``poses``)."""
        try:
            if d.get("model") != "pinhole":
                raise InputError(f"camera: expected model 'pinhole', got {d.get('model')!r}")
            dist = d["distortion"]
            if dist.get("convention", "opencv") != "opencv":
                raise InputError("camera: only the 'opencv' distortion convention is read here")
            poses = d["poses"]
            st = [p.get("stage_xy_mm") for p in poses]
            out = cls(
                method=d.get("method", "unknown"), lens=d.get("lens", "unknown"),
                image_size=tuple(d["image_size"]), K=np.array(d["K"], float),
                k=tuple(dist.get("k", ())), t=tuple(dist.get("t", (0.0, 0.0))),
                R=[np.array(p["R"], float) for p in poses],
                C=[np.array(p["C"], float) for p in poses],
                paths=[p.get("path", f"image{j}") for j, p in enumerate(poses)],
                repro_error_px=d.get("repro_error_px", {}),
                per_image_rms_px=[p.get("rms_px", float("nan")) for p in poses],
                std=d.get("std", {}),
                stage_xy_mm=None if all(s is None for s in st) else st,
                use_stage=bool(d.get("use_stage", False)),
                conic=bool(d.get("conic", False)),
            )
            if all("K" in p for p in poses):
                out.per_image = [{"K": np.array(p["K"], float), "k": tuple(p["distortion"]["k"]),
                                  "t": tuple(p["distortion"]["t"]), "std": p.get("std", {})}
                                 for p in poses]
            out._covariance_json = d.get("covariance")
            out._sigma0 = (d.get("solver") or {}).get("sigma0_px")
            if "field" in d:
                out.field_ids = np.array(d["field"]["ids"], int)
                out.field_xyz = np.array(d["field"]["xyz"], float)
            return out
        except KeyError as e:
            raise InputError(f"camera: missing key {e}") from None


# --------------------------------------------------------------------------- start values
def _linear_distortion(K, R, C, uv, xyz, n_k, tangential):
    """Linear least squares for forward distortion given a fixed pinhole."""
    if n_k == 0 and not tangential:
        return np.zeros(0), np.zeros(2)
    xc = (R @ (xyz - C).T).T
    xn = xc[:, :2] / xc[:, 2:3]
    Ki = np.linalg.inv(K)
    xo = (Ki @ np.c_[uv, np.ones(len(uv))].T).T[:, :2]
    r2 = (xn**2).sum(1)
    cols = [np.stack([xn[:, 0] * r2**i, xn[:, 1] * r2**i], 1) for i in range(1, n_k + 1)]
    if tangential:
        x, y = xn[:, 0], xn[:, 1]
        cols.append(np.stack([2 * x * y, r2 + 2 * y * y], 1))
        cols.append(np.stack([r2 + 2 * x * x, 2 * x * y], 1))
    A = np.stack([c.ravel() for c in cols], 1)
    b = (xo - xn).ravel()
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    k = sol[:n_k]
    t = sol[n_k:] if tangential else np.zeros(2)
    return k, t


def _dlt_view(v: View):
    uv = v.uv_corr if v.uv_corr is not None else v.uv
    P = dlt(uv, v.xyz, what=v.path)
    return decompose_projection(P)


def _zhang_closed_form(Hs: list[np.ndarray], image_size) -> np.ndarray:
    """Zhang's closed-form K (zero skew) from plane homographies; with fewer
    than three views the principal point is fixed at the image centre."""
    def vij(H, i, j):
        h = H.T
        return np.array([h[i, 0] * h[j, 0], h[i, 0] * h[j, 1] + h[i, 1] * h[j, 0],
                         h[i, 1] * h[j, 1], h[i, 2] * h[j, 0] + h[i, 0] * h[j, 2],
                         h[i, 2] * h[j, 1] + h[i, 1] * h[j, 2], h[i, 2] * h[j, 2]])
    w, hgt = image_size
    if len(Hs) >= 3:
        V = []
        for H in Hs:
            Hn = H / np.linalg.norm(H[:, 0])
            V.append(vij(Hn, 0, 1))
            V.append(vij(Hn, 0, 0) - vij(Hn, 1, 1))
        V.append([0, 1, 0, 0, 0, 0])  # zero skew
        _, _, Vt = np.linalg.svd(np.array(V))
        B11, B12, B22, B13, B23, B33 = Vt[-1]
        if B11 < 0:
            B11, B12, B22, B13, B23, B33 = -Vt[-1]
        v0 = (B12 * B13 - B11 * B23) / (B11 * B22 - B12**2)
        lam = B33 - (B13**2 + v0 * (B12 * B13 - B11 * B23)) / B11
        if lam / B11 > 0 and lam * B11 / (B11 * B22 - B12**2) > 0:
            a = np.sqrt(lam / B11)
            b = np.sqrt(lam * B11 / (B11 * B22 - B12**2))
            u0 = -B13 * a**2 / lam
            K = np.array([[a, 0, u0], [0, b, v0], [0, 0, 1.0]])
            if np.all(np.isfinite(K)):
                return K
    # principal point at the centre, one focal length from the orthogonality
    cx0, cy0 = (w - 1) / 2, (hgt - 1) / 2
    T = np.array([[1, 0, -cx0], [0, 1, -cy0], [0, 0, 1.0]])
    f2 = []
    for H in Hs:
        h = T @ H
        h1, h2 = h[:, 0], h[:, 1]
        den = -(h1[2] * h2[2])
        if abs(den) > 1e-15:
            f2.append((h1[0] * h2[0] + h1[1] * h2[1]) / den)
        den2 = h1[2] ** 2 - h2[2] ** 2
        if abs(den2) > 1e-15:
            f2.append((h2[0] ** 2 + h2[1] ** 2 - h1[0] ** 2 - h1[1] ** 2) / den2)
    f2 = [f for f in f2 if f > 0]
    f = np.sqrt(np.median(f2)) if f2 else float(max(w, hgt))
    return np.array([[f, 0, cx0], [0, f, cy0], [0, 0, 1.0]])


def _pose_from_homography(K, H):
    A = np.linalg.inv(K) @ H
    lam = 1.0 / np.linalg.norm(A[:, 0])
    if A[2, 2] * lam < 0:  # plane in front of the camera
        lam = -lam
    r1, r2, t = lam * A[:, 0], lam * A[:, 1], lam * A[:, 2]
    Rm = np.stack([r1, r2, np.cross(r1, r2)], 1)
    U, _, Vt = np.linalg.svd(Rm)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R, -R.T @ t


def _is_planar(v: View) -> bool:
    try:
        check_geometry(v.xyz, what=v.path)
        return False
    except DegenerateGeometryError as e:
        if "planar" in str(e):
            return True
        raise


def _initial_state(views: list[View], lens: str, image_size, start=None) -> CameraState:
    """Start values: given ``start``, or DLT per image (3D field), or Zhang's
    closed form from homographies (planar targets)."""
    n_k, tang = lens_spec(lens)
    if start is not None:
        st = start.state() if isinstance(start, CalibrationResult) else start
        intr = np.array(st.intrinsics, float)
        k = np.zeros(n_k)
        k[: min(n_k, len(st.k))] = np.asarray(st.k)[:n_k]
        t = np.array(st.t, float) if tang else np.zeros(2)
        if len(st.rvecs) == len(views):
            return CameraState(intr, k, t, np.array(st.rvecs), np.array(st.C))
        # intrinsics only: poses by resection below
        Ks = intr
        rv, Cs = [], []
        for v in views:
            R, C = _resect_init(st.K, v)
            rv.append(Rotation.from_matrix(R).as_rotvec())
            Cs.append(C)
        return CameraState(Ks, k, t, np.array(rv), np.array(Cs))
    planar = [_is_planar(v) for v in views]
    if any(planar) and not all(planar):
        raise InputError("correspondences: mixes planar and non-planar views")
    if all(planar):
        Hs = [homography(v.xyz[:, :2] if np.ptp(v.xyz[:, 2]) < 1e-9 else _plane_xy(v),
                         v.uv_corr if v.uv_corr is not None else v.uv) for v in views]
        if any(np.ptp(v.xyz[:, 2]) > 1e-9 for v in views):
            raise DegenerateGeometryError("planar views: the target plane must be Z = const")
        K = _zhang_closed_form(Hs, image_size)
        Z0 = [float(v.xyz[0, 2]) for v in views]
        rv, Cs = [], []
        for H, z0 in zip(Hs, Z0):
            R, C = _pose_from_homography(K, H)
            C = C + np.array([0, 0, z0])
            rv.append(Rotation.from_matrix(R).as_rotvec())
            Cs.append(C)
        intr = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0])
        return CameraState(intr, np.zeros(n_k), np.zeros(2), np.array(rv), np.array(Cs))
    dec = [_dlt_view(v) for v in views]
    Kmed = np.median(np.array([d[0] for d in dec]), axis=0)
    intr = np.array([Kmed[0, 0], Kmed[1, 1], Kmed[0, 2], Kmed[1, 2], 0.0])
    rv = np.array([Rotation.from_matrix(d[1]).as_rotvec() for d in dec])
    Cs = np.array([d[2] for d in dec])
    K0, R0, C0 = dec[0]
    k, t = _linear_distortion(K0, R0, C0, views[0].uv, views[0].xyz, n_k, tang)
    return CameraState(intr, k, t, rv, Cs)


def _plane_xy(v):
    return v.xyz[:, :2]


def _resect_init(K, v: View):
    """Pose start for fixed intrinsics: DLT for 3D points, homography for planar."""
    if _is_planar(v):
        H = homography(v.xyz[:, :2], v.uv)
        R, C = _pose_from_homography(K, H)
        return R, C + np.array([0, 0, v.xyz[0, 2]])
    _, R, C = decompose_projection(dlt(v.uv_corr if v.uv_corr is not None else v.uv, v.xyz, what=v.path))
    return R, C


# --------------------------------------------------------------------------- solves
def _subset_view(v: View, keep_ids: set) -> View:
    """The view restricted to the markers in ``keep_ids``."""
    m = np.array([i in keep_ids for i in v.ids.tolist()], bool)
    cut = (lambda a: None if a is None else np.asarray(a)[m])
    return View(v.path, v.ids[m], v.uv[m], v.xyz[m], cut(v.uv_corr), cut(v.kind),
                cut(v.diameter_mm), v.stage_xy_mm)


def _with_points(v: View, xyz_of: dict) -> View:
    """The view with its field coordinates replaced from ``xyz_of`` (id -> XYZ)."""
    xyz = np.array([xyz_of[i] for i in v.ids.tolist()], float).reshape(-1, 3)
    return View(v.path, v.ids, v.uv, xyz, v.uv_corr, v.kind, v.diameter_mm, v.stage_xy_mm)


def _make_obs(views, points_xyz=None, diameters=None):
    ids, xyz, rho, img, pt, uv = _point_table(views, diameters)
    if points_xyz is not None:
        xyz = points_xyz
    return ids, Observations(img=img, pt=pt, uv=uv, points=xyz, rho=rho)


def _result(method, lens, image_size, views, res: BundleResult, obs, ids, stage, use_stage,
            conic, history=None, t_s=0.0) -> CalibrationResult:
    st = res.state
    rms = res.per_image_rms_px(obs.img)
    return CalibrationResult(
        method=method, lens=lens, image_size=tuple(image_size), K=st.K,
        k=tuple(float(x) for x in st.k), t=tuple(float(x) for x in st.t),
        R=[Rotation.from_rotvec(r).as_matrix() for r in st.rvecs], C=[c.copy() for c in st.C],
        paths=[v.path for v in views],
        repro_error_px={"mean": res.mean_px, "rms": res.rms_px},
        per_image_rms_px=[float(x) for x in rms], std=res.std, bundle=res,
        field_ids=ids, field_xyz=(st.points if st.points is not None else obs.points).copy(),
        history=history or [], stage_xy_mm=stage, use_stage=use_stage, conic=conic,
        status=res.status, message=res.message, success=res.success, time_s=t_s,
    )


def _stage_list(views, stage_xy_mm):
    if stage_xy_mm is not None:
        st = np.asarray(stage_xy_mm, float)
        if st.shape != (len(views), 2):
            raise InputError(f"stage_xy_mm: expected ({len(views)}, 2), got {st.shape}")
        return [tuple(map(float, s)) for s in st]
    if all(v.stage_xy_mm is not None for v in views):
        return [tuple(map(float, v.stage_xy_mm)) for v in views]
    return None


def _solve_mc(views, lens, image_size, *, state0, stage, use_stage, conic, fix, points_xyz=None,
              diameters=None, max_nfev=200, point_sd_mm=None):
    ids, obs = _make_obs(views, points_xyz, diameters)
    if conic and not np.any(obs.rho > 0):
        raise InputError("conic: no marker diameters known (give diameter_mm or a target)")
    layout = ParamLayout(len(views), lens, stage_xy_mm=stage if use_stage else None,
                         frozen=frozenset(fix))
    if use_stage:
        if stage is None:
            raise InputError("use_stage: every image needs stage_xy_mm")
        # one rotation (mean of the per-image ones), one reference centre
        Rm = Rotation.from_rotvec(state0.rvecs).mean()
        st0 = np.asarray(stage, float)
        C_ref = np.mean(state0.C - np.c_[st0, np.zeros(len(st0))], axis=0)
        state0 = CameraState(state0.intrinsics, state0.k, state0.t,
                             np.repeat(Rm.as_rotvec()[None], len(views), 0),
                             C_ref[None] + np.c_[st0, np.zeros(len(st0))])
    x0 = layout.pack(state0)
    res = solve_bundle(layout, x0, obs, conic=conic, max_nfev=max_nfev, point_sd_mm=point_sd_mm)
    return ids, obs, res


def _default_fix(fix, fix_skew):
    fix = tuple(fix or ())
    if fix_skew and "s" not in fix and "intrinsics" not in fix:
        fix = fix + ("s",)
    return fix


def calibrate(
    correspondences: Sequence,
    method: str,
    lens: str = "k1-k2",
    image_size: tuple = (2048, 2048),
    *,
    stage_xy_mm=None,
    use_stage: bool = False,
    conic: bool = False,
    start=None,
    fix: Sequence[str] = (),
    fix_skew: bool = True,
    diameters: dict | None = None,
    max_iter: int = 10,
    datum: str = "prior",
    field_sd_um: float = 5.0,
    prior_px: float | None = None,
    image: int | None = None,
    mcco_datum: str = "none",
    mcco_points: str = "triangulated",
    zhang_flags: int | None = None,
) -> CalibrationResult:
    """Calibrate a normal-case camera from 2D-3D correspondences.

    Parameters
    ----------
    correspondences : list
        One entry per image (see :func:`as_views`).  For ``zhang`` and
        ``sc2d`` the views of a planar target.
    method : str
        ``"dlt"`` (H Eq. 17, per image; the shared K is the median),
        ``"sc"`` (H Eq. 18, LM over all parameters of one image: by default
        every image is calibrated on its own, with its own intrinsics, as H's
        SC; with ``image=j`` image j's intrinsics are used for all and the
        other images get their pose by resection),
        ``"mc"`` (shared intrinsics, a pose per image, H Eq. 19),
        ``"mcco"`` (H Sec. 2.5.5: triangulate the field from all views,
        replace its coordinates, recalibrate, until the reprojection error
        stops falling or ``max_iter``), ``"mcco-joint"`` (one bundle
        adjustment over cameras and field points, datum fixed),
        ``"zhang"`` (cv2.calibrateCamera on planar views), ``"sc2d"``
        (single planar view: principal point at the image centre and the
        principal distance from the view's homography held, pose and lens
        fitted).
    lens : str
        Lens model, see :data:`microcal.calibrate.params.LENS_MODELS`.
    image_size : (width, height)
    stage_xy_mm : (M, 2) array, optional
        Recorded stage moves (else taken from the views when all have them).
    use_stage : bool
        mc/mcco: cameras share one rotation and differ only by the stage
        moves (``C_j = C_ref + (dx_j, dy_j, 0)``).
    conic : bool
        Fit the centre of each marker's projected circle outline instead of
        the projected centre (needs marker diameters).
    start : CalibrationResult or CameraState, optional
        Start values instead of the DLT / homography start.
    fix : sequence of str
        Parameters or groups held at their start values.
    fix_skew : bool
        Hold the skew at 0 (default).
    diameters : dict, optional
        Marker id -> circle diameter (mm), for ``conic``.
    max_iter : int
        Outer iterations of ``mcco``.
    datum : str
        ``mcco-joint``: ``"prior"`` (default: inner constraints plus a prior
        of ``field_sd_um`` on every point against its nominal coordinates,
        weighted against ``prior_px`` image noise; this keeps the normal
        case's depth-relief/principal-distance mode fixed), ``"inner"`` (no
        net similarity motion of the field against its nominal coordinates:
        free network) or ``"three-points"`` (two points fixed, Z of a third).
    field_sd_um, prior_px : float
        The field's manufacturing tolerance (um, per coordinate; the
        standard deviations of ``mc`` and ``mcco`` count it as an error
        shared by the images) and the image noise (px) that weight the prior
        of ``datum="prior"``.  ``prior_px=None`` (default): the image noise is
        estimated from the image residuals' own redundancy (variance
        component estimation), so the prior weighs what the images do not
        determine by the stated tolerance and nothing else.
    mcco_datum : {"nominal", "similarity", "none"}
        ``mcco``: the triangulated field is the field only up to the datum
        of the cameras it was triangulated with; before it replaces the
        field coordinates its net similarity motion against the nominal
        field (``"similarity"``), and also its net scale of the relief in Z
        (``"nominal"``: the relief of the field's levels is known far
        better than the calibration determines it), can be removed.
        ``"none"`` (default): H Sec. 2.5.5 as printed.  Measured on the
        simulated presets: "nominal" brings the principal distance within
        2 sd of the truth (none: 3-6 sd) but raises the glass-field error
        (10 mm: 2.16 against 1.78 um RMS).
    mcco_points : {"triangulated", "all"}
        ``mcco``: which points recalibrate the camera in the loop.
        ``"triangulated"`` (default; H Sec. 2.5.5: "these points were used to
        recalibrate"): the points seen in two or more views, whose
        coordinates the loop corrects; ``"all"``: also the points seen once,
        at their nominal coordinates (their manufacturing deviations then
        bias the cameras: measured on the 10 mm preset, principal point
        +2.6 / -2.8 sd and principal distance +2.7 sd against <= 1 sd).
    image : int, optional
        The image used by ``sc`` (see above) / ``sc2d`` (default 0).
    zhang_flags : int, optional
        cv2.calibrateCamera flags for ``zhang`` (default
        ``CALIB_FIX_ASPECT_RATIO``).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    InputError
        Unknown method or lens, malformed correspondences.
    DegenerateGeometryError
        Planar, collinear or too few points for the method.
    """
    if method not in METHODS:
        raise InputError(f"method: unknown method {method!r}; expected one of {list(METHODS)}")
    lens_spec(lens)
    views = as_views(correspondences)
    t0 = time.perf_counter()
    stage = _stage_list(views, stage_xy_mm)
    fixx = _default_fix(fix, fix_skew)
    if use_stage and method not in ("mc", "mcco", "mcco-joint", "sc", "sc2d"):
        raise InputError(f"use_stage: not available for method {method!r}")

    if method == "dlt":
        dec = [_dlt_view(v) for v in views]
        K = np.median(np.array([d[0] for d in dec]), axis=0)
        ids, obs = _make_obs(views)
        n_k = lens_spec(lens)[0]
        st = CameraState(np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]), np.zeros(n_k),
                         np.zeros(2), np.array([Rotation.from_matrix(d[1]).as_rotvec() for d in dec]),
                         np.array([d[2] for d in dec]))
        uv = project_state(st, obs.img, obs.points[obs.pt])
        r = uv - obs.uv
        d2 = (r**2).sum(1)
        per = [float(np.sqrt(d2[obs.img == j].mean())) for j in range(len(views))]
        return CalibrationResult(
            "dlt", lens, tuple(image_size), K, tuple(np.zeros(n_k)), (0.0, 0.0),
            [d[1] for d in dec], [d[2] for d in dec], [v.path for v in views],
            {"mean": float(np.sqrt(d2).mean()), "rms": float(np.sqrt(d2.mean()))}, per,
            field_ids=ids, field_xyz=obs.points, stage_xy_mm=stage, status=1,
            message="linear DLT per image (K = median)", time_s=time.perf_counter() - t0,
        )

    if method == "zhang":
        return _zhang(views, lens, image_size, zhang_flags, stage, t0)

    if method == "sc" and image is None:
        # H Sec. 2.5.3 for every image on its own: own intrinsics, lens, pose
        singles = [calibrate([v], "sc", lens, image_size, conic=conic, start=None, fix=fix,
                             fix_skew=fix_skew, diameters=diameters, image=0) for v in views]
        first = singles[0]
        alld = np.concatenate([np.linalg.norm(r.bundle.residuals_px, axis=1) for r in singles])
        out = CalibrationResult(
            "sc", lens, tuple(image_size), first.K, first.k, first.t,
            [r.R[0] for r in singles], [r.C[0] for r in singles], [v.path for v in views],
            {"mean": float(alld.mean()), "rms": float(np.sqrt(np.mean(alld**2)))},
            [r.per_image_rms_px[0] for r in singles], std=first.std, bundle=None,
            stage_xy_mm=stage, conic=conic, status=min(r.status for r in singles),
            message="independent single-image calibrations (H SC)",
            success=all(r.success for r in singles), time_s=time.perf_counter() - t0,
            per_image=[{"K": r.K, "k": r.k, "t": r.t, "std": r.std} for r in singles],
        )
        return out
    if image is None:
        image = 0
    if method in ("sc", "sc2d"):
        if not 0 <= image < len(views):
            raise InputError(f"image: index {image} out of range for {len(views)} images")
        v = views[image]
        if method == "sc" and _is_planar(v):
            raise DegenerateGeometryError(f"{v.path}: sc needs a 3D field; use sc2d for a planar one")
        if method == "sc2d" and not _is_planar(v):
            raise InputError(f"{v.path}: sc2d expects a planar target")
        fx = fixx
        if method == "sc2d":
            # one view of a plane does not fix the principal distance stably:
            # it comes from the closed form of that view's homography
            # (principal point at the image centre, cx = cy) and is held
            fx = tuple(fx) + ("hx", "hy", "cx", "cy")
        st0 = _initial_state([v], lens, image_size, start=start)
        if method == "sc2d":
            w, h = image_size
            f = 0.5 * (st0.intrinsics[0] + st0.intrinsics[1])
            st0.intrinsics[:4] = [f, f, (w - 1) / 2, (h - 1) / 2]
        ids1, obs1, res1 = _solve_mc([v], lens, image_size, state0=st0, stage=None,
                                     use_stage=False, conic=conic, fix=fx, diameters=diameters)
        single = _result(method, lens, image_size, [v], res1, obs1, ids1, None, False, conic)
        if len(views) == 1:
            single.time_s = time.perf_counter() - t0
            return single
        # poses of the other images: from the stage moves (normal case) when
        # asked and known, else by resection with the intrinsics held
        if use_stage and stage is not None:
            Rj = [single.R[0]] * len(views)
            d0 = np.r_[stage[image], 0.0]
            Cj = [single.C[0] + np.r_[s, 0.0] - d0 for s in stage]
            ids, obs = _make_obs(views, diameters=diameters)
            layout = ParamLayout(len(views), lens, frozen=frozenset(("intrinsics", "distortion", "poses")) )
            stf = CameraState(res1.state.intrinsics, res1.state.k, res1.state.t,
                              np.array([Rotation.from_matrix(R).as_rotvec() for R in Rj]), np.array(Cj))
            uv = project_state(stf, obs.img, obs.points[obs.pt], obs.rho[obs.pt] if conic else None)
            d2 = ((uv - obs.uv) ** 2).sum(1)
            per = [float(np.sqrt(d2[obs.img == j].mean())) for j in range(len(views))]
            out = single
            out.R, out.C, out.paths = Rj, Cj, [x.path for x in views]
            out.repro_error_px = {"mean": float(np.sqrt(d2).mean()), "rms": float(np.sqrt(d2.mean()))}
            out.per_image_rms_px = per
            out.stage_xy_mm = stage
            out.use_stage = True
            out.time_s = time.perf_counter() - t0
            del layout
            return out
        out = resect(single, views, conic=conic, diameters=diameters)
        out.method = method
        out.std = single.std
        out.bundle = single.bundle
        out.stage_xy_mm = stage
        out.time_s = time.perf_counter() - t0
        return out

    # multi-image methods
    st0 = _initial_state(views, lens, image_size, start=start)
    if start is None and not all(_is_planar(v) for v in views):
        # H Sec. 2.5.4: a first free solve (no shared-stage constraint)
        pass
    sd_mm = field_sd_um * 1e-3 if field_sd_um else None
    # the field-deviation covariance only where it is the one reported (mc)
    ids, obs, res = _solve_mc(views, lens, image_size, state0=st0, stage=stage,
                              use_stage=use_stage, conic=conic, fix=fixx, diameters=diameters,
                              point_sd_mm=sd_mm if method == "mc" else None)
    history = [{"iteration": 0, "rms_px": res.rms_px, "mean_px": res.mean_px,
                "status": res.status}]
    if method == "mc":
        return _result("mc", lens, image_size, views, res, obs, ids, stage, use_stage, conic,
                       history, time.perf_counter() - t0)

    if method == "mcco":
        from microcal.measure.triangulate import triangulate_state

        if mcco_points not in ("triangulated", "all"):
            raise InputError(f"mcco_points: expected 'triangulated' or 'all', got {mcco_points!r}")
        cur = dict(zip(ids.tolist(), obs.points.copy()))
        nominal = dict(cur)
        loop_views = views
        if mcco_points == "triangulated":
            # H Sec. 2.5.5: "these points" (the triangulated ones) recalibrate
            # the camera.  A point seen in one view cannot be triangulated; at
            # its nominal coordinates its manufacturing deviation would pull
            # the cameras (on the 10 mm preset: the principal point 10+ sd)
            nview0 = np.bincount(obs.pt, minlength=len(ids))
            keep_ids = set(ids[nview0 >= 2].tolist())
            sub = [_subset_view(v, keep_ids) for v in views]
            if all(len(v.ids) >= 6 for v in sub):
                loop_views = sub
        best = (res, obs, ids)
        for it in range(1, max_iter + 1):
            bres, bobs, bids = best
            X, nview = triangulate_state(bres.state, bobs.img, bobs.pt, bobs.uv, len(bobs.points),
                                         rho=bobs.rho if conic else None)
            ok = nview >= 2
            okids = bids[ok]
            Xd = _datum(X[ok], np.array([nominal[i] for i in okids.tolist()]), mcco_datum)
            new = dict(cur)
            new.update(zip(okids.tolist(), Xd))
            lv = [_with_points(v, new) for v in loop_views]
            ids_i, obs_i, res_i = _solve_mc(
                lv, lens, image_size, state0=bres.state, stage=stage, use_stage=use_stage,
                conic=conic, fix=fixx, diameters=diameters)
            history.append({"iteration": it, "rms_px": res_i.rms_px, "mean_px": res_i.mean_px,
                            "status": res_i.status, "n_corrected": int(ok.sum()),
                            "n_points": int(len(ids_i))})
            if res_i.rms_px >= bres.rms_px * (1 - 1e-4):
                if res_i.rms_px < bres.rms_px:
                    best = (res_i, obs_i, ids_i)
                break
            best = (res_i, obs_i, ids_i)
            cur = new
        res, obs, ids_b = best
        out = _result("mcco", lens, image_size, views, res, obs, ids_b, stage, use_stage, conic,
                      history, time.perf_counter() - t0)
        # The covariance of the last solve treats the corrected field as exact
        # (kept as std_field_fixed).  MCCo's loop is block-coordinate descent
        # of a free-network bundle: along the network's flat modes (the
        # normal case's translation-only motion leaves the principal distance
        # and the field's relief scale nearly free together) it cannot move
        # far from its MC start, so there its error is MC's.  The reported
        # std is therefore MC's, with the field deviations as shared errors
        # (field_sd_um).  Over 10 seeded synthetic calibrations: rms of
        # (estimate - truth) / std = 1.16, 1.16, 0.87, 0.73 for cx, cy, hx,
        # hy, against 2.9 with the last solve's own covariance.
        if sd_mm:
            # MC's sandwich, linearised at MCCo's own solution (no step taken)
            sw = solve_bundle(res.layout, res.x, obs, conic=conic, max_nfev=1, point_sd_mm=sd_mm)
            out.std_field_fixed = out.std
            out._nfev = res.nfev
            out._sigma0 = res.sigma0
            out.std = dict(sw.std)
            out.bundle = sw
        return out

    # mcco-joint: cameras and field points in one adjustment
    layout = ParamLayout(len(views), lens, n_points=len(obs.points),
                         stage_xy_mm=stage if use_stage else None, frozen=frozenset(fixx))
    st1 = res.state.copy()
    st1.points = obs.points.copy()
    dw = 0.0
    if datum in ("inner", "prior"):
        dw = 1e4
    elif datum == "three-points":
        layout = layout.freeze(*_three_point_datum(obs.points))
    else:
        raise InputError(f"datum: expected 'prior', 'inner' or 'three-points', got {datum!r}")
    nview = np.bincount(obs.pt, minlength=len(obs.points))
    if np.any(nview < 2) and datum != "prior":
        # without a prior, points seen once cannot move against the cameras:
        # hold them (under the prior they are parameters like the others)
        lone = np.flatnonzero(nview < 2)
        layout = layout.freeze(*[f"point{p}.{a}" for p in lone for a in "XYZ"])
    entry = {"iteration": 1, "joint": True}
    if datum == "prior":
        resj, entry["prior_px"] = _solve_with_prior(layout, layout.pack(st1), obs, conic, dw,
                                                    field_sd_um, prior_px)
    else:
        resj = solve_bundle(layout, layout.pack(st1), obs, conic=conic, datum_weight=dw, max_nfev=200)
    history.append({**entry, "rms_px": resj.rms_px, "mean_px": resj.mean_px, "status": resj.status})
    return _result("mcco-joint", lens, image_size, views, resj, obs, ids, stage, use_stage, conic,
                   history, time.perf_counter() - t0)


def _datum(X: np.ndarray, X0: np.ndarray, how: str) -> np.ndarray:
    """Remove the net similarity (and Z relief scale) motion of X against X0."""
    if how == "none":
        return X
    if how not in ("nominal", "similarity"):
        raise InputError(f"mcco_datum: expected 'nominal', 'similarity' or 'none', got {how!r}")
    from microcal.geometry import umeyama

    Y = np.array(X, float)
    for _ in range(20 if how == "nominal" else 1):  # alternate the two fits
        s, R, t = umeyama(Y, X0, with_scale=True)
        Y = s * Y @ R.T + t
        if how == "nominal":
            zc = Y[:, 2] - Y[:, 2].mean()
            z0 = X0[:, 2] - X0[:, 2].mean()
            den = float(zc @ zc)
            if den > 0:
                Y[:, 2] = Y[:, 2].mean() + zc * float(zc @ z0) / den
    return Y


def _solve_with_prior(layout, x0, obs, conic, datum_weight, field_sd_um, prior_px,
                      max_nfev=200, max_rounds=4):
    """Joint adjustment under the field prior.  The prior's weight is the
    ratio of image noise to field tolerance; when ``prior_px`` is None the
    image noise is estimated from the image rows' own variance component
    and the solve repeated until it changes by < 2 % (Helmert's variance
    component estimation with the field tolerance held known).  Returns the
    solution and the image noise used."""
    s_img = float(prior_px) if prior_px else 0.05
    res = None
    for _ in range(1 if prior_px else max_rounds):
        res = solve_bundle(layout, x0 if res is None else res.x, obs, conic=conic,
                           datum_weight=datum_weight,
                           prior_weight=s_img / (field_sd_um * 1e-3), max_nfev=max_nfev,
                           noise="images")
        est = res.sigma_img
        if prior_px or not np.isfinite(est) or est <= 0:
            break
        done = abs(est - s_img) <= 0.02 * s_img
        s_img = est
        if done:
            break
    return res, s_img


def _three_point_datum(P: np.ndarray) -> list[str]:
    """Two far-apart points fixed fully, the Z of a third far from their line."""
    c = P.mean(0)
    a = int(np.argmax(np.linalg.norm(P - c, axis=1)))
    b = int(np.argmax(np.linalg.norm(P - P[a], axis=1)))
    ab = P[b] - P[a]
    ab /= np.linalg.norm(ab)
    d = P - P[a]
    perp = np.linalg.norm(d - np.outer(d @ ab, ab), axis=1)
    c3 = int(np.argmax(perp))
    return [f"point{a}.X", f"point{a}.Y", f"point{a}.Z", f"point{b}.X", f"point{b}.Y",
            f"point{b}.Z", f"point{c3}.Z"]


def resect(cal: CalibrationResult, correspondences, *, conic=False, diameters=None) -> CalibrationResult:
    """Poses of new images with the intrinsics and lens of ``cal`` held.

    Returns a :class:`CalibrationResult` with ``cal``'s intrinsics and one
    pose per given image (each pose solved on its own image).
    """
    views = as_views(correspondences)
    st = cal.state()
    n_k = len(cal.k)
    lens = cal.lens if cal.lens in ("none", "k1", "k1-k2", "k1-k3", "k1-k4", "k1-k4-t1-t2",
                                    "opencv", "k1-k2-t1-t2") else "k1-k4-t1-t2"
    n_k_l, tang = lens_spec(lens)
    k = np.zeros(n_k_l)
    k[: min(n_k, n_k_l)] = np.asarray(cal.k)[:n_k_l]
    rv, Cs = [], []
    for v in views:
        R, C = _resect_init(cal.K, v)
        rv.append(Rotation.from_matrix(R).as_rotvec())
        Cs.append(C)
    st0 = CameraState(st.intrinsics, k, np.asarray(cal.t, float), np.array(rv), np.array(Cs))
    ids, obs, res = _solve_mc(views, lens, cal.image_size, state0=st0, stage=None, use_stage=False,
                              conic=conic, fix=("intrinsics", "distortion"), diameters=diameters)
    out = _result(cal.method, lens, cal.image_size, views, res, obs, ids, None, False, conic)
    return out


# --------------------------------------------------------------------------- zhang
def detect_chessboard(images: Sequence, pattern=(9, 6), square_mm: float = 1.0, *,
                      paths: Sequence[str] | None = None) -> list[View]:
    """Chessboard inner corners by cv2.findChessboardCorners + cornerSubPix.

    Parameters
    ----------
    images : sequence of (H, W) uint8 arrays
    pattern : (cols, rows) inner corners
    square_mm : float
    paths : names for the views

    Returns
    -------
    list of View
        One per image where the board was found (planar, Z = 0, ids
        ``row * cols + col``); images without a board are left out.
    """
    import cv2

    cols, rows = pattern
    obj = np.zeros((rows * cols, 3))
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    out = []
    for i, img in enumerate(images):
        g = np.asarray(img)
        if g.dtype != np.uint8:
            g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        ok, corners = cv2.findChessboardCorners(g, (cols, rows), None)
        if not ok:
            continue
        corners = cv2.cornerSubPix(g, corners, (11, 11), (-1, -1), crit)
        name = paths[i] if paths is not None else f"image{i}"
        out.append(View(str(name), np.arange(rows * cols), corners.reshape(-1, 2).astype(float),
                        obj.copy()))
    return out


def _zhang(views, lens, image_size, flags, stage, t0) -> CalibrationResult:
    import cv2

    for v in views:
        if not _is_planar(v):
            raise InputError(f"{v.path}: zhang expects planar views (Z = const)")
    n_k, tang = lens_spec(lens)
    if flags is None:
        flags = cv2.CALIB_FIX_ASPECT_RATIO
    if not tang:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if n_k < 3:
        flags |= cv2.CALIB_FIX_K3
    if n_k < 2:
        flags |= cv2.CALIB_FIX_K2
    if n_k < 1:
        flags |= cv2.CALIB_FIX_K1
    if n_k > 3:
        raise InputError("zhang: OpenCV's polynomial model has at most k1-k3 (use lens k1-k3 or opencv)")
    objp = [np.c_[v.xyz[:, :2], np.zeros(len(v.xyz))].astype(np.float32) for v in views]
    imgp = [v.uv.astype(np.float32).reshape(-1, 1, 2) for v in views]
    rms, K, dist, rvecs, tvecs, sd_in, _, _ = cv2.calibrateCameraExtended(
        objp, imgp, tuple(int(x) for x in image_size), None, None, flags=flags)
    dist = np.asarray(dist).ravel()
    # OpenCV's standard deviations (its covariance, scaled by the residuals)
    sd_in = np.asarray(sd_in, float).ravel()
    std = {}
    for name, i in (("cx", 0), ("cy", 1), ("hx", 2), ("hy", 3), ("k1", 4), ("k2", 5),
                    ("t1", 6), ("t2", 7), ("k3", 8)):
        if i < len(sd_in) and sd_in[i] > 0:
            std[name] = float(sd_in[i])
    if flags & cv2.CALIB_FIX_ASPECT_RATIO:
        # OpenCV reports the free focal length (fy) and 0 for the tied fx
        f_sd = max(std.get("cx", 0.0), std.get("cy", 0.0))
        if f_sd > 0:
            std["cx"] = std["cy"] = f_sd
    Rs, Cs = [], []
    for rv, tv, v in zip(rvecs, tvecs, views):
        R = cv2.Rodrigues(rv)[0]
        C = -R.T @ np.asarray(tv).ravel() + np.array([0, 0, v.xyz[0, 2]])
        Rs.append(R)
        Cs.append(C)
    k = tuple(float(x) for x in [dist[0], dist[1], dist[4]][:n_k])
    t = (float(dist[2]), float(dist[3])) if tang else (0.0, 0.0)
    per = []
    for v, rv, tv in zip(views, rvecs, tvecs):
        pr, _ = cv2.projectPoints(np.c_[v.xyz[:, :2], np.zeros(len(v.xyz))], rv, tv, K, dist)
        per.append(float(np.sqrt(np.mean(np.sum((pr.reshape(-1, 2) - v.uv) ** 2, 1)))))
    allr = np.concatenate([
        np.linalg.norm(cv2.projectPoints(np.c_[v.xyz[:, :2], np.zeros(len(v.xyz))], rv, tv, K, dist)[0]
                       .reshape(-1, 2) - v.uv, axis=1) for v, rv, tv in zip(views, rvecs, tvecs)])
    return CalibrationResult(
        "zhang", lens, tuple(image_size), K, k, t, Rs, Cs, [v.path for v in views],
        {"mean": float(allr.mean()), "rms": float(np.sqrt(np.mean(allr**2))),
         "opencv_rms": float(rms)}, per, std=std, stage_xy_mm=None, status=1,
        message=f"cv2.calibrateCamera flags={flags}", time_s=time.perf_counter() - t0,
    )
