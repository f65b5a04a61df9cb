"""The calibration methods selectable by name (H Sec. 2.5.3-2.5.5 and the
baselines): ``dlt``, ``sc``, ``mc``, ``mcco``, ``mcco-joint``, ``zhang``,
``sc2d``, each returning a :class:`microcal.camera.rig.CalibrationResult`.

Every method except ``dlt`` and ``zhang`` is a least-squares problem solved
by :func:`microcal.calibrate.bundle.solve_bundle` over a vector laid out by
:class:`microcal.camera.params.ParamLayout`.

Examples
--------
>>> calibrate([], "mc", image_size=(2048, 2048))
Traceback (most recent call last):
...
microcal.errors.InputError: correspondences: no images given
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from microcal import limits
from microcal.calibrate.bundle import BundleResult, Observations, project_state, solve_bundle
from microcal.calibrate.dlt import check_geometry, decompose_projection, dlt, homography
from microcal.camera.params import CameraState, ParamLayout, lens_spec
from microcal.camera.observations import Correspondences, as_correspondences
from microcal.camera.rig import CalibrationResult
from microcal.camera.triangulate import triangulate_state
from microcal.errors import CalibrationError, DegenerateGeometryError, InputError
from microcal.geometry import umeyama

__all__ = [
    "METHODS",
    "Correspondences",
    "as_correspondences",
    "CalibrationResult",
    "calibrate",
    "resect",
    "zhang_on_field",
    "detect_chessboard",
    "METHOD_TABLE",
    "SingleOptions",
    "McOptions",
    "MccoOptions",
    "JointOptions",
    "ZhangOptions",
]

METHODS = ("dlt", "sc", "mc", "mcco", "mcco-joint", "zhang", "sc2d")


def _point_table(views: list[Correspondences], diameters: dict | None = None):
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


def _dlt_view(v: Correspondences):
    uv = v.uv_corrected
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


def _is_planar(v: Correspondences) -> bool:
    try:
        check_geometry(v.xyz, what=v.path)
        return False
    except DegenerateGeometryError as e:
        if "planar" in str(e):
            return True
        raise


def _initial_state(views: list[Correspondences], lens: str, image_size, start=None) -> CameraState:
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
                         v.uv_corrected) for v in views]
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


def _resect_init(K, v: Correspondences):
    """Pose start for fixed intrinsics: DLT for 3D points, homography for planar."""
    if _is_planar(v):
        H = homography(v.xyz[:, :2], v.uv)
        R, C = _pose_from_homography(K, H)
        return R, C + np.array([0, 0, v.xyz[0, 2]])
    _, R, C = decompose_projection(dlt(v.uv_corrected, v.xyz, what=v.path))
    return R, C


# --------------------------------------------------------------------------- solves
def _subset_view(v: Correspondences, keep_ids: set) -> Correspondences:
    """The view restricted to the markers in ``keep_ids``."""
    m = np.array([i in keep_ids for i in v.ids.tolist()], bool)
    cut = (lambda a: None if a is None else np.asarray(a)[m])
    return replace(v, ids=v.ids[m], uv=v.uv[m], uv_corrected=v.uv_corrected[m], xyz=v.xyz[m],
                   kind=v.kind[m], axes_px=v.axes_px[m], angle_deg=v.angle_deg[m],
                   diameter_mm=cut(v.diameter_mm))


def _with_points(v: Correspondences, xyz_of: dict) -> Correspondences:
    """The view with its field coordinates replaced from ``xyz_of`` (id -> XYZ)."""
    xyz = np.array([xyz_of[i] for i in v.ids.tolist()], float).reshape(-1, 3)
    return replace(v, xyz=xyz)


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


# --------------------------------------------------------------------------- options
@dataclass(frozen=True)
class Common:
    """What every method is given: the lens, the image, the stage and the
    parameters held (``fix`` with the skew default applied)."""

    lens: str
    image_size: tuple
    stage: list | None
    use_stage: bool
    conic: bool
    start: Any
    fix: tuple
    fix_given: tuple
    fix_skew: bool
    diameters: dict | None
    t0: float


@dataclass(frozen=True)
class SingleOptions:
    """``sc`` / ``sc2d``: the image calibrated (``sc``: None = every image on
    its own, H's SC; ``sc2d``: default 0)."""

    image: int | None = None


@dataclass(frozen=True)
class McOptions:
    """``mc``: the field's manufacturing tolerance the standard deviations count."""

    field_sd_um: float = 5.0


@dataclass(frozen=True)
class MccoOptions:
    """``mcco``: outer iterations, datum of the triangulated field, the points
    that recalibrate, and the field tolerance of the reported std."""

    max_iter: int = 10
    datum: str = "none"
    points: str = "triangulated"
    field_sd_um: float = 5.0


@dataclass(frozen=True)
class JointOptions:
    """``mcco-joint``: the datum, and the prior's field tolerance and image noise."""

    datum: str = "prior"
    field_sd_um: float = 5.0
    prior_px: float | None = None


@dataclass(frozen=True)
class ZhangOptions:
    """``zhang``: cv2.calibrateCamera flags (None: ``CALIB_FIX_ASPECT_RATIO``)."""

    flags: int | None = None


def _repro(d2: np.ndarray) -> dict:
    return {"mean": float(np.sqrt(d2).mean()), "rms": float(np.sqrt(d2.mean()))}


# --------------------------------------------------------------------------- methods
def _calibrate_dlt(views, method, c: Common, opts) -> CalibrationResult:
    """H Eq. 17 per image; the shared K is the median of the images' K."""
    dec = [_dlt_view(v) for v in views]
    K = np.median(np.array([d[0] for d in dec]), axis=0)
    ids, obs = _make_obs(views)
    n_k = lens_spec(c.lens)[0]
    st = CameraState(np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]), np.zeros(n_k),
                     np.zeros(2), np.array([Rotation.from_matrix(d[1]).as_rotvec() for d in dec]),
                     np.array([d[2] for d in dec]))
    uv = project_state(st, obs.img, obs.points[obs.pt])
    d2 = ((uv - obs.uv) ** 2).sum(1)
    per = [float(np.sqrt(d2[obs.img == j].mean())) for j in range(len(views))]
    return CalibrationResult(
        "dlt", c.lens, tuple(c.image_size), K, tuple(np.zeros(n_k)), (0.0, 0.0),
        [d[1] for d in dec], [d[2] for d in dec], [v.path for v in views], _repro(d2), per,
        field_ids=ids, field_xyz=obs.points, stage_xy_mm=c.stage, status=1,
        message="linear DLT per image (K = median)", time_s=time.perf_counter() - c.t0,
    )


