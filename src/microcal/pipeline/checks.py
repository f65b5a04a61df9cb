"""Sanity checks a result must pass before it is written as a success
(calibration, evaluation, telecentric system).

A result that fails is a :class:`~microcal.errors.ResultCheckError` (exit 2)
naming what failed; with ``force`` it is returned marked as failed instead
(``"status": "failed"`` and the reasons under ``"failed_checks"``), so a
user can still look at it but no reader mistakes it for a good one.

The thresholds are deliberately loose: they catch results that are wrong by
construction (NaN residuals, residuals of hundreds of pixels, a solver that
stopped at its iteration limit, a camera of another image size), not
results that are merely worse than they could be.
"""

from __future__ import annotations

import math

import numpy as np

from microcal.errors import ResultCheckError

__all__ = ["MAX_REPRO_RMS_PX", "STAGE_SCALE_TOL", "THIN_LENS_TOL", "check_calibration", "check_evaluation",
           "check_camera_matches", "check_scale", "check_telecentric_system", "fail_or_mark", "lens_of_manifest",
           "stage_scales"]

#: A calibration's or evaluation's reprojection RMS above this is no calibration:
#: detection noise of dot centres is a few hundredths of a pixel, a poor
#: real set a few tenths.
MAX_REPRO_RMS_PX = 3.0

#: The stage check: the median image shift of a marker per mm of stage move
#: may differ from the calibrated camera's scale at that marker by this
#: fraction (lens distortion and stage errors make well under 1 %).
STAGE_SCALE_TOL = 0.05

#: The thin-lens check: the calibrated principal distance over the one the
#: lens's focal length and the measured magnification give, ``F (1 + m)``
#: (H Sec. 2.1), must lie in ``[1 / THIN_LENS_TOL, THIN_LENS_TOL]`` (nominal
#: focal lengths are good to a few per cent; 25 % leaves room for thick lenses).
THIN_LENS_TOL = 1.25


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def fail_or_mark(result: dict, problems: list[str], *, force: bool, where: str, what: str) -> dict:
    """Raise ResultCheckError for ``problems``, or (``force``) mark ``result`` failed."""
    if not problems:
        return result
    if not force:
        raise ResultCheckError(f"{where}: the {what} fails its sanity checks: {'; '.join(problems)} "
                               "(nothing written; --force writes it marked as failed)")
    out = dict(result)
    out["status"] = "failed"
    out["failed_checks"] = list(problems)
    return out


def check_calibration(cam: dict, *, force: bool = False, where: str = "calibration", views=None,
                      manifest: dict | None = None) -> dict:
    """Check a camera model JSON (``calibrate_dataset``'s result) before it is written.

    Fails on: a non-finite or implausibly large reprojection RMS (overall or
    of one image), a solver that stopped at its evaluation limit (scipy
    status 0) or reported no success, non-finite or non-positive principal
    distances, a principal point far outside the image, and (given the
    calibration ``views``) a scale that contradicts the stage moves or a
    principal distance that contradicts the lens (:func:`check_scale`).
    The scale check's figures are stored under ``"scale_check"``.
    """
    problems: list[str] = []
    if views is not None:
        focal, pitch = lens_of_manifest(manifest or {})
        scale_problems, record = check_scale(cam, views, focal_length_mm=focal, pixel_pitch_um=pitch)
        cam = {**cam, "scale_check": record}
        problems += scale_problems
    rms = (cam.get("repro_error_px") or {}).get("rms")
    if not _finite(rms):
        problems.append(f"reprojection rms is {rms!r} (not a finite number)")
    elif rms > MAX_REPRO_RMS_PX:
        problems.append(f"reprojection rms {rms:.3g} px is far above detection noise (> {MAX_REPRO_RMS_PX} px)")
    for p in cam.get("poses", []):
        r = p.get("rms_px")
        if r is not None and (not _finite(r) or r > MAX_REPRO_RMS_PX):
            problems.append(f"image {p.get('path')!r}: rms {r!r} px")
            break
    solver = cam.get("solver") or {}
    if solver.get("status") == 0:
        problems.append("the solver stopped at its iteration limit")
    elif solver.get("success") is False:
        problems.append(f"the solver did not converge ({solver.get('message')})")
    K = np.asarray(cam.get("K", np.full((3, 3), np.nan)), dtype=float)
    w, h = (cam.get("image_size") or (0, 0))[:2]
    if not np.all(np.isfinite(K)):
        problems.append("K has non-finite entries")
    elif not (K[0, 0] > 0 and K[1, 1] > 0):
        problems.append(f"principal distances fx {K[0, 0]:.4g}, fy {K[1, 1]:.4g} px are not positive")
    elif w and h and not (-w <= K[0, 2] <= 2 * w and -h <= K[1, 2] <= 2 * h):
        problems.append(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) px lies far outside the {w} x {h} image")
    elif w and h and abs(K[0, 0] / K[1, 1] - 1.0) > 0.2:
        problems.append(f"aspect fx/fy = {K[0, 0] / K[1, 1]:.3f} is implausible for square pixels")
    return fail_or_mark(cam, problems, force=force, where=where, what="calibration")


