"""The error figures of a calibration (H Sec. 2.6): reconstruction of the
independent 2D glass field from its images by linear triangulation, rigid
(Kabsch) alignment to the field's coordinates, epsilon_recon split into
(x, y) and z, epsilon_repro, and the reconstruction uncertainty predicted
from the calibration's covariance.

Definitions (all distances of the aligned reconstruction from the field's
coordinates, per point ``e_i = R X_recon,i + t - X_i``):

- ``recon_error_um["mean"]``: mean distance ``mean |e_i|``;
- ``recon_error_um["rms"]``: RMS distance ``sqrt(mean |e_i|^2)``;
- ``recon_error_um["h_eq20_um2"]``: H Eq. 20 as printed, ``mean |e_i|^2``
  (um^2);
- ``recon_error_um["xy"]`` / ``["z"]``: RMS of the lateral ``|e_xy|`` and
  vertical ``|e_z|`` components, so ``rms^2 = xy^2 + z^2`` (H Table 3's
  2.27 um = sqrt(1.4^2 + 1.8^2) fits this reading); ``xy_mean`` / ``z_mean``
  are the mean absolute values.
- ``repro_error_px``: distances between the observed marker centres and the
  projection of the field's (aligned) coordinates, mean and RMS.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.camera.params import CameraState, ParamLayout
from microcal.camera.projection import project_state
from microcal.camera.observations import Correspondences, as_correspondences
from microcal.camera.rig import CalibrationResult
from microcal.camera.triangulate import (normalise_pixels, remove_outline_bias, triangulate,
                                         undistort_normalised)
from microcal.errors import CalibrationError, InputError
from microcal.geometry import kabsch

__all__ = ["ViewCameras", "eval_cameras", "reconstruct", "evaluate_reconstruction", "recon_statistics",
           "kabsch_align", "recon_jacobian"]


def kabsch_align(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid ``B ~ R A + t`` (geometry.kabsch)."""
    return kabsch(A, B)


def _pose_map(cal: CalibrationResult, views: list[Correspondences]) -> list[tuple[int, np.ndarray]]:
    """For each evaluation view: (calibration pose index, centre offset).

    Matched by stage position when both sides know it (a position the
    calibration lacks gets the nearest pose moved by the stage difference,
    the normal case: same rotation), else by order.
    """
    st_cal = cal.stage_xy_mm
    out = []
    have = st_cal is not None and all(s is not None for s in st_cal) and \
        all(v.stage_xy_mm is not None for v in views)
    if have:
        S = np.asarray(st_cal, float)
        for v in views:
            s = np.asarray(v.stage_xy_mm, float)
            d = np.linalg.norm(S - s, axis=1)
            j = int(np.argmin(d))
            off = np.zeros(3) if d[j] < 1e-9 else np.r_[s - S[j], 0.0]
            out.append((j, off))
        return out
    if len(views) > len(cal.R):
        raise InputError(
            f"evaluation: {len(views)} images but the camera has {len(cal.R)} poses and no "
            "stage positions to place the others")
    return [(j, np.zeros(3)) for j in range(len(views))]


class ViewCameras:
    """One camera per evaluation view, each with its own intrinsics and lens
    (shared ones repeated; H's SC gives every image its own)."""

    def __init__(self, states: list[CameraState]):
        self.states = states

    def __len__(self) -> int:
        return len(self.states)

    @property
    def Rs(self) -> np.ndarray:
        return np.array([Rotation.from_rotvec(s.rvecs[0]).as_matrix() for s in self.states])

    @property
    def Cs(self) -> np.ndarray:
        return np.array([s.C[0] for s in self.states])

    def project(self, img, X, jac: bool = False, rho=None):
        """Project points (``rho``: circle radii per observation, mm: the
        centre of each circle's image outline instead)."""
        img = np.asarray(img, int)
        uv = np.full((len(img), 2), np.nan)
        Jp = np.zeros((len(img), 2, 3))
        for j, st in enumerate(self.states):
            m = img == j
            if not m.any():
                continue
            r = None if rho is None else np.asarray(rho, float)[m]
            if jac:
                uv[m], J = project_state(st, np.zeros(m.sum(), int), X[m], r, jac=True)
                Jp[m] = J["points"]
            else:
                uv[m] = project_state(st, np.zeros(m.sum(), int), X[m], r)
        return (uv, Jp) if jac else uv

    def ideal(self, img, uv) -> np.ndarray:
        """Undistorted normalised coordinates of pixel observations."""
        img = np.asarray(img, int)
        xy = np.full((len(img), 2), np.nan)
        for j, st in enumerate(self.states):
            m = img == j
            if m.any():
                xy[m] = undistort_normalised(normalise_pixels(uv[m], st.K), st.k, st.t)
        return xy