def _calibrate_zhang(views, method, c: Common, opts: ZhangOptions) -> CalibrationResult:
    return _zhang(views, c.lens, c.image_size, opts.flags, c.stage, c.t0)


def _calibrate_sc_each(views, c: Common) -> CalibrationResult:
    """H Sec. 2.5.3 for every image on its own: own intrinsics, lens, pose."""
    singles = [calibrate([v], "sc", c.lens, c.image_size, conic=c.conic, start=None, fix=c.fix_given,
                         fix_skew=c.fix_skew, diameters=c.diameters, image=0) for v in views]
    first = singles[0]
    alld = np.concatenate([np.linalg.norm(r.bundle.residuals_px, axis=1) for r in singles])
    return CalibrationResult(
        "sc", c.lens, tuple(c.image_size), first.K, first.k, first.t,
        [r.R[0] for r in singles], [r.C[0] for r in singles], [v.path for v in views],
        {"mean": float(alld.mean()), "rms": float(np.sqrt(np.mean(alld**2)))},
        [r.per_image_rms_px[0] for r in singles], std=first.std, bundle=None,
        stage_xy_mm=c.stage, conic=c.conic, status=min(r.status for r in singles),
        message="independent single-image calibrations (H SC)",
        success=all(r.success for r in singles), time_s=time.perf_counter() - c.t0,
        per_image=[{"K": r.K, "k": r.k, "t": r.t, "std": r.std} for r in singles],
        # image 0's own covariance: its intrinsics and pose are the camera(0)
        # a normal-case measurement uses
        covariance_json=first.to_dict().get("covariance"),
    )


