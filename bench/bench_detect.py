"""Benchmark of marker detection on the simulator's images (truth known).

Prints, each as a table:
  1. clean images, every lens preset, stepped and glass field: found / visible,
     false, wrong special markers, scale used, RMS centre error;
  2. 50 seeded images with dust, scratches, reflections (stepped field);
  3. centre accuracy at read noise sigma = 2 DN beside the Cramer-Rao bound and
     cv2.SimpleBlobDetector's error on the same images;
  4. speed on one 2048 x 2048 image against cv2.SimpleBlobDetector.detect
     (cv2.setNumThreads(1), one run each, wall and CPU time);
  5. the kNN filter's neighbour count k (H: 5 for 2D, 30-40 for 3D) and H's
     Rel_v test on dirty images;
  6. a two-level staggered plate (special markers in gaps, 16-bit, 7 planes),
     frontal, oblique (35 deg) and steep (45 deg) camera, and a plate with a
     different pitch per level (15 / 7.5 mm, "pitches-*"), clean (noise only) and with artefacts: dots
     found, square and triangle in every image, wrong kinds, RMS centre error
     beside cv2.SimpleBlobDetector's on the same images.

Usage: PYTHONPATH=src python bench/bench_detect.py [--quick] [--only 1,2,3,4,5,6]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "detect"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _sim import render, rms_axis, score  # noqa: E402

from microcal.detect import detect_markers  # noqa: E402
from microcal.detect.centres import crb_disc_centre_px  # noqa: E402
from microcal.errors import DetectionError  # noqa: E402
from microcal.simulate.optics import get_preset, preset_names  # noqa: E402

BEST = ["10mm-5.9", "16mm-10.1", "25mm-16.2"]
MIN_DOT_PX = 6.0


def blob_detector():
    p = cv2.SimpleBlobDetector_Params()
    p.blobColor = 255
    p.minArea = 10
    p.maxArea = 1e7
    return cv2.SimpleBlobDetector_create(p)


def section_clean(presets):
    print("\n## 1. Clean images (seed 3), every fully visible marker")
    print(f"{'preset':10s} {'target':12s} {'dot px':>7s} {'visible':>7s} {'found':>6s} {'false':>5s} {'wrong':>5s} "
          f"{'scale':>5s} {'rms px':>7s}  note")
    for p in presets:
        mm = get_preset(p).mm_per_px
        for tname, dmin in (("stepped-field", 0.8), ("glass-field", 0.25)):
            dpx = dmin / mm
            if dpx < MIN_DOT_PX:
                print(f"{p:10s} {tname:12s} {dpx:7.1f} {'-':>7s} {'-':>6s} {'-':>5s} {'-':>5s} {'-':>5s} {'-':>7s}  "
                      f"out of scope: smallest dots {dpx:.1f} px < {MIN_DOT_PX} px")
                continue
            img, truth, tg = render(p, tname, seed=3)
            try:
                ms = detect_markers(img, tg)
            except DetectionError as e:
                print(f"{p:10s} {tname:12s} {dpx:7.1f} ERROR {e}")
                continue
            s = score(ms, truth)
            print(f"{p:10s} {tname:12s} {dpx:7.1f} {s['n_visible']:7d} {s['found']:6d} {s['false']:5d} {s['wrong_kind']:5d} "
                  f"{ms.scale:5d} {rms_axis(s['err']):7.4f}", flush=True)


def section_dirty(n=50, preset="10mm-5.9"):
    print(f"\n## 2. {n} seeded images with artefacts (dust, fibres, scratches, reflections, sensor dust), {preset}, stepped field")
    tot = {"vis": 0, "found": 0, "false": 0, "wrong": 0, "errors": 0}
    worst = []
    for seed in range(1000, 1000 + n):
        img, truth, tg = render(preset, "stepped-field", seed=seed, artefacts=True)
        try:
            ms = detect_markers(img, tg)
        except DetectionError as e:
            tot["errors"] += 1
            tot["vis"] += sum(1 for m in truth["markers"] if m["visible"])
            print(f"  seed {seed}: {e}")
            continue
        s = score(ms, truth)
        tot["vis"] += s["n_visible"]
        tot["found"] += s["found"]
        tot["false"] += s["false"]
        tot["wrong"] += s["wrong_kind"]
        if s["found"] < s["n_visible"] or s["false"] or s["wrong_kind"]:
            worst.append((seed, s["n_visible"], s["found"], s["false"], s["wrong_kind"]))
    print(f"visible {tot['vis']}, found {tot['found']} ({100.0 * tot['found'] / max(1, tot['vis']):.2f} %), "
          f"false {tot['false']}, wrong special {tot['wrong']}, images failed {tot['errors']}")
    for w in worst:
        print(f"  seed {w[0]}: visible {w[1]} found {w[2]} false {w[3]} wrong {w[4]}")


def section_accuracy(presets):
    print("\n## 3. Centre accuracy, read noise sigma = 2 DN (no shot noise, no texture), stepped field, RMS per axis (px)")
    print(f"{'preset':10s} {'r px':>6s} {'blur s':>6s} {'n':>5s} {'ellipse':>8s} {'centroid':>8s} {'CRB':>7s} "
          f"{'blob':>7s} {'ell/blob':>8s} {'ell/CRB':>7s}")
    det = blob_detector()
    for p, size in presets:
        img, truth, tg = render(p, "stepped-field", seed=21, full_well_e=1e12, read_noise_dn=2.0, texture=False,
                                image_size=(size, size))
        ms = detect_markers(img, tg)
        s = score(ms, truth)
        vis = [m for m in truth["markers"] if m["visible"] and m["kind"] == "dot"]
        tu = np.array([[m["u"], m["v"]] for m in vis])
        kb = np.array([k.pt for k in det.detect(img)])
        d, i = cKDTree(tu).query(kb)
        e_blob = rms_axis(kb[d < 3] - tu[i[d < 3]])
        r = float(np.median(ms.axes_px[ms.kind == "dot"].mean(axis=1))) / 2
        sig = float(np.hypot(np.median([m["blur_px"] for m in vis]) / 4, 0.5))
        crb = crb_disc_centre_px(r, sig, 186.0, 2.0)
        e = rms_axis(s["err_ell"])
        print(f"{p:10s} {r:6.1f} {sig:6.2f} {len(s['err']):5d} {e:8.4f} {rms_axis(s['err_cen']):8.4f} {crb:7.4f} "
              f"{e_blob:7.4f} {e / e_blob:8.2f} {e / crb:7.2f}", flush=True)


def section_speed(preset="10mm-5.9"):
    print(f"\n## 4. Speed, one 2048 x 2048 image ({preset}, stepped field), cv2.setNumThreads(1), one run each")
    cv2.setNumThreads(1)
    img, truth, tg = render(preset, "stepped-field", seed=7)
    detect_markers(img, tg)  # warm caches (imports, lattice model)
    det = blob_detector()
    det.detect(img)
    w0, c0 = time.perf_counter(), time.process_time()
    ms = detect_markers(img, tg)
    w1, c1 = time.perf_counter(), time.process_time()
    kp = det.detect(img)
    w2, c2 = time.perf_counter(), time.process_time()
    print(f"{'':28s} {'wall s':>8s} {'cpu s':>8s} {'found':>6s}")
    print(f"{'microcal detect_markers':28s} {w1 - w0:8.3f} {c1 - c0:8.3f} {len(ms):6d}")
    print(f"{'cv2.SimpleBlobDetector':28s} {w2 - w1:8.3f} {c2 - c1:8.3f} {len(kp):6d}")
    print(f"ratio microcal / blob: wall {(w1 - w0) / (w2 - w1):.2f}, cpu {(c1 - c0) / (c2 - c1):.2f}; "
          f"steps: " + ", ".join(f"{k} {v:.3f}" for k, v in ms.timings_s.items()))


def section_knn(n=5, preset="10mm-3.4"):
    print(f"\n## 5. kNN filter: neighbour count k, H's Rel_v, growth; {n} dirty images ({preset}, stepped field)")
    print(f"{'k':>3s} {'Rel_v':>6s} {'grow':>5s} {'visible':>7s} {'found':>6s} {'found %':>7s} {'false':>5s} {'failed':>6s}")
    imgs = [render(preset, "stepped-field", seed=2000 + s, artefacts=True) for s in range(n)]
    for grow in (False, True):
        for k in (5, 8, 30, 40):
            for rv in (False, True):
                tot = [0, 0, 0, 0]
                for img, truth, tg in imgs:
                    try:
                        ms = detect_markers(img, tg, k_neighbours=k, use_rel_v=rv, grow=grow, min_markers=1)
                    except DetectionError:
                        tot[3] += 1
                        tot[0] += sum(1 for m in truth["markers"] if m["visible"])
                        continue
                    s = score(ms, truth)
                    tot[0] += s["n_visible"]
                    tot[1] += s["found"]
                    tot[2] += s["false"]
                print(f"{k:3d} {str(rv):>6s} {str(grow):>5s} {tot[0]:7d} {tot[1]:6d} {100.0 * tot[1] / max(1, tot[0]):7.1f} "
                      f"{tot[2]:5d} {tot[3]:6d}", flush=True)


def section_plate():
    import tempfile

    from _plate import MORE_SCENES, SCENES, dataset, fully_visible

    from microcal.io import read_image
    from microcal.targets import load_target

    print("\n## 6. Two-level staggered plate, 7 planes 1 mm apart, 16-bit (target-geometry rule)")
    print(f"{'scene':14s} {'images':>6s} {'visible':>7s} {'found':>6s} {'false':>5s} {'square':>6s} {'triangle':>8s} "
          f"{'wrong':>5s} {'rms px':>7s} {'blob rms':>8s} {'ratio':>6s}")
    blob = blob_detector()
    with tempfile.TemporaryDirectory() as tmp:
        for scene in SCENES + MORE_SCENES:
            for dirty in (False, True):
                root, truth = dataset(Path(tmp), scene, artefacts=dirty)
                tg = load_target(root / "target.json")
                n_vis = n_found = n_false = n_sq = n_tri = n_wrong = 0
                err, berr = [], []
                for tim in truth["images"]:
                    img = read_image(root / tim["path"])
                    ms = detect_markers(img, tg)
                    tuv = np.array([[m["u"], m["v"]] for m in tim["markers"]])
                    tk = np.array([m["kind"] for m in tim["markers"]])
                    full = np.array([fully_visible(m) for m in tim["markers"]])
                    d, j = cKDTree(tuv).query(ms.uv)
                    hit = d < 3.0
                    n_false += int((~hit).sum())
                    n_wrong += int(np.sum(hit & (tk[j] != ms.kind)))
                    got = set(j[hit].tolist())
                    n_vis += int(full.sum())
                    n_found += sum(1 for i in np.nonzero(full)[0] if i in got)
                    n_sq += int(np.any(ms.kind == "square"))
                    n_tri += int(np.any(ms.kind == "triangle"))
                    ok = hit & (ms.kind == "dot")
                    err += d[ok].tolist()
                    # the peer on the same image (8-bit view of it, the dots' own centres)
                    lo, hi = np.percentile(img, [0.5, 99.5])
                    img8 = np.clip((img - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)
                    kp = blob.detect(img8)
                    if kp:
                        buv = np.array([k.pt for k in kp])
                        bd, bj = cKDTree(buv).query(tuv[full & (tk == "dot")])
                        berr += bd[bd < 3.0].tolist()
                rms = float(np.sqrt(np.mean(np.square(err))))
                brms = float(np.sqrt(np.mean(np.square(berr)))) if berr else float("nan")
                name = scene + (" dirty" if dirty else "")
                print(f"{name:14s} {len(truth['images']):6d} {n_vis:7d} {n_found:6d} {n_false:5d} {n_sq:6d} {n_tri:8d} "
                      f"{n_wrong:5d} {rms:7.4f} {brms:8.4f} {rms / brms:6.2f}", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="best spacer per lens, 10 dirty images")
    ap.add_argument("--only", default="1,2,3,4,5,6")
    a = ap.parse_args()
    only = set(a.only.split(","))
    if "1" in only:
        section_clean(BEST if a.quick else preset_names())
    if "2" in only:
        section_dirty(10 if a.quick else 50)
    if "3" in only:
        section_accuracy([(p, 2048) for p in BEST] + [("10mm-2.4", 1024), ("10mm-1.9", 1024)])
    if "4" in only:
        section_speed()
    if "5" in only:
        section_knn(3 if a.quick else 5)
    if "6" in only:
        section_plate()


if __name__ == "__main__":
    main()