def eval_cameras(cal: CalibrationResult, views: list[Correspondences], state: CameraState | None = None
                 ) -> ViewCameras:
    """One camera per evaluation view (pose matched by stage position)."""
    st = cal.state() if state is None else state
    pm = _pose_map(cal, views)
    per = getattr(cal, "per_image", None)
    out = []
    for j, off in pm:
        if per:
            K = np.asarray(per[j]["K"], float)
            intr = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]])
            k = np.asarray(per[j]["k"], float)
            t = np.asarray(per[j]["t"], float)
        else:
            intr, k, t = st.intrinsics, st.k, st.t
        out.append(CameraState(intr, k, t, st.rvecs[j][None], (st.C[j] + off)[None]))
    return ViewCameras(out)


def _obs(views: list[Correspondences]):
    ids = np.unique(np.concatenate([v.ids for v in views]))
    img, pt, uv = [], [], []
    for j, v in enumerate(views):
        img.append(np.full(len(v.ids), j))
        pt.append(np.searchsorted(ids, v.ids))
        uv.append(v.uv)
    return ids, np.concatenate(img), np.concatenate(pt), np.concatenate(uv)


def reconstruct(cams: ViewCameras, img, pt, uv, n_points, rho=None, iterations: int = 3):
    """Triangulate (undistorted observations, linear N-view DLT).

    ``rho`` (per point, mm): the observations are outline centres of circles
    (conic model); their bias against the projected centres is predicted at
    the triangulated points and removed, ``iterations`` times (see
    :func:`microcal.camera.triangulate.triangulate_state`)."""
    return remove_outline_bias(
        lambda u: triangulate(cams.Rs, cams.Cs, img, pt, cams.ideal(img, u), n_points),
        lambda i, P, r: cams.project(i, P, rho=r), img, pt, uv, rho, iterations)


def recon_statistics(e_mm: np.ndarray) -> dict:
    """Error statistics in um of per-point error vectors (mm)."""
    e = np.asarray(e_mm, float) * 1e3
    d = np.linalg.norm(e, axis=1)
    exy = np.linalg.norm(e[:, :2], axis=1)
    ez = np.abs(e[:, 2])
    return {
        "mean": float(d.mean()), "rms": float(np.sqrt(np.mean(d**2))),
        "xy": float(np.sqrt(np.mean(exy**2))), "z": float(np.sqrt(np.mean(ez**2))),
        "xy_mean": float(exy.mean()), "z_mean": float(ez.mean()),
        "max": float(d.max()), "h_eq20_um2": float(np.mean(d**2)), "n_points": int(len(d)),
    }


def _rigid_basis(X: np.ndarray) -> np.ndarray:
    """(3P, 6) orthonormal basis of small rigid motions of a point set."""
    Xc = X - X.mean(0)
    P = len(X)
    B = np.zeros((P, 3, 6))
    B[:, :, :3] = np.eye(3)[None]
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1
        B[:, :, 3 + a] = np.cross(e[None], Xc)
    q, _ = np.linalg.qr(B.reshape(3 * P, 6))
    return q


