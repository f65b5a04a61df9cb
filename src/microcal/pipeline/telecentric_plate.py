"""The plate route of the telecentric job: plate images through detection and assignment, plate intrinsics, distortion and offsets per camera, Q's two-ball rotation on undistorted centres, Table I."""

from __future__ import annotations

import warnings

import numpy as np

from microcal.calibrate.telecentric import TelecentricSystem, TwoBallWarning, _roi, image_jacobians, rotation_between_cameras, two_ball_centre, two_ball_vector
from microcal.calibrate.telecentric_plate import MIN_DOTS, PlateCalibration, PlateRelation, PlateView, dot_blur_px, fit_plate, image_blur_px, plate_pose, relate_by_plate
from microcal.errors import CalibrationError, DetectionError, InputError
from microcal.io import load_dataset, read_image, to_jsonable
from microcal.pipeline.telecentric import _rot_angle_deg, load_truth, measure_table

__all__ = ["plate_view", "calibrate_plate", "plate_system", "relate_through_shared_plate", "run_plate_route"]


def plate_view(image, target, *, name: str, attitude: int, focus_um: float, esw_threshold_px: float = 11.6, roi_px=(0.0, 0.0)) -> PlateView:
    """Detect and assign one plate image (perspective side's stages) and measure each dot's blur.

    Raises
    ------
    DetectionError
        The plate is out of focus (ESW above ``esw_threshold_px``) or the
        detection fails.
    CalibrationError
        Fewer than :data:`MIN_DOTS` dots assigned.
    """
    from microcal.correspond.assign import assign
    from microcal.detect.markers import detect_markers
    from microcal.errors import MicrocalError

    def out_of_focus(esw):
        return DetectionError(
            f"{name}: the plate is out of focus (edge spread width {esw:.1f} px > {esw_threshold_px:.1f} px); "
            "refocus so the plate lies within the depth of field"
        )

    if len(target) < MIN_DOTS:
        raise InputError(f"{name}: the plate target has {len(target)} dots; need >= {MIN_DOTS} (use a plate with more dots)")
    try:
        m = detect_markers(image, target, path=name)
        c = assign(m, target)
    except MicrocalError as exc:
        esw = image_blur_px(image)
        if esw > esw_threshold_px:
            raise out_of_focus(esw) from None
        msg = str(exc) if str(exc).startswith(name) else f"{name}: {exc}"
        raise type(exc)(f"plate dots: {msg}") from None
    if len(c) < MIN_DOTS:
        raise CalibrationError(f"{name}: {len(c)} plate dots assigned; need >= {MIN_DOTS} (use a plate with more dots or fill the field)")
    uv = np.asarray(c.uv, float) + np.asarray(roi_px, float)
    r_px = 0.25 * float(np.median(np.asarray(c.axes_px, float).sum(axis=1)))
    blur = dot_blur_px(image, np.asarray(c.uv, float), r_px)
    esw = 4.0 * float(np.nanmin(blur)) if np.any(np.isfinite(blur)) else float("nan")
    if esw > esw_threshold_px:
        raise out_of_focus(esw)
    return PlateView(name, int(attitude), float(focus_um), uv, np.asarray(c.xyz, float)[:, :2] * 1000.0, blur)



def calibrate_plate(dataset, camera_id: int = 1, *, tangential: bool = False, progress=None) -> PlateCalibration:
    """Plate calibration of one camera from a telecentric dataset's ``"plate"`` images.

    Each plate image carries ``camera_id``, ``focus_um`` and ``attitude``
    (images of one attitude differ only by the focus position) and a
    ``target`` (built-in name or target file; the manifest's
    ``"plate_target"`` otherwise).
    """
    from microcal.io import Dataset

    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    where = ds.root / "dataset.json"
    # images of a plate seen by several cameras at once (``shared_pose``) relate the cameras; each camera is calibrated from its own
    recs = [r for r in ds.by_role("plate") if int(r.extra.get("camera_id", -1)) == int(camera_id) and "shared_pose" not in r.extra]
    if not recs:
        raise InputError(f"{where}: camera {camera_id} has no 'plate' images")
    say = progress or (lambda s: None)
    thr = float(ds.manifest.get("esw_threshold_px", 11.6))
    views = []
    cache = {}
    for r in recs:
        for k in ("focus_um", "attitude"):
            if k not in r.extra:
                raise InputError(f"{where}: plate image {r.name!r} lacks key {k!r}")
        say(f"plate: {r.name}")
        views.append(_plate_image_view(ds, r, cache, what="plate", attitude=int(r.extra["attitude"]), thr=thr))
    size = tuple(ds.image_size or (2456, 2058))
    return fit_plate(views, size, tangential=tangential, name=f"{where} camera {camera_id}")


