"""The perspective job: a dataset folder -> detection and correspondences ->
normal-case calibration (camera model JSON) -> evaluation on the glass field.

The only place that knows the order of the stages for a perspective
dataset; everything numeric lives in :mod:`microcal.calibrate` and
:mod:`microcal.measure`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from microcal.errors import CalibrationError, InputError

__all__ = ["correspondences_of", "calibration_views", "evaluation_views",
           "calibrate_dataset", "evaluate_dataset", "load_camera"]

_CACHE: dict = {}


def correspondences_of(dataset_dir, *, source: str = "detect") -> dict:
    """Correspondences of every image of a dataset (cached per process).

    Parameters
    ----------
    source : {"detect", "truth"}
        ``"detect"``: the detection and correspondence stages
        (:func:`microcal.pipeline.correspond.correspond_dataset`);
        ``"truth"``: the simulator's truth.json marker centres (development
        and tests only).
    """
    root = Path(dataset_dir)
    man = root / "dataset.json"
    if not man.is_file():
        raise InputError(f"{root}: no dataset.json in the dataset folder")
    key = (str(root.resolve()), source, os.path.getmtime(man))
    if key in _CACHE:
        return _CACHE[key]
    if source == "detect":
        from microcal.pipeline.correspond import correspond_dataset

        out = correspond_dataset(root)
    elif source == "truth":
        out = _truth_correspondences(root)
    else:
        raise InputError(f"source: expected 'detect' or 'truth', got {source!r}")
    _CACHE[key] = out
    return out


def _truth_correspondences(root: Path) -> dict:
    from microcal.io import load_dataset, read_json

    ds = load_dataset(root)
    tr = read_json(ds.truth_path)
    out = []
    for im in tr["images"]:
        if im.get("role") == "zhang":
            continue
        rec = next((r for r in ds.images if r.name == im["path"]), None)
        target = ds.target_of(rec) if rec is not None else None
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
        out.append({"path": im["path"], "role": im.get("role"), "points": pts})
    return {"images": out, "failed": [], "source": "truth"}


def _stage_of(ds) -> dict:
    return {r.name: r.stage_xy_mm for r in ds.images}


def _diameters(target) -> dict | None:
    if target is None or not hasattr(target, "diameter"):
        return None
    return dict(zip(np.asarray(target.ids).tolist(), np.asarray(target.diameter, float).tolist()))


def calibration_views(dataset_dir, corr: dict | None = None, *, role: str = "calibration",
                      source: str = "detect") -> list[dict]:
    """The correspondences of one role with their stage positions attached."""
    from microcal.io import load_dataset

    ds = load_dataset(dataset_dir)
    corr = corr if corr is not None else correspondences_of(dataset_dir, source=source)
    stage = _stage_of(ds)
    roles = {r.name: r.role for r in ds.images}
    out = []
    for n, im in enumerate(corr["images"]):
        if im["path"] not in roles:
            raise InputError(f"correspondences: images[{n}].path: {str(im['path'])[:80]!r} is not an image of "
                             f"{ds.root / 'dataset.json'}")
        if roles.get(im["path"], im.get("role")) != role:
            continue
        v = dict(im)
        st = stage.get(im["path"])
        v["stage_xy_mm"] = None if st is None else list(st)
        out.append(v)
    if not out:
        failed = [f["path"] + ": " + f["error"] for f in corr.get("failed", [])][:3]
        raise CalibrationError(f"{dataset_dir}: no {role} image has correspondences"
                               + (f" ({'; '.join(failed)})" if failed else ""))
    return out


def evaluation_views(dataset_dir, corr: dict | None = None, *, source: str = "detect"):
    return calibration_views(dataset_dir, corr, role="evaluation", source=source)


def _chessboard_records(ds, roles=("zhang",)):
    from microcal.targets import ChessboardTarget

    recs = [r for r in ds.images if r.role in roles]
    return [r for r in recs if isinstance(ds.target_of(r), ChessboardTarget)]


def _zhang_views(ds, roles=("zhang",)):
    from microcal.calibrate.methods import detect_chessboard
    from microcal.io import read_image

    recs = _chessboard_records(ds, roles)
    if not recs:
        raise InputError(f"{ds.root}: method zhang needs chessboard images (role {' or '.join(map(repr, roles))})")
    target = ds.target_of(recs[0])
    cols = int(getattr(target, "cols"))
    rows = int(getattr(target, "rows"))
    sq = float(getattr(target, "square_mm"))
    imgs = [read_image(r.path) for r in recs]
    # cv2.findChessboardCorners can search a board-less image for a minute:
    # the quick check (tens of ms) rejects those first
    keep = [i for i, im in enumerate(imgs) if _may_hold_chessboard(im, (cols, rows))]
    views = detect_chessboard([imgs[i] for i in keep], (cols, rows), sq, paths=[recs[i].name for i in keep])
    if len(views) < 2:
        missing = [r.name for r in recs if r.name not in {v.path for v in views}][:3]
        raise CalibrationError(f"{ds.root}: chessboard {cols}x{rows} found in {len(views)} of {len(recs)} "
                               f"images; need at least 2 (not found in {', '.join(missing)})")
    return views


def _may_hold_chessboard(img, pattern) -> bool:
    """cv2.checkChessboard: False when the image cannot hold the board."""
    import cv2

    g = np.asarray(img)
    if g.dtype != np.uint8:
        g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    try:
        return bool(cv2.checkChessboard(g, tuple(int(v) for v in pattern)))
    except cv2.error:
        return True


def _image_size(ds) -> tuple[int, int]:
    if ds.image_size:
        return tuple(ds.image_size)
    from microcal.io import read_image

    h, w = read_image(ds.images[0].path).shape[:2]
    return (int(w), int(h))


#: The lens models OpenCV's calibrateCamera (method zhang) can fit.
_ZHANG_LENSES = ("none", "k1", "k1-k2", "k1-k3", "opencv")


def _check_method_lens(method: str, lens: str) -> None:
    """Method and lens model known, and the lens one the method fits (up front,
    before any image is read; never a silent substitution)."""
    from microcal.calibrate.methods import METHODS, lens_spec

    if method not in METHODS:
        raise InputError(f"--method: expected one of {', '.join(METHODS)}, got {method!r}")
    lens_spec(lens)
    if method == "zhang" and lens not in _ZHANG_LENSES:
        raise InputError(f"--lens {lens}: method zhang (cv2.calibrateCamera) fits only {', '.join(_ZHANG_LENSES)}")


def _calibrate_chessboard_dataset(ds, method, lens, **opts) -> dict:
    """A dataset of chessboard views only (an ordinary planar target):
    ``zhang`` is cv2.calibrateCamera on them, every other method is our
    solver on the same corners, started from homographies."""
    from microcal.calibrate.methods import calibrate

    views = _zhang_views(ds, roles=("calibration", "zhang"))
    image_size = _image_size(ds)
    if method == "zhang":
        res = calibrate(views, "zhang", lens, image_size, **opts)
    elif method in ("mc", "sc", "dlt"):
        res = calibrate(views, method, lens, image_size, **opts)
    else:
        raise InputError(f"method {method!r} needs a 3D field or stage positions; a chessboard-only "
                         "dataset calibrates with 'zhang' or 'mc'")
    out = res.to_dict()
    out["dataset"] = str(ds.root)
    out["correspondences"] = "chessboard corners (cv2.findChessboardCorners + cornerSubPix)"
    out["n_observations"] = int(sum(len(v.ids) if hasattr(v, "ids") else len(v["points"]) for v in views))
    return out


def calibrate_dataset(dataset_dir, method: str = "mcco", lens: str = "k1-k2", *,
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
        Camera model JSON (DESIGN.md) with per-image poses, residuals,
        standard deviations and the covariance.
    """
    from microcal.calibrate.methods import calibrate, resect
    from microcal.io import load_dataset

    _check_method_lens(method, lens)
    ds = load_dataset(dataset_dir)
    cal_recs = ds.by_role("calibration")
    if (cal_recs and _chessboard_records(ds, ("calibration",))) or (not cal_recs and _chessboard_records(ds)):
        from microcal.pipeline.checks import check_calibration

        return check_calibration(_calibrate_chessboard_dataset(ds, method, lens, **opts), force=force,
                                 where=str(dataset_dir))
    size = ds.image_size
    corr = correspondences if correspondences is not None else correspondences_of(
        dataset_dir, source=source)
    views = calibration_views(dataset_dir, corr, source=source)
    image_size = tuple(size) if size else (2048, 2048)
    tgt = ds.target_of(ds.by_role("calibration")[0]) if ds.by_role("calibration") else None
    diam = _diameters(tgt) if conic else None
    if method == "zhang":
        zv = _zhang_views(ds)
        zres = calibrate(zv, "zhang", lens, image_size, **opts)
        res = resect(zres, views)
        # intrinsics' std from OpenCV (chessboard views), the poses' from the resection
        res.std = {**zres.std, **{k: v for k, v in res.std.items() if k.startswith("pose")}}
        res.method = "zhang"
        res.stage_xy_mm = [tuple(v["stage_xy_mm"]) if v.get("stage_xy_mm") else None for v in views]
        out = res.to_dict()
        out["zhang"] = {"n_views": len(zv), "repro_error_px": zres.repro_error_px,
                        "per_image_rms_px": zres.per_image_rms_px}
        out.pop("covariance", None)
    elif method == "sc2d":
        ev = evaluation_views(dataset_dir, corr, source=source)
        res = calibrate(ev, "sc2d", lens, image_size, use_stage=True, **opts)
        out = res.to_dict()
    else:
        res = calibrate(views, method, lens, image_size, use_stage=use_stage, conic=conic,
                        diameters=diam, **opts)
        out = res.to_dict()
    out["dataset"] = str(Path(dataset_dir))
    out["correspondences"] = corr.get("source", "detect") if corr else source
    out["n_observations"] = int(sum(len(v["points"]) for v in views))
    from microcal.pipeline.checks import check_calibration

    return check_calibration(out, force=force, where=str(dataset_dir))


def load_camera(camera) -> "CalibrationResult":  # noqa: F821
    """A camera model from a dict or a JSON file path."""
    from microcal.calibrate.methods import CalibrationResult
    from microcal.io import read_json

    from microcal.schemas import validate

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
    from microcal.io import load_dataset
    from microcal.measure.evaluate import evaluate_reconstruction

    from microcal.pipeline.checks import check_camera_matches, check_evaluation

    cal = load_camera(camera_json)
    ds = load_dataset(dataset_dir)
    check_camera_matches({"image_size": list(cal.image_size)}, _image_size(ds), where=str(dataset_dir))
    corr = correspondences if correspondences is not None else correspondences_of(dataset_dir, source=source)
    ev = evaluation_views(dataset_dir, corr, source=source)
    recs = ds.by_role("evaluation")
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
    out.pop("per_point_um", None)
    return check_evaluation(out, where=str(dataset_dir))