def _layout_of(cal: CalibrationResult):
    """Layout, full vector and covariance of the cameras (None if unknown)."""
    b = cal.bundle
    if b is not None and b.covariance is not None and b.layout.n_images == len(cal.R):
        lay = b.layout
        names = lay.free_names()
        cov = b.covariance
        if lay.n_points:
            keep = [i for i, n in enumerate(names) if not n.startswith("point")]
            cov = cov[np.ix_(keep, keep)]
            lay = ParamLayout(lay.n_images, lay.lens, 0, lay.stage_xy_mm,
                              frozen=frozenset(f for f in lay.frozen if not f.startswith("point")))
        x = lay.pack(cal.state()) if not lay.stage_mode else lay.pack(b.state)
        return lay, x, cov
    cj = cal.covariance_json
    if cj is None or b is not None:
        return None
    names = cj["names"]
    stage = cal.stage_xy_mm if cal.use_stage else None
    lay0 = ParamLayout(len(cal.R), cal.lens, 0, stage)
    frozen = [n for n in lay0.names if n not in set(names)]
    lay = ParamLayout(len(cal.R), cal.lens, 0, stage, frozen=frozenset(frozen))
    if lay.free_names() != list(names):
        return None
    return lay, lay.pack(cal.state()), np.asarray(cj["matrix"], float)


def recon_jacobian(cal, views, lay, x, sd, img, pt, uv, n_points, X, ok) -> np.ndarray:
    """(3P, n_free) derivative of the reconstructed points ``X[ok]`` by the
    free camera parameters of layout ``lay`` at ``x`` (central differences,
    steps of 1 % of ``sd``), with the reconstruction's rigid modes removed
    (the alignment removes them)."""
    free = np.flatnonzero(lay.free_mask())
    D = np.zeros((3 * int(ok.sum()), len(free)))
    for c, (fi, s) in enumerate(zip(free, sd)):
        h = max(float(s), 1e-12) * 1e-2
        xp = x.copy()
        xp[fi] += h
        xm = x.copy()
        xm[fi] -= h
        Xp, _ = reconstruct(eval_cameras(cal, views, lay.unpack(xp)), img, pt, uv, n_points)
        Xm, _ = reconstruct(eval_cameras(cal, views, lay.unpack(xm)), img, pt, uv, n_points)
        D[:, c] = ((Xp[ok] - Xm[ok]) / (2 * h)).ravel()
    Q = _rigid_basis(X[ok])  # rigid modes in the reconstruction's own frame
    return D - Q @ (Q.T @ D)