def _plate_image_view(ds, r, cache: dict, *, what: str, attitude: int, thr: float):
    """One plate image's view: its target (the image's own or the
    manifest's ``plate_target``, loaded once per ``cache``) detected and
    assigned (:func:`plate_view`)."""
    from microcal.targets import load_target

    spec = r.target or ds.manifest.get("plate_target")
    if spec is None:
        raise InputError(f"{ds.root / 'dataset.json'}: {what} image {r.name!r} names no 'target' and the manifest "
                          "has no 'plate_target'")
    key = spec if isinstance(spec, str) else repr(spec)
    if key not in cache:
        cache[key] = load_target(spec, base=ds.root)
    return plate_view(read_image(r.path), cache[key], name=r.name, attitude=attitude,
                      focus_um=float(r.extra["focus_um"]), esw_threshold_px=thr, roi_px=r.extra.get("roi_px", (0, 0)))


def _two_ball_rotation(ds, cams, undistort, progress=None):
    """Q Sec. III.D on the two-ball images with the given cameras and undistorted ball centres."""
    say = progress or (lambda s: None)
    tb = (ds.manifest.get("balls") or {}).get("two_ball")
    if tb is None:
        raise InputError(f"{ds.root / 'dataset.json'}: key 'balls.two_ball' (the two-ball object) is missing")
    r1, r2 = float(tb["r1_um"]), float(tb["r2_um"])
    L = r1 + r2
    c1, c2 = sorted(cams)[:2]
    by_att: dict = {}
    for rec in ds.by_role("two-ball"):
        by_att.setdefault(int(rec.extra["attitude"]), {})[(int(rec.extra["camera_id"]), str(rec.extra["ball"]).upper())] = rec
    vec = {c1: [], c2: []}
    for k in sorted(by_att):
        d = by_att[k]
        if not all((c, b) in d for c in (c1, c2) for b in ("A", "B")):
            raise InputError(f"{ds.root / 'dataset.json'}: two-ball attitude {k} lacks an image (need each camera focused on A and on B)")
        say(f"plate route: two-ball attitude {k}")
        for c in (c1, c2):
            ra, rb = d[(c, "A")], d[(c, "B")]
            pa = undistort[c](two_ball_centre(read_image(ra.path), cams[c].K, r1, r2, name=ra.name, roi_px=_roi(ra.extra))[0])
            pb = undistort[c](two_ball_centre(read_image(rb.path), cams[c].K, r2, r1, name=rb.name, roi_px=_roi(rb.extra))[0])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TwoBallWarning)
                v, _ = two_ball_vector(pa, pb, float(ra.extra["focus_um"]), float(rb.extra["focus_um"]), cams[c].K, cams[c].offset, L, name=f"attitude {k}, camera {c}")
            vec[c].append(v)
    return rotation_between_cameras(np.array(vec[c1]), np.array(vec[c2]), L)


def plate_system(ds, *, tangential: bool = False, progress=None):
    """Calibrate every camera from its plate images and relate them through Q's two-ball object.

    Returns
    -------
    system : TelecentricSystem
        Cameras from the plates (``u0, v0`` the sensor centre), the
        rotation, the Jacobians (Q Eqs. 23-24).
    plates : dict
        Camera id -> :class:`~microcal.calibrate.telecentric_plate.PlateCalibration`.
    rotation : RotationResult
    """
    cam_ids = sorted({int(r.extra["camera_id"]) for r in ds.by_role("plate") if "shared_pose" not in r.extra})
    if not cam_ids:
        raise InputError(f"{ds.root / 'dataset.json'}: no 'plate' images")
    plates = {c: calibrate_plate(ds, c, tangential=tangential, progress=progress) for c in cam_ids}
    cams = {c: p.camera() for c, p in plates.items()}
    und = {c: p.undistort for c, p in plates.items()}
    rot = None
    R21 = np.eye(3)
    if len(cam_ids) >= 2:
        rot = _two_ball_rotation(ds, cams, und, progress)
        R21 = rot.R
        cams[cam_ids[1]] = cams[cam_ids[1]].with_(R=R21)
    J1, J2 = image_jacobians(cams[cam_ids[0]].K, cams[cam_ids[-1]].K, R21)
    jac = {f"J{cam_ids[0]}": J1, f"J{cam_ids[-1]}": J2}
    report = {"plate": {str(c): p.to_dict() for c, p in plates.items()}, "rotation": None if rot is None else rot.to_dict()}
    return TelecentricSystem(cams, R21, jac, {}, {}, report), plates, rot


