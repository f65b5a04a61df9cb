"""Peer run on discorpy's own real image (data/real/discorpy-dot-pattern/dot_pattern_05.jpg):
our geometry-based pre-correction (straightness and H Eq. 15 angle variants) against
discorpy 1.7 (its own dot grouping, centre of distortion and backward polynomial), and
against discorpy's published coefficients (coef_dot_05.txt).

Every correction is evaluated on the same two point sets (discorpy's grouped dots and ours):
residual straightness of the lines (px, at the scale of the input) and the mean
neighbour-angle error |alpha - 90 deg|, plus the time each estimation took.

    PYTHONPATH=src python bench/bench_discorpy.py
"""

from __future__ import annotations

import sys
import time
import os
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
# the real photographs of tests/data/real (MICROCAL_REAL_DATA: another folder of the same layout)
REAL = Path(os.environ.get("MICROCAL_REAL_DATA") or HERE.parents[1] / "tests" / "data" / "real") / "discorpy-dot-pattern"


def discorpy_undistort(xy, xc, yc, fact, iters=30):
    """Apply discorpy's backward model (rd = ru * sum f_i ru^i) to points (x, y): solve ru
    by Newton (the same root discorpy's unwarp_line_backward finds with scipy.minimize)."""
    d = xy - np.array([xc, yc])
    rd = np.linalg.norm(d, axis=1)
    ru = rd.copy()
    f = np.asarray(fact, float)
    for _ in range(iters):
        p = sum(fi * ru ** i for i, fi in enumerate(f))
        dp = sum(i * fi * ru ** (i - 1) for i, fi in enumerate(f) if i > 0)
        g = ru * p - rd
        ru = ru - g / (p + ru * dp)
    with np.errstate(invalid="ignore", divide="ignore"):
        fac = np.where(rd > 0, ru / rd, 1.0)
    return np.array([xc, yc]) + d * fac[:, None]


def read_published(path):
    vals = {}
    for line in Path(path).read_text().splitlines():
        if ":" in line:
            k, v = line.split(":")
            vals[k.strip()] = float(v)
    fact = [vals[f"factor{i}"] for i in range(10) if f"factor{i}" in vals]
    return vals["xcenter"], vals["ycenter"], fact


def evaluate(name, correct, sets):
    """Straightness (RMS, max px, normalised to the input's line spacing) and angle error."""
    from microcal.correspond import angle_errors_deg, straightness_px
    from microcal.correspond.precorrect import _line_index, _line_spacing

    row = [name]
    for pts, lines, tri in sets:
        c = correct(pts)
        idx, seg, nseg = _line_index(lines)
        sp0 = np.mean(_line_spacing(pts, idx, seg, nseg))
        sp1 = np.mean(_line_spacing(c, idx, seg, nseg))
        r = straightness_px(c, lines) * sp0 / sp1
        a = np.abs(angle_errors_deg(c, tri))
        row += [float(np.sqrt(np.mean(r ** 2))), float(np.max(np.abs(r))), float(np.mean(a))]
    return row