def _predict(cal, views, ids, img, pt, uv, X, ok, R_al, sigma_px, field_sd_um=None):
    """Predicted reconstruction RMS (um): calibration covariance propagated
    through the triangulation (rigid part removed, as the alignment does)
    plus the image noise of the evaluation observations."""
    out = {}
    lay_x = None if getattr(cal, "per_image", None) else _layout_of(cal)
    Pn = int(ok.sum())
    if lay_x is not None:
        lay, x, cov = lay_x
        D = recon_jacobian(cal, views, lay, x, np.sqrt(np.clip(np.diag(cov), 0, None)),
                           img, pt, uv, len(ids), X, ok)
        D = np.einsum("ij,pjc->pic", R_al, D.reshape(Pn, 3, -1)).reshape(3 * Pn, -1)
        C3 = np.einsum("ik,kl,il->i", D, cov, D).reshape(Pn, 3)  # per-point variances
        out["calibration_rms_um"] = float(np.sqrt(C3.sum(1).mean()) * 1e3)
        out["calibration_xy_um"] = float(np.sqrt(C3[:, :2].sum(1).mean()) * 1e3)
        out["calibration_z_um"] = float(np.sqrt(C3[:, 2].mean()) * 1e3)
    # image noise: sigma^2 (A^T A)^-1 of each point's triangulation
    cams = eval_cameras(cal, views)
    sel = ok[pt]
    uvt, Jpts = cams.project(img[sel], X[pt[sel]], jac=True)
    if sigma_px is None:
        # the evaluation images' own noise, from the triangulation residuals
        r = uvt - uv[sel]
        nobs = int(sel.sum())
        dof = max(2 * nobs - 3 * Pn, 1)
        sigma_px = float(np.sqrt(np.sum(r**2) / dof))
    A = np.zeros((len(ids), 3, 3))
    np.add.at(A, pt[sel], np.einsum("nij,nik->njk", Jpts, Jpts))
    Cn = np.linalg.inv(A[ok]) * sigma_px**2
    Cn = np.einsum("ij,njk,lk->nil", R_al, Cn, R_al)
    out["noise_rms_um"] = float(np.sqrt(np.trace(Cn, axis1=1, axis2=2).mean()) * 1e3)
    out["noise_xy_um"] = float(np.sqrt((Cn[:, 0, 0] + Cn[:, 1, 1]).mean()) * 1e3)
    out["noise_z_um"] = float(np.sqrt(Cn[:, 2, 2].mean()) * 1e3)
    out["sigma_px"] = float(sigma_px)
    f2 = 0.0
    if field_sd_um:
        # the evaluation field's own deviations from its coordinates (per
        # axis), less the six dof the rigid alignment takes
        f2 = float(field_sd_um) ** 2 * max(3 * Pn - 6, 1) / (3 * Pn)
        out["field_rms_um"] = float(np.sqrt(3 * f2))
    tot = out["noise_rms_um"] ** 2 + out.get("calibration_rms_um", 0.0) ** 2 + 3 * f2
    out["rms_um"] = float(np.sqrt(tot))
    # the linear propagation holds while the principal distance is known to
    # about 1 %: beyond that the estimates' errors follow the normal case's
    # curved flat mode, on which the reconstruction stays right, and the
    # linearisation at the estimate overstates it (docs/calibration.md)
    c_sd = (getattr(cal, "std", None) or {}).get("fx")
    if c_sd and np.isfinite(c_sd):
        rel = float(c_sd) / float(np.asarray(cal.K)[0, 0])
        out["principal_distance_rel_sd"] = rel
        out["reliable"] = bool(rel <= 0.01)
    out["xy_um"] = float(np.sqrt(out["noise_xy_um"] ** 2 + out.get("calibration_xy_um", 0.0) ** 2
                                 + 2 * f2))
    out["z_um"] = float(np.sqrt(out["noise_z_um"] ** 2 + out.get("calibration_z_um", 0.0) ** 2 + f2))
    return out


#: Smallest angle (deg) between two evaluation views' rays to the field centre
#: that triangulation is asked to work with (H's stage moves give several
#: degrees; a camera that only sees the target move along its normal gives
#: hundredths of one).
MIN_CONVERGENCE_DEG = 1.0


def check_convergence(cams: ViewCameras, field_xyz) -> float:
    """Largest angle (deg) between the evaluation views' rays to the field
    centre; InputError when it is below :data:`MIN_CONVERGENCE_DEG` (the
    reconstruction error would measure the views' geometry, not the
    calibration)."""
    if len(cams) < 2 or not len(field_xyz):
        return float("nan")
    c = np.mean(np.asarray(field_xyz, float), axis=0)
    C = cams.Cs
    r = c - C
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    ang = float(np.degrees(np.arccos(np.clip(np.min(r @ r.T), -1.0, 1.0))))
    if ang < MIN_CONVERGENCE_DEG:
        span = float(np.max(np.linalg.norm(C[:, None] - C[None], axis=2)))
        raise InputError(
            f"evaluation: the {len(cams)} evaluation images, placed at the calibration's camera poses, see the field "
            f"from directions at most {ang:.2g} deg apart (camera centres {span:.3g} mm apart), too few to triangulate "
            f"(need {MIN_CONVERGENCE_DEG:g} deg); give every calibration and evaluation image its stage_xy_mm and take "
            "the evaluation images at stage positions apart (H Sec. 2.6)")
    return ang


