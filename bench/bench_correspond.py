"""Correspondence benchmark: simulated stepped-field images per lens preset (artefacts on),
detected, pre-corrected (H Eq. 15) and assigned; ids compared with the simulator's truth.

Peer run in the same process: H's own line assignment (rotate by the field direction, cut
lines at 1.25 mm intervals with px/mm from the square, x by rounding the position in the
line) on the same pre-corrected markers, and on the raw markers.

    PYTHONPATH=src python bench/bench_correspond.py [--n 50] [--presets 10mm-5.9,16mm-10.1,25mm-16.2] [--all]
        [--target glass-field] [--no-plate]

Then, in the same run, a two-level staggered plate (special markers in gaps, 16-bit,
7 planes 1 mm apart, frontal, oblique (35 deg) and steep (45 deg) camera, clean and with
artefacts), a plate with a different pitch per level (15 / 7.5 mm, "pitches-*") and H's
stepped field seen obliquely ("stepped-oblique", 30 deg): fully visible markers assigned,
wrong ids, square and triangle in every image, and mc over the 7 planes against the truth
with its reprojection RMS beside the image noise.

ang0/ang1: mean |alpha - 90| over the pre-correction's own pairs (same-height 5 mm
diagonals on the stepped field) before/after; NN-pair ang0/ang1: over H Eq. 13
nearest-neighbour pairs (which cross height levels on the stepped field).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def h_line_assignment(uv, kind, area, target, y_dir):
    """H Sec. 2.5.2 literally: rotate, bin lines at 1.25 mm, x from the position in the line."""
    sq = np.nonzero(kind == "square")[0]
    if sq.size == 0:
        return None
    sq = sq[0]
    px_per_mm = np.sqrt(area[sq]) / 1.6  # the square's side
    x_dir = np.array([-y_dir[1], y_dir[0]])
    d = uv - uv[sq]
    x_mm = d @ x_dir / px_per_mm
    y_mm = d @ y_dir / px_per_mm
    j = np.round(y_mm / 1.25).astype(int)
    i = np.round((x_mm - 1.25 * np.mod(j, 2)) / 2.5).astype(int)
    lut = {(int(a), int(b)): int(t) for (a, b), t in zip(target.lattice, target.ids)}
    return np.array([lut.get((int(a), int(b)), -1) for a, b in zip(i, j)])


def run_preset(preset, n, seed0=1000, target_name="stepped-field"):
    from microcal.detect.markers import detect_markers
    from microcal.errors import MicrocalError
    from microcal.pipeline.correspond import correspond_markers
    from microcal.simulate.optics import get_preset
    from microcal.simulate.scenes import perspective_camera, render_target
    from microcal.correspond import angle_errors_deg, right_angle_triples_knn
    from microcal.targets import load_target

    T = load_target(target_name)
    stepped = target_name == "stepped-field"
    p = get_preset(preset)
    fov = np.array(p.field_of_view_mm)
    rng = np.random.default_rng(seed0)
    st = dict(far=0, images=0, refused=0, visible=0, detected=0, assigned=0, correct=0, wrong=0,
              h_correct=0, h_wrong=0, hr_correct=0, hr_wrong=0, knn0=[], knn1=[], ang0=[], ang1=[], t_corr=[], t_h=[], errors=[])
    for k in range(n):
        stage = rng.uniform(-0.3, 0.3, 2) * np.minimum(fov, 30.0)
        if not stepped:
            stage = stage * 0.3 + np.array([2.0, -2.0])  # the glass field's centre
        cam = perspective_camera(preset, stage_xy_mm=stage)
        img, truth = render_target(cam, T, seed=seed0 + k, artefacts=True)
        tm = truth["markers"]
        t_uv = np.array([[m["u"], m["v"]] for m in tm])
        t_id = np.array([m["id"] for m in tm])
        vis = np.array([m["visible"] for m in tm])
        st["images"] += 1
        st["visible"] += int(vis.sum())
        try:
            ms = detect_markers(img, T, path=f"{preset}#{k}")
        except MicrocalError as exc:
            st["refused"] += 1
            st["errors"].append(str(exc))
            continue
        st["detected"] += len(ms.uv)
        t0 = time.perf_counter()
        try:
            corr, pc = correspond_markers(ms, T)
        except MicrocalError as exc:
            st["refused"] += 1
            st["errors"].append(str(exc))
            continue
        st["t_corr"].append(time.perf_counter() - t0)
        if pc is not None and pc.angle_error_deg:
            st["ang0"].append(pc.angle_error_deg[0])
            st["ang1"].append(pc.angle_error_deg[-1])
        for u, i in zip(corr.uv, corr.ids):
            # right id = the nearest true marker carries it (a detection off its
            # marker by more than 3 px is counted apart; its id can still be right)
            dd = np.linalg.norm(t_uv - u, axis=1)
            m = int(np.argmin(dd))
            st["assigned"] += 1
            st["far"] += int(dd[m] >= 3.0)
            if t_id[m] == i:
                st["correct"] += 1
            else:
                st["wrong"] += 1
        dots = np.asarray(ms.kind) == "dot"
        try:
            tri = right_angle_triples_knn(np.asarray(ms.uv, float)[dots])
            st["knn0"].append(float(np.mean(np.abs(angle_errors_deg(np.asarray(ms.uv, float)[dots], tri)))))
            st["knn1"].append(float(np.mean(np.abs(angle_errors_deg(pc.uv_corrected[dots], tri)))))
        except MicrocalError:
            pass
        if not stepped:
            continue
        # peer: H's line binning on the same pre-corrected markers
        t0 = time.perf_counter()
        y_dir = np.asarray(corr.info["y_direction"], float)
        hid = h_line_assignment(pc.uv_corrected, np.asarray(ms.kind), np.asarray(ms.area_px), T, y_dir)
        st["t_h"].append(time.perf_counter() - t0)
        hraw = h_line_assignment(np.asarray(ms.uv, float), np.asarray(ms.kind), np.asarray(ms.area_px), T, y_dir)
        for ids_, key in ((hid, "h"), (hraw, "hr")):
            if ids_ is None:
                continue
            for u, i in zip(ms.uv, ids_):
                if i < 0:
                    continue
                dd = np.linalg.norm(t_uv - u, axis=1)
                m = int(np.argmin(dd))
                if t_id[m] == i:
                    st[key + "_correct"] += 1
                else:
                    st[key + "_wrong"] += 1
    return st


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--presets", default="10mm-5.9,16mm-10.1,25mm-16.2")
    ap.add_argument("--all", action="store_true", help="every lens preset")
    ap.add_argument("--target", default="stepped-field", help="stepped-field or glass-field")
    ap.add_argument("--no-plate", action="store_true", help="leave the two-level plate section out")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="only the plate evaluation section (evaluate on a second plate)")
    a = ap.parse_args(argv)
    if a.evaluate_only:
        evaluate_section()
        return
    from microcal.simulate.optics import preset_names

    presets = preset_names() if a.all else a.presets.split(",")
    print(f"{'preset':10s} {'imgs':>4s} {'refused':>7s} {'visible':>7s} {'assigned':>8s} {'frac':>6s} "
          f"{'ids ok %':>8s} {'wrong':>5s} {'ang0 deg':>8s} {'ang1 deg':>8s} {'ms/img':>6s} | "
          f"{'H-bin ok %':>10s} {'H wrong':>7s} {'ms/img':>6s} {'H-bin raw ok %':>14s} {'raw wrong':>9s} | "
          f"{'NN-pair ang0':>12s} {'ang1':>6s}")
    worst_ang10 = None
    ok_all = True
    for pre in presets:
        t = time.time()
        s = run_preset(pre, a.n, target_name=a.target)
        frac = s["assigned"] / max(s["visible"], 1)
        okp = 100.0 * s["correct"] / max(s["assigned"], 1)
        hok = 100.0 * s["h_correct"] / max(s["h_correct"] + s["h_wrong"], 1)
        hrok = 100.0 * s["hr_correct"] / max(s["hr_correct"] + s["hr_wrong"], 1)
        a0 = np.mean(s["ang0"]) if s["ang0"] else float("nan")
        a1 = np.mean(s["ang1"]) if s["ang1"] else float("nan")
        if pre.startswith("10mm") and s["ang1"]:
            worst_ang10 = max(worst_ang10 or 0.0, float(np.max(s["ang1"])))
        ok_all &= s["wrong"] == 0
        print(f"{pre:10s} {s['images']:4d} {s['refused']:7d} {s['visible']:7d} {s['assigned']:8d} {frac:6.3f} "
              f"{okp:8.3f} {s['wrong']:5d} {a0:8.3f} {a1:8.3f} {1000 * np.mean(s['t_corr'] or [np.nan]):6.1f} | "
              f"{hok:10.3f} {s['h_wrong']:7d} {1000 * np.mean(s['t_h'] or [np.nan]):6.2f} {hrok:14.3f} {s['hr_wrong']:9d}"
              f" | {np.mean(s['knn0'] or [np.nan]):12.3f} {np.mean(s['knn1'] or [np.nan]):6.3f}"
              f"   ({time.time() - t:.0f} s)")
        if s["far"]:
            print(f"    {s['far']} assigned detections lie >= 3 px from their true marker (ids still checked)")
        for e in sorted(set(s["errors"]))[:3]:
            print(f"    refused: {e}")
        sys.stdout.flush()
    print(f"all assigned ids equal the truth: {ok_all}")
    if worst_ang10 is not None:
        print(f"10 mm presets: worst angle error after pre-correction {worst_ang10:.3f} deg (target < 0.2)")
    if not a.no_plate:
        plate_section()
        evaluate_section()


def evaluate_section():
    """`evaluate` on plate datasets: 7 calibration planes, 5 evaluation images
    of a second plate (its own 2 um deviations) with the camera moved 20 mm
    by a stage; recon error of the mc camera beside the simulator's true
    camera on the same observations (the peer: what the views and the image
    noise alone give), and the error the calibration's covariance predicts."""
    import tempfile

    from microcal.measure.evaluate import evaluate_reconstruction
    from microcal.pipeline.dataset import open_dataset
    from microcal.pipeline.perspective import (calibrate_dataset, correspondences_of, evaluate_dataset,
                                               evaluation_views)
    from microcal.simulate.scenes import simulate_scene, truth_calibration

    print("\nevaluate on a second plate, 5 evaluation images 20 mm stage moves apart (mc k1-k2 camera vs the true camera)")
    print(f"{'scene':14s} {'images':>6s} {'points':>6s} {'recon rms um':>12s} {'true cam um':>11s} {'ratio':>6s} "
          f"{'predicted um':>12s} {'not used':>8s}")
    with tempfile.TemporaryDirectory() as tmp:
        for scene in ("plate-frontal", "plate-oblique"):
            root = Path(tmp) / scene
            simulate_scene(root, scene, seed=3, artefacts=False, n_evaluation=5)
            cam = calibrate_dataset(root, "mc", "k1-k2")
            corr = correspondences_of(open_dataset(root), roles=("evaluation",))
            ev = evaluate_dataset(root, cam, correspondences=corr)
            ds = open_dataset(root)
            tg = ds.target_of(ds.by_role("evaluation")[0])
            tr = evaluate_reconstruction(truth_calibration(root), evaluation_views(ds, corr), tg.ids, tg.xyz,
                                         predict=False)
            r, r0 = ev["recon_error_um"]["rms"], tr["recon_error_um"]["rms"]
            print(f"{scene:14s} {ev['n_images']:6d} {ev['n_points']:6d} {r:12.2f} {r0:11.2f} {r / r0:6.2f} "
                  f"{ev['predicted_um']['rms_um']:12.2f} {len(ev['images_not_used']):8d}", flush=True)