def main():
    import cv2
    import discorpy.losa.loadersaver as dio
    import discorpy.post.postprocessing as post
    import discorpy.prep.preprocessing as prep
    import discorpy.proc.processing as proc

    from microcal.correspond import (
        grow_lattice,
        lattice_lines,
        lattice_right_angle_triples,
        precorrect,
        precorrect_lines,
        right_angle_triples_knn,
    )
    from microcal.detect.grid import detect_dot_grid

    img_path = REAL / "dot_pattern_05.jpg"
    if not img_path.is_file():
        print(f"discorpy image not found at {img_path}; nothing to compare")
        return 0
    times = {}
    # ---------------------------------------------------------------- discorpy
    t0 = time.perf_counter()
    mat0 = dio.load_image(str(img_path))
    mat1 = prep.binarization(mat0)
    dot_size, dot_dist = prep.calc_size_distance(mat1)
    mat1 = prep.select_dots_based_size(mat1, dot_size)
    mat1 = prep.select_dots_based_ratio(mat1)
    hs, vs = prep.calc_hor_slope(mat1), prep.calc_ver_slope(mat1)
    hl = prep.group_dots_hor_lines(mat1, hs, dot_dist)
    vl = prep.group_dots_ver_lines(mat1, vs, dot_dist)
    hl = prep.remove_residual_dots_hor(hl, hs)
    vl = prep.remove_residual_dots_ver(vl, vs)
    times["discorpy dots + line grouping"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    xc, yc = proc.find_cod_coarse(hl, vl)
    xc, yc = proc.find_cod_fine(hl, vl, xc, yc, dot_dist)
    fact = proc.calc_coef_backward(hl, vl, xc, yc, 5)
    times["discorpy estimation (COD coarse+fine, 5 factors)"] = time.perf_counter() - t0
    pxc, pyc, pfact = read_published(REAL / "coef_dot_05.txt")
    # check our Newton inverse against discorpy's own unwarping on one line
    ref = post.unwarp_line_backward([hl[len(hl) // 2]], xc, yc, fact)[0][:, ::-1]
    mine = discorpy_undistort(hl[len(hl) // 2][:, ::-1], xc, yc, fact)
    newton_dev = float(np.max(np.abs(ref - mine)))

    # discorpy's point set: (y, x) -> (x, y); hor lines then ver lines
    A_pts = np.vstack([ln[:, ::-1] for ln in hl] + [ln[:, ::-1] for ln in vl]).astype(float)
    A_lines, o = [], 0
    for ln in list(hl) + list(vl):
        A_lines.append(np.arange(o, o + len(ln)))
        o += len(ln)
    nh = sum(len(ln) for ln in hl)
    A_tri = right_angle_triples_knn(A_pts[:nh])

    # ---------------------------------------------------------------- ours
    grey = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
    size = (grey.shape[1], grey.shape[0])
    t0 = time.perf_counter()
    ms = detect_dot_grid(grey, path=img_path.name)
    times["microcal dot detection (detect_dot_grid)"] = time.perf_counter() - t0
    uv = np.asarray(ms.uv, float)
    t0 = time.perf_counter()
    lat = grow_lattice(uv)
    B_lines = lattice_lines(lat.pq, lat.mask, (1, 0), 4) + lattice_lines(lat.pq, lat.mask, (0, 1), 4)
    B_tri = lattice_right_angle_triples(lat.pq, lat.mask, [((1, 0), (0, 1)), ((0, 1), (-1, 0)), ((-1, 0), (0, -1)), ((0, -1), (1, 0))])
    times["microcal lattice + lines"] = time.perf_counter() - t0
    ours = {}
    for label, kw in (("ours straightness, centre = image centre", dict(fit_centre=False)),
                      ("ours straightness, centre fitted", dict(fit_centre=True))):
        t0 = time.perf_counter()
        pc = precorrect_lines(uv, B_lines, size, n_k=4, **kw)
        times[label] = time.perf_counter() - t0
        ours[label] = pc
    for label, kw in (("ours H Eq.15 angles, centre = image centre", dict(fit_centre=False)),
                      ("ours H Eq.15 angles, centre fitted", dict(fit_centre=True))):
        t0 = time.perf_counter()
        pc = precorrect(uv, size, n_k=4, neighbours=B_tri, **kw)
        times[label] = time.perf_counter() - t0
        ours[label] = pc

    sets = [(A_pts, A_lines, A_tri), (uv, B_lines, B_tri)]
    rows = [evaluate("no correction", lambda p: p, sets)]
    for label, pc in ours.items():
        rows.append(evaluate(label, pc.apply, sets))
    rows.append(evaluate("discorpy (own estimate)", lambda p: discorpy_undistort(p, xc, yc, fact), sets))
    rows.append(evaluate("discorpy published coef_dot_05", lambda p: discorpy_undistort(p, pxc, pyc, pfact), sets))

    print(f"image {img_path.name} {size[0]}x{size[1]}: discorpy {nh} dots in {len(hl)} hor / {len(vl)} ver lines; "
          f"microcal {len(uv)} dots, {lat.mask.sum()} on the lattice, {len(B_lines)} lines")
    print(f"(discorpy unwarp_line_backward vs our Newton inverse of its model: max {newton_dev:.2e} px)")
    hdr = (f"{'correction':44s} | {'discorpy set: rms px':>20s} {'max px':>7s} {'angle deg':>9s} | "
           f"{'our set: rms px':>15s} {'max px':>7s} {'angle deg':>9s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r[0]:44s} | {r[1]:20.4f} {r[2]:7.3f} {r[3]:9.4f} | {r[4]:15.4f} {r[5]:7.3f} {r[6]:9.4f}")
    print()
    print("centres: " + ", ".join(f"{k}: ({v.centre_px[0]:.1f}, {v.centre_px[1]:.1f})" for k, v in ours.items()
                                  if "fitted" in k) + f"; discorpy own ({xc:.1f}, {yc:.1f}); published ({pxc:.1f}, {pyc:.1f})")
    print()
    print(f"{'step':52s} {'time s':>8s}")
    for k, v in times.items():
        print(f"{k:52s} {v:8.3f}")
    disc = [r for r in rows if r[0] == "discorpy (own estimate)"][0]
    print()
    for r in rows:
        if r[0].startswith("ours"):
            print(f"straightness rms ratio {r[0]} / discorpy: {r[4] / disc[4]:.3f} on our set, "
                  f"{r[1] / disc[1]:.3f} on discorpy's set (<= 1: at least as good)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