def evaluate_reconstruction(cal: CalibrationResult, evaluation, field_ids, field_xyz, *,
                            predict: bool = True, sigma_px: float | None = None,
                            field_diameter_mm=None, conic: bool | None = None,
                            field_sd_um: float | None = None) -> dict:
    """Reconstruct the evaluation field and compare it with its coordinates.

    Parameters
    ----------
    cal : CalibrationResult
        The calibrated cameras (poses at the calibration's stage positions).
    evaluation : list
        Correspondences of the evaluation images (:func:`as_correspondences` forms),
        each ideally with ``stage_xy_mm``.
    field_ids, field_xyz : (P,) int, (P, 3) float
        The evaluation field's marker ids and coordinates (mm).
    predict : bool
        Also give the reconstruction uncertainty predicted from the
        calibration's covariance (scaled by its a-posteriori sigma0) and
        ``sigma_px`` image noise.
    sigma_px : float, optional
        Image noise per coordinate of the evaluation images for the
        prediction (default: estimated from the triangulation residuals of
        the evaluation images themselves).
    field_diameter_mm : (P,) float, optional
        Dot diameter per field point, for the conic model.
    conic : bool, optional
        Take the observations as outline centres of the dots (the conic
        model) and remove their bias before triangulating.  Default: as the
        calibration did (``cal.conic``), when the diameters are given.
    field_sd_um : float, optional
        The evaluation field's manufacturing tolerance (um per axis); the
        prediction then includes what it adds to the measured error (the
        glass field of H: 0.5 um, which alone gives 0.87 um RMS distance).

    Returns
    -------
    dict
        ``{"recon_error_um": {...}, "repro_error_px": {"mean", "rms"},
        "predicted_um": {...}, "n_images", "per_point_um"}`` (see the module
        docstring for the definitions).
    """
    views = as_correspondences(evaluation)
    field_ids = np.asarray(field_ids, int)
    field_xyz = np.asarray(field_xyz, float)
    ids, img, pt, uv = _obs(views)
    cams = eval_cameras(cal, views)
    check_convergence(cams, field_xyz[np.isin(field_ids, ids)])
    rho = None
    if conic is None:
        conic = bool(getattr(cal, "conic", False)) and field_diameter_mm is not None
    if conic:
        if field_diameter_mm is None:
            raise InputError("evaluation: the conic model needs the field's dot diameters")
        dia = dict(zip(field_ids.tolist(), np.broadcast_to(
            np.asarray(field_diameter_mm, float), field_ids.shape).tolist()))
        rho = np.array([dia.get(int(i), 0.0) / 2 for i in ids], float)
    X, nview = reconstruct(cams, img, pt, uv, len(ids), rho=rho)
    known = np.isin(ids, field_ids)
    ok = (nview >= 2) & np.all(np.isfinite(X), 1) & known
    if ok.sum() < 3:
        raise CalibrationError(
            f"evaluation: only {int(ok.sum())} field points seen in two or more images; "
            "need at least 3 to align")
    order = np.argsort(field_ids)
    F = field_xyz[order][np.searchsorted(field_ids[order], ids[ok])]
    R_al, t_al = kabsch_align(X[ok], F)
    e = X[ok] @ R_al.T + t_al - F
    stats = recon_statistics(e)
    # reprojection of the field's coordinates placed in the reconstruction frame
    Fw = np.full_like(X, np.nan)
    Fw[ok] = (F - t_al) @ R_al
    sel = ok[pt]
    uvp = cams.project(img[sel], Fw[pt[sel]], rho=None if rho is None else rho[pt[sel]])
    d = np.linalg.norm(uvp - uv[sel], axis=1)
    out = {
        "recon_error_um": stats,
        "repro_error_px": {"mean": float(d.mean()), "rms": float(np.sqrt(np.mean(d**2)))},
        "n_images": len(views),
        "n_points": int(ok.sum()),
        "conic": bool(conic),
        "per_point_um": {"ids": [int(i) for i in ids[ok]], "error": (e * 1e3).tolist()},
    }
    if predict:
        out["predicted_um"] = _predict(cal, views, ids, img, pt, uv, X, ok, R_al, sigma_px,
                                       field_sd_um)
    return out
