"""The perspective job: a dataset folder -> detection and correspondences ->
normal-case calibration (camera model JSON) -> evaluation on the glass field.

The only place that knows the order of the stages for a perspective
dataset; everything numeric lives in :mod:`microcal.calibrate` and
:mod:`microcal.measure`.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from microcal.calibrate.methods import METHODS, calibrate, detect_chessboard, zhang_on_field
from microcal.camera.params import lens_spec
from microcal.camera.rig import CalibrationResult
from microcal.errors import CalibrationError, InputError
from microcal.io import read_image, read_json
from microcal.measure.evaluate import evaluate_reconstruction
from microcal.camera.observations import Correspondences
from microcal.pipeline.blur import rim_blur_table
from microcal.pipeline.correspond import correspond_images
from microcal.pipeline.checks import check_calibration, check_camera_matches, check_evaluation
from microcal.pipeline.dataset import OpenDataset, open_dataset
from microcal.schemas import validate
from microcal.targets import ChessboardTarget

__all__ = ["correspondences_of", "calibration_views", "evaluation_views",
           "calibrate_dataset", "evaluate_dataset", "load_camera", "check_options", "ZHANG_LENSES",
           "judge_prediction"]

#: Lens models cv2.calibrateCamera fits (method ``zhang``).
ZHANG_LENSES = ("none", "k1", "k1-k2", "k1-k3", "opencv")

#: (dataset root, source, manifest mtime) -> [(roles or None, correspondences)]
_CACHE: dict = {}


def _select_roles(corr: dict, roles) -> dict:
    if roles is None:
        return corr
    keep = [im for im in corr["images"] if im.role in roles]
    return {**corr, "images": keep}


def correspondences_of(dataset, *, source: str = "detect", roles=None) -> dict:
    """Correspondences of the images of a dataset (cached per process; the
    detections also on disk, :mod:`microcal.pipeline.cache`).

    Returns ``{"images": [Correspondences], "failed", "skipped", ...}``
    (:func:`microcal.pipeline.correspond.correspond_images`), each image
    with its ``role`` and ``stage_xy_mm``.

    Parameters
    ----------
    dataset : path or OpenDataset
    source : {"detect", "truth"}
        ``"detect"``: the detection and correspondence stages
        (:func:`microcal.pipeline.correspond.correspond_dataset`);
        ``"truth"``: the simulator's truth.json marker centres (development
        and tests only).
    roles : sequence of str, optional
        Only the images of these roles (default: every role); an earlier
        call that covered them is reused, so no image is detected twice in
        one process.
    """
    if source not in ("detect", "truth"):
        raise InputError(f"source: expected 'detect' or 'truth', got {source!r}")
    job = open_dataset(dataset)
    man = job.root / "dataset.json"
    key = (str(job.root.resolve()), source, os.path.getmtime(man))
    want = None if roles is None else frozenset(roles)
    for have, out in _CACHE.get(key, []):
        if have is None or (want is not None and want <= have):
            return _select_roles(out, want)
    if source == "detect":
        out = correspond_images(job, roles=want)
    else:
        out = _select_roles(_truth_correspondences(job), want)
    _CACHE.setdefault(key, []).append((want, out))
    return out


def _truth_correspondences(job: OpenDataset) -> dict:
    tr = read_json(job.dataset.truth_path)
    out = []
    for im in tr["images"]:
        if im.get("role") == "zhang":
            continue
        rec = next((r for r in job.images if r.name == im["path"]), None)
        target = job.target_of(rec) if rec is not None else None
        if target is None or not hasattr(target, "ids"):
            continue
        nom = dict(zip(np.asarray(target.ids).tolist(), np.asarray(target.xyz).tolist()))
        pts = []
        for m in im["markers"]:
            if not m.get("visible", True) or m["id"] not in nom:
                continue
            X, Y, Z = nom[m["id"]]
            pts.append({"id": int(m["id"]), "kind": m.get("kind", "dot"), "u": m["u"], "v": m["v"],
                        "u_corr": m["u"], "v_corr": m["v"], "X": X, "Y": Y, "Z": Z})
        out.append(Correspondences.from_dict({
            "path": im["path"], "role": rec.role if rec is not None else im.get("role"), "points": pts,
            "stage_xy_mm": None if rec is None else rec.stage_xy_mm}, len(out)))
    return {"images": out, "failed": [], "source": "truth"}


def _diameters(target) -> dict | None:
    if target is None or not hasattr(target, "diameter"):
        return None
    return dict(zip(np.asarray(target.ids).tolist(), np.asarray(target.diameter, float).tolist()))


def calibration_views(dataset, corr: dict | None = None, *, role: str = "calibration",
                      source: str = "detect") -> list[Correspondences]:
    """The correspondences of one role, with the manifest's roles and stage
    positions attached.

    ``corr``: :func:`correspondences_of`' result, or a correspondences file
    (``{"images": [dict]}``), which is read here (the JSON edge).
    """
    job = open_dataset(dataset)
    corr = corr if corr is not None else correspondences_of(job, source=source, roles=(role,))
    recs = {r.name: r for r in job.images}
    out = []
    for n, im in enumerate(corr["images"]):
        if not isinstance(im, Correspondences):
            im = Correspondences.from_dict(im, n)
        rec = recs.get(im.path)
        if rec is None:
            raise InputError(f"correspondences: images[{n}].path: {str(im.path)[:80]!r} is not an image of "
                             f"{job.root / 'dataset.json'}")
        if rec.role != role:
            continue
        out.append(replace(im, role=rec.role, stage_xy_mm=rec.stage_xy_mm))
    if not out:
        failed = [f["path"] + ": " + f["error"] for f in corr.get("failed", [])][:3]
        raise CalibrationError(f"{job.root}: no {role} image has correspondences"
                               + (f" ({'; '.join(failed)})" if failed else ""))
    return out


def evaluation_views(dataset, corr: dict | None = None, *, source: str = "detect"):
    """The correspondences of the evaluation (glass-field) images."""
    return calibration_views(dataset, corr, role="evaluation", source=source)


def _chessboard_records(job: OpenDataset, roles=("zhang",)):
    recs = [r for r in job.images if r.role in roles]
    return [r for r in recs if isinstance(job.target_of(r), ChessboardTarget)]


def _zhang_views(job: OpenDataset, roles=("zhang",)):
    recs = _chessboard_records(job, roles)
    if not recs:
        raise InputError(f"{job.root}: method zhang needs chessboard images (role {' or '.join(map(repr, roles))})")
    target = job.target_of(recs[0])
    imgs = [read_image(r.path) for r in recs]
    cols, rows, sq = int(target.cols), int(target.rows), float(target.square_mm)
    # cv2.findChessboardCorners can search a board-less image for a minute:
    # the quick check (tens of ms) rejects those first
    keep = [i for i, im in enumerate(imgs) if _may_hold_chessboard(im, (cols, rows))]
    views = detect_chessboard([imgs[i] for i in keep], (cols, rows), sq, paths=[recs[i].name for i in keep])
    if len(views) < 2:
        missing = [r.name for r in recs if r.name not in {v.path for v in views}][:3]
        raise CalibrationError(f"{job.root}: chessboard {cols}x{rows} found in {len(views)} of {len(recs)} "
                               f"images; need at least 2 (not found in {', '.join(missing)})")
    return views


def _may_hold_chessboard(img, pattern) -> bool:
    """cv2.checkChessboard: False when the image cannot hold the board."""
    g = np.asarray(img)
    if g.dtype != np.uint8:
        g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    try:
        return bool(cv2.checkChessboard(g, tuple(int(v) for v in pattern)))
    except cv2.error:
        return True


def check_options(method: str, lens: str | None, *, use_stage: bool = False, conic: bool = False) -> str:
    """The lens model to use, or an InputError for an option the method
    would silently ignore.

    ``lens=None`` is the method's default (``none`` for ``dlt``, ``k1-k2``
    otherwise).
    """
    if method not in METHODS:
        raise InputError(f"--method: unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if lens is None:
        lens = "none" if method == "dlt" else "k1-k2"
    lens_spec(lens)
    if method == "dlt" and lens != "none":
        raise InputError(f"--lens {lens}: method dlt is a linear DLT per image and fits no lens model; "
                         "use --lens none, or --method sc / mc for a lens")
    if method == "zhang" and lens not in ZHANG_LENSES:
        raise InputError(f"--lens {lens}: method zhang (cv2.calibrateCamera) fits only "
                         f"{', '.join(ZHANG_LENSES)}")
    if use_stage and method in ("dlt", "zhang"):
        raise InputError(f"--use-stage: method {method} does not use the stage positions; "
                         "use it with sc, mc, mcco or mcco-joint")
    if conic and method in ("dlt", "zhang"):
        raise InputError(f"--conic: method {method} has no circle model (it fits point centres); "
                         "use it with sc, mc, mcco or mcco-joint")
    return lens


def _warnings(method: str, views) -> list[str]:
    """What the user should know about a run that goes ahead."""
    out = []
    if method in ("mc", "mcco", "mcco-joint") and len(views) == 1:
        out.append(f"method {method} on 1 calibration view: the multi-image solution is not determined "
                   "better than sc by one view (the principal distance and the field correction "
                   "are poorly fixed); use several stage positions")
    return out


def _image_size(job: OpenDataset, records) -> tuple[int, int]:
    """``(width, height)`` from the manifest, else from the first image the
    method uses (never a guess: the principal point's start, and sc2d's fixed
    principal point, sit at the image centre)."""
    if job.image_size:
        return tuple(job.image_size)
    if not records:
        raise InputError(f"{job.root / 'dataset.json'}: camera.image_size missing and no image to read it from")
    h, w = read_image(records[0].path).shape[:2]
    return (int(w), int(h))


def _calibrate_chessboard_dataset(job: OpenDataset, method, lens, **opts) -> dict:
    """A dataset of chessboard views only (an ordinary planar target):
    ``zhang`` is cv2.calibrateCamera on them, every other method is our
    solver on the same corners, started from homographies."""
    roles = ("calibration", "zhang")
    views = _zhang_views(job, roles=roles)
    found = {v.path for v in views}
    missing = [{"path": r.name, "reason": "no chessboard found (cv2.findChessboardCorners)"}
               for r in _chessboard_records(job, roles) if r.name not in found]
    image_size = _image_size(job, _chessboard_records(job, roles))
    if method == "zhang":
        res = calibrate(views, "zhang", lens, image_size, **opts)
    elif method in ("mc", "sc", "dlt"):
        res = calibrate(views, method, lens, image_size, **opts)
    else:
        raise InputError(f"method {method!r} needs a 3D field or stage positions; a chessboard-only "
                         "dataset calibrates with 'zhang' or 'mc'")
    out = res.to_dict()
    out["dataset"] = str(job.root)
    out["correspondences"] = "chessboard corners (cv2.findChessboardCorners + cornerSubPix)"
    out["n_observations"] = int(sum(len(v.ids) if hasattr(v, "ids") else len(v["points"]) for v in views))
    out["warnings"] = _warnings(method, views)
    out["images_not_used"] = missing
    return out


#: the image roles each method reads (the others are not loaded)
_ROLES_OF_METHOD = {"sc2d": ("evaluation",)}


def calibrate_dataset(dataset_dir, method: str = "mcco", lens: str | None = None, *,
                      use_stage: bool = False, conic: bool = False, source: str = "detect",
                      correspondences: dict | None = None, force: bool = False, **opts: Any) -> dict:
    """Calibrate the camera of a perspective dataset.

    Parameters
    ----------
    dataset_dir : path
        Folder with ``dataset.json``: calibration images of the stepped field
        (role ``calibration``, with ``stage_xy_mm``), optionally chessboard
        images (role ``zhang``) and glass-field images (role ``evaluation``).
    method : str
        One of :data:`microcal.calibrate.methods.METHODS`.  ``zhang``
        calibrates the intrinsics on the chessboard images
        (cv2.calibrateCamera) and places a camera at each calibration stage
        position by resection on the stepped field; ``sc2d`` calibrates on
        the first glass-field image and places the others by the stage moves.
    lens : str
        Lens model (``none``, ``k1``, ``k1-k2``, ``k1-k3``, ``k1-k4``,
        ``k1-k4-t1-t2``, ``opencv``).
    use_stage, conic : bool
        See :func:`microcal.calibrate.methods.calibrate`.
    source : {"detect", "truth"}
        Where the correspondences come from (``truth``: simulator truth,
        for development only).
    correspondences : dict, optional
        Precomputed output of ``correspond_dataset`` (saves the detection).
    force : bool
        Return a result that fails :func:`microcal.pipeline.checks.check_calibration`
        marked as failed instead of raising ResultCheckError.
    **opts
        Passed to :func:`microcal.calibrate.methods.calibrate`.

    Returns
    -------
    dict
        Camera model JSON (docs/calibration.md) with per-image poses, residuals,
        standard deviations and the covariance.
    """
    lens = check_options(method, lens, use_stage=use_stage, conic=conic)
    job = open_dataset(dataset_dir)
    cal_recs = job.by_role("calibration")
    if (cal_recs and _chessboard_records(job, ("calibration",))) or \
            (not cal_recs and _chessboard_records(job)):
        return check_calibration(_calibrate_chessboard_dataset(job, method, lens, **opts), force=force,
                                 where=str(dataset_dir))
    role = _ROLES_OF_METHOD.get(method, ("calibration",))[0]
    corr = correspondences if correspondences is not None else correspondences_of(
        job, source=source, roles=(role,))
    views = calibration_views(job, corr, role=role, source=source)
    image_size = _image_size(job, job.by_role(role))
    if method == "zhang":
        zv = _zhang_views(job)
        zres = calibrate(zv, "zhang", lens, image_size, **opts)
        out = zhang_on_field(zres, views).to_dict()
    elif method == "sc2d":
        res = calibrate(views, "sc2d", lens, image_size, use_stage=True, **opts)
        out = res.to_dict()
    else:
        diam = _diameters(job.target_of(cal_recs[0])) if conic and cal_recs else None
        res = calibrate(views, method, lens, image_size, use_stage=use_stage, conic=conic,
                        diameters=diam, **opts)
        out = res.to_dict()
    out["dataset"] = str(Path(dataset_dir))
    out["correspondences"] = corr.get("source", "detect") if corr else source
    out["n_observations"] = int(sum(len(v) for v in views))
    out["warnings"] = _warnings(method, views)
    out["images_not_used"] = _not_used(corr, job)
    blur = rim_blur_table(job, views, out)
    if blur is not None:
        out["blur"] = blur
    return check_calibration(out, force=force, where=str(dataset_dir), views=views, manifest=job.manifest)


def _not_used(corr, ds) -> list[dict]:
    """``[{"path", "reason"}]``: the images detection or correspondence failed
    on or skipped (other than the chessboard views method zhang reads)."""
    if not corr:
        return []
    zhang = {r.name for r in ds.by_role("zhang")}
    out = [{"path": f["path"], "reason": f["error"]} for f in corr.get("failed", [])]
    out += [{"path": f["path"], "reason": f["reason"]} for f in corr.get("skipped", [])
            if f["path"] not in zhang]
    return out


def load_camera(camera) -> CalibrationResult:
    """A camera model from a dict or a JSON file path."""
    d = camera if isinstance(camera, dict) else read_json(camera)
    validate("camera", d, where=str(camera) if not isinstance(camera, dict) else "camera")
    return CalibrationResult.from_dict(d)


def evaluate_dataset(dataset_dir, camera_json, *, source: str = "detect",
                     correspondences: dict | None = None, predict: bool = True,
                     field_sd_um: float | None = None) -> dict:
    """Reconstruction and reprojection errors of a camera model on the
    dataset's glass-field images (H Sec. 2.6).

    ``field_sd_um``: the glass field's manufacturing tolerance (um per axis)
    for the predicted error; default the manifest's
    ``evaluation_field_sd_um`` if it has one (the simulator writes it).
    A camera calibrated with the conic model (``conic``) has the dots'
    outline-centre bias removed before triangulation, from the glass field's
    dot diameters.

    Returns
    -------
    dict
        ``{"recon_error_um": {"mean", "rms", "xy", "z", ...},
        "repro_error_px": {"mean", "rms"}, "predicted_um": {...}, ...}``
    """
    cal = load_camera(camera_json)
    ds = open_dataset(dataset_dir)
    recs = ds.by_role("evaluation")
    if not recs:
        raise InputError(f"{ds.root / 'dataset.json'}: the dataset has no evaluation images (role "
                         "'evaluation', e.g. a glass field); add some to evaluate a calibration")
    check_camera_matches({"image_size": list(cal.image_size)}, _image_size(ds, ds.by_role("evaluation")),
                         where=str(dataset_dir))
    corr = correspondences if correspondences is not None else correspondences_of(
        ds, source=source, roles=("evaluation",))
    ev = evaluation_views(ds, corr, source=source)
    target = ds.target_of(recs[0])
    dia = getattr(target, "diameter", None)
    if field_sd_um is None:
        field_sd_um = ds.manifest.get("evaluation_field_sd_um")
        if field_sd_um is not None and not (isinstance(field_sd_um, (int, float)) and field_sd_um >= 0):
            raise InputError(f"{ds.root}/dataset.json: evaluation_field_sd_um must be a number >= 0, "
                             f"got {field_sd_um!r}")
    out = evaluate_reconstruction(cal, ev, target.ids, target.xyz, predict=predict,
                                  field_diameter_mm=dia, field_sd_um=field_sd_um)
    out["method"] = cal.method
    out["lens"] = cal.lens
    out["images_not_used"] = _not_used(corr, ds)
    out.pop("per_point_um", None)
    if out.get("predicted_um"):
        judge_prediction(out["predicted_um"], cal.method)
    return check_evaluation(out, where=str(dataset_dir))


#: Above this, an image-noise estimate from triangulation residuals is the
#: model's misfit rather than noise (marker centres are good to ~0.1 px).
NOISE_PLAUSIBLE_PX = 1.0


def judge_prediction(pred: dict, method: str) -> dict:
    """Name the terms a predicted error has and flag it when it cannot be trusted.

    Adds ``terms`` (of ``calibration``, ``image noise``, ``glass field``),
    ``reliable`` (bool) and ``unreliable_because`` (list of reasons) to
    ``pred`` in place, and returns it. Unreliable when the calibration term
    is missing (a method that keeps no covariance: the prediction holds
    the evaluation's image noise only), when the principal distance is
    uncertain by more than 1 % (the linear propagation does not hold there;
    it may over- or understate), or when the image-noise estimate exceeds
    :data:`NOISE_PLAUSIBLE_PX` (it then holds the model's misfit).
    """
    terms, why = [], []
    if "calibration_rms_um" in pred:
        terms.append("calibration")
    else:
        why.append(f"no calibration term (method {method} keeps no covariance): it counts image noise "
                   "and the glass field only")
    terms.append("image noise")
    if "field_rms_um" in pred:
        terms.append("glass field")
    rel = pred.get("principal_distance_rel_sd")
    if rel is not None and rel > 0.01:
        why.append(f"the principal distance is uncertain by {100 * rel:.1f} % (> 1 %), where the linear "
                   "propagation does not hold")
    sig = pred.get("sigma_px")
    if sig is not None and sig > NOISE_PLAUSIBLE_PX:
        why.append(f"the image-noise term rests on triangulation residuals of {sig:.2f} px "
                   f"(> {NOISE_PLAUSIBLE_PX:g} px): the model's misfit, not image noise")
    pred["terms"] = terms
    pred["reliable"] = not why
    pred["unreliable_because"] = why
    return pred