def lens_of_manifest(manifest: dict) -> tuple[float | None, float | None]:
    """The lens focal length (mm) and pixel pitch (um) a manifest states.

    The focal length is ``camera.focal_length_mm``, else the focal length of
    the lens preset named by ``lens`` (H Table 1, e.g. ``"10mm-5.9"``); the
    pitch is ``camera.pixel_pitch_um``.  Either is None when not stated.
    """
    cam = manifest.get("camera") or {}
    focal = cam.get("focal_length_mm")
    if focal is None and isinstance(manifest.get("lens"), str):
        from microcal.errors import InputError
        from microcal.simulate.optics import get_preset

        try:
            focal = get_preset(manifest["lens"]).focal_mm
        except InputError:
            focal = None
    pitch = cam.get("pixel_pitch_um")
    return (float(focal) if _finite(focal) and focal > 0 else None,
            float(pitch) if _finite(pitch) and pitch > 0 else None)


def _pose(p: dict):
    R = p.get("R_cam_world", p.get("R"))
    C = p.get("C_world", p.get("C"))
    if R is None or C is None:
        return None
    R, C = np.asarray(R, dtype=float), np.asarray(C, dtype=float)
    return (R, C) if R.shape == (3, 3) and C.shape == (3,) and np.all(np.isfinite(R)) and np.all(np.isfinite(C)) \
        else None


def _arrays(view) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ids (N,), observed uv (N, 2) and target XYZ (N, 3) of a view's points."""
    return np.asarray(view.ids), np.asarray(view.uv, dtype=float).reshape(-1, 2), \
        np.asarray(view.xyz, dtype=float).reshape(-1, 3)


def stage_scales(views) -> np.ndarray:
    """The image scale the stage moves show, one row per marker seen in two views.

    For every pair of views at different stage positions and every marker
    id seen in both, the image shift of the marker (px) over the stage move
    (mm).  Uses only the observations and the stage positions, no camera.

    Returns
    -------
    (N, 4) ndarray
        ``view index a, view index b, marker row in view b, px per mm``.
    """
    arrays = [_arrays(v) for v in views]
    rows = []
    for a, va in enumerate(views):
        for b in range(a + 1, len(views)):
            vb = views[b]
            if va.stage_xy_mm is None or vb.stage_xy_mm is None:
                continue
            move = float(np.hypot(*np.subtract(vb.stage_xy_mm, va.stage_xy_mm)))
            if not (move > 0):
                continue
            (ia, uva, _), (ib, uvb, _) = arrays[a], arrays[b]
            _, ka, kb = np.intersect1d(ia, ib, assume_unique=False, return_indices=True)
            if len(kb):
                shift = np.hypot(*(uvb[kb] - uva[ka]).T) / move
                rows.append(np.column_stack([np.full(len(kb), a), np.full(len(kb), b), kb, shift]))
    return np.concatenate(rows).astype(float) if rows else np.zeros((0, 4))


