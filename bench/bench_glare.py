"""Glare detector bench: the score of :mod:`microcal.measure.glare` on the
inspection bench's boards, matte against shiny, and the board's verdict.

Every board is inspected at the defaults (no high-pass) with our MCCo
camera; the first pass's cap fits (each deposit with its own board plane,
the views resampled at the dense map's plane: what ``fit_caps`` holds
when it would decide on the high-pass) are taken as they are made (a
wrapper around ``deposit_fit.fit_deposit``) and scored on the same views.
The volume errors are the inspection's final figures, against truth.json.

Groups: the twelve matte accuracy boards, boards 0-2 with a 20 DN and a
40 DN specular lobe, the short-baseline crop boards of the scaling section
(768 x 768 crops, 2 x 1, 2 x 2 and 4 x 4 stage grids: where the high-pass
costs most) and boards 0-2 tilted and bowed (matte).  Printed per board:
the score of the 5 nl and the 50 nl deposits (median [min, max]), the
median over the deposits of 0.6 mm or more (the board's verdict against
``GLARE_THRESHOLD``) and the 5 and 50 nl volume errors; then the
separations (per deposit and per board) and the 5 nl errors per group.
``--small-highpass-um`` also inspects the shiny and matte boards 0-2 with
every deposit, the small ones too, fitted on views high-passed at each
sigma given (um), for their 5 nl errors.

Run:  PYTHONPATH=src python bench/bench_glare.py [--fresh] [--groups matte,spec20,spec40,crop,warped]
          [--small-highpass-um 60,120]

The boards and the calibrated camera are those of bench/bench_inspect.py
(cached in $MICROCAL_BENCH_DIR/inspect, default /tmp/microcal_bench); the
scores are cached in $MICROCAL_BENCH_DIR/glare (``--fresh``: again).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from microcal.io import read_json, write_json  # noqa: E402

BENCH = Path(os.environ.get("MICROCAL_BENCH_DIR", "/tmp/microcal_bench"))
WORK = BENCH / "inspect"
CACHE = BENCH / "glare"

#: The boards of each group (folders of WORK, made by bench/bench_inspect.py).
GROUPS = {
    "matte": [f"board_{k}_g2x2_ss3" for k in range(12)],
    "spec20": [f"board_{k}_g2x2_ss3_spec20" for k in range(3)],
    "spec40": [f"board_{k}_g2x2_ss3_spec40" for k in range(3)],
    "crop": [f"board_0_g{g}_ss3_crop_union" for g in ("2x1", "2x2", "4x4")],
    "warped": [f"board_{k}_g2x2_ss3_{w}" for k in range(3) for w in ("tilt", "bow")],
}
SHINY = ("spec20", "spec40")
LARGE_MM = 0.6


def camera_for(name: str) -> dict:
    """The bench's MCCo camera; for a crop board, cropped like its images
    (the principal point moves with the centred 768 x 768 crop)."""
    from microcal.pipeline.perspective import load_camera

    cam = read_json(WORK / "cameras2" / "mcco.json")
    if "crop" not in name:
        return cam
    cd = load_camera(cam).to_dict()
    w, h = cd["image_size"]
    K = np.array(cd["K"])
    K[0, 2] -= (w - 768) / 2
    K[1, 2] -= (h - 768) / 2
    return dict(cd, K=K.tolist(), image_size=[768, 768])


def inspect_capturing(d: Path, cam: dict, **kw):
    """``inspect_dataset(d, cam, **kw)`` and the first pass's fits: ``(run,
    fits, ortho, cameras, blur_mm, centres)``, ``fits`` by program index."""
    import microcal.measure.deposit_fit as dfm
    import microcal.pipeline.inspect as pim

    calls, lock, seen = [], threading.Lock(), {}
    fit_deposit, fit_caps = dfm.fit_deposit, pim.fit_caps

    def wrapped(images, cameras, centre_mm, *a, **k):
        f = fit_deposit(images, cameras, centre_mm, *a, **k)
        # the first pass: no held plane, no covariance
        if k.get("plane") is None and not k.get("uncertainty", True):
            with lock:
                calls.append((np.asarray(centre_mm, float), k.get("ortho"), f))
        return f

    def caps(results, images, cameras, program, z_board_mm, thresholds=None, **k):
        seen.update(cameras=cameras, program=program, blur_mm=float(k.get("blur_mm", 0.0)))
        return fit_caps(results, images, cameras, program, z_board_mm, thresholds, **k)

    dfm.fit_deposit, pim.fit_caps = wrapped, caps
    try:
        run = pim.inspect_dataset(d, cam, **kw)
    finally:
        dfm.fit_deposit, pim.fit_caps = fit_deposit, fit_caps
    centres = seen["program"].stage_xy_mm
    fits, ortho = {}, None
    for c, o, f in calls:   # (the last round's, when the first pass has several)
        fits[int(np.argmin(np.hypot(*(centres - c).T)))] = f
        ortho = o
    return run, fits, ortho, seen["cameras"], seen["blur_mm"], seen["program"]


def board_rows(name: str, fresh: bool = False) -> list:
    """Per deposit of board ``name``: its class, truth, final volume error
    and first-pass glare score (cached)."""
    from microcal.measure.glare import glare_score

    f = CACHE / f"{name}.json"
    if f.is_file() and not fresh:
        return read_json(f)["rows"]
    d = WORK / name
    t0 = time.perf_counter()
    run, fits, ortho, cams, blur_mm, prog = inspect_capturing(d, camera_for(name))
    t1 = time.perf_counter()
    truth = {t["id"]: t for t in read_json(d / "truth.json")["deposits"]}
    rows = []
    for n, r in enumerate(run["results"]):
        t = truth[r.id]
        s = glare_score(fits[n], ortho, cams, blur_mm=blur_mm) if n in fits else None
        rows.append({"id": r.id, "class_nl": float(r.volume_nominal_nl),
                     "diameter_mm": 1e-3 * float(prog.diameter_um[n]), "defect": t["defect"], "flags": list(r.flags),
                     "vol_err_pct": 100 * (r.volume_nl / t["volume_nl"] - 1) if t["volume_nl"] > 0 else None,
                     "score": None if s is None or not np.isfinite(s.score) else s.score,
                     "low_dn": None if s is None else s.low_dn, "noise_dn": None if s is None else s.noise_dn})
    t2 = time.perf_counter()
    print(f"  ({name}: inspected in {t1 - t0:.0f} s, {sum(r['score'] is not None for r in rows)} deposits scored "
          f"in {t2 - t1:.1f} s)", flush=True)
    write_json(f, {"rows": rows})
    return rows


def _scores(rows, sel) -> np.ndarray:
    return np.array([r["score"] for r in rows if r["score"] is not None and sel(r)], float)


def _errs(rows, nl: float) -> np.ndarray:
    v = [r["vol_err_pct"] for r in rows if r["class_nl"] == nl and r["defect"] == "none"
         and r["vol_err_pct"] is not None and "not-seen" not in r["flags"]]
    return np.array(v, float)


def _dist(s: np.ndarray) -> str:
    return f"{np.median(s):.3f} [{s.min():.3f}, {s.max():.3f}] n={s.size:3d}" if s.size else "       -" + " " * 21


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if len(a) else float("nan")


def report(groups: dict) -> None:
    from microcal.measure.glare import GLARE_THRESHOLD, board_glare

    large = lambda r: r["diameter_mm"] >= LARGE_MM  # noqa: E731
    per = {g: {"5": [], "50": [], "large": [], "board": [], "board5": [], "e5": [], "e50": []} for g in groups}
    print(f"\n== Glare score per board (first-pass fits; threshold {GLARE_THRESHOLD}) ==")
    print(f"{'board':34s} {'5 nl: median [min, max]':30s} {'50 nl: median [min, max]':30s} large median  "
          "verdict   5 nl err RMS/mean  50 nl err RMS/mean")
    for g, boards in groups.items():
        for name, rows in boards.items():
            s5, s50 = _scores(rows, lambda r: r["class_nl"] == 5.0), _scores(rows, lambda r: r["class_nl"] == 50.0)
            shiny, med, nl_ = board_glare(_scores(rows, large))
            e5, e50 = _errs(rows, 5.0), _errs(rows, 50.0)
            p = per[g]
            p["5"] += list(s5)
            p["50"] += list(s50)
            p["large"] += list(_scores(rows, large))
            p["board"].append(med)
            p["board5"].append(float(np.median(s5)) if s5.size else np.nan)
            p["e5"] += list(e5)
            p["e50"] += list(e50)
            print(f"{name:34s} {_dist(s5):30s} {_dist(s50):30s} {med:6.3f} ({nl_:3d}) "
                  f"{'shiny' if shiny else 'matte':7s}"
                  f"  {_rms(e5):5.2f} / {np.mean(e5):+5.2f} %    {_rms(e50):5.2f} / {np.mean(e50):+5.2f} %")
    _separations(per)


def _separations(per: dict) -> None:
    from microcal.measure.glare import GLARE_THRESHOLD

    matte = [g for g in per if g not in SHINY]
    print("\n== Separation: the largest matte score (matte, crop and warped boards) against the smallest "
          "shiny one ==")
    for key, what in (("5", "5 nl deposit"), ("50", "50 nl deposit"), ("large", ">= 0.6 mm deposit"),
                      ("board5", "board (5 nl median)"), ("board", "board (>= 0.6 mm median)")):
        m = max((v for g in matte for v in per[g][key] if np.isfinite(v)), default=np.nan)
        line = f"per {what:26s} matte max {m:6.3f}"
        for g in SHINY:
            if g in per:
                s = min((v for v in per[g][key] if np.isfinite(v)), default=np.nan)
                line += f"   {g} min {s:6.3f} (x{s / m:4.2f})"
        print(line)
    if all(g in per for g in SHINY) and matte:
        m = max(v for g in matte for v in per[g]["board"])
        s = min(v for g in SHINY for v in per[g]["board"])
        print(f"threshold {GLARE_THRESHOLD}: x{GLARE_THRESHOLD / m:.2f} above the largest matte board's median, "
              f"x{s / GLARE_THRESHOLD:.2f} below the smallest shiny board's")
    print("\n== Volume errors by group (good deposits, the default inspection: no high-pass) ==")
    for g in per:
        e5, e50 = np.array(per[g]["e5"]), np.array(per[g]["e50"])
        print(f"{g:7s} 5 nl: {_rms(e5):5.2f} % RMS, mean {np.mean(e5):+5.2f} % (n={e5.size:3d})   "
              f"50 nl: {_rms(e50):5.2f} % RMS, mean {np.mean(e50):+5.2f} % (n={e50.size:3d})")


def small_highpass(sigmas_um, fresh: bool = False) -> None:
    """The 5 nl (and 50 nl) errors with every deposit fitted on high-passed
    views (``SHADING_MIN_DIAMETER_MM`` set to 0 for the run) at each sigma."""
    import microcal.measure.deposit_fit as dfm
    from microcal.pipeline.inspect import inspect_dataset

    boards = {"matte": GROUPS["matte"][:3], "spec20": GROUPS["spec20"], "spec40": GROUPS["spec40"]}
    print("\n== 5 nl deposits fitted on high-passed views too (all deposits high-passed) ==")
    for um in sigmas_um:
        for g, names in boards.items():
            e5, e50 = [], []
            for name in names:
                f = CACHE / f"{name}_hpall{um:g}.json"
                if f.is_file() and not fresh:
                    rows = read_json(f)["rows"]
                else:
                    old, dfm.SHADING_MIN_DIAMETER_MM = dfm.SHADING_MIN_DIAMETER_MM, 0.0
                    try:
                        run = inspect_dataset(WORK / name, camera_for(name), glare_highpass_mm=1e-3 * um)
                    finally:
                        dfm.SHADING_MIN_DIAMETER_MM = old
                    truth = {t["id"]: t for t in read_json(WORK / name / "truth.json")["deposits"]}
                    rows = [{"class_nl": float(r.volume_nominal_nl), "defect": truth[r.id]["defect"],
                             "flags": list(r.flags),
                             "vol_err_pct": 100 * (r.volume_nl / truth[r.id]["volume_nl"] - 1)
                             if truth[r.id]["volume_nl"] > 0 else None} for r in run["results"]]
                    write_json(f, {"rows": rows})
                e5 += list(_errs(rows, 5.0))
                e50 += list(_errs(rows, 50.0))
            print(f"high-pass {um:5.0f} um  {g:7s} boards 0-2: 5 nl {_rms(e5):5.2f} % RMS, mean {np.mean(e5):+5.2f} %;"
                  f"  50 nl {_rms(e50):5.2f} % RMS, mean {np.mean(e50):+5.2f} %", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--groups", default=",".join(GROUPS))
    ap.add_argument("--fresh", action="store_true", help="score again (not from the cache)")
    ap.add_argument("--small-highpass-um", default="", help="comma-separated sigmas (um) of the all-deposit run")
    a = ap.parse_args()
    CACHE.mkdir(parents=True, exist_ok=True)
    groups = {}
    for g in a.groups.split(","):
        groups[g] = {}
        for name in GROUPS[g]:
            if not (WORK / name / "dataset.json").is_file():
                print(f"  ({name}: not simulated, skipped; run bench/bench_inspect.py)")
                continue
            groups[g][name] = board_rows(name, a.fresh)
    report(groups)
    if a.small_highpass_um:
        small_highpass([float(v) for v in a.small_highpass_um.split(",")], a.fresh)


if __name__ == "__main__":
    main()