def _single_view(views, method, image: int) -> Correspondences:
    if not 0 <= image < len(views):
        raise InputError(f"image: index {image} out of range for {len(views)} images")
    v = views[image]
    if method == "sc" and _is_planar(v):
        raise DegenerateGeometryError(f"{v.path}: sc needs a 3D field; use sc2d for a planar one")
    if method == "sc2d" and not _is_planar(v):
        raise InputError(f"{v.path}: sc2d expects a planar target")
    return v


def _poses_from_stage(single: CalibrationResult, res1: BundleResult, views, image: int,
                      c: Common) -> CalibrationResult:
    """The single image's camera moved by the recorded stage moves (normal case)."""
    Rj = [single.R[0]] * len(views)
    d0 = np.r_[c.stage[image], 0.0]
    Cj = [single.C[0] + np.r_[s, 0.0] - d0 for s in c.stage]
    ids, obs = _make_obs(views, diameters=c.diameters)
    stf = CameraState(res1.state.intrinsics, res1.state.k, res1.state.t,
                      np.array([Rotation.from_matrix(R).as_rotvec() for R in Rj]), np.array(Cj))
    uv = project_state(stf, obs.img, obs.points[obs.pt], obs.rho[obs.pt] if c.conic else None)
    d2 = ((uv - obs.uv) ** 2).sum(1)
    per = [float(np.sqrt(d2[obs.img == j].mean())) for j in range(len(views))]
    return replace(single, R=Rj, C=Cj, paths=[x.path for x in views], repro_error_px=_repro(d2),
                   per_image_rms_px=per, stage_xy_mm=c.stage, use_stage=True,
                   time_s=time.perf_counter() - c.t0)


def _calibrate_sc(views, method, c: Common, opts: SingleOptions) -> CalibrationResult:
    """``sc`` (H Eq. 18 on one image) and ``sc2d`` (one planar view: principal
    point at the image centre and principal distance from the view's
    homography held); the other images by the stage moves or by resection."""
    if method == "sc" and opts.image is None:
        return _calibrate_sc_each(views, c)
    image = 0 if opts.image is None else opts.image
    v = _single_view(views, method, image)
    fix_sc = c.fix
    st0 = _initial_state([v], c.lens, c.image_size, start=c.start)
    if method == "sc2d":
        # one view of a plane does not fix the principal distance stably:
        # it comes from the closed form of that view's homography
        # (principal point at the image centre, fx = fy) and is held
        fix_sc = tuple(fix_sc) + ("cx", "cy", "fx", "fy")
        w, h = c.image_size
        f = 0.5 * (st0.intrinsics[0] + st0.intrinsics[1])
        st0.intrinsics[:4] = [f, f, (w - 1) / 2, (h - 1) / 2]
    ids1, obs1, res1 = _solve_mc([v], c.lens, c.image_size, state0=st0, stage=None,
                                 use_stage=False, conic=c.conic, fix=fix_sc, diameters=c.diameters)
    single = _result(method, c.lens, c.image_size, [v], res1, obs1, ids1, None, False, c.conic)
    if len(views) == 1:
        return replace(single, time_s=time.perf_counter() - c.t0)
    # poses of the other images: from the stage moves (normal case) when
    # asked and known, else by resection with the intrinsics held
    if c.use_stage and c.stage is not None:
        return _poses_from_stage(single, res1, views, image, c)
    out = resect(single, views, conic=c.conic, diameters=c.diameters)
    return replace(out, method=method, std=single.std, bundle=single.bundle, stage_xy_mm=c.stage,
                   time_s=time.perf_counter() - c.t0)


