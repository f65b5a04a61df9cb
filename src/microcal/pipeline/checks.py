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

__all__ = ["MAX_REPRO_RMS_PX", "check_calibration", "check_evaluation", "check_camera_matches",
           "check_telecentric_system", "fail_or_mark"]

#: A calibration's or evaluation's reprojection RMS above this is no calibration:
#: detection noise of dot centres is a few hundredths of a pixel, a poor
#: real set a few tenths.
MAX_REPRO_RMS_PX = 3.0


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


def check_calibration(cam: dict, *, force: bool = False, where: str = "calibration") -> dict:
    """Check a camera model JSON (``calibrate_dataset``'s result) before it is written.

    Fails on: a non-finite or implausibly large reprojection RMS (overall or
    of one image), a solver that stopped at its evaluation limit (scipy
    status 0) or reported no success, non-finite or non-positive principal
    distances, a principal point far outside the image.
    """
    problems: list[str] = []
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
