"""Solder-paste inspection bench on the simulated 10mm-5.9 bench: deposit
volume, height and centroid errors against the simulator's truth over
>= 1000 deposits, with the camera from our own MCCo calibration (not the
true camera); the StereoSGBM-only peer on the same images with the ratio;
defect flags; speed against StereoSGBM on one 2048 x 2048 pair; cost per
image as the board grows; the same inspection with the Zhang and SC cameras;
the first three boards again tilted and bowed (``warped``) and with a
specular lobe on the paste (``specular``); board 0 altered as a user's
bench might give it (``robustness``: 16-bit, unequal exposures, one
image vignetted, the stage read the other way, two images swapped, the
program mirrored).

Run:  PYTHONPATH=src python bench/bench_inspect.py [--boards 12] [--grid 2x2] [--supersample 3]
          [--sections accuracy,speed,scaling,cameras,warped,warp2,depth,specular,robustness,tiles,
                      placement,repeatability,models,sparse]
          [--blur]

By default the inspection corrects the blur the calibration measured on
the plate's dot rims (camera.json ``blur``).  ``--blur`` adds two accuracy
runs: the blur not corrected (``--blur-um 0``) and corrected by the blur
the simulator states for its board (its PSF at the board and the pixel's
area; :func:`optics_blur_mm`).  Defects are flagged with the default guard
bands (k = 3); the flags at k = 2 are printed beside them.

The accuracy boards are seen from a 2 x 2 stage grid (every deposit in four
images, baselines along x and y; seeds 100, 101, ...); the speed section
inspects one 2 x 1 pair.

Simulated data and the calibrated cameras are cached in
$MICROCAL_BENCH_DIR/inspect (default /tmp/microcal_bench/inspect).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from microcal.io import read_json, write_json  # noqa: E402

WORK = Path(os.environ.get("MICROCAL_BENCH_DIR", "/tmp/microcal_bench")) / "inspect"
PRESET = "10mm-5.9"
GOOD = ("none",)
MID_WINDOW = (75.0, 125.0)


def cameras(methods=("mcco", "zhang", "sc")) -> dict:
    """Calibrate the bench camera with each method on a simulated 3 x 3
    stepped-field dataset (detection + correspondence stages, no truth)."""
    from microcal.pipeline.correspond import correspond_dataset
    from microcal.pipeline.perspective import calibrate_dataset
    from microcal.simulate.scenes import simulate_perspective

    d = WORK / "calibration"
    if not (d / "dataset.json").is_file():
        simulate_perspective(d, preset=PRESET, seed=0)
    out = {}
    corr = None
    for m in methods:
        f = WORK / "cameras2" / f"{m}.json"   # (cameras2: camera.json with the dot-rim blur)
        if not f.is_file():
            if corr is None:
                corr = correspond_dataset(d)
            t0 = time.perf_counter()
            cam = calibrate_dataset(d, m, "k1-k2", correspondences=corr)
            write_json(f, cam)
            print(f"calibrated {m} in {time.perf_counter() - t0:.0f} s", flush=True)
        out[m] = read_json(f)
    return out


#: Stage grid and rays per pixel of the accuracy boards (``--grid``, ``--supersample``).
OPTS = {"grid": (2, 2), "supersample": 3}


#: The warped boards of the ``warped`` section: ``(tag, tilt_mrad, bow_um)``.
WARPS = (("_tilt", (5.0, -3.0), 0.0), ("_bow", (0.0, 0.0), 40.0))


def board(k: int, grid=None, image_size=None, tag="", area: str = "common", tilt_mrad=(0.0, 0.0),
          bow_um: float = 0.0, specular: float = 0.0, **kw) -> Path:
    from microcal.simulate.board import simulate_board

    grid = OPTS["grid"] if grid is None else grid
    ss = OPTS["supersample"]
    d = WORK / f"board_{k}_g{grid[0]}x{grid[1]}_ss{ss}{tag}"
    if not (d / "dataset.json").is_file():
        t0 = time.perf_counter()
        simulate_board(d, preset=PRESET, grid=grid, seed=100 + k, image_size=image_size, supersample=ss, area=area,
                       tilt_mrad=tilt_mrad, bow_um=bow_um, specular=specular, **kw)
        print(f"simulated {d.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return d


def errors(run: dict, truth: dict) -> dict:
    """Per-deposit errors of one inspection against truth.json, with the
    flags the inspection's own rule gives under guard bands of k = 2 (the
    default is k = 3)."""
    from microcal.inspect import Thresholds, flags_under

    k2 = Thresholds(guard=2.0)
    tr = {t["id"]: t for t in truth["deposits"]}
    rows = []
    for r in run["results"]:
        t = tr[r.id]
        rows.append({"id": r.id, "defect": t["defect"], "class_nl": r.volume_nominal_nl,
                     "flags": list(r.flags), "flags_guard_2": flags_under(r, k2), "vol_pct": r.volume_pct,
                     "vol_err_pct": 100 * (r.volume_nl / t["volume_nl"] - 1) if t["volume_nl"] > 0 else np.nan,
                     "h_err_um": r.height_max_um - t["height_um"],
                     "vol_u_rel_pct": 100 * r.volume_u_pct / r.volume_pct if r.volume_pct > 0 else np.nan,
                     "vol_u_pct": r.volume_u_pct,
                     "h_u_um": r.height_u_um, "c_u_um": r.offset_u_um,
                     "c_err_um": 1000 * float(np.hypot(r.centroid_x_mm - t["centroid_mm"][0],
                                                       r.centroid_y_mm - t["centroid_mm"][1])),
                     "c_err_xy_um": [1000 * (r.centroid_x_mm - t["centroid_mm"][0]),
                                     1000 * (r.centroid_y_mm - t["centroid_mm"][1])],
                     "offset_um": r.offset_um,
                     "true_offset_um": 1000 * float(np.hypot(t["centroid_mm"][0] - r.x_mm, t["centroid_mm"][1] - r.y_mm)),
                     "area_err_pct": 100 * (r.area_mm2 / t["area_mm2"] - 1) if t["area_mm2"] > 0 else np.nan})
    return rows


def _rms(a):
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def _window_detections(rows: list, kinds, lo: float, hi: float) -> dict:
    """Per defect kind ``[flagged, count]`` by the plain volume window
    ``lo-hi`` % applied to the readings (a 150 % defect: above ``hi``; the
    others: below ``lo``)."""
    out = {}
    for dk in kinds:
        rs = [r for r in rows if r["defect"] == dk]
        out[dk] = [sum((r["vol_pct"] > hi) if dk == "volume-150" else (not r["vol_pct"] >= lo) for r in rs), len(rs)]
    return out


def _flag_detections(rows: list, want: dict, key: str) -> dict:
    """Per defect kind ``[flagged, count]`` by the flags in ``row[key]`` (a
    50 % defect read as missing counts as flagged)."""
    out = {}
    for dk, fl in want.items():
        rs = [r for r in rows if r["defect"] == dk]
        out[dk] = [sum(fl in r[key] or (dk == "volume-50" and "missing" in r[key]) for r in rs), len(rs)]
    return out


def summarise(rows: list) -> dict:
    good = [r for r in rows if r["defect"] in GOOD and "not-seen" not in r["flags"]]
    out = {"n_good": len(good)}
    for c in (5.0, 50.0):
        v = [r["vol_err_pct"] for r in good if r["class_nl"] == c]
        out[f"vol_rms_pct_{int(c)}nl"] = _rms(v)
        out[f"vol_mean_pct_{int(c)}nl"] = float(np.nanmean(v)) if v else float("nan")
        out[f"n_{int(c)}nl"] = len(v)
        # the stated uncertainty against the error: RMS of error / u (1: honest)
        z = [r["vol_err_pct"] / r["vol_u_rel_pct"] for r in good if r["class_nl"] == c]
        out[f"vol_z_rms_{int(c)}nl"] = _rms(z)
        out[f"vol_u_rms_pct_{int(c)}nl"] = _rms([r["vol_u_rel_pct"] for r in good if r["class_nl"] == c])
    out["vol_rms_pct_all"] = _rms([r["vol_err_pct"] for r in good])
    out["vol_z_rms_all"] = _rms([r["vol_err_pct"] / r["vol_u_rel_pct"] for r in good])
    out["h_z_rms"] = _rms([r["h_err_um"] / r["h_u_um"] for r in good])
    # the centroid's error (radial) against its stated radial u (sqrt(u_x^2 + u_y^2))
    out["c_z_rms"] = _rms([r["c_err_um"] / r["c_u_um"] for r in good])
    out["h_rms_um"] = _rms([r["h_err_um"] for r in good])
    out["h_mean_um"] = float(np.nanmean([r["h_err_um"] for r in good]))
    out["c_rms_um"] = _rms([r["c_err_um"] for r in good])
    out["area_rms_pct"] = _rms([r["area_err_pct"] for r in good])
    out["area_mean_pct"] = float(np.nanmean([r["area_err_pct"] for r in good]))
    # the other defects the simulator draws: bridged pairs flagged; the
    # 60 um misplaced deposits' offsets read (not flagged at the default
    # limit, half the diameter); deposits with satellite drops beside them
    br = [r for r in rows if r["defect"] == "bridged"]
    out["bridged_flagged"] = [sum("bridged" in r["flags"] for r in br), len(br)]
    off = [r for r in rows if r["defect"] == "offset-60um" and "not-seen" not in r["flags"]]
    out["offset_60_n"] = len(off)
    out["offset_60_read_mean_um"] = float(np.nanmean([r["offset_um"] for r in off])) if off else float("nan")
    out["offset_60_true_mean_um"] = float(np.nanmean([r["true_offset_um"] for r in off])) if off else float("nan")
    out["offset_60_c_rms_um"] = _rms([r["c_err_um"] for r in off])
    out["offset_60_flagged"] = sum(1 for r in off if r["flags"])
    sat = [r for r in rows if r["defect"] == "satellite" and "not-seen" not in r["flags"]]
    out["satellite_n"] = len(sat)
    out["satellite_vol_rms_pct"] = _rms([r["vol_err_pct"] for r in sat])
    out["satellite_flagged"] = sum(1 for r in sat if r["flags"])
    # the centroid errors' mean (x, y): what every board shares (the camera's)
    xy = np.array([r["c_err_xy_um"] for r in good], float).reshape(-1, 2)
    out["c_mean_xy_um"] = [float(v) for v in np.nanmean(xy, axis=0)] if len(xy) else [float("nan")] * 2
    want = {"missing": "missing", "volume-50": "insufficient", "volume-150": "excess"}
    out["detected"] = _flag_detections(rows, want, "flags")
    # the plain window (no guard band): flagged when the reading itself is outside
    out["detected_plain_50_150"] = _window_detections(rows, want, 50.0, 150.0)
    # the same with the volume window at 75-125 % (a user threshold halfway
    # between the good deposits and the 50 % / 150 % defects: at the default
    # 50-150 % a defect of exactly 150 % sits on the threshold)
    lo, hi = MID_WINDOW
    out["detected_75_125"] = _window_detections(rows, want, lo, hi)
    out["false_flags_good_75_125"] = sum(1 for r in good if not lo <= r["vol_pct"] <= hi
                                         or any(f not in ("insufficient", "excess") for f in r["flags"]))
    out["false_flags_good"] = sum(1 for r in good if r["flags"])
    # of which "uncertain" (the reading too uncertain to judge: measure again), and on the defects
    out["uncertain_good"] = sum(1 for r in good if "uncertain" in r["flags"])
    out["uncertain_defects"] = sum(1 for r in rows if r["defect"] in want and "uncertain" in r["flags"])
    # the largest stated volume uncertainty of a good deposit (% of the programmed volume)
    us = np.array([r["vol_u_pct"] for r in good], float)
    out["vol_u_max_pct_good"] = float(np.nanmax(us)) if np.any(np.isfinite(us)) else float("nan")
    # what the smaller coverage factor of ISO 14253-1's 95 % gives (the default is k = 3)
    out["detected_guard_2"] = _flag_detections(rows, want, "flags_guard_2")
    out["false_flags_good_guard_2"] = sum(1 for r in good if r["flags_guard_2"])
    return out


def optics_blur_mm(d: Path) -> float:
    """The blur the simulator states for its board (its PSF at the board and
    the pixel's area, mm; ``simulate.board.render_blur_mm``): the truth's
    value of ``--blur-um``, against which the camera's own measurement on
    the plate's dot rims (the default) is compared."""
    from microcal.simulate.board import render_blur_mm

    return render_blur_mm(read_json(d / "truth.json"))


def board_scale_ppm(run: dict, truth: dict) -> tuple[float, float]:
    """The scale of one board's centroid errors against the truth (their
    least-squares growth with the distance from the deposits' middle, ppm)
    and the stage errors' share in the board plane's pattern, which no
    registration can see (``sum D_i . e_i / |D|^2``, ``D_i`` the believed
    stage positions less their mean, ``e_i`` their errors; ppm): the
    reconstruction is scaled by the latter, so the two agree but for the
    camera's own scale error (docs/inspection.md)."""
    ims = truth["images"]
    e = np.array([np.subtract(i["stage_xy_mm"], i["stage_xy_true_mm"]) for i in ims])
    dc = np.array([i["stage_xy_mm"] for i in ims], float)
    dc -= dc.mean(axis=0)
    tr = {t["id"]: t for t in truth["deposits"]}
    rs = [r for r in run["results"] if r.method == "cap-fit" and tr[r.id]["defect"] == "none"]
    X = np.array([tr[r.id]["centroid_mm"] for r in rs], float)
    err = np.array([[r.centroid_x_mm, r.centroid_y_mm] for r in rs]) - X
    X -= X.mean(axis=0)
    return 1e6 * float(np.sum(X * err) / np.sum(X * X)), 1e6 * float(np.sum(dc * e) / np.sum(dc * dc))


def accuracy(n_boards: int, cams: dict, methods=("mcco",), peer: bool = True, dense: bool = False,
             blur: bool = False) -> dict:
    from microcal.pipeline.inspect import inspect_dataset

    res = {}
    for m in methods:
        variants = [(True, True, False)]
        if m == "mcco" and peer:
            variants.append((False, False, False))
        if m == "mcco" and dense:
            variants.append((True, False, False))
        if m == "mcco" and blur:
            variants += [(True, True, "off"), (True, True, "truth")]
        for refine, fit, corr in variants:
            key = f"{m}{'' if refine and fit else '-dense-only' if refine else '-sgbm-only'}{'-blur-' + corr if corr else ''}"
            rows, scales = [], []
            t0 = time.perf_counter()
            for k in range(n_boards):
                d = board(k)
                # default: the camera's own blur (measured on the plate's dot rims)
                run = inspect_dataset(d, cams[m], refine=refine, fit=fit,
                                      blur_mm={"off": 0.0, "truth": optics_blur_mm(d), False: None}[corr])
                blur_um = run["blur_um"]
                tr = read_json(d / "truth.json")
                rows += errors(run, tr)
                if refine and fit:
                    scales.append(board_scale_ppm(run, tr))
            s = summarise(rows)
            if scales:
                sc = np.array(scales)
                s.update(scale_rms_ppm=float(np.sqrt(np.mean(sc[:, 0] ** 2))),
                         scale_less_stage_mean_ppm=float(np.mean(sc[:, 0] - sc[:, 1])),
                         scale_less_stage_sd_ppm=float(np.std(sc[:, 0] - sc[:, 1], ddof=1)) if len(sc) > 1 else 0.0)
            s["wall_s"] = time.perf_counter() - t0
            s["blur_um_last_board"] = blur_um
            res[key] = s
            print(key, json.dumps(s), flush=True)
    return res


def print_accuracy(res: dict) -> None:
    ours, peer = res.get("mcco"), res.get("mcco-sgbm-only")
    print(f"\n== Accuracy over the good deposits (camera: our MCCo calibration; {OPTS['grid'][0]}x{OPTS['grid'][1]} "
          f"stage grid, {OPTS['supersample']}x{OPTS['supersample']} rays per pixel) ==")
    print(f"{'figure':32s} {'ours':>10s} {'SGBM only':>10s} {'peer/ours':>10s}  target")
    for k, tgt in (("vol_rms_pct_5nl", "<= 2 %"), ("vol_rms_pct_50nl", "<= 1 %"), ("vol_rms_pct_all", ""),
                   ("h_rms_um", "<= 3 um"), ("c_rms_um", "<= 5 um")):
        a, b = ours[k], peer[k] if peer else float("nan")
        print(f"{k:32s} {a:10.2f} {b:10.2f} {b / a:10.2f}  {tgt}")
    print(f"good deposits: {ours['n_good']} (5 nl: {ours['n_5nl']}, 50 nl: {ours['n_50nl']})")
    print(f"blur corrected (the camera's dot-rim measurement at the board's depth): {ours['blur_um_last_board']:.2f} um "
          f"(the simulator states {1000 * optics_blur_mm(board(0)):.2f} um)")
    print(f"defects flagged (ours, guard bands k = 3): {ours['detected']}, false flags on good deposits: "
          f"{ours['false_flags_good']} (of which 'uncertain': {ours['uncertain_good']}; defects 'uncertain': "
          f"{ours['uncertain_defects']}); by the plain 50-150 % window: {ours['detected_plain_50_150']}")
    print(f"largest stated volume uncertainty of a good deposit: {ours['vol_u_max_pct_good']:.2f} % of the "
          f"programmed volume (a reading within k u of a limit with u above 5 % is 'uncertain')")
    print(f"stated volume uncertainty: RMS u {ours['vol_u_rms_pct_5nl']:.2f} % (5 nl), {ours['vol_u_rms_pct_50nl']:.2f} % "
          f"(50 nl); RMS of error / u {ours['vol_z_rms_5nl']:.2f}, {ours['vol_z_rms_50nl']:.2f}, all sizes "
          f"{ours['vol_z_rms_all']:.2f}; height {ours['h_z_rms']:.2f}; centroid {ours['c_z_rms']:.2f} (1 = honest; "
          f"the centroid errors' mean {ours['c_mean_xy_um'][0]:+.2f} / {ours['c_mean_xy_um'][1]:+.2f} um)")
    if "scale_rms_ppm" in ours:
        print(f"the boards' scale (the centroid errors' growth from the middle): {ours['scale_rms_ppm']:.0f} ppm RMS; "
              f"less the stage errors' share that no registration sees: {ours['scale_less_stage_mean_ppm']:+.1f} ppm "
              f"(sd {ours['scale_less_stage_sd_ppm']:.1f} over the boards: the camera's own)")
    print(f"the same with guard bands k = 2 (--guard 2): {ours['detected_guard_2']}, false flags on good deposits "
          f"{ours['false_flags_good_guard_2']}")
    print(f"with the volume window at {MID_WINDOW[0]:.0f}-{MID_WINDOW[1]:.0f} %: flagged {ours['detected_75_125']}, "
          f"false flags on good deposits {ours['false_flags_good_75_125']}")
    if peer:
        print(f"defects flagged (SGBM only): {peer['detected']}, false flags: {peer['false_flags_good']}")
    print(f"mean volume error (the bias): 5 nl {ours['vol_mean_pct_5nl']:+.2f} %, 50 nl {ours['vol_mean_pct_50nl']:+.2f} %; "
          f"height {ours['h_mean_um']:+.2f} um")
    print(f"area (the footprint): {ours['area_rms_pct']:.2f} % RMS (mean {ours['area_mean_pct']:+.2f} %) over the good "
          f"deposits")
    print(f"the other defects: bridged deposits flagged {ours['bridged_flagged']}; {ours['offset_60_n']} deposits "
          f"printed 60 um off: offset read {ours['offset_60_read_mean_um']:.1f} um (mean; true "
          f"{ours['offset_60_true_mean_um']:.1f} um), centroid error {ours['offset_60_c_rms_um']:.2f} um RMS, "
          f"{ours['offset_60_flagged']} flagged (the default offset limit is half the diameter); {ours['satellite_n']} "
          f"with satellite drops beside them: volume error {ours['satellite_vol_rms_pct']:.2f} % RMS, "
          f"{ours['satellite_flagged']} flagged")
    for key, what in (("mcco-blur-off", "blur not corrected (--blur-um 0)"),
                      ("mcco-blur-truth", f"the simulator's stated blur (--blur-um {1000 * optics_blur_mm(board(0)):.2f})")):
        if key in res:
            r = res[key]
            print(f"{what}: vol rms 5 nl {r['vol_rms_pct_5nl']:.2f} % (mean {r['vol_mean_pct_5nl']:+.2f}), 50 nl "
                  f"{r['vol_rms_pct_50nl']:.2f} % (mean {r['vol_mean_pct_50nl']:+.2f}), h rms {r['h_rms_um']:.2f} um "
                  f"(mean {r['h_mean_um']:+.2f}), centroid rms {r['c_rms_um']:.2f} um; flagged {r['detected']} "
                  f"(k = 2: {r['detected_guard_2']}, false {r['false_flags_good_guard_2']}), false flags "
                  f"{r['false_flags_good']}; RMS of error / u {r['vol_z_rms_5nl']:.2f}, {r['vol_z_rms_50nl']:.2f}")
    if "mcco-dense-only" in res:
        r = res["mcco-dense-only"]
        print(f"dense map alone (no cap fit): vol rms 5 nl {r['vol_rms_pct_5nl']:.2f} %, 50 nl "
              f"{r['vol_rms_pct_50nl']:.2f} %, h rms {r['h_rms_um']:.2f} um, centroid rms {r['c_rms_um']:.2f} um")
    for m in ("zhang", "sc"):
        if m in res:
            r = res[m]
            print(f"camera {m:6s}: vol rms 5 nl {r['vol_rms_pct_5nl']:.2f} %, 50 nl {r['vol_rms_pct_50nl']:.2f} %, "
                  f"h rms {r['h_rms_um']:.2f} um, centroid rms {r['c_rms_um']:.2f} um, "
                  f"false flags {r['false_flags_good']}, flagged {r['detected']}")


def warped(n_boards: int, cams: dict) -> dict:
    """The accuracy boards ``0 .. n_boards - 1`` as simulated, tilted 5 and
    -3 mrad (a board not level in its clamp: one corner of the 17.6 mm
    area 60 um up) and bowed 40 um (the area's corners below its middle:
    a 100 mm PCB at IPC's 0.75 % bow limit), each inspected with our MCCo
    camera: the same deposits, so the differences are the board's shape."""
    from microcal.pipeline.inspect import inspect_dataset

    out = {}
    for tag, tilt, bow in (("", (0.0, 0.0), 0.0),) + WARPS:
        rows, tilts = [], []
        for k in range(n_boards):
            d = board(k, tag=tag, tilt_mrad=tilt, bow_um=bow)
            run = inspect_dataset(d, cams["mcco"])
            rows += errors(run, read_json(d / "truth.json"))
            tilts.append(run["hmap"].info.get("board_tilt_mrad"))
        s = summarise(rows)
        s["tilt_mrad_read"] = tilts
        out[tag.strip("_") or "flat"] = s
    print(f"\n== Warped boards (boards 0-{n_boards - 1}, our MCCo camera, RMS over the good deposits) ==")
    for name, s in out.items():
        print(f"{name:5s}: {_group_line(s)}, tilt read {s['tilt_mrad_read']}", flush=True)
    return out


def sparse(n_boards: int, cams: dict, pitch_mm: float = 4.5) -> dict:
    """The accuracy boards ``0 .. n_boards - 1`` printed sparse: deposits
    ``pitch_mm`` apart (the bench's 1.5 mm: every deposit has some twenty
    neighbours within the pooled planes' 4 mm; at 4.5 mm none), so each
    deposit's board plane is its own fit's, its slopes bounded or held at
    the height map's board.  Prints the errors and how they stand against
    the stated u (RMS of error / u: 1 for an honest u)."""
    from microcal.pipeline.inspect import inspect_dataset

    rows = []
    for k in range(n_boards):
        d = board(k, tag=f"_p{pitch_mm:g}", pitch_mm=pitch_mm)
        rows += errors(inspect_dataset(d, cams["mcco"]), read_json(d / "truth.json"))
    s = summarise(rows)
    print(f"\n== Sparse boards (boards 0-{n_boards - 1}, deposits {pitch_mm:g} mm apart, our MCCo camera, RMS over "
          f"the good deposits) ==\n{_group_line(s)}\nerror / u RMS: volume 5 nl {s['vol_z_rms_5nl']:.2f}, 50 nl "
          f"{s['vol_z_rms_50nl']:.2f}, all {s['vol_z_rms_all']:.2f}; height {s['h_z_rms']:.2f}; centroid "
          f"{s['c_z_rms']:.2f}", flush=True)
    return s


def _group_line(s: dict) -> str:
    """One group of boards' figures (:func:`summarise`) on a line."""
    return (f"vol 5 nl {s['vol_rms_pct_5nl']:.2f} % (mean {s['vol_mean_pct_5nl']:+.2f}), 50 nl "
            f"{s['vol_rms_pct_50nl']:.2f} % (mean {s['vol_mean_pct_50nl']:+.2f}), h {s['h_rms_um']:.2f} um "
            f"(mean {s['h_mean_um']:+.2f}), centroid {s['c_rms_um']:.2f} um, good {s['n_good']}, false flags "
            f"{s['false_flags_good']}, flagged {s['detected']}")


#: The specular lobes of the ``specular`` section (DN at the mirror direction).
LOBES = (20.0, 40.0)


def specular(n_boards: int, cams: dict) -> dict:
    """The accuracy boards ``0 .. n_boards - 1`` matte (as simulated) and
    with the paste's specular lobe (``simulate board --specular``: DN at
    the mirror direction of the ring light, Gaussian in the half-vector's
    angle, sigma 8 deg): a view-dependent glow on each cap, which no
    per-view gain and offset models; each at the default (``auto``: the
    high-pass where the first fits find the paste shiny, with the glare
    scores each board got), never (``--glare-highpass-um 0``) and always
    (``120``: the deposits of 0.6 mm or more fitted on high-passed views)."""
    from microcal.pipeline.inspect import inspect_dataset

    out = {}
    for name, hp in (("auto", None), ("never", 0.0), ("120 um", 0.12)):
        for lobe in (0.0,) + LOBES:
            rows, scores = [], []
            for k in range(n_boards):
                d = board(k, tag=f"_spec{int(lobe)}" if lobe else "", specular=lobe)
                run = inspect_dataset(d, cams["mcco"], glare_highpass_mm=hp)
                rows += errors(run, read_json(d / "truth.json"))
                if isinstance(run.get("glare"), list):
                    scores += [round(v["score"], 2) for v in run["glare"]]
            s = summarise(rows)
            s["glare_scores"] = scores
            out[f"lobe {lobe:g} DN, high-pass {name}"] = s
    print(f"\n== Specular paste (boards 0-{n_boards - 1}, our MCCo camera, RMS over the good deposits) ==")
    for name, s in out.items():
        sc = f", glare scores {s['glare_scores']}" if s["glare_scores"] else ""
        print(f"{name}: {_group_line(s)}{sc}", flush=True)
    return out


def _derived(name: str, images=None, manifest=None, program=None) -> Path:
    """Board 0 copied to ``robust_<name>`` with its images (``images(k,
    a) -> array``), manifest (``manifest(dict)``, in place) or program
    rows (``program(rows)``, in place; dicts of deposits.csv) altered;
    truth.json as it was."""
    import csv
    import shutil

    import imageio.v3 as iio

    src = board(0)
    d = WORK / f"robust_{name}"
    if (d / "dataset.json").is_file():
        return d
    tmp = WORK / f"robust_{name}.part"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    m = read_json(tmp / "dataset.json")
    if images is not None:
        for k, im in enumerate(m["images"]):
            iio.imwrite(tmp / im["path"], images(k, iio.imread(tmp / im["path"])))
    if manifest is not None:
        manifest(m)
        write_json(tmp / "dataset.json", m)
    if program is not None:
        with open(tmp / "deposits.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        program(rows)
        with open(tmp / "deposits.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    tmp.rename(d)
    return d


def _vignetted(k: int, a):
    """Image 1 darkened 15 % more at its corners than at its middle."""
    if k != 1:
        return a
    h, w = a.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    return np.clip(a * (1 - 0.15 * r2), 0, 255).round().astype(np.uint8)


def _exposed(k: int, a):
    """Image 1 at 1.25 x the exposure and 10 DN of offset, image 2 at 0.8 x."""
    g, o = {1: (1.25, 10.0), 2: (0.8, 0.0)}.get(k, (1.0, 0.0))
    return np.clip(a * g + o, 0, 255).round().astype(np.uint8)


def _mirrored_program(rows) -> None:
    xs = [float(r["x_mm"]) for r in rows]
    for r in rows:
        r["x_mm"] = f"{max(xs) + min(xs) - float(r['x_mm']):.6f}"


def _swapped_images(m) -> None:
    ims = m["images"]
    ims[0]["path"], ims[3]["path"] = ims[3]["path"], ims[0]["path"]


def _stage_negated(m) -> None:
    for im in m["images"]:
        im["stage_xy_mm"] = [-v for v in im["stage_xy_mm"]]


#: The altered copies of board 0 of the ``robustness`` section.
ALTERED = {
    "as simulated": {},
    "16-bit images (x 257)": {"images": lambda k, a: (a.astype(np.uint16) * 257)},
    "unequal exposures (1.25 x + 10 DN, 0.8 x)": {"images": _exposed},
    "one image vignetted 15 % more": {"images": _vignetted},
    "stage positions negated (a stage that moves the board)": {"manifest": _stage_negated},
    "first and last images swapped": {"manifest": _swapped_images},
    "program mirrored in x": {"program": _mirrored_program},
}


def robustness(cams: dict) -> dict:
    """Board 0 as a user's bench might give it: each alteration of
    :data:`ALTERED` inspected at the defaults, the figures it reads or the
    one-line error it stops with, and its warnings."""
    from microcal.errors import InputError
    from microcal.pipeline.inspect import inspect_dataset

    out = {}
    print("\n== Robustness: board 0 altered (our MCCo camera, RMS over the good deposits) ==")
    for name, how in ALTERED.items():
        tag = "".join(c if c.isalnum() else "_" for c in name)[:40]
        d = _derived(tag, **how) if how else board(0)
        try:
            run = inspect_dataset(d, cams["mcco"])
        except InputError as exc:
            out[name] = {"error": str(exc)}
            print(f"{name}: stops: {str(exc)[:160]}", flush=True)
            continue
        s = summarise(errors(run, read_json(d / "truth.json")))
        s["warnings"] = list(run.get("warnings", []))
        s["flagged_all"] = sum(1 for r in run["results"] if r.flags)
        out[name] = s
        print(f"{name}: {_group_line(s)}; {s['flagged_all']} of {len(run['results'])} deposits flagged; "
              f"warnings: {[w[:70] for w in s['warnings']]}", flush=True)
    return out


def speed(cams: dict) -> dict:
    """The whole inspection of one 2048 x 2048 pair against StereoSGBM on
    the same pair, same run.

    The peer gets the pair rectified as the inspection rectifies it (the
    views resampled onto the inspection's own board grid, the program's
    area, at its board plane) and runs with the configuration of the
    StereoSGBM-only peer of the accuracy section (``stereo._sgbm``: block 3,
    the disparity range of the heights searched); only ``compute`` is
    timed; again on the whole rectified pair (every cell either view sees,
    which SGBM matches where both do).  A third peer is that whole
    StereoSGBM-only inspection (load, rectify, SGBM, triangulate,
    measure)."""
    import cv2

    from microcal.measure import stereo
    from microcal.pipeline.inspect import board_cameras, inspect_dataset
    from microcal.io import load_dataset, read_image
    from microcal.pipeline.perspective import load_camera

    d = board(0, grid=(2, 1))
    ts, tw, parts = [], [], []
    for _ in range(2):
        t0 = time.perf_counter()
        run = inspect_dataset(d, cams["mcco"])
        ts.append(time.perf_counter() - t0)
        parts.append(run["timing_s"])
    for _ in range(2):
        t0 = time.perf_counter()
        inspect_dataset(d, cams["mcco"], refine=False, fit=False)
        tw.append(time.perf_counter() - t0)
    ds = load_dataset(d)
    recs = [r for r in ds.images if r.role in ("inspection", "other")]
    cs = board_cameras(load_camera(cams["mcco"]), recs, "bench")
    ims = [read_image(r.path) for r in recs]
    g = run["hmap"].grid
    z = float(run["hmap"].info.get("z_ortho_mm", run["hmap"].z_board_mm))
    # the disparity range the inspection searches (stereo.sgbm_heights's default heights)
    b = abs(float(cs[1].C[0] - cs[0].C[0]))
    cz = float(cs[0].C[2])
    dmin = int(np.floor(-0.1 / (cz - z) * b / g.cell_mm)) - 1
    dmax = int(np.ceil(0.4 / (cz - z) * b / g.cell_mm)) + 1
    nd = int(np.ceil((dmax - dmin + 1) / 16.0)) * 16
    sg = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=nd, blockSize=3, P1=72, P2=288,
                               disp12MaxDiff=1, uniquenessRatio=5, speckleWindowSize=0, speckleRange=0,
                               mode=cv2.STEREO_SGBM_MODE_SGBM)
    peers = {}
    # on the inspection's own grid (the program's area), and on the whole
    # rectified pair (every cell either view sees)
    for name, grid in (("grid", g), ("pair", stereo.grid_for(cs, z, g.cell_mm))):
        # the whole rectified images (every cell of the grid, as a user
        # would hand them to StereoSGBM)
        o = [stereo.ortho_image(im, cam, grid, z)[0] for im, cam in zip(ims, cs)]
        L = np.clip(o[1], 0, 255).astype(np.uint8)
        R = np.clip(o[0], 0, 255).astype(np.uint8)
        tp = []
        for _ in range(2):
            t0 = time.perf_counter()
            sg.compute(L, R)
            tp.append(time.perf_counter() - t0)
        peers[name] = (min(tp), list(grid.shape))
    out = {"ours_s": min(ts), "sgbm_s": peers["grid"][0], "sgbm_pair_s": peers["pair"][0],
           "sgbm_inspection_s": min(tw), "grid": peers["grid"][1], "pair_grid": peers["pair"][1],
           "disparities": nd, "ratio": min(ts) / peers["grid"][0], "ratio_pair": min(ts) / peers["pair"][0],
           "ratio_sgbm_inspection": min(ts) / min(tw), "breakdown_s": parts[int(np.argmin(ts))]}
    (gh, gw), (ph, pw) = out["grid"], out["pair_grid"]
    print(f"\n== Speed: one 2048 x 2048 pair (min of 2 runs each) ==\nwhole inspection {out['ours_s']:.2f} s "
          f"against StereoSGBM alone ({nd} disparities, block 3) on the pair rectified as the inspection "
          f"rectifies it, the program's area ({gw} x {gh} cells) {out['sgbm_s']:.2f} s: ratio "
          f"{out['ratio']:.1f} (target <= 3); on the whole rectified pair ({pw} x {ph} cells) "
          f"{out['sgbm_pair_s']:.2f} s: ratio {out['ratio_pair']:.1f}", flush=True)
    print(f"the whole StereoSGBM-only inspection (load, rectify, SGBM, triangulate, measure) "
          f"{out['sgbm_inspection_s']:.2f} s: ratio {out['ratio_sgbm_inspection']:.1f}", flush=True)
    b = out["breakdown_s"]
    print(f"of which: load and dense reconstruction {b['reconstruct']:.2f} s (ratio {b['reconstruct'] / out['sgbm_s']:.1f}), "
          f"dense figures {b['measure']:.2f} s, registration and cap fits {b['fit']:.2f} s", flush=True)
    return out


# (the peak resident set from /proc: getrusage's ru_maxrss survives the
# exec and starts at the forking bench's own size)
_RSS_CHILD = """
import json, sys
sys.path.insert(0, sys.argv[1])
from microcal.io import read_json
from microcal.pipeline.inspect import inspect_dataset

def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])

cam = read_json(sys.argv[3])
base = hwm()
inspect_dataset(sys.argv[2], cam, tile_mm=float(sys.argv[4]) if len(sys.argv) > 4 else None)
print(json.dumps({"base_kb": base, "peak_kb": hwm()}))
"""


def peak_memory_mb(d: Path, cam: dict, tile_mm: float | None = None) -> tuple[float, float]:
    """The peak resident memory (MB) of a fresh process that inspects ``d``
    with ``cam`` (in tiles of ``tile_mm`` when given), and the part above
    what the process held before the inspection (its imports)."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as t:
        f = Path(t) / "camera.json"
        write_json(f, cam)
        out = subprocess.run([sys.executable, "-c", _RSS_CHILD, str(ROOT / "src"), str(d), str(f)]
                             + ([] if tile_mm is None else [str(tile_mm)]), capture_output=True, text=True,
                             check=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    return r["peak_kb"] / 1024.0, (r["peak_kb"] - r["base_kb"]) / 1024.0


def cropped_camera(cam: dict, size: int = 768) -> dict:
    """The calibrated camera cropped like the crop boards' images: the
    principal point moves with the centred ``size`` x ``size`` crop."""
    from microcal.pipeline.perspective import load_camera

    cd = load_camera(cam).to_dict()
    w, h = cd["image_size"]
    K = np.array(cd["K"])
    K[0, 2] -= (w - size) / 2
    K[1, 2] -= (h - size) / 2
    return dict(cd, K=K.tolist(), image_size=[size, size])


def scaling(cams: dict) -> dict:
    """Cost per image as the board grows: 2, 4 and 16 images (768 x 768
    crops of the sensor; deposits over every area two or more images see,
    so the board grows with the grid).  One image cannot be inspected
    (stereo needs two).  The peak memory comes from a second, untimed run
    in a fresh process (:func:`peak_memory_mb`)."""
    from microcal.pipeline.inspect import inspect_dataset

    cd = cropped_camera(cams["mcco"])
    out = {}
    print("\n== Cost per image as the board grows (768 x 768 crops) ==")
    for grid in ((2, 1), (2, 2), (4, 4)):
        d = board(0, grid=grid, image_size=(768, 768), tag="_crop_union", area="union")
        t0 = time.perf_counter()
        run = inspect_dataset(d, cd)
        dt = time.perf_counter() - t0
        n = grid[0] * grid[1]
        nd = len(run["results"])
        seen = sum("not-seen" not in r.flags for r in run["results"])
        t = run["timing_s"]
        cells = int(np.prod(run["hmap"].grid.shape))
        acc = summarise(errors(run, read_json(d / "truth.json")))
        peak, used = peak_memory_mb(d, cd)
        px = n * 768 * 768
        out[n] = {"total_s": dt, "per_image_s": dt / n, "deposits": nd, "seen": seen, "per_deposit_s": dt / max(nd, 1),
                  "breakdown_s": t, "grid_cells": cells, "vol_rms_pct_all": acc["vol_rms_pct_all"],
                  "n_good": acc["n_good"], "false_flags_good": acc["false_flags_good"],
                  "uncertain_good": acc["uncertain_good"], "peak_memory_mb": peak, "inspection_memory_mb": used, "bytes_per_image_pixel": used * 2 ** 20 / px}
        print(f"{n:3d} images: {dt:6.2f} s, {dt / n:5.2f} s per image, {nd} deposits ({seen} seen by two "
              f"images or more), {dt / max(nd, 1):.3f} s per deposit; load and dense reconstruction "
              f"{t['reconstruct']:.2f} s ({1e9 * t['reconstruct'] / (n * cells):.0f} ns per image and cell of "
              f"the {cells / 1e6:.1f} M-cell grid), fits {t['fit']:.2f} s; volume error {acc['vol_rms_pct_all']:.2f} % "
              f"RMS over {acc['n_good']} good deposits, {acc['false_flags_good']} flagged ({acc['uncertain_good']} "
              f"'uncertain', largest u {acc['vol_u_max_pct_good']:.1f} %); peak memory {peak:.0f} MB "
              f"({used:.0f} MB above the process's imports: {used * 2 ** 20 / px:.0f} bytes per image pixel)",
              flush=True)
    return out


def tiles(cams: dict, tile_mm: float = 8.0) -> dict:
    """A board of 36 images (6 x 6 stage grid of 768 x 768 crops, stage
    step 3.8 mm, half the field of view: every area in about four images)
    inspected in one area and in square tiles of ``tile_mm``: time, peak
    memory (a fresh process each), accuracy."""
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    d = WORK / "board_0_g6x6_step3.8_crop_union"
    if not (d / "dataset.json").is_file():
        simulate_board(d, preset=PRESET, grid=(6, 6), seed=100, image_size=(768, 768), step_mm=3.8,
                       supersample=OPTS["supersample"], area="union")
    cd = cropped_camera(cams["mcco"])
    out = {}
    print("\n== A board of 36 images in one area and in tiles (768 x 768 crops, stage step 3.8 mm) ==")
    for tm in (0.0, tile_mm):
        t0 = time.perf_counter()
        run = inspect_dataset(d, cd, tile_mm=tm)
        dt = time.perf_counter() - t0
        acc = summarise(errors(run, read_json(d / "truth.json")))
        peak, used = peak_memory_mb(d, cd, tm)
        ts = run.get("tiles", [])
        out["one_area" if tm == 0 else "tiles"] = {
            "total_s": dt, "peak_memory_mb": peak, "inspection_memory_mb": used, "tiles": len(ts),
            "images_per_tile": [len(t["images"]) for t in ts], "vol_rms_pct_all": acc["vol_rms_pct_all"],
            "n_good": acc["n_good"], "false_flags_good": acc["false_flags_good"]}
        what = "one area" if tm == 0 else (f"{len(ts)} tiles of {tm:g} mm ({min(len(t['images']) for t in ts)}-"
                                           f"{max(len(t['images']) for t in ts)} images each)")
        print(f"{what}: {dt:.1f} s, peak memory {peak:.0f} MB ({used:.0f} MB above the imports); volume error "
              f"{acc['vol_rms_pct_all']:.2f} % RMS over {acc['n_good']} good deposits, "
              f"{acc['false_flags_good']} flagged ({acc['uncertain_good']} 'uncertain')", flush=True)
    return out


#: The repeatability section: the noise seeds of the re-imaged board (accuracy board 0, seed 100).
REPEATS = (1, 2, 3, 4, 5)


def repeat_study(cams: dict, stage_um: float = 1.0, reclamp: bool = False) -> dict:
    """The same board (accuracy board 0: seed 100, 2 x 2 stage grid) imaged
    again with new sensor noise and stage errors (``noise_seed`` 1-5) and
    inspected with our MCCo camera each time: each deposit's spread over
    the runs, pooled (:mod:`microcal.inspect.repeatability`), against the
    uncertainty the runs stated less the calibration's share.  ``stage_um``:
    the stage's repeatability errors of the simulated images (1 um, the
    bench's; ``--repeat-stage-um 0``: none, to see what they add).
    ``reclamp`` (``--reclamp``): the placement section's board (seed 200,
    three fiducials, :data:`STRETCH_PPM` stretched) clamped anew for each
    run (origin +-150 um, rotation +-0.3 deg, from the noise seed) and
    placed on its fiducials: the deposits' spread in the board frame and
    the placement's over the runs."""
    from microcal.inspect.repeatability import placement_spread, repeatability
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    runs, places = [], []
    for ns in REPEATS:
        if reclamp:
            c = np.random.default_rng(1000 + ns).uniform(-1.0, 1.0, 3) * (150.0, 150.0, 0.3)
            d = WORK / f"board_fid_g2x2_ss{OPTS['supersample']}_reclamp{ns}"
            kw = dict(seed=200, fiducials=True, placement_um=tuple(c[:2]), placement_deg=float(c[2]),
                      placement_ppm=STRETCH_PPM)
        else:
            d = WORK / (f"board_0_g2x2_ss{OPTS['supersample']}_noise{ns}" + ("" if stage_um == 1.0 else f"_stage{stage_um:g}"))
            kw = dict(seed=100)
        if not (d / "dataset.json").is_file():
            t0 = time.perf_counter()
            simulate_board(d, preset=PRESET, grid=(2, 2), supersample=OPTS["supersample"], noise_seed=ns,
                           stage_repeat_um=stage_um, **kw)
            print(f"simulated {d.name} in {time.perf_counter() - t0:.0f} s", flush=True)
        run = inspect_dataset(d, cams["mcco"])
        runs.append([r.to_dict() for r in run["results"]])
        places.append(run.get("placement"))
    res = repeatability(runs, [f"noise seed {ns}" for ns in REPEATS])
    p = res["pooled"]
    what = (f"board seed 200 clamped anew {len(REPEATS)} times ({STRETCH_PPM:g} ppm stretched, placed on three "
            "fiducials)" if reclamp else f"board seed 100 imaged {len(REPEATS)} times")
    print(f"\n== Repeatability: {what} (new sensor noise and stage errors of {stage_um:g} um), our MCCo camera ==")
    print(f"{p['deposits']} deposits pooled ({res['left_out']} left out: missing or not seen; {p['not_pooled']} "
          f"not pooled: bridged, dense figures); flags differ between runs on {len(res['flag_changes'])}")
    print(f"volume sd {p['sd_volume_pct']:.2f} % of the programmed volume (median {p['median_sd_volume_pct']:.2f} %; "
          f"P/T {p['p_to_t_volume']:.3f} of the "
          f"50-150 % window), height sd {p['sd_height_um']:.2f} um, centroid sd {p['sd_centroid_um']:.2f} um "
          f"(the board's shift from run to run {p['sd_board_shift_um']:.2f} um, each deposit's own "
          f"{p['sd_centroid_local_um']:.2f} um)")
    print(f"sd / stated u less the calibration's share (1: honest): volume {p['sd_over_u_volume']:.2f}, height "
          f"{p['sd_over_u_height']:.2f}, centroid {p['sd_over_u_centroid']:.2f}")
    for nl, q in res["by_volume_nl"].items():
        print(f"  {nl:>3s} nl ({q['deposits']:3d}): volume sd {q['sd_volume_pct']:.2f} % (stated u "
              f"{q['u_volume_random_pct']:.2f} %, sd / u {q['sd_over_u_volume']:.2f}), height sd "
              f"{q['sd_height_um']:.2f} um, centroid sd {q['sd_centroid_um']:.2f} um (sd / u "
              f"{q['sd_over_u_centroid']:.2f})", flush=True)
    q = placement_spread(places)
    if q is not None:
        res["placement"] = q
        print(f"the placement over the runs: origin sd {q['sd_origin_um'][0]:.1f} / {q['sd_origin_um'][1]:.1f} um and "
              f"rotation sd {q['sd_rotation_deg']:.3f} deg (the clamps'), scale sd {q['sd_scale_ppm']:.1f} ppm "
              f"(stated u {q.get('u_scale_ppm', float('nan')):.1f} ppm, sd / u {q.get('sd_over_u_scale', float('nan')):.2f}); "
              f"scales {', '.join(format(x['scale_ppm'], '+.0f') for x in places)} ppm (true {STRETCH_PPM:+g})", flush=True)
    res.pop("deposits")
    return res


#: The placement section's board: clamped this far off its given origin (um, um, degrees).
PLACEMENT = (150.0, -100.0, 0.25)
#: ... and the stretched one: this much larger than its program (ppm; PCBs move by some 100s).
STRETCH_PPM = 300.0


def placement(cams: dict) -> dict:
    """The board's placement measured on its fiducials: 2 x 2 boards of
    2048 x 2048 images (seed 200) with three fiducials, clamped
    :data:`PLACEMENT` off the origin their manifest gives, one of them also
    :data:`STRETCH_PPM` larger than its program (a PCB's stretch), each
    inspected with our MCCo camera placed on the fiducials with their scale
    (the default with three), placed rigidly (``--rigid-placement``) and
    with the origin as given: the placement's error against the truth, the
    deposits' centroid and volume errors in the board frame and the
    centroids' error / u, the good deposits flagged, the time."""
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    dx, dy, deg = PLACEMENT
    out = {}
    for ppm in (0.0, STRETCH_PPM):
        d = WORK / (f"board_fid_g2x2_ss{OPTS['supersample']}" + (f"_ppm{ppm:g}" if ppm else ""))
        if not (d / "dataset.json").is_file():
            simulate_board(d, preset=PRESET, grid=(2, 2), seed=200, supersample=OPTS["supersample"], fiducials=True,
                           placement_um=(dx, dy), placement_deg=deg, placement_ppm=ppm)
        tr = read_json(d / "truth.json")
        true = tr["board"]["placement"]
        print(f"\n== The board's placement from its fiducials (2 x 2 board, clamped {dx:g} / {dy:g} um and {deg:g} "
              f"deg off its given origin, {ppm:g} ppm larger than its program; our MCCo camera) ==")
        t = np.radians(deg)
        R = (1.0 + 1e-6 * ppm) * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        for how, kw in (("scale", {}), ("rigid", {"placement_scale": False}), ("given", {"fiducials": False})):
            t0 = time.perf_counter()
            run = inspect_dataset(d, cams["mcco"], **kw)
            dt = time.perf_counter() - t0
            acc = summarise(errors(run, tr))
            r = {"total_s": dt, "c_rms_um": acc["c_rms_um"], "c_z_rms": acc["c_z_rms"],
                 "vol_rms_pct_all": acc["vol_rms_pct_all"], "n_good": acc["n_good"],
                 "false_flags_good": acc["false_flags_good"]}
            if how != "given":
                pl = run["placement"]
                fe = [1000 * float(np.hypot(*(np.array(f["stage_xy_mm"]) - np.array(true["origin_stage_xy_mm"])
                                             - R @ [ft["x_mm"], ft["y_mm"]])))
                      for f, ft in zip(pl["fiducials"], tr["fiducials"])]
                r.update(origin_err_um=[1000 * (a - b) for a, b in zip(pl["origin_stage_xy_mm"],
                                                                        true["origin_stage_xy_mm"])],
                         rotation_err_deg=pl["rotation_deg"] - deg, scale_ppm=pl["scale_ppm"],
                         scale_u_ppm=pl.get("scale_u_ppm"), fiducial_err_um=fe,
                         residual_rms_um=pl["residual_rms_um"], fiducial_sigma_um=pl["fiducial_sigma_um"])
                print(f"{how} placement: origin off the truth by {r['origin_err_um'][0]:+.2f} / "
                      f"{r['origin_err_um'][1]:+.2f} um, rotation by {r['rotation_err_deg']:+.4f} deg, scale "
                      f"{r['scale_ppm']:+.1f} ppm (u {r['scale_u_ppm'] or 0:.0f}, true {ppm:+g}); the fiducials {min(fe):.2f}-{max(fe):.2f} um from "
                      f"their true places, fit residual RMS {r['residual_rms_um']:.2f} um")
            print(f"  {how}: centroid error {acc['c_rms_um']:.2f} um RMS (error / u {acc['c_z_rms']:.2f}), volume error "
                  f"{acc['vol_rms_pct_all']:.2f} % RMS over {acc['n_good']} good deposits, {acc['false_flags_good']} "
                  f"flagged; {dt:.1f} s", flush=True)
            out[f"{ppm:g}ppm_{how}"] = r
    return out


#: The warps of the ``warp2`` section, no quadratic among them:
#: ``(tag, simulate_board's keywords)``.
WARPS2 = (("_s40", {"s_um": 40.0}), ("_wave20x10", {"wave_um": 20.0, "wave_mm": 10.0}),
          ("_wave20x25", {"wave_um": 20.0, "wave_mm": 25.0}))


def board_as(k: int, tag: str, **kw) -> Path:
    """Accuracy board ``k`` (:func:`board`'s seed, grid and rays) simulated
    with ``simulate_board``'s keywords ``kw`` (a warp, a height), cached
    under ``tag`` beside it: the same deposits as the flat board's."""
    from microcal.simulate.board import simulate_board

    grid, ss = OPTS["grid"], OPTS["supersample"]
    d = WORK / f"board_{k}_g{grid[0]}x{grid[1]}_ss{ss}{tag}"
    if not (d / "dataset.json").is_file():
        t0 = time.perf_counter()
        simulate_board(d, preset=PRESET, grid=grid, seed=100 + k, supersample=ss, **kw)
        print(f"simulated {d.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return d


def warp2(n_boards: int, cams: dict) -> dict:
    """The accuracy boards ``0 .. n_boards - 1`` flat and warped in ways
    no quadratic describes (:data:`WARPS2`), inspected with our MCCo
    camera: the inspection takes one quadratic out over the whole board
    and fits local planes to what is left, which a warp of changing
    curvature leaves biased.

    The warps, against the IPC limit (IPC-A-600 / IPC-6012: 0.75 % bow and
    twist, a 100 mm board 0.75 mm off: a curvature radius of ~1.7 m, which
    the ``warped`` section's 40 um bow over the 12.4 mm half diagonal is):
    an S-warp with the 17.6 mm area's left and right edges 40 um below and
    above its middle (``s (x / 8.8 mm)^3``: curvature radius 320 mm at the
    edges, a board bent one way on one side of a stiffener and the other
    way on the other, as shadow-moire warpage maps of BGA sites show); a
    sinusoid of 20 um and 25 mm (radius 0.8 m: a bump and dip at a BGA
    site's scale, twice the IPC-limit curvature); and one of 20 um and
    10 mm (radius 0.13 m, 13 times the IPC limit's curvature: a local bump
    from a support pin or a thick copper plane's edge under a thin board,
    the stress case).  Measured (5 / 50 nl RMS, 303 good deposits): flat
    1.53 / 0.26 %; with one quadratic and local planes alone S-warp 2.19 /
    1.55 %, 10 mm sinusoid 5.98 / 5.97 %, 25 mm 1.73 / 0.87 %; with the
    pooled planes' choice of shape (deposit_fit.pooled_planes) 1.46 /
    0.32 %, 1.62 / 0.93 %, 1.52 / 0.33 %, flat the same; no false flags,
    every defect flagged in all."""
    from microcal.pipeline.inspect import inspect_dataset

    out = {}
    for tag, kw in (("", {}),) + WARPS2:
        rows = []
        for k in range(n_boards):
            d = board_as(k, tag, **kw) if kw else board(k)
            rows += errors(inspect_dataset(d, cams["mcco"]), read_json(d / "truth.json"))
        out[tag.strip("_") or "flat"] = summarise(rows)
    print(f"\n== Warps no quadratic describes (boards 0-{n_boards - 1}, our MCCo camera, RMS over the good "
          "deposits) ==")
    for name, s in out.items():
        print(f"{name:10s}: {_group_line(s)}", flush=True)
    return out


#: The board heights of the ``depth`` section (mm above the plane the
#: bench focuses on and calibrates for).
DEPTHS = (-1.0, -0.6, -0.3, 0.0, 0.3, 0.6, 1.0)


def _stage_check_figures(d: Path, cam: dict) -> dict:
    """The stage checks of :func:`microcal.pipeline.inspect.inspect_dataset`
    on board ``d``: the scores with the positions as given, read through
    each wrong reading of :data:`microcal.measure.stage_check.READINGS`
    (the moves from the first image), and with the first and last images
    swapped, and whether the checks stop each."""
    from microcal.errors import InputError
    from microcal.io import load_dataset, read_image
    from microcal.measure.stage_check import READINGS, motion_scores, neighbour_scores
    from microcal.pipeline import inspect as pi
    from microcal.pipeline.perspective import load_camera

    recs = pi._board_records(load_dataset(d))
    cams = pi.board_cameras(load_camera(cam), recs, "bench")
    imgs = [read_image(r.path) for r in recs]
    c0 = np.asarray(cams[0].C, float)

    def read(M):
        return [c.with_pose(c.R, np.r_[c0[:2] + np.linalg.solve(M, np.asarray(c.C, float)[:2] - c0[:2]), c.C[2]])
                for c in cams]

    cases = {"as given": (imgs, cams), "swapped": ([imgs[3], imgs[1], imgs[2], imgs[0]], cams)}
    cases.update((name, (imgs, read(M))) for name, M in READINGS.items() if name != "as given")
    out = {}
    for name, (ims, cs) in cases.items():
        ms = motion_scores(ims, cs).scores
        ns = neighbour_scores(ims, cs)
        try:
            pi._check_stage_positions(ims, cs, recs, "bench")
            stops = False
        except InputError:
            stops = True
        best = max((k for k in ms if np.isfinite(ms[k])), key=ms.get) if ms else None
        out[name] = {"motion": ms, "best": best, "neighbour_min": float(np.nanmin(list(ns.values()))),
                     "stops": stops}
    return out


def depth(cams: dict) -> dict:
    """Board 0 simulated :data:`DEPTHS` above (below) the plane the bench
    focuses on and calibrates for, the camera where it was (the 10mm-5.9
    depth of field is 743 um: at 1 mm the board is blurred): the stage
    checks' scores as given, with the stage read the other way and with
    two images swapped (:func:`_stage_check_figures`), and the
    inspection's figures.  Measured: the checks pass as given (0.96-0.99,
    the next reading 0.63-0.68) and stop every wrong reading and the swap
    at every height; the inspection holds near the focus only (5 / 50 nl
    RMS 1.56 / 0.24 % at 0, 2.01 / 0.24 % at +0.3 mm with one 50 % defect
    missed, 4.10 / 0.46 % at -0.3 mm, 31 % with 4 false flags at +0.6 mm,
    every deposit missing at +-1 mm: blur 24-26 um against 7 um)."""
    from microcal.errors import InputError
    from microcal.pipeline.inspect import inspect_dataset

    out = {}
    print("\n== Board depth: board 0 raised or lowered (our MCCo camera, RMS over the good deposits) ==")
    for z in DEPTHS:
        d = board_as(0, f"_z{z:+.1f}", z_mm=z) if z else board(0)
        r = {"checks": _stage_check_figures(d, cams["mcco"]), "blur_um": 1000 * optics_blur_mm(d)}
        try:
            run = inspect_dataset(d, cams["mcco"])
            r.update(summarise(errors(run, read_json(d / "truth.json"))), z_board_mm=float(run["hmap"].z_board_mm))
            line = f"{_group_line(r)}, board plane {r['z_board_mm']:.3f} mm"
        except InputError as exc:
            r["error"] = str(exc)
            line = f"stops: {str(exc)[:160]}"
        out[f"{z:+.1f}"] = r
        c = r["checks"]
        ok = c["as given"]
        wrong = {k: v for k, v in c.items() if k not in ("as given", "swapped")}
        print(f"z {z:+.1f} mm (blur {r['blur_um']:.1f} um): as given {ok['motion']['as given']:.2f} (next "
              f"{max(v for k, v in ok['motion'].items() if k != 'as given'):.2f}), neighbours >= "
              f"{ok['neighbour_min']:.2f}, stops {ok['stops']}; read wrong: "
              + ", ".join(f"{k} {v['motion'][k]:.2f} vs {v['motion']['as given']:.2f} stops {v['stops']}"
                          for k, v in wrong.items())
              + f"; swapped: neighbours >= {c['swapped']['neighbour_min']:.2f}, stops {c['swapped']['stops']}; "
              f"{line}", flush=True)
    return out


def models(n_boards: int, cams: dict, methods=("mcco", "sc")) -> dict:
    """The pooled planes' choice of the board's shape against the one
    quadratic alone (``pooled_planes(models=((2, 1),))``), per camera over
    the accuracy boards: the boards on which the choice moved a plane (and
    by how much at most), the volume errors, and each defect's error over
    its u (error: the reading less the defect's own 50 % or 150 %) with the
    flags: does the choice decide which defects escape?"""
    import functools

    from microcal.measure import deposit_fit
    from microcal.pipeline.inspect import inspect_dataset

    orig = deposit_fit.pooled_planes
    first = functools.partial(orig, models=((2, 1),))
    moved: list = []

    def spy(*a, **k):
        out = orig(*a, **k)
        one = first(*a, **k)
        o0, o1 = (out[0], one[0]) if isinstance(out, tuple) else (out, one)
        moved.append(1000.0 * float(np.nanmax(np.abs(o0[:, 0] - o1[:, 0]), initial=0.0)))
        return out

    res = {}
    try:
        for m in methods:
            for mode, fn in (("choice", spy), ("quadratic", first)):
                rows, z, esc, shifts = [], [], [], []
                for k in range(n_boards):
                    d = board(k)
                    moved.clear()
                    deposit_fit.pooled_planes = fn
                    run = inspect_dataset(d, cams[m])
                    tr = read_json(d / "truth.json")
                    rows += errors(run, tr)
                    shifts += moved
                    want = {"volume-50": (50.0, "insufficient"), "volume-150": (150.0, "excess")}
                    kind = {t["id"]: t["defect"] for t in tr["deposits"]}
                    for r in run["results"]:
                        if kind[r.id] in want and r.volume_u_pct > 0:
                            pct, flag = want[kind[r.id]]
                            z.append((r.volume_pct - pct) / r.volume_u_pct)
                            if flag not in r.flags:
                                esc.append((k, r.id, round(r.volume_pct, 2), round(r.volume_u_pct, 2)))
                s = summarise(rows)
                zz = np.array(z)
                out = {"vol_rms_pct_5nl": s["vol_rms_pct_5nl"], "vol_rms_pct_50nl": s["vol_rms_pct_50nl"],
                       "defects": len(zz), "defect_z_rms": float(np.sqrt(np.mean(zz ** 2))),
                       "defects_over_2_5u": int(np.sum(np.abs(zz) > 2.5)), "escaped": esc,
                       "false_flags_good": s["false_flags_good"]}
                if mode == "choice":
                    out["boards_moved"] = int(sum(v > 1e-6 for v in shifts))
                    out["most_moved_um"] = float(max(shifts, default=0.0))
                res[f"{m}-{mode}"] = out
                print(f"{m:6s} {mode:9s} 5 / 50 nl {out['vol_rms_pct_5nl']:.2f} / {out['vol_rms_pct_50nl']:.2f} %; "
                      f"{out['defects']} defects, error / u RMS {out['defect_z_rms']:.2f}, beyond 2.5 u "
                      f"{out['defects_over_2_5u']}, escaped {esc or 'none'}; false flags {out['false_flags_good']}"
                      + (f"; the choice moved the planes on {out['boards_moved']} of {n_boards} boards, by "
                         f"{out['most_moved_um']:.2f} um at most" if mode == "choice" else ""), flush=True)
    finally:
        deposit_fit.pooled_planes = orig
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--boards", type=int, default=12, help="boards of ~120 deposits (4 images each at 2x2; 12: 1182 good)")
    ap.add_argument("--grid", default="2x2", help="stage grid of the accuracy boards, NXxNY")
    ap.add_argument("--supersample", type=int, default=3, help="rays per pixel along each axis (1: point-sampled)")
    ap.add_argument("--sections", default="accuracy,cameras,warped,specular,robustness,speed,scaling,tiles,"
                    "placement,repeatability")
    ap.add_argument("--no-peer", action="store_true", help="skip the StereoSGBM-only run")
    ap.add_argument("--dense", action="store_true", help="also the dense map's figures without the cap fit")
    ap.add_argument("--blur", action="store_true",
                    help="also with the blur not corrected and with the simulator's stated blur (optics_blur_mm)")
    ap.add_argument("--reclamp", action="store_true", help="the repeatability section on a board clamped anew for "
                    "each run and placed on its fiducials")
    ap.add_argument("--repeat-stage-um", type=float, default=1.0,
                    help="the repeatability section's stage errors (um; 0: none)")
    a = ap.parse_args()
    OPTS["grid"] = tuple(int(v) for v in a.grid.lower().split("x"))
    OPTS["supersample"] = a.supersample
    secs = a.sections.split(",")
    cams = cameras()
    res = {}
    if "accuracy" in secs or "cameras" in secs:
        ms = (("mcco",) if "accuracy" in secs else ()) + (("zhang", "sc") if "cameras" in secs else ())
        res.update(accuracy(a.boards, cams, ms, peer=not a.no_peer, dense=a.dense, blur=a.blur))
        if "mcco" in res:
            print_accuracy(res)
    if "warped" in secs:
        res["warped"] = warped(min(a.boards, 3), cams)
    if "specular" in secs:
        res["specular"] = specular(min(a.boards, 3), cams)
    if "robustness" in secs:
        res["robustness"] = robustness(cams)
    if "speed" in secs:
        res["speed"] = speed(cams)
    if "scaling" in secs:
        res["scaling"] = scaling(cams)
    if "tiles" in secs:
        res["tiles"] = tiles(cams)
    if "placement" in secs:
        res["placement"] = placement(cams)
    if "repeatability" in secs:
        res["repeatability"] = repeat_study(cams, a.repeat_stage_um, a.reclamp)
    if "warp2" in secs:
        res["warp2"] = warp2(min(a.boards, 3), cams)
    if "depth" in secs:
        res["depth"] = depth(cams)
    if "models" in secs:
        res["models"] = models(a.boards, cams)
    if "sparse" in secs:
        res["sparse"] = sparse(min(a.boards, 4), cams)
    res["options"] = {"grid": list(OPTS["grid"]), "supersample": OPTS["supersample"], "boards": a.boards}
    write_json(WORK / "results.json", res)


if __name__ == "__main__":
    main()