def relate_through_shared_plate(ds, plates: dict, *, progress=None) -> PlateRelation | None:
    """The two cameras related through the plate images both saw (key ``shared_pose``), or None if there are none.

    Each camera's pose of each shared plate pose with its own plate
    calibration (intrinsics, distortion, offset matrix), then
    :func:`~microcal.calibrate.telecentric_plate.relate_by_plate`.
    """

    where = ds.root / "dataset.json"
    recs = [r for r in ds.by_role("plate") if "shared_pose" in r.extra]
    if not recs:
        return None
    say = progress or (lambda s: None)
    cam_ids = sorted(plates)[:2]
    groups: dict = {}
    targets: dict = {}
    thr = float(ds.manifest.get("esw_threshold_px", 11.6))
    for r in recs:
        c = int(r.extra["camera_id"])
        if c not in cam_ids:
            continue
        say(f"shared plate: {r.name}")
        k = int(r.extra["shared_pose"])
        v = _plate_image_view(ds, r, targets, what="shared plate", attitude=k, thr=thr)
        groups.setdefault(k, {}).setdefault(c, []).append(v)
    both = [k for k in sorted(groups) if all(c in groups[k] for c in cam_ids)]
    if len(cam_ids) < 2 or len(both) < 2:
        raise InputError(f"{where}: the shared plate images show {len(both)} pose(s) seen by both cameras; need >= 2 (key 'shared_pose', each camera at >= 2 focus positions)")
    poses = {c: [plate_pose(groups[k][c], plates[c].K, plates[c].offset, undistort=plates[c].undistort, name=f"{where} shared plate pose {k}, camera {c}") for k in both] for c in cam_ids}
    centre = np.mean(np.vstack([v.xy_um for v in groups[both[0]][cam_ids[0]]]), axis=0)
    c1, c2 = cam_ids
    return relate_by_plate(poses[c1], poses[c2], plates[c1].K, plates[c2].K, centre, plates[c1].image_size, name=f"{where} shared plate")


def _shared_truth(truth, rel: PlateRelation) -> dict:
    """The relation's errors against truth.json: rotation angle and each translation part."""
    R_true = np.asarray(truth["rotation"]["R_c2_c1"], float)
    cams = truth["cameras"]
    size = truth["sensor"]["width"], truth["sensor"]["height"]
    ctr = np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])

    def lateral(cd):
        K = np.array([[cd["alpha"], cd["gamma"]], [0.0, cd["beta"]]])
        return np.append(np.linalg.solve(K, np.array([cd["u0"], cd["v0"]]) - ctr), 0.0)

    t_true = lateral(cams["2"]) - R_true @ lateral(cams["1"])  # both focus planes at stage 0 through the world origin
    out = {"shared_plate_rotation_error_deg": _rot_angle_deg(rel.R_c2_c1 @ R_true.T)}
    for k, v in rel.axes_c2.items():
        out[f"shared_plate_t_error_um_{k.replace(' ', '_').replace(chr(39), '')}"] = float((rel.t_c2_c1_um - t_true) @ v)
    return out