def _first_solve(views, method, c: Common, field_sd_um):
    """The multi-image solve every multi-image method starts from (H Sec. 2.5.4)."""
    st0 = _initial_state(views, c.lens, c.image_size, start=c.start)
    sd_mm = field_sd_um * 1e-3 if field_sd_um else None
    # the field-deviation covariance only where it is the one reported (mc)
    ids, obs, res = _solve_mc(views, c.lens, c.image_size, state0=st0, stage=c.stage,
                              use_stage=c.use_stage, conic=c.conic, fix=c.fix, diameters=c.diameters,
                              point_sd_mm=sd_mm if method == "mc" else None)
    history = [{"iteration": 0, "rms_px": res.rms_px, "mean_px": res.mean_px, "status": res.status}]
    return ids, obs, res, history


def _calibrate_mc(views, method, c: Common, opts: McOptions) -> CalibrationResult:
    """H Eq. 19: shared intrinsics and lens, a pose per image."""
    ids, obs, res, history = _first_solve(views, "mc", c, opts.field_sd_um)
    return _result("mc", c.lens, c.image_size, views, res, obs, ids, c.stage, c.use_stage, c.conic,
                   history, time.perf_counter() - c.t0)


def _mcco_loop_views(views, ids, obs, points: str):
    if points not in ("triangulated", "all"):
        raise InputError(f"mcco_points: expected 'triangulated' or 'all', got {points!r}")
    if points == "triangulated":
        # H Sec. 2.5.5: "these points" (the triangulated ones) recalibrate
        # the camera.  A point seen in one view cannot be triangulated; at
        # its nominal coordinates its manufacturing deviation would pull
        # the cameras (on the 10 mm preset: the principal point 10+ sd)
        nview0 = np.bincount(obs.pt, minlength=len(ids))
        keep_ids = set(ids[nview0 >= 2].tolist())
        sub = [_subset_view(v, keep_ids) for v in views]
        if all(len(v.ids) >= 6 for v in sub):
            return sub
    return views


def _calibrate_mcco(views, method, c: Common, opts: MccoOptions) -> CalibrationResult:
    """H Sec. 2.5.5: triangulate the field from all views, replace its
    coordinates, recalibrate, until the reprojection error stops falling."""
    ids, obs, res, history = _first_solve(views, "mcco", c, opts.field_sd_um)
    loop_views = _mcco_loop_views(views, ids, obs, opts.points)
    cur = dict(zip(ids.tolist(), obs.points.copy()))
    nominal = dict(cur)
    best = (res, obs, ids)
    for it in range(1, opts.max_iter + 1):
        bres, bobs, bids = best
        X, nview = triangulate_state(bres.state, bobs.img, bobs.pt, bobs.uv, len(bobs.points),
                                     rho=bobs.rho if c.conic else None)
        ok = nview >= 2
        okids = bids[ok]
        Xd = _datum(X[ok], np.array([nominal[i] for i in okids.tolist()]), opts.datum)
        new = dict(cur)
        new.update(zip(okids.tolist(), Xd))
        lv = [_with_points(v, new) for v in loop_views]
        ids_i, obs_i, res_i = _solve_mc(
            lv, c.lens, c.image_size, state0=bres.state, stage=c.stage, use_stage=c.use_stage,
            conic=c.conic, fix=c.fix, diameters=c.diameters)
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
    out = _result("mcco", c.lens, c.image_size, views, res, obs, ids_b, c.stage, c.use_stage,
                  c.conic, history, time.perf_counter() - c.t0)
    return _mcco_std(out, res, obs, c, opts.field_sd_um)