def check_scale(cam: dict, views, *, focal_length_mm: float | None = None,
                pixel_pitch_um: float | None = None) -> tuple[list[str], dict]:
    """Does the calibration's scale agree with the stage moves, and its
    principal distance with the lens?

    Two independent figures:

    - **stage**: a marker at depth ``z`` (camera frame, mm) moved by a
      stage move of ``d`` mm shifts by ``f d / z`` px in a normal-case
      camera; the median of the measured shifts per mm
      (:func:`stage_scales`) over the calibrated ``f / z`` must be 1 within
      :data:`STAGE_SCALE_TOL` (catches a wrong target pitch, stage moves in
      the wrong unit, a camera of another set).
    - **thin lens**: with the lens's focal length ``F`` and the pixel pitch,
      the magnification ``m`` (the scale in px per mm times the pitch,
      from the stage moves, else from the calibration) fixes the principal
      distance ``F (1 + m)`` (H Sec. 2.1); the calibrated one must agree
      within a factor :data:`THIN_LENS_TOL`.  This catches target heights
      in a wrong scale: the images alone cannot, since heights, principal
      distance and distance scaled by one factor give the same images.

    Returns
    -------
    problems : list of str
        Empty when the figures agree (or cannot be made).
    record : dict
        The figures, and ``"not_checked"`` naming what was missing.
    """
    problems: list[str] = []
    record: dict = {"not_checked": []}
    K = np.asarray(cam.get("K", np.full((3, 3), np.nan)), dtype=float)
    f = float(K[0, 0]) if K.shape == (3, 3) else float("nan")
    poses = {p.get("path"): _pose(p) for p in cam.get("poses", [])}
    if not (math.isfinite(f) and f > 0):
        record["not_checked"].append("no finite principal distance")
        return problems, record

    def depths(view) -> np.ndarray:
        """Depth (mm, camera frame) of each of the view's points under the calibrated pose (NaN: no pose)."""
        xyz = _arrays(view)[2]
        pose = poses.get(view.path)
        if pose is None:
            return np.full(len(xyz), np.nan)
        R, C = pose
        return (xyz - C) @ R[2]

    z_all = [depths(v) for v in views]
    z_flat = np.concatenate(z_all) if z_all else np.zeros(0)
    z_flat = z_flat[z_flat > 0]
    s_cal = float(np.median(f / z_flat)) if len(z_flat) else None
    rows = stage_scales(views)
    s_stage = None
    if len(rows):
        z = np.array([z_all[int(b)][int(k)] for b, k in rows[:, 1:3]])
        ok = z > 0
        ratios = rows[ok, 3] / (f / z[ok])
        s_stage = float(np.median(rows[:, 3]))
        record["stage_scale_px_per_mm"] = s_stage
        if len(ratios):
            r = float(np.median(ratios))
            record["stage_over_calibrated_scale"] = r
            if not abs(r - 1.0) <= STAGE_SCALE_TOL:
                problems.append(f"the stage moves show an image scale of {s_stage:.4g} px/mm, {r:.3g} times the "
                                f"calibrated camera's (tolerance {STAGE_SCALE_TOL:.0%}): is the target's pitch "
                                "or are the stage positions (stage_xy_mm, in mm) wrong?")
        else:
            record["not_checked"].append("stage: no camera poses for the views")
    else:
        record["not_checked"].append("stage: no two calibration views at different stage positions share a marker")
    scale = s_stage if s_stage is not None else s_cal
    if focal_length_mm is None or pixel_pitch_um is None or scale is None:
        record["not_checked"].append("thin lens: needs camera.focal_length_mm (or a lens preset) and "
                                     "camera.pixel_pitch_um in the manifest")
        return problems, record
    m = scale * pixel_pitch_um * 1e-3
    c_lens = focal_length_mm * (1.0 + m) / (pixel_pitch_um * 1e-3)
    ratio = f / c_lens
    record.update(magnification=m, focal_length_mm=focal_length_mm, principal_distance_thin_lens_px=c_lens,
                  calibrated_over_thin_lens=ratio)
    if not (1.0 / THIN_LENS_TOL <= ratio <= THIN_LENS_TOL):
        problems.append(f"principal distance {f:.4g} px contradicts the lens: a {focal_length_mm:g} mm lens at "
                        f"magnification {m:.3g} (from the {'stage moves' if s_stage is not None else 'calibration'}) "
                        f"gives {c_lens:.4g} px (ratio {ratio:.3g}, tolerance x{THIN_LENS_TOL}); are the target's "
                        "heights in mm?")
    return problems, record