def run_plate_route(dataset_dir, *, tangential: bool = False, progress=None) -> dict:
    """The plate route end to end, with the truth comparison where a truth.json exists.

    Returns
    -------
    dict with ``plate`` (per camera: the calibration), ``rotation``,
    ``measure`` (Table I rows as :func:`~microcal.pipeline.telecentric.measure_table`)
    and ``truth_comparison`` (``alpha_rel_error_cam1``, ...,
    ``k1_error_sd_cam1``, ``offset_rel_error_cam1``,
    ``tilt_signs_correct_cam1``, ``pose_error_deg_max_cam1``,
    ``rotation_error_deg``, Table I maxima); with shared plate images also
    ``shared_plate`` (the cameras related through the plate both saw,
    :func:`relate_through_shared_plate`), ``measure_shared_plate`` (Table I
    with that rotation instead of the two-ball one) and the relation's
    errors ``shared_plate_rotation_error_deg``, ``shared_plate_t_error_um_*``.
    """
    ds = load_dataset(dataset_dir)
    truth = load_truth(ds)
    system, plates, rot = plate_system(ds, tangential=tangential, progress=progress)
    und = {c: p.undistort for c, p in plates.items()}
    out: dict = {"dataset": str(ds.root), "plate": {str(c): p.to_dict() for c, p in plates.items()}, "rotation": None if rot is None else rot.to_dict()}
    out["jacobians"] = {k: np.asarray(v).tolist() for k, v in system.jacobians.items()}
    has_table = any(r.extra.get("move_set") == "table1" for r in ds.by_role("measure"))
    if has_table:
        out["measure"] = measure_table(ds, system, move_set="table1", truth=truth, progress=progress, undistort=und)
    rel = relate_through_shared_plate(ds, plates, progress=progress) if len(plates) >= 2 else None
    out["shared_plate"] = None if rel is None else rel.to_dict()
    if rel is not None and has_table:
        ids = sorted(plates)[:2]
        cams = {**system.cameras, ids[1]: system.cameras[ids[1]].with_(R=rel.R_c2_c1)}
        J1, J2 = image_jacobians(cams[ids[0]].K, cams[ids[1]].K, rel.R_c2_c1)
        plate_only = TelecentricSystem(cams, rel.R_c2_c1, {f"J{ids[0]}": J1, f"J{ids[1]}": J2}, {}, {}, {})
        out["measure_shared_plate"] = measure_table(ds, plate_only, move_set="table1", truth=truth, progress=progress, undistort=und)
    cmp: dict = {}
    if truth is not None:
        for c, p in plates.items():
            tc = truth["cameras"][str(c)]
            cmp[f"alpha_rel_error_cam{c}"] = (p.alpha - tc["alpha"]) / tc["alpha"]
            cmp[f"beta_rel_error_cam{c}"] = (p.beta - tc["beta"]) / tc["beta"]
            cmp[f"gamma_rel_alpha_error_cam{c}"] = (p.gamma - tc["gamma"]) / tc["alpha"]
            k1t = float((truth.get("distortion") or {}).get("k1", 0.0))
            cmp[f"k1_error_cam{c}"] = p.k1 - k1t
            cmp[f"k1_error_sd_cam{c}"] = (p.k1 - k1t) / max(p.std["k1"], 1e-300)
            to = np.asarray(truth["offsets_px_per_um"][str(c)], float)
            cmp[f"offset_rel_error_cam{c}"] = float(np.linalg.norm(p.offset - to) / np.linalg.norm(to))
            tp = {q["attitude"]: np.asarray(q["R_cam_plate"], float) for q in ((truth.get("plate") or {}).get("cameras", {}).get(str(c), {}).get("poses", []))}
            if tp:
                errs = [_rot_angle_deg(q.R_cam_plate @ tp[q.attitude].T) for q in p.poses]
                cmp[f"pose_error_deg_max_cam{c}"] = float(max(errs))
                cmp[f"tilt_signs_correct_cam{c}"] = int(sum(e < 1.0 for e in errs))
                cmp[f"tilt_signs_total_cam{c}"] = len(errs)
        if rot is not None:
            cmp["rotation_error_deg"] = _rot_angle_deg(rot.R @ np.asarray(truth["rotation"]["R_c2_c1"], float).T)
        if rel is not None:
            cmp.update(_shared_truth(truth, rel))
        if "measure" in out:
            for k in ("", "commanded_"):
                if f"{k}max_abs_e_l_um" in out["measure"]:
                    cmp[f"{k}max_abs_e_l_um"] = out["measure"][f"{k}max_abs_e_l_um"]
                    cmp[f"{k}max_abs_e_psi_deg"] = out["measure"][f"{k}max_abs_e_psi_deg"]
    out["truth_comparison"] = cmp
    return to_jsonable(out)