def _mcco_std(out: CalibrationResult, res: BundleResult, obs, c: Common, field_sd_um):
    """MCCo's reported std.

    The covariance of the last solve treats the corrected field as exact
    (kept as std_field_fixed).  MCCo's loop is block-coordinate descent of a
    free-network bundle: along the network's flat modes (the normal case's
    translation-only motion leaves the principal distance and the field's
    relief scale nearly free together) it cannot move far from its MC
    start, so there its error is MC's.  The reported std is therefore MC's,
    with the field deviations as shared errors (field_sd_um).  Over 10
    seeded synthetic calibrations: rms of (estimate - truth) / std = 1.16,
    1.16, 0.87, 0.73 for fx, fy, cx, cy, against 2.9 with the last solve's
    own covariance.
    """
    if not field_sd_um:
        return out
    # MC's sandwich, linearised at MCCo's own solution (no step taken)
    sw = solve_bundle(res.layout, res.x, obs, conic=c.conic, max_nfev=1,
                      point_sd_mm=field_sd_um * 1e-3)
    return replace(out, std_field_fixed=out.std, nfev=res.nfev, sigma0=res.sigma0,
                   std=dict(sw.std), bundle=sw)


def _joint_layout(views, obs, c: Common, datum: str):
    layout = ParamLayout(len(views), c.lens, n_points=len(obs.points),
                         stage_xy_mm=c.stage if c.use_stage else None, frozen=frozenset(c.fix))
    if datum == "three-points":
        layout = layout.freeze(*_three_point_datum(obs.points))
    elif datum not in ("inner", "prior"):
        raise InputError(f"datum: expected 'prior', 'inner' or 'three-points', got {datum!r}")
    nview = np.bincount(obs.pt, minlength=len(obs.points))
    if np.any(nview < 2) and datum != "prior":
        # without a prior, points seen once cannot move against the cameras:
        # hold them (under the prior they are parameters like the others)
        lone = np.flatnonzero(nview < 2)
        layout = layout.freeze(*[f"point{p}.{a}" for p in lone for a in "XYZ"])
    return layout


def _calibrate_joint(views, method, c: Common, opts: JointOptions) -> CalibrationResult:
    """MCCo-joint: cameras and field points in one adjustment, datum fixed."""
    ids, obs, res, history = _first_solve(views, "mcco-joint", c, opts.field_sd_um)
    layout = _joint_layout(views, obs, c, opts.datum)
    st1 = res.state.copy()
    st1.points = obs.points.copy()
    dw = 1e4 if opts.datum in ("inner", "prior") else 0.0
    entry = {"iteration": 1, "joint": True}
    if opts.datum == "prior":
        resj, entry["prior_px"] = _solve_with_prior(layout, layout.pack(st1), obs, c.conic, dw,
                                                    opts.field_sd_um, opts.prior_px)
    else:
        resj = solve_bundle(layout, layout.pack(st1), obs, conic=c.conic, datum_weight=dw,
                            max_nfev=200)
    history.append({**entry, "rms_px": resj.rms_px, "mean_px": resj.mean_px, "status": resj.status})
    return _result("mcco-joint", c.lens, c.image_size, views, resj, obs, ids, c.stage, c.use_stage,
                   c.conic, history, time.perf_counter() - c.t0)


#: method name -> (function, its option class, calibrate()'s keywords -> option fields)
METHOD_TABLE: dict[str, tuple] = {
    "dlt": (_calibrate_dlt, None, {}),
    "sc": (_calibrate_sc, SingleOptions, {"image": "image"}),
    "mc": (_calibrate_mc, McOptions, {"field_sd_um": "field_sd_um"}),
    "mcco": (_calibrate_mcco, MccoOptions, {"max_iter": "max_iter", "mcco_datum": "datum",
                                            "mcco_points": "points", "field_sd_um": "field_sd_um"}),
    "mcco-joint": (_calibrate_joint, JointOptions, {"datum": "datum", "field_sd_um": "field_sd_um",
                                                    "prior_px": "prior_px"}),
    "zhang": (_calibrate_zhang, ZhangOptions, {"zhang_flags": "flags"}),
    "sc2d": (_calibrate_sc, SingleOptions, {"image": "image"}),
}