def plate_section():
    """The two-level staggered plate, 7 planes, frontal and oblique: ids, special
    markers, and mc over the 7 planes against the truth (z = error / sd) with
    its reprojection RMS beside the image noise (detected centres against the
    truth, with the plate's deviations seen at f / D)."""
    import tempfile

    from _plate import MORE_SCENES, SCENES, dataset, fully_visible

    from microcal.pipeline.correspond import correspond_dataset
    from microcal.pipeline.perspective import calibrate_dataset
    from microcal.simulate.scenes import SCENES as SC

    print("\ntwo-level plate, 7 planes 1 mm apart, mc k1-k2 (z = (estimate - truth) / sd)")
    print(f"{'scene':14s} {'visible':>7s} {'assigned':>8s} {'wrong':>5s} {'specials':>8s} {'z fx':>6s} {'z fy':>6s} "
          f"{'z cx':>6s} {'z cy':>6s} {'z k1':>6s} {'rms px':>7s} {'noise px':>8s} {'ratio':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        for scene in SCENES + MORE_SCENES + ("stepped-oblique",):
            for dirty in (False, True):
                root, truth = dataset(Path(tmp), scene, artefacts=dirty)
                corr = correspond_dataset(root)
                n_vis = n_as = n_wrong = n_sp = 0
                err = []
                for im, tim in zip(corr["images"], truth["images"]):
                    tid = {m["id"]: m for m in tim["markers"]}
                    got = {p["id"]: p for p in im["points"]}
                    full = {i for i, m in tid.items() if fully_visible(m)}
                    n_vis += len(full)
                    n_as += len(full & set(got))
                    n_sp += int({"square", "triangle"} <= {p["kind"] for p in im["points"]})
                    for i, p in got.items():
                        e = np.hypot(p["u"] - tid[i]["u"], p["v"] - tid[i]["v"]) if i in tid else np.inf
                        n_wrong += int(e > 3.0)
                        if e <= 3.0:
                            err.append(e)
                cam = calibrate_dataset(root, "mc", "k1-k2", correspondences=corr)
                K, K0, sd = np.array(cam["K"]), np.array(truth["camera"]["K"]), cam["std"]
                z = [(K[0, 0] - K0[0, 0]) / sd["fx"], (K[1, 1] - K0[1, 1]) / sd["fy"], (K[0, 2] - K0[0, 2]) / sd["cx"],
                     (K[1, 2] - K0[1, 2]) / sd["cy"],
                     (cam["distortion"]["k"][0] - truth["camera"]["distortion"]["k"][0]) / sd["k1"]]
                noise = float(np.sqrt(np.mean(np.square(err))))
                sc = SC[scene]
                field_px = 2.0 / 1000.0 * sc["f_px"] / sc["distance_mm"] * np.sqrt(2)
                expect = float(np.hypot(noise, field_px))
                rms = cam["repro_error_px"]["rms"]
                name = scene + (" dirty" if dirty else "")
                print(f"{name:14s} {n_vis:7d} {n_as:8d} {n_wrong:5d} {n_sp:4d} / {len(truth['images'])} "
                      + " ".join(f"{v:6.2f}" for v in z) + f" {rms:7.4f} {expect:8.4f} {rms / expect:6.2f}",
                      flush=True)


if __name__ == "__main__":
    main()
