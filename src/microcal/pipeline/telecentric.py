"""The telecentric job, wired end to end: dataset folder in, JSON-able results (and the arrays the report plots) out."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..calibrate.telecentric import TelecentricSystem, _roi, autofocus, ball_centre, calibrate_system
from ..errors import InputError
from ..io import load_dataset, read_image, read_json, to_jsonable
from ..measure.telecentric import measure_vector, vector_errors

__all__ = ["run_telecentric", "measure_table", "replay_autofocus", "load_truth"]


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