#: the methods that can tie the cameras to the recorded stage moves
_STAGE_METHODS = ("mc", "mcco", "mcco-joint", "sc", "sc2d")


def calibrate(
    correspondences: Sequence,
    method: str,
    lens: str = "k1-k2",
    image_size: tuple | None = None,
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

    The method is looked up in :data:`METHOD_TABLE`; the keywords that
    belong to it become its option object (:class:`SingleOptions`,
    :class:`McOptions`, :class:`MccoOptions`, :class:`JointOptions`,
    :class:`ZhangOptions`).

    Parameters
    ----------
    correspondences : list
        One entry per image (see :func:`as_correspondences`).  For ``zhang`` and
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
        Lens model, see :data:`microcal.camera.params.LENS_MODELS`.
    image_size : (width, height)
        Required: the start values (and sc2d's fixed principal point) sit at
        the image centre.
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
        Parameters or groups held at their start values (names of
        :class:`microcal.camera.params.ParamLayout`: ``fx, fy, cx, cy, s``,
        ``k1`` ..., or a group).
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
        Frozen: built once by the method.

    Raises
    ------
    InputError
        Unknown method or lens, no image size, malformed correspondences.
    DegenerateGeometryError
        Planar, collinear or too few points for the method.
    """
    if method not in METHOD_TABLE:
        raise InputError(f"method: unknown method {method!r}; expected one of {list(METHODS)}")
    lens_spec(lens)
    views = as_correspondences(correspondences)
    if image_size is None:
        raise InputError("image_size: expected (width, height) in px, got None (the dataset's "
                         "camera.image_size, or the size of its images)")
    if use_stage and method not in _STAGE_METHODS:
        raise InputError(f"use_stage: not available for method {method!r}")
    kw = {"image": image, "field_sd_um": field_sd_um, "max_iter": max_iter, "mcco_datum": mcco_datum,
          "mcco_points": mcco_points, "datum": datum, "prior_px": prior_px, "zhang_flags": zhang_flags}
    fn, option_class, fields = METHOD_TABLE[method]
    opts = option_class(**{f: kw[k] for k, f in fields.items()}) if option_class else None
    common = Common(lens=lens, image_size=tuple(image_size), stage=_stage_list(views, stage_xy_mm),
                    use_stage=use_stage, conic=conic, start=start, fix=_default_fix(fix, fix_skew),
                    fix_given=tuple(fix or ()), fix_skew=fix_skew, diameters=diameters,
                    t0=time.perf_counter())
    return fn(views, method, common, opts)


def _datum(X: np.ndarray, X0: np.ndarray, how: str) -> np.ndarray:
    """Remove the net similarity (and Z relief scale) motion of X against X0."""
    if how == "none":
        return X
    if how not in ("nominal", "similarity"):
        raise InputError(f"mcco_datum: expected 'nominal', 'similarity' or 'none', got {how!r}")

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
    views = as_correspondences(correspondences)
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


def zhang_on_field(zhang: CalibrationResult, correspondences) -> CalibrationResult:
    """The Zhang baseline on the field's images: the chessboard intrinsics
    (``zhang``, from ``calibrate(..., "zhang")``) held and a pose placed on
    each field image by resection.

    The intrinsics' std are OpenCV's (chessboard views), the poses' the
    resection's; the resection's covariance is not kept (it holds the
    intrinsics exact), the chessboard calibration is recorded in ``zhang``.
    """
    views = as_correspondences(correspondences)
    res = resect(zhang, views)
    std = {**zhang.std, **{k: v for k, v in res.std.items() if k.startswith("pose")}}
    stage = [tuple(v.stage_xy_mm) if v.stage_xy_mm is not None else None for v in views]
    b = res.bundle
    return replace(res, method="zhang", std=std, stage_xy_mm=stage, bundle=None,
                   nfev=b.nfev, sigma0=b.sigma0,
                   covariance_json=_zhang_field_covariance(zhang.covariance_json, res.to_dict().get("covariance")),
                   zhang={"n_views": len(zhang.paths), "repro_error_px": zhang.repro_error_px,
                          "per_image_rms_px": zhang.per_image_rms_px})


def _zhang_field_covariance(intrinsics: dict | None, poses: dict | None) -> dict | None:
    """The chessboard's intrinsics covariance and the field resection's
    pose covariance side by side (block-diagonal: the resection held the
    intrinsics exact, so their correlation is not known)."""
    if not intrinsics or not poses:
        return None
    n1, n2 = list(intrinsics["names"]), list(poses["names"])
    M = np.zeros((len(n1) + len(n2),) * 2)
    M[:len(n1), :len(n1)] = np.asarray(intrinsics["matrix"], float)
    M[len(n1):, len(n1):] = np.asarray(poses["matrix"], float)
    return {"names": n1 + n2, "matrix": M.tolist()}


# --------------------------------------------------------------------------- zhang
def detect_chessboard(images: Sequence, pattern=(9, 6), square_mm: float = 1.0, *,
                      paths: Sequence[str] | None = None) -> list[Correspondences]:
    """Chessboard inner corners by cv2.findChessboardCorners + cornerSubPix.

    Parameters
    ----------
    images : sequence of (H, W) uint8 arrays
    pattern : (cols, rows) inner corners
    square_mm : float
    paths : names for the views

    Returns
    -------
    list of Correspondences
        One per image where the board was found (planar, Z = 0, ids
        ``row * cols + col``); images without a board are left out.
    """
    cols, rows = pattern
    obj = np.zeros((rows * cols, 3))
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    out = []
    for i, img in enumerate(images):
        g = np.asarray(img)
        if g.dtype != np.uint8:
            g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        ok, corners = limits.within_time("chessboard_timeout_s", cv2.findChessboardCorners, g, (cols, rows), None,
                                         what=f"{paths[i] if paths is not None else f'image{i}'}: the {cols}x{rows} "
                                              "chessboard search (cv2.findChessboardCorners)")
        if not ok:
            continue
        corners = cv2.cornerSubPix(g, corners, (11, 11), (-1, -1), crit)
        name = paths[i] if paths is not None else f"image{i}"
        out.append(Correspondences(str(name), np.arange(rows * cols), corners.reshape(-1, 2).astype(float),
                                   xyz=obj.copy()))
    return out


def _zhang(views, lens, image_size, flags, stage, t0) -> CalibrationResult:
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
    for name, i in (("fx", 0), ("fy", 1), ("cx", 2), ("cy", 3), ("k1", 4), ("k2", 5),
                    ("t1", 6), ("t2", 7), ("k3", 8)):
        if i < len(sd_in) and sd_in[i] > 0:
            std[name] = float(sd_in[i])
    if flags & cv2.CALIB_FIX_ASPECT_RATIO:
        # OpenCV reports the free focal length (fy) and 0 for the tied fx
        f_sd = max(std.get("fx", 0.0), std.get("fy", 0.0))
        if f_sd > 0:
            std["fx"] = std["fy"] = f_sd
    # OpenCV gives no correlations: a diagonal covariance, fx and fy one
    # parameter when the aspect ratio is held
    names = [n for n in ("fx", "fy", "cx", "cy", "k1", "k2", "t1", "t2", "k3") if n in std]
    cov = np.diag([std[n] ** 2 for n in names])
    if flags & cv2.CALIB_FIX_ASPECT_RATIO and "fx" in names and "fy" in names:
        cov[names.index("fx"), names.index("fy")] = cov[names.index("fy"), names.index("fx")] = std["fx"] ** 2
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
        covariance_json={"names": names, "matrix": cov.tolist()} if names else None,
    )