def check_camera_matches(cam: dict, image_size, *, where: str) -> None:
    """``evaluate``: the camera must have been calibrated for images of this size."""
    cs = cam.get("image_size")
    if image_size is not None and cs is not None and tuple(int(v) for v in cs) != tuple(int(v) for v in image_size):
        raise ResultCheckError(f"{where}: the camera model is for {cs[0]} x {cs[1]} px images, the dataset's are "
                               f"{image_size[0]} x {image_size[1]} px; is it the camera of this dataset?")


def check_evaluation(res: dict, *, where: str) -> dict:
    """``evaluate``: errors must be finite and the glass field must reproject
    (a camera of another setup gives residuals of many pixels)."""
    problems = []
    rms = (res.get("repro_error_px") or {}).get("rms")
    if not _finite(rms):
        problems.append(f"reprojection rms is {rms!r}")
    elif rms > MAX_REPRO_RMS_PX:
        problems.append(f"the glass field reprojects with rms {rms:.3g} px (> {MAX_REPRO_RMS_PX} px): the camera "
                        "does not belong to these images")
    e = (res.get("recon_error_um") or {}).get("rms")
    if not _finite(e):
        problems.append(f"reconstruction rms is {e!r}")
    return fail_or_mark(res, problems, force=False, where=where, what="evaluation")


def check_telecentric_system(system: dict, *, force: bool = False, where: str = "telecentric system") -> dict:
    """Check ``system.json`` before it is written: finite intrinsics and
    Jacobians, and each depth of field inside its focus sweep's range."""
    problems = []
    for cid, cam in (system.get("cameras") or {}).items():
        for k in ("alpha", "beta", "gamma", "u0", "v0"):
            if not _finite(cam.get(k)):
                problems.append(f"camera {cid}: {k} is {cam.get(k)!r}")
        a, b = cam.get("alpha"), cam.get("beta")
        if _finite(a) and _finite(b) and not (a > 0 and b > 0):
            problems.append(f"camera {cid}: alpha, beta must be > 0, got {a}, {b}")
    for name, J in (system.get("jacobians") or {}).items():
        if J is None or not np.all(np.isfinite(np.asarray(J, dtype=float))):
            problems.append(f"Jacobian {name} has non-finite entries")
    for key, d in (system.get("dof") or {}).items():
        if not isinstance(d, dict):
            continue
        dof, focus = d.get("dof_um"), d.get("focus_um") or []
        span = float(np.ptp(np.asarray(focus, dtype=float))) if len(focus) > 1 else 0.0
        if not _finite(dof) or dof <= 0:
            problems.append(f"focus sweep {key}: DOF is {dof!r}")
        elif span > 0 and dof > 2.0 * span:
            problems.append(f"focus sweep {key}: DOF {dof:.4g} um exceeds twice the swept range {span:.4g} um "
                            "(the images do not change with focus)")
    return fail_or_mark(system, problems, force=force, where=where, what="telecentric calibration")
