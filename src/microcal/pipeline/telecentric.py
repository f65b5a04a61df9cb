"""The telecentric job, wired end to end: dataset folder in, the order of the calibration steps (:func:`calibrate_system`), JSON-able results (and the arrays the report plots) out."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from microcal.calibrate.telecentric import (OffsetResult, TelecentricSystem, TwoBallWarning, _esw_or_nan,
                                    active_motion_jacobian, autofocus, dof_from_sweep,
                                    image_jacobians, intrinsics_from_conic, offset_matrix,
                                    rotation_between_cameras, two_ball_centre, two_ball_vector)
from microcal.camera.telecentric import ESW_THRESHOLD_PX, TelecentricCamera
from microcal.detect.ball import _roi, ball_centre
from microcal.errors import InputError
from microcal.io import Dataset, load_dataset, read_image, read_json, to_jsonable
from microcal.measure.telecentric import measure_vector, vector_errors

__all__ = ["run_telecentric", "calibrate_system", "STEPS", "measure_table", "replay_autofocus", "load_truth"]


def load_truth(ds) -> dict | None:
    """truth.json beside a simulated dataset, or None."""
    p = Path(ds.root) / "truth.json"
    return read_json(p) if p.is_file() else None


def _rot_angle_deg(R):
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def measure_table(ds, system: TelecentricSystem, *, move_set: str = "table1", truth: dict | None = None, progress=None, undistort=None) -> dict:
    """Measure the manipulator moves of ``move_set`` with the ball-calibrated and the active-motion Jacobians.

    Consecutive positions ``i-1 -> i`` give one vector each (Q Table I).
    ``true_um`` comes from truth.json (the manipulator's actual moves) when
    present, else null; ``commanded_um`` is the dataset's ``move_um``
    difference.

    Returns
    -------
    dict with ``"vectors"`` (the fixed keys of ``telecentric measure --json``
    plus ``commanded_um`` and the baseline's figures) and summary maxima.
    ``undistort`` maps a camera id to a function observed -> ideal pixels
    applied to the ball centres (a plate calibration's distortion).
    With a truth.json the figures are against the actual moves (the
    method's own error) and, prefixed ``commanded_``, against the commanded
    moves as Q Table I has them (the manipulator's error counts too).
    """
    say = progress or (lambda s: None)
    recs = [r for r in ds.by_role("measure") if r.extra.get("move_set", move_set) == move_set]
    if not recs:
        raise InputError(f"{ds.root / 'dataset.json'}: no 'measure' images with move_set {move_set!r}")
    cam_ids = sorted(int(c) for c in system.cameras)
    pos: dict = {}
    for r in recs:
        pos.setdefault(int(r.extra.get("position", 0)), {})[int(r.extra["camera_id"])] = r
    idx = sorted(pos)
    cent: dict = {}
    for i in idx:
        say(f"measure: position {i}")
        for c in cam_ids:
            r = pos[i].get(c)
            if r is None:
                raise InputError(f"{ds.root / 'dataset.json'}: measure position {i} has no image from camera {c}")
            p = ball_centre(read_image(r.path), name=r.name, roi_px=_roi(r.extra))[0]
            if undistort is not None and c in undistort:
                p = undistort[c](p)
            cent[(i, c)] = (p, float(r.extra["focus_um"]))
    Jb = system.J_stack("ball")
    Ja = system.J_stack("active") if system.active_jacobians else None
    offs = [system.cameras[c].offset for c in cam_ids]
    true_all = None
    if truth is not None and move_set in truth.get("manipulator", {}):
        true_all = np.asarray(truth["manipulator"][move_set]["actual_um"], float)
    rows = []
    meas_b, meas_a, trues = [], [], []
    for a, b in zip(idx[:-1], idx[1:]):
        dps = [cent[(b, c)][0] - cent[(a, c)][0] for c in cam_ids]
        dls = [cent[(b, c)][1] - cent[(a, c)][1] for c in cam_ids]
        vb = measure_vector(Jb, dps, offs, dls)
        va = measure_vector(Ja, dps, offs, dls) if Ja is not None else None
        cmd = np.asarray(pos[b][cam_ids[0]].extra.get("move_um"), float) - np.asarray(pos[a][cam_ids[0]].extra.get("move_um"), float)
        tv = None if true_all is None else true_all[b] - true_all[a]
        meas_b.append(vb)
        meas_a.append(va)
        trues.append(tv)
        rows.append({"measured_um": vb.tolist(), "true_um": None if tv is None else tv.tolist(), "commanded_um": cmd.tolist(), "baseline_measured_um": None if va is None else va.tolist()})
    out = {"move_set": move_set, "vectors": rows}
    ref = np.array(trues) if trues[0] is not None else np.array([r["commanded_um"] for r in rows])
    out["reference"] = "truth (actual manipulator moves)" if trues[0] is not None else "commanded manipulator moves"
    _add_vector_errors(out, rows, meas_b, ref, "")
    if Ja is not None:
        _add_vector_errors(out, rows, meas_a, ref, "baseline_")
    if trues[0] is not None:
        # Q Table I's own reference: the commanded moves (the manipulator's error counts against the method)
        cmd_ref = np.array([r["commanded_um"] for r in rows])
        _add_vector_errors(out, rows, meas_b, cmd_ref, "commanded_")
        if Ja is not None:
            _add_vector_errors(out, rows, meas_a, cmd_ref, "commanded_baseline_")
    return out


def _add_vector_errors(out: dict, rows: list, measured, ref, prefix: str) -> None:
    """Q Eq. 33-34 errors of ``measured`` against ``ref``: per row
    ``<prefix>e_l_um`` / ``<prefix>e_psi_deg`` and their maxima in ``out``."""
    el, ep = vector_errors(np.array(measured), ref)
    for r, a_, b_ in zip(rows, el, ep):
        r[f"{prefix}e_l_um"] = float(a_)
        r[f"{prefix}e_psi_deg"] = None if not math.isfinite(b_) else float(b_)
    out[f"{prefix}max_abs_e_l_um"] = float(np.max(np.abs(el)))
    out[f"{prefix}max_abs_e_psi_deg"] = float(np.nanmax(np.abs(ep)))


def replay_autofocus(ds, camera_id: int = 1, aperture: str | None = None) -> dict:
    """Autofocus on a recorded focus sweep: each "move" grabs the nearest recorded image.

    The coarse-to-fine search cannot be finer than the recording's step,
    but the final ESW-model fit is.
    """
    recs = [r for r in ds.by_role("focus-sweep") if int(r.extra.get("camera_id", -1)) == camera_id]
    if aperture is not None:
        recs = [r for r in recs if str(r.extra.get("aperture")) == str(aperture)]
    elif recs:
        ap = sorted({str(r.extra.get("aperture")) for r in recs})[-1]
        recs = [r for r in recs if str(r.extra.get("aperture")) == ap]
    if len(recs) < 3:
        raise InputError(f"{ds.root / 'dataset.json'}: camera {camera_id} needs >= 3 focus-sweep images for autofocus")
    ls = np.array([float(r.extra["focus_um"]) for r in recs])
    cache: dict = {}

    def grab(l):
        i = int(np.argmin(np.abs(ls - l)))
        if i not in cache:
            cache[i] = read_image(recs[i].path)
        return cache[i]

    step = float(np.median(np.diff(np.sort(ls))))
    mid = float(np.median(ls))
    res = autofocus(grab, mid, range_um=float(np.ptp(ls)), coarse_step_um=4 * step, fine_step_um=step)
    d = res.to_dict()
    d.update({"camera_id": camera_id, "aperture": recs[0].extra.get("aperture"), "images_read": len(cache)})
    return d


def run_telecentric(dataset_dir, progress=None, *, steps=None) -> dict:
    """Calibrate and measure a telecentric dataset; every figure as a JSON-able dict.

    Parameters
    ----------
    dataset_dir : path
    progress : callable(str), optional
    steps : ignored (all steps run; kept for CLI symmetry)

    Returns
    -------
    dict with keys ``dof`` (per aperture, with ``true_dof_um`` where a
    truth.json exists), ``intrinsics``, ``offset``, ``rotation``,
    ``jacobians``, ``active_jacobians``, ``two_ball``, ``measure`` (Table-I
    rows, both methods), ``truth_comparison`` (errors against the
    simulator's truth), ``system`` (the model dict) and ``plots`` (ESW
    curves with DOF bands, offsets against stage position).
    """
    ds = load_dataset(dataset_dir)
    truth = load_truth(ds)
    system = calibrate_system(ds, progress=progress)
    rep = system.report
    out: dict = {"dataset": str(ds.root), "kind": "telecentric"}
    out["dof"] = rep.get("dof", {})
    out["intrinsics"] = rep.get("intrinsics", {})
    out["offset"] = rep.get("offset", {})
    out["rotation"] = rep.get("rotation")
    out["two_ball"] = rep.get("two_ball")
    out["jacobians"] = rep.get("jacobians")
    out["active_jacobians"] = rep.get("active_motion")
    sets = {r.extra.get("move_set") for r in ds.by_role("measure")}
    if "table1" in sets:
        out["measure"] = measure_table(ds, system, move_set="table1", truth=truth, progress=progress)
    cmp: dict = {}
    if truth is not None:
        for k, v in out["dof"].items():
            t = truth.get("dof_um", {}).get(str(v["aperture"]))
            if t is not None:
                v["true_dof_um"] = t
                cmp[f"dof_error_um_{k}"] = v["dof_fit_um"] - t
                cmp[f"dof_q_error_um_{k}"] = v["dof_um"] - t
        tb = truth.get("best_focus_um", {}).get("one_ball_camera_1")
        if tb is not None:
            for k, v in out["dof"].items():
                v["true_best_focus_um"] = tb
        for c, v in out["intrinsics"].items():
            tc = truth["cameras"].get(c)
            if tc:
                v["true"] = {k: tc[k] for k in ("alpha", "beta", "gamma")}
                cmp[f"alpha_rel_error_cam{c}"] = (v["alpha"] - tc["alpha"]) / tc["alpha"]
                cmp[f"beta_rel_error_cam{c}"] = (v["beta"] - tc["beta"]) / tc["beta"]
                cmp[f"gamma_abs_error_cam{c}"] = v["gamma"] - tc["gamma"]
        for c, v in out["offset"].items():
            to = truth.get("offsets_px_per_um", {}).get(c)
            if to:
                to = np.asarray(to, float)
                v["true_offset_px_per_um"] = to.tolist()
                cmp[f"offset_rel_error_cam{c}"] = float(np.linalg.norm(np.asarray(v["offset_px_per_um"]) - to) / np.linalg.norm(to))
        if out["rotation"] is not None:
            Rt = np.asarray(truth["rotation"]["R_c2_c1"], float)
            R = np.asarray(out["rotation"]["R_c2_c1"], float)
            out["rotation"]["true_R_c2_c1"] = Rt.tolist()
            cmp["rotation_error_deg"] = _rot_angle_deg(R @ Rt.T)
            cmp["rotation_error_deg_kabsch"] = _rot_angle_deg(np.asarray(out["rotation"]["R_kabsch"]) @ Rt.T)
            cmp["rotation_error_deg_q_lm"] = _rot_angle_deg(np.asarray(out["rotation"]["R_q"]) @ Rt.T)
        if "measure" in out:
            cmp["max_abs_e_l_um"] = out["measure"]["max_abs_e_l_um"]
            cmp["max_abs_e_psi_deg"] = out["measure"]["max_abs_e_psi_deg"]
            for k in ("baseline_", "commanded_", "commanded_baseline_"):
                if f"{k}max_abs_e_l_um" in out["measure"]:
                    cmp[f"{k}max_abs_e_l_um"] = out["measure"][f"{k}max_abs_e_l_um"]
                    cmp[f"{k}max_abs_e_psi_deg"] = out["measure"][f"{k}max_abs_e_psi_deg"]
    out["truth_comparison"] = cmp
    out["system"] = system.to_dict()
    plots = {"esw_curves": [], "offsets": []}
    for k, v in out["dof"].items():
        plots["esw_curves"].append(
            {
                "label": f"camera {v['camera_id']}, aperture {v['aperture']}",
                "focus_um": v["focus_um"],
                "esw_px": v["esw_px"],
                "threshold_px": v["threshold_px"],
                "dof_band_um": [v["near_um"], v["far_um"]],
                "best_focus_um": v["best_focus_um"],
                "dof_um": v["dof_um"],
                "dof_fit_um": v["dof_fit_um"],
                "true_dof_um": v.get("true_dof_um"),
            }
        )
    for c, v in out["offset"].items():
        l = np.asarray(v["focus_um"])
        plots["offsets"].append(
            {
                "camera_id": int(c),
                "dl_um": (l - l[0]).tolist(),
                "offsets_px": v["offsets_px"],
                "offset_px_per_um": v["offset_px_per_um"],
                "rms_px": v["rms_px"],
            }
        )
    out["plots"] = plots
    return to_jsonable(out)


# --------------------------------------------------------------------------- calibration
#: the steps of :func:`calibrate_system`, in the order they run
STEPS = ("dof", "offset", "intrinsics", "rotation", "active")


def _balls(ds) -> dict:
    b = ds.manifest.get("balls")
    if not isinstance(b, dict):
        raise InputError(f"{ds.root / 'dataset.json'}: key 'balls' (ball radii) is missing")
    return b


def _key(rec, k, ds):
    if k not in rec.extra:
        raise InputError(f"{ds.root / 'dataset.json'}: image {rec.name!r} lacks key {k!r}")
    return rec.extra[k]


def _read(rec):
    return read_image(rec.path)


def _steps_wanted(steps) -> set:
    want = set(STEPS if steps is None else steps)
    bad = want - set(STEPS)
    if bad:
        raise InputError(f"steps: unknown step(s) {sorted(bad)}; expected some of {STEPS}")
    if "rotation" in want:
        want |= {"offset", "intrinsics"}
    if "active" in want:
        want |= {"offset", "intrinsics"}
    return want


def _dof_step(ds, thr, say) -> dict:
    """DOF per camera and aperture from the focus sweeps (Q Sec. III.A)."""
    sweeps: dict = {}
    for rec in ds.by_role("focus-sweep"):
        key = (int(_key(rec, "camera_id", ds)), str(rec.extra.get("aperture", "?")))
        sweeps.setdefault(key, []).append(rec)
    dof = {}
    for (cid, ap), recs in sorted(sweeps.items()):
        say(f"DOF: camera {cid}, aperture {ap} ({len(recs)} images)")
        l = [float(_key(r, "focus_um", ds)) for r in recs]
        e = [_esw_or_nan(_read(r), r.name) for r in recs]
        res = dof_from_sweep(l, e, thr)
        dof[f"camera{cid}_aperture{ap}"] = {"camera_id": cid, "aperture": ap, **res.to_dict()}
    return dof


def _offset_step(ds, cam_ids, say) -> dict:
    """Image offset matrix of each camera from its offset sweep (Q Sec. III.C)."""
    offsets = {}
    for cid in cam_ids:
        recs = [r for r in ds.by_role("offset-sweep") if int(r.extra.get("camera_id", -1)) == cid]
        if len(recs) < 2:
            raise InputError(f"{ds.root / 'dataset.json'}: camera {cid} has {len(recs)} offset-sweep images; need >= 2")
        say(f"offset: camera {cid} ({len(recs)} images)")
        l = [float(_key(r, "focus_um", ds)) for r in recs]
        cs = [ball_centre(_read(r), name=r.name, roi_px=_roi(r.extra))[0] for r in recs]
        offsets[cid] = offset_matrix(l, cs)
    return offsets


def _intrinsics_step(ds, cam_ids, offsets, rb, say):
    """Intrinsics of each camera from its one-ball images (Q Sec. III.B)."""
    cams, intr = {}, {}
    for cid in cam_ids:
        recs = [r for r in ds.by_role("intrinsics") if int(r.extra.get("camera_id", -1)) == cid]
        if not recs:
            raise InputError(f"{ds.root / 'dataset.json'}: camera {cid} has no intrinsics image")
        say(f"intrinsics: camera {cid}")
        vals, conics, centres = [], [], []
        size = ds.image_size
        for r in recs:
            img = _read(r)
            size = size or (int(img.shape[1]), int(img.shape[0]))
            c, fit, pts = ball_centre(img, name=r.name, roi_px=_roi(r.extra))
            vals.append(intrinsics_from_conic(fit.conic, rb, name=r.name))
            conics.append({"path": r.name, "conic": fit.conic.tolist(), "rms_px": fit.rms_px, "n_points": fit.n_points})
            centres.append(c - offsets[cid].offset * float(_key(r, "focus_um", ds)))
        a, b, g = np.mean(vals, axis=0)
        u0, v0 = np.mean(centres, axis=0)
        intr[str(cid)] = {"alpha": a, "beta": b, "gamma": g, "conics": conics}
        cams[cid] = TelecentricCamera(a, b, g, u0, v0, np.eye(3), offsets[cid].offset, size)
    return cams, intr


def _two_ball_attitude(ds, k, d, cams, cam_ids, r1, r2, L, dof_big, vec, warn_list) -> dict:
    """The two-ball vector of one attitude in each camera (Q Eqs. 18-19)."""
    row = {"attitude": k}
    for c in cam_ids[:2]:
        ra, rbb = d[(c, "A")], d[(c, "B")]
        pa, ia = two_ball_centre(_read(ra), cams[c].K, r1, r2, name=ra.name, roi_px=_roi(ra.extra))
        pb, ib = two_ball_centre(_read(rbb), cams[c].K, r2, r1, name=rbb.name, roi_px=_roi(rbb.extra))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TwoBallWarning)
            v, msg = two_ball_vector(pa, pb, float(ra.extra["focus_um"]), float(rbb.extra["focus_um"]), cams[c].K, cams[c].offset, L, dof_um=dof_big, name=f"attitude {k}, camera {c}")
        if msg:
            warn_list.append(msg)
        vec[c].append(v)
        row[f"camera{c}"] = {"pA_px": pa.tolist(), "pB_px": pb.tolist(), "dP_um": v.tolist(), "nA": ia["n_points"], "nB": ib["n_points"]}
    return row


def _rotation_step(ds, cams, cam_ids, tb, dof, report, say):
    """Two-ball vectors and the rotation between the cameras (Q Sec. III.D)."""
    r1, r2 = float(tb["r1_um"]), float(tb["r2_um"])
    L = r1 + r2
    dof_big = max((v["dof_fit_um"] for v in dof.values()), default=None)
    by_att: dict = {}
    for rec in ds.by_role("two-ball"):
        k = int(_key(rec, "attitude", ds))
        by_att.setdefault(k, {})[(int(_key(rec, "camera_id", ds)), str(_key(rec, "ball", ds)).upper())] = rec
    vec = {c: [] for c in cam_ids[:2]}
    rows, warn_list = [], []
    for k in sorted(by_att):
        d = by_att[k]
        if not all((c, bl) in d for c in cam_ids[:2] for bl in ("A", "B")):
            raise InputError(f"{ds.root / 'dataset.json'}: two-ball attitude {k} lacks an image (need each camera focused on A and on B)")
        say(f"two-ball: attitude {k}")
        rows.append(_two_ball_attitude(ds, k, d, cams, cam_ids, r1, r2, L, dof_big, vec, warn_list))
    c1, c2 = cam_ids[:2]
    rot = rotation_between_cameras(np.array(vec[c1]), np.array(vec[c2]), L)
    cams[c2] = cams[c2].with_(R=rot.R)
    report["two_ball"] = {"vectors": rows, "warnings": warn_list, "L_b_um": L}
    report["rotation"] = rot.to_dict()
    return rot.R


def _active_step(ds, cam_ids, cams, say):
    """Active-motion Jacobians from the manipulator images (Q Sec. IV.E baseline)."""
    mrecs = [r for r in ds.by_role("measure") if r.extra.get("move_set", "jacobian") == "jacobian"]
    active, rep = {}, {}
    if not mrecs:
        return active, None
    for cid in cam_ids:
        rs = sorted((r for r in mrecs if int(r.extra.get("camera_id", -1)) == cid), key=lambda r: int(r.extra.get("position", 0)))
        if len(rs) < 4:
            continue
        say(f"active motion: camera {cid} ({len(rs)} images)")
        M = [list(map(float, _key(r, "move_um", ds))) for r in rs]
        P = [ball_centre(_read(r), name=r.name, roi_px=_roi(r.extra))[0] for r in rs]
        l = [float(_key(r, "focus_um", ds)) for r in rs]
        J, rms = active_motion_jacobian(M, P, l, cams[cid].offset)
        active[f"J{cid}"] = J
        rep[str(cid)] = {"J": J.tolist(), "rms_px": rms, "n_moves": len(rs) - 1}
    return active, rep


def calibrate_system(dataset, progress=None, *, steps=None) -> TelecentricSystem:
    """Run the whole calibration of Q Sec. III on a telecentric dataset.

    In order: DOF per aperture from the focus sweeps (Q III.A); image offset
    matrices from the offset sweeps (Q III.C); intrinsics from the one-ball
    images (Q III.B); two-ball vectors and the rotation between the cameras
    (Q III.D); the image Jacobians (Q Eqs. 23-24); and, where manipulator
    images with ``"move_set": "jacobian"`` exist, the active-motion
    Jacobians (Q IV.E baseline).  The numeric steps are those of
    :mod:`microcal.calibrate.telecentric`; this function owns their order.

    Parameters
    ----------
    dataset : Dataset or path
    progress : callable(str), optional
    steps : iterable of str, optional
        Subset of ``("dof", "offset", "intrinsics", "rotation", "active")``;
        the steps a chosen one needs run too (rotation needs offset and
        intrinsics; intrinsics uses the offset for ``u0, v0``).  Default: all.
    """
    want = _steps_wanted(steps)
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    if ds.kind != "telecentric":
        raise InputError(f"{ds.root / 'dataset.json'}: kind is {ds.kind!r}, expected 'telecentric'")
    say = progress or (lambda s: None)
    balls = _balls(ds)
    thr = float(ds.manifest.get("esw_threshold_px", ESW_THRESHOLD_PX))
    report: dict = {}
    dof = _dof_step(ds, thr, say) if "dof" in want else {}
    report["dof"] = dof
    cam_ids = sorted({int(_key(r, "camera_id", ds)) for r in ds.images})
    offsets = _offset_step(ds, cam_ids, say) if "offset" in want else {}
    report["offset"] = {str(k): v.to_dict() for k, v in offsets.items()}
    zero = OffsetResult(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)))
    for cid in cam_ids:
        offsets.setdefault(cid, zero)
    rb = float(balls["one_ball"]["radius_um"])
    cams, intr = _intrinsics_step(ds, cam_ids, offsets, rb, say) if "intrinsics" in want else ({}, {})
    report["intrinsics"] = intr
    if not cams:
        return TelecentricSystem({}, np.eye(3), {}, dof, {}, report)
    tb = balls.get("two_ball")
    R21 = np.eye(3)
    if len(cam_ids) >= 2 and tb is not None and "rotation" in want:
        R21 = _rotation_step(ds, cams, cam_ids, tb, dof, report, say)
    J1, J2 = image_jacobians(cams[cam_ids[0]].K, cams[cam_ids[-1]].K, R21)
    jac = {f"J{cam_ids[0]}": J1, f"J{cam_ids[-1]}": J2}
    report["jacobians"] = {k: v.tolist() for k, v in jac.items()}
    active = {}
    if "active" in want:
        active, rep = _active_step(ds, cam_ids, cams, say)
        if rep is not None:
            report["active_motion"] = rep
    return TelecentricSystem(cams, R21, jac, dof, active, report)
