"""Normal-case calibration bench (H Tables 2-3, Figs. 8-10) on the simulator's
lens presets, peer runs against OpenCV (and mrcal if installed), and the real
chessboard / dot-grid photographs.

Run:  PYTHONPATH=src python bench/bench_calibrate.py [--quick] [--sections a,b,...]

Sections: table (H Tables 2/3 for 10/16/25 mm), lens (H Fig. 10), peer
(our mc vs cv2.calibrateCamera and mrcal, same correspondences), real
(OpenCV chessboard and BoofCV dot grids), zhang (the Zhang baseline against
the chessboard's quality and the seed).  Simulated datasets are written
once to $MICROCAL_BENCH_DIR (default /tmp/microcal_bench) with their
correspondences (detection + correspondence stages) beside them.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from microcal.calibrate.methods import CalibrationResult, as_correspondences, calibrate, detect_chessboard  # noqa: E402
from microcal.measure.evaluate import evaluate_reconstruction  # noqa: E402
from microcal.pipeline.perspective import (calibrate_dataset, calibration_views,  # noqa: E402
                                           evaluate_dataset, evaluation_views)

BENCH_DIR = Path(os.environ.get("MICROCAL_BENCH_DIR", "/tmp/microcal_bench"))
PRESETS = ["10mm-5.9", "16mm-10.1", "25mm-16.2"]
# the real photographs of tests/data/real (MICROCAL_REAL_DATA: another folder of the same layout)
REAL = Path(os.environ.get("MICROCAL_REAL_DATA") or ROOT / "tests" / "data" / "real")
H_TABLE2 = {  # H Table 2/3: epsilon_recon (um) and (xy, z) for the best spacers
    "mcco": {"10mm-5.9": (2.27, 1.4, 1.8), "16mm-10.1": (15.3, 6.0, 13.5), "25mm-16.2": (15.0, 4.2, 13.9)},
    "mc": {"10mm-5.9": (14.0, 6.4, 11.9), "16mm-10.1": (15.5, 6.4, 13.2), "25mm-16.2": (20.6, 2.2, 20.4)},
    "sc": {"10mm-5.9": (203.0, 184.0, 85.0), "16mm-10.1": (416.6, 285.5, 303.2), "25mm-16.2": (765.5, 688.6, 334.1)},
    "sc2d": {"10mm-5.9": (1172.3, 406.3, 1098.9), "16mm-10.1": (1260.5, 583.5, 1116.5), "25mm-16.2": (1580.5, 1163.6, 1067.3)},
    "zhang": {"10mm-5.9": (221.2, 209.7, 57.2), "16mm-10.1": (1398.1, 1396.2, 56.4), "25mm-16.2": (6477.1, 6451.0, 459.2)},
}


def dataset(preset: str, seed: int = 1, quick: bool = False, **overrides) -> tuple[Path, dict]:
    """The simulated dataset of a preset and its correspondences (cached;
    ``overrides`` go to simulate_perspective and into the cache name)."""
    from microcal.pipeline.correspond import correspond_dataset
    from microcal.simulate.scenes import simulate_perspective

    tag = "".join(f"_{k}{v:g}" for k, v in sorted(overrides.items()))
    d = BENCH_DIR / f"{preset}_s{seed}{'_quick' if quick else ''}{tag}"
    cj = Path(str(d) + ".corr.json")
    if not (d / "dataset.json").exists():
        t = time.perf_counter()
        print(f"  simulating {preset} (seed {seed}) into {d} ...", file=sys.stderr, flush=True)
        simulate_perspective(d, preset, seed=seed, quick=quick, **overrides)
        print(f"  ... {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
    if not cj.exists():
        corr = correspond_dataset(d)
        cj.write_text(json.dumps(corr))
    return d, json.loads(cj.read_text())


def truth_K(d: Path) -> np.ndarray:
    tr = json.loads((d / "truth.json").read_text())
    return np.array(tr["images"][0]["camera"]["K"])


def run(d, corr, method, lens="k1-k2", **kw):
    t = time.perf_counter()
    cam = calibrate_dataset(d, method, lens, correspondences=corr, **kw)
    t_cal = time.perf_counter() - t
    ev = evaluate_dataset(d, cam, correspondences=corr)
    return cam, ev, t_cal


def _row(name, cam, ev, t, Kt=None, h=None):
    e = ev["recon_error_um"]
    K = cam["K"]
    s = (f"{name:<22s} {cam['repro_error_px']['rms']:8.3f} {e['mean']:8.2f} {e['rms']:8.2f} "
         f"{e['xy']:7.2f} {e['z']:7.2f} {ev['predicted_um']['rms_um']:8.2f} {K[0][0]:9.1f}")
    if Kt is not None:
        sd = cam.get("std", {}).get("fx")
        dev = (K[0][0] - Kt[0, 0]) / sd if sd else float("nan")
        s += f" {dev:7.1f}"
    s += f" {t:6.2f}"
    if h:
        s += f"   H: {h[0]:7.2f} ({h[1]}, {h[2]})"
    return s


HEADER = (f"{'method':<22s} {'repro':>8s} {'recMean':>8s} {'recRMS':>8s} {'xy':>7s} {'z':>7s} "
          f"{'predRMS':>8s} {'fx':>9s} {'dfx/sd':>7s} {'t_s':>6s}")


def section_table(quick=False):
    print("\n== H Table 2/3: epsilon_recon (um) of the glass field, epsilon_repro (px) of the calibration ==")
    print("   repro: RMS px; recMean/recRMS: mean / RMS distance (um); xy, z: RMS components (um);")
    print("   predRMS: reconstruction RMS predicted from the covariance + image noise; dfx/sd: (fx - true) / std")
    results = {}
    for p in (PRESETS[:1] if quick else PRESETS):
        d, corr = dataset(p, quick=quick)
        Kt = truth_K(d)
        print(f"\n-- {p}: true fx {Kt[0, 0]:.1f}, cx {Kt[0, 2]:.1f}, cy {Kt[1, 2]:.1f}")
        print(HEADER)
        for name, m, kw in [("MCCo", "mcco", {}), ("MCCo conic", "mcco", {"conic": True}),
                            ("MCCo stage", "mcco", {"use_stage": True}),
                            ("MCCo-joint", "mcco-joint", {}),
                            ("MCCo-joint conic", "mcco-joint", {"conic": True}), ("MC", "mc", {}),
                            ("MC stage", "mc", {"use_stage": True}), ("SC", "sc", {}),
                            ("SC2D", "sc2d", {}), ("Zhang", "zhang", {})]:
            try:
                cam, ev, t = run(d, corr, m, **kw)
            except Exception as exc:  # report, keep going
                print(f"{name:<22s} failed: {exc}")
                continue
            results[(p, name)] = (cam, ev)
            h = H_TABLE2.get(m, {}).get(p) if not kw else None
            print(_row(name, cam, ev, t, Kt, h))
        r = {n: results[(p, n)][1]["recon_error_um"]["rms"] for n in ("MCCo", "MC", "SC", "Zhang")
             if (p, n) in results}
        if len(r) == 4:
            order = r["MCCo"] < r["MC"] < r["SC"] < r["Zhang"]
            print(f"   ordering MCCo < MC < SC < Zhang: {order} "
                  f"({r['MCCo']:.2f} < {r['MC']:.2f} < {r['SC']:.2f} < {r['Zhang']:.2f}); "
                  f"Zhang / MCCo = {r['Zhang'] / r['MCCo']:.1f} (target >= 20)")
        for nm in ("MC", "MCCo", "MCCo-joint", "Zhang"):
            if (p, nm) not in results:
                continue
            cam = results[(p, nm)][0]
            K = np.array(cam["K"])
            std = cam["std"]
            devs = {n: (v - t) / std[n] for n, v, t in (("fx", K[0, 0], Kt[0, 0]), ("fy", K[1, 1], Kt[1, 1]),
                                                       ("cx", K[0, 2], Kt[0, 2]), ("cy", K[1, 2], Kt[1, 2]))}
            print(f"   {nm} intrinsics - truth in std: " + ", ".join(f"{k} {v:+.1f}" for k, v in devs.items())
                  + f" (within 3 sd: {all(abs(v) <= 3 for v in devs.values())}); principal distance "
                  f"{100 * (K[0, 0] / Kt[0, 0] - 1):+.2f} % (sd {100 * std['fx'] / Kt[0, 0]:.2f} %)")
        if (p, "SC") in results and (p, "MCCo") in results:
            sc = results[(p, "SC")]
            print(f"   SC: repro {sc[0]['repro_error_px']['rms']:.3f} px, recon {sc[1]['recon_error_um']['rms']:.2f} um "
                  "(H Figs. 8-9: small repro, large recon)")
    return results


def section_lens(quick=False):
    print("\n== H Fig. 10: lens models, 10 mm / 5.9 mm, MC and MCCo ==")
    d, corr = dataset("10mm-5.9", quick=quick)
    print(f"{'lens':<14s} {'MC repro':>9s} {'MC recon':>9s} {'MCCo repro':>11s} {'MCCo recon':>11s}")
    for lens in ["none", "k1", "k1-k2", "k1-k3", "k1-k4", "k1-k4-t1-t2"]:
        row = [lens]
        for m in ("mc", "mcco"):
            try:
                cam, ev, _ = run(d, corr, m, lens)
                row += [cam["repro_error_px"]["rms"], ev["recon_error_um"]["rms"]]
            except Exception as exc:
                row += [float("nan"), float("nan")]
                print(f"  {lens} {m}: {exc}", file=sys.stderr)
        print(f"{row[0]:<14s} {row[1]:9.3f} {row[2]:9.2f} {row[3]:11.3f} {row[4]:11.2f}")


def _cv_result(K, dist, rvecs, tvecs, views, size):
    import cv2

    Rs = [cv2.Rodrigues(r)[0] for r in rvecs]
    Cs = [-R.T @ np.asarray(t).ravel() for R, t in zip(Rs, tvecs)]
    d = np.asarray(dist).ravel()
    return CalibrationResult("opencv", "opencv", size, K, (d[0], d[1], d[4]), (d[2], d[3]), Rs, Cs,
                             [v.path for v in views], {}, [0.0] * len(views),
                             stage_xy_mm=[tuple(v.stage_xy_mm) for v in views])


def section_peer(quick=False):
    import cv2

    print("\n== Peer run: same correspondences (10 mm / 5.9 mm, 9 images), lens k1,k2,p1,p2,k3 ==")
    d, corr = dataset("10mm-5.9", quick=quick)
    cal = calibration_views(d, corr)
    views = as_correspondences(cal)
    ev_views = evaluation_views(d, corr)
    from microcal.pipeline.dataset import open_dataset

    ds = open_dataset(d)
    gt = ds.target_of(ds.by_role("evaluation")[0])
    size = ds.image_size
    n_obs = sum(len(v.ids) for v in views)
    print(f"  {len(views)} images, {n_obs} observations ({n_obs / len(views):.0f} per image)")
    # ours (start from DLT, as OpenCV is started from the same K guess)
    start = calibrate(views, "dlt", "none", size)
    reps = 7
    t_ours = []
    for _ in range(reps):
        t = time.perf_counter()
        ours = calibrate(views, "mc", "opencv", size)
        t_ours.append(time.perf_counter() - t)
    e_ours = evaluate_reconstruction(ours, ev_views, gt.ids, gt.xyz, predict=False)
    # OpenCV: non-planar points need CALIB_USE_INTRINSIC_GUESS
    objp = [v.xyz.astype(np.float32) for v in views]
    imgp = [v.uv.astype(np.float32).reshape(-1, 1, 2) for v in views]
    K0 = start.K.copy()
    K0[0, 1] = 0.0  # OpenCV has no skew
    t_cv = []
    for _ in range(reps):
        t = time.perf_counter()
        rms, K, dist, rv, tv = cv2.calibrateCamera(objp, imgp, tuple(size), K0.copy(), np.zeros(5),
                                                   flags=cv2.CALIB_USE_INTRINSIC_GUESS)
        t_cv.append(time.perf_counter() - t)
    cvres = _cv_result(K, dist, rv, tv, views, size)
    e_cv = evaluate_reconstruction(cvres, ev_views, gt.ids, gt.xyz, predict=False)
    print(f"{'solver':<28s} {'repro rms':>9s} {'recon rms':>9s} {'fx':>9s} {'time s':>8s}")
    print(f"{'microcal mc (LM, sparse)':<28s} {ours.repro_error_px['rms']:9.4f} "
          f"{e_ours['recon_error_um']['rms']:9.3f} {ours.K[0, 0]:9.2f} {min(t_ours):8.3f}")
    print(f"{'cv2.calibrateCamera':<28s} {rms:9.4f} {e_cv['recon_error_um']['rms']:9.3f} {K[0, 0]:9.2f} "
          f"{min(t_cv):8.3f}")
    print(f"  whole calibrate('mc') / OpenCV = {min(t_ours) / min(t_cv):.2f} (includes our DLT start, which "
          "OpenCV was handed, and the covariance)")
    # scipy trf with the same analytic Jacobian, from the same start as our LM
    from microcal.calibrate.bundle import solve_bundle
    from microcal.calibrate.methods import _initial_state

    b = ours.bundle
    x0 = b.layout.pack(_initial_state(views, "opencv", size))
    obs = _obs_of(ours, views)
    for solver in ("lm", "trf"):
        ts = []
        for _ in range(reps if solver == "lm" else 1):
            t = time.perf_counter()
            rb = solve_bundle(b.layout, x0, obs, solver=solver)
            ts.append(time.perf_counter() - t)
        print(f"  solve_bundle solver={solver} (same DLT start, covariance included): {min(ts):.3f} s, "
              f"{rb.nfev} evaluations, rms {rb.rms_px:.4f} px, {rb.message}")
        if solver == "lm":
            print(f"  solve time ratio microcal / OpenCV = {min(ts) / min(t_cv):.2f} (target <= 2)")
    # mrcal (Debian's python3-mrcal, built for the system python and its numpy)
    _mrcal_peer(views, ev_views, gt, size, start, min(t_cv))


def _mrcal_peer(views, ev_views, gt, size, start, t_cv):
    import subprocess
    import tempfile

    import cv2

    syspy = "/usr/bin/python3"
    chk = subprocess.run([syspy, "-c", "import mrcal"], capture_output=True, text=True)
    if chk.returncode != 0:
        print(f"  mrcal: not importable with {syspy} ({chk.stderr.strip().splitlines()[-1:]}); "
              "install python3-mrcal (apt) to compare")
        return
    obs = _obs_of(None, views)
    st = start.state()
    rt0 = np.array([np.r_[r, -cv2.Rodrigues(r)[0] @ c] for r, c in zip(st.rvecs, st.C)])
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "in.npz"
        np.savez(npz, uv=obs.uv, img=obs.img, pt=obs.pt, points=obs.points, K0=start.K,
                 size=np.array(size), rt0=rt0)
        out = Path(tmp) / "out.json"
        run = subprocess.run([syspy, str(ROOT / "bench" / "_mrcal_peer.py"), str(npz), str(out)],
                             capture_output=True, text=True)
        if run.returncode != 0:
            print(f"  mrcal: solve failed ({run.stderr.strip().splitlines()[-1:]})")
            return
        res = json.loads(out.read_text())
    q = res["intrinsics"]
    K = np.array([[q[0], 0, q[2]], [0, q[1], q[3]], [0, 0, 1.0]])
    dist = np.array([q[4], q[5], q[6], q[7], q[8]])
    rts = np.array(res["rt"])
    mr = _cv_result(K, dist, rts[:, :3], rts[:, 3:], views, size)
    e = evaluate_reconstruction(mr, ev_views, gt.ids, gt.xyz, predict=False)
    uvp = mr.state()
    from microcal.calibrate.bundle import project_state

    rr = project_state(uvp, obs.img, obs.points[obs.pt]) - obs.uv
    rms = float(np.sqrt(np.mean(np.sum(rr**2, 1))))
    print(f"{'mrcal ' + str(res['version']) + ' (surveyed)':<28s} {rms:9.4f} {e['recon_error_um']['rms']:9.3f} "
          f"{K[0, 0]:9.2f} {res['time_s']:8.3f}   (ratio mrcal / OpenCV time {res['time_s'] / t_cv:.2f})")


def _obs_of(res, views):
    from microcal.calibrate.methods import _make_obs

    return _make_obs(views)[1]


def section_real():
    import cv2

    print("\n== Real photographs ==")
    files = sorted(glob.glob(str(REAL / "opencv-chessboard" / "left*.jpg")))
    if not files:
        print("  opencv-chessboard not found; skipped")
        return
    imgs = [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in files]
    views = detect_chessboard(imgs, (9, 6), 1.0, paths=[Path(f).name for f in files])
    objp = [v.xyz.astype(np.float32) for v in views]
    imgp = [v.uv.astype(np.float32) for v in views]
    t = time.perf_counter()
    rms, K, dist, _, _ = cv2.calibrateCamera(objp, imgp, (640, 480), None, None)
    t_cv = time.perf_counter() - t
    t = time.perf_counter()
    mc = calibrate(views, "mc", "opencv", (640, 480))
    t_mc = time.perf_counter() - t
    rel = max(abs(mc.K[0, 0] / K[0, 0] - 1), abs(mc.K[1, 1] / K[1, 1] - 1), abs(mc.K[0, 2] / K[0, 2] - 1),
              abs(mc.K[1, 2] / K[1, 2] - 1))
    print(f"  chessboard ({len(views)} views): OpenCV fx {K[0, 0]:.4f} fy {K[1, 1]:.4f} cx {K[0, 2]:.4f} "
          f"cy {K[1, 2]:.4f} rms {rms:.5f} ({t_cv:.3f} s)")
    print(f"  microcal mc (opencv lens): fx {mc.K[0, 0]:.4f} fy {mc.K[1, 1]:.4f} cx {mc.K[0, 2]:.4f} "
          f"cy {mc.K[1, 2]:.4f} rms {mc.repro_error_px['rms']:.5f} ({t_mc:.3f} s)")
    print(f"  max relative intrinsics difference {rel * 100:.2e} % (target 0.05 %), "
          f"rms difference {abs(mc.repro_error_px['rms'] - rms):.2e} px (target 0.001)")
    z = calibrate(views, "zhang", "opencv", (640, 480))
    ref = {"f": 535.9157, "cx": 342.2832, "cy": 235.5708}
    print(f"  zhang (FIX_ASPECT_RATIO): f {z.K[0, 0]:.4f} cx {z.K[0, 2]:.4f} cy {z.K[1, 2]:.4f}; "
          f"left_intrinsics.yml f {ref['f']} cx {ref['cx']} cy {ref['cy']}: differences "
          f"{z.K[0, 0] - ref['f']:+.3f}, {z.K[0, 2] - ref['cx']:+.3f}, {z.K[1, 2] - ref['cy']:+.3f} px (target 0.5)")
    for name in ("boofcv-circle-regular", "boofcv-circle-hexagonal"):
        folder = REAL / name
        try:
            from microcal.pipeline.correspond import correspond_dataset  # noqa: F401

            res = _dot_grid(folder)
        except Exception as exc:
            print(f"  {name}: not calibrated ({type(exc).__name__}: {exc})")
            continue
        print(f"  {name}: {len(res.paths)} views, repro rms {res.repro_error_px['rms']:.3f} px, "
              f"fx {res.K[0, 0]:.1f} fy {res.K[1, 1]:.1f} cx {res.K[0, 2]:.1f} cy {res.K[1, 2]:.1f}")
        for p, r in zip(res.paths, res.per_image_rms_px):
            print(f"      {p}: rms {r:.3f} px")


def _dot_grid(folder: Path) -> CalibrationResult:
    """Dot-grid views through the detection + correspondence stages."""
    from microcal.detect.markers import detect_markers
    from microcal.io import read_image
    from microcal.pipeline.correspond import correspond_markers
    from microcal.targets import load_target

    target = load_target(folder / "calibration_target.yaml")
    views = []
    for f in sorted(glob.glob(str(folder / "image*.jpg"))):
        img = read_image(f)
        try:
            ms = detect_markers(img, target, path=Path(f).name)
            corr, _ = correspond_markers(ms, target, (img.shape[1], img.shape[0]))
        except Exception as exc:
            print(f"      {Path(f).name}: skipped ({exc})", file=sys.stderr)
            continue
        d = corr.to_dict()
        d["path"] = Path(f).name
        views.append(d)
    if len(views) < 3:
        raise RuntimeError(f"only {len(views)} views assigned")
    size = (img.shape[1], img.shape[0])
    res = calibrate(views, "mc", "k1-k2-t1-t2", size)
    try:
        dia = dict(zip(np.asarray(target.ids).tolist(), np.asarray(target.diameter, float).tolist()))
        con = calibrate(views, "mc", "k1-k2-t1-t2", size, conic=True, diameters=dia)
        print(f"      conic model: repro rms {con.repro_error_px['rms']:.3f} px (point model "
              f"{res.repro_error_px['rms']:.3f}), fx {con.K[0, 0]:.1f} (point {res.K[0, 0]:.1f}, "
              f"std {res.std.get('fx', float('nan')):.1f})")
    except Exception as exc:
        print(f"      conic model failed: {exc}")
    return res


def section_zhang(quick=False):
    """Zhang's baseline against the chessboard's quality and the seed: its
    principal distance is what epsilon_recon sees (bench_sensitivity.py:
    ~5 um per 1 % on the 10 mm preset), and under the DOF-limited tilts it
    is uncertain by ~2 % (OpenCV's own standard deviation)."""
    print("\n== Zhang baseline: chessboard quality and seed (10 mm / 5.9 mm, 10 views, "
          "tilt <= atan(DOF / FOV)) ==")
    print(f"{'board':<44s} {'seed':>4s} {'c err %':>8s} {'c sd %':>7s} {'err/sd':>7s} "
          f"{'recRMS':>7s} {'MCCo':>6s} {'ratio':>6s}")
    boards = [("film on glass: lines 2 um, bow 5 um (default)", {}),
              ("film, poorly flat carrier: bow 50 um", {"chess_bow_um": 50.0}),
              ("laser-printed paper: lines 10 um, bow 200 um",
               {"chess_line_sd_um": 10.0, "chess_bow_um": 200.0})]
    runs = [(b, kw, 1) for b, kw in boards] + [(boards[0][0], {}, s) for s in (2, 3)]
    for label, kw, seed in runs[:2] if quick else runs:
        d, corr = dataset("10mm-5.9", seed=seed, quick=quick, **kw)
        Kt = truth_K(d)
        cam, ev, _ = run(d, corr, "zhang")
        _, ev_co, _ = run(d, corr, "mcco")
        K = np.array(cam["K"])
        sd = cam["std"].get("fx", float("nan"))
        z, co = ev["recon_error_um"]["rms"], ev_co["recon_error_um"]["rms"]
        print(f"{label:<44s} {seed:4d} {100 * (K[0, 0] / Kt[0, 0] - 1):+8.2f} {100 * sd / Kt[0, 0]:7.2f} "
              f"{(K[0, 0] - Kt[0, 0]) / sd:+7.1f} {z:7.2f} {co:6.2f} {z / co:6.1f}")
    print("   ratio: Zhang / MCCo epsilon_recon RMS (H Table 2: 221.2 / 2.27 = 97; target >= 20)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sections", default="table,lens,peer,real,zhang")
    a = ap.parse_args()
    secs = a.sections.split(",")
    t0 = time.perf_counter()
    if "table" in secs:
        section_table(a.quick)
    if "lens" in secs:
        section_lens(a.quick)
    if "peer" in secs:
        section_peer(a.quick)
    if "real" in secs:
        section_real()
    if "zhang" in secs:
        section_zhang(a.quick)
    print(f"\nbench total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
