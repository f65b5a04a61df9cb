"""Benchmark of the perspective renderer: one 2048 x 2048 field
image <= 2 s on one core and <= 1 GiB, against a peer (OpenCV's
anti-aliased cv2.circle drawing of the same dots at their projected
centres, plus the same blur), and the simulator's accuracy figures.

Run:  PYTHONPATH=src python bench/bench_render.py
      (add ``--sheets docs/img`` to also write the contact sheets of
      docs/simulator.md)
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import math  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from microcal.camera.pinhole import PinholeCamera  # noqa: E402
from microcal.simulate.optics import get_preset  # noqa: E402
from microcal.simulate.render import Shape, outline_truth, render_dots  # noqa: E402
from microcal.simulate.scenes import chessboard_for, perspective_camera, render_target  # noqa: E402
from microcal.targets import glass_field, stepped_field  # noqa: E402


def timed(fn, repeat=3):
    """Best wall time and best CPU time (process_time: the time on one core,
    which does not count waiting for the shared machine's other jobs)."""
    best, best_cpu, out = math.inf, math.inf, None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    return (best, best_cpu), out


def peak_mem(fn):
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def peer_cv2_circles(cam, xyz, diam, optics):
    """cv2.circle(LINE_AA, 8 fractional bits) of each dot at its projected
    centre with its projected radius, one Gaussian blur, noise: the usual
    quick way to fake such an image."""
    w, h = cam.image_size
    img = np.full((h, w), 14.0, np.float32)
    uv = cam.project(xyz)
    depth = (xyz - cam.C) @ cam.R[2]
    r_px = 0.5 * diam * cam.fx / depth
    S = 256
    for (u, v), r in zip(uv, r_px):
        if -r < u < w + r and -r < v < h + r:
            cv2.circle(img, (int(round(u * S)), int(round(v * S))), int(round(r * S)), 200.0, -1,
                       cv2.LINE_AA, 8)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    rng = np.random.default_rng(0)
    img += rng.standard_normal(img.shape, dtype=np.float32) * 2.0
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def centroid_accuracy(n=40, supersample=8):
    cam = PinholeCamera(fx=2644.6, fy=2644.6, cx=80.3, cy=79.8, R=np.diag([1.0, -1, -1]),
                        C=np.array([0.0, 0.0, 32.0]), image_size=(160, 160))
    rng = np.random.default_rng(11)
    worst_sim = worst_peer = 0.0
    v, u = np.mgrid[:160, :160]
    for _ in range(n):
        X = np.array([[rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), 0.0]])
        img, _ = render_dots(cam, X, [Shape("circle", 0.8)], noise=False, blur=False, shading=False,
                             ground_dn=0.0, mark_dn=1.0, return_float=True, supersample=supersample)
        c = cam.project(X)[0]
        e = np.hypot((img * u).sum() / img.sum() - c[0], (img * v).sum() / img.sum() - c[1])
        worst_sim = max(worst_sim, e)
        pk = np.zeros((160, 160), np.float32)
        r = 0.4 * 2644.6 / 32.0
        cv2.circle(pk, (int(round(c[0] * 256)), int(round(c[1] * 256))), int(round(r * 256)), 1.0, -1,
                   cv2.LINE_AA, 8)
        e2 = np.hypot((pk * u).sum() / pk.sum() - c[0], (pk * v).sum() / pk.sum() - c[1])
        worst_peer = max(worst_peer, e2)
    return worst_sim, worst_peer


def main():
    p = get_preset("10mm-5.9")
    cam = perspective_camera(p)
    field = stepped_field()
    glass = glass_field()
    rows = []

    # warm-up (imports, caches)
    render_target(cam, field, seed=0, artefacts=True)
    t_step, (img, tr) = timed(lambda: render_target(cam, field, seed=0, artefacts=True))
    m_step = peak_mem(lambda: render_target(cam, field, seed=0, artefacts=True))
    n_in = sum(1 for m in tr["markers"])
    rows.append(("stepped field 2048^2 (artefacts, blur, noise)", t_step, m_step, n_in))
    gc = glass.xyz.mean(axis=0)
    t_glass, (gimg, gtr) = timed(lambda: render_target(cam, glass, seed=0,
                                                        t_world_target=np.array([-gc[0], -gc[1], 0.5])))
    m_glass = peak_mem(lambda: render_target(cam, glass, seed=0, t_world_target=np.array([-gc[0], -gc[1], 0.5])))
    rows.append(("glass field 2048^2", t_glass, m_glass, len(gtr["markers"])))
    board = chessboard_for(p)
    half = np.array([(board.cols - 1) / 2 * board.square_mm, -(board.rows - 1) / 2 * board.square_mm, 0.0])
    t_ch, _ = timed(lambda: render_target(cam, board, seed=0, t_world_target=np.array([0, 0, 0.5]) - half),
                    repeat=1)
    m_ch = peak_mem(lambda: render_target(cam, board, seed=0, t_world_target=np.array([0, 0, 0.5]) - half))
    rows.append(("chessboard 2048^2", t_ch, m_ch, board.cols * board.rows))
    dots = field.kind == "dot"
    t_peer, _ = timed(lambda: peer_cv2_circles(cam, field.xyz[dots], field.diameter[dots], p))
    m_peer = peak_mem(lambda: peer_cv2_circles(cam, field.xyz[dots], field.diameter[dots], p))
    rows.append(("peer: cv2.circle LINE_AA + blur + noise", t_peer, m_peer, int(dots.sum())))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    print("Renderer speed and memory (single-threaded numpy/OpenCV; best of 3)")
    print(f"load average now: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'case':48s} {'wall s':>8s} {'cpu s':>8s} {'peak MiB':>9s} {'markers':>8s}")
    for name, (t, c), m, n in rows:
        print(f"{name:48s} {t:8.3f} {c:8.3f} {m / 2**20:9.1f} {n:8d}")
    print(f"ratio stepped field / peer: wall {t_step[0] / t_peer[0]:.1f}x, cpu {t_step[1] / t_peer[1]:.1f}x")
    print(f"process max RSS: {rss:.0f} MiB (tracemalloc peak above: numpy allocations)")
    print(f"target: stepped field <= 2 s on one core: cpu {t_step[1]:.2f} s "
          f"{'met' if t_step[1] <= 2 else 'MISSED'} (wall {t_step[0]:.2f} s on the shared machine); "
          f"<= 1 GiB: {'met' if m_step <= 2**30 and rss <= 1024 else 'MISSED'}")

    print("\nAccuracy of a noiseless, unblurred, undistorted frontal dot (40 positions)")
    ws, wp = centroid_accuracy()
    print(f"  worst intensity-centroid error, microcal renderer: {ws:.5f} px (target 0.002)")
    print(f"  worst intensity-centroid error, cv2.circle LINE_AA: {wp:.5f} px")

    print("\nDistortion bias of ellipse centres, 10 mm / 5.9 mm preset, camera over the origin")
    sel = field.kind == "dot"
    truth = outline_truth(cam, field.xyz[sel], [Shape("circle", 0.8)] * int(sel.sum()))
    vis = [m for m in truth if m["visible"]]
    d = np.array([[m["u"] - m["u_proj"], m["v"] - m["v_proj"]] for m in vis])
    e = np.array([[m["u"] - m["u_ell"], m["v"] - m["v_ell"]] for m in vis])
    n = np.hypot(*d.T)
    print(f"  visible dots: {len(vis)}")
    print(f"  |outline centre - projected centre|: max {n.max():.4f} px, RMS {np.sqrt((n**2).mean()):.4f} px "
          f"(issue clarification: up to 0.06, 0.044 RMS)")
    print(f"  |area centroid - fitted-conic centre| of the outline: max {np.hypot(*e.T).max():.2e} px")

    print("\nNeighbour-angle error before correction (H Sec. 3.2 reports 4.5 deg, 10 mm lens)")
    from scipy.spatial import cKDTree

    def ang_err(uv):
        ins = (uv[:, 0] > 0) & (uv[:, 0] < 2047) & (uv[:, 1] > 0) & (uv[:, 1] < 2047)
        uv = uv[ins]
        d, idx = cKDTree(uv).query(uv, 5)
        errs = []
        for a in range(len(uv)):
            if d[a, 4] > 1.3 * d[a, 1]:
                continue
            v = uv[idx[a, 1:]] - uv[a]
            ang = np.sort(np.arctan2(v[:, 1], v[:, 0]))
            errs.extend(np.abs(np.degrees(np.diff(np.r_[ang, ang[0] + 2 * np.pi])) - 90))
        return float(np.mean(errs))

    X = field.xyz[sel]
    flat = X.copy()
    flat[:, 2] = 0.5
    from microcal.camera.distortion import Distortion

    ideal = cam.with_distortion(Distortion())
    for name in ("10mm-5.9", "16mm-10.1", "25mm-16.2"):
        c = perspective_camera(name)
        print(f"  {name:10s} stepped field {ang_err(c.project(X)):.2f} deg; same field flat "
              f"(distortion only) {ang_err(c.project(flat)):.2f} deg")
    print(f"  10mm-5.9 without distortion (perspective of the steps only): {ang_err(ideal.project(X)):.2f} deg")


def _label(img, text):
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 26), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (80, 220, 255), 1, cv2.LINE_AA)
    return out


def _zoom(img, r, c, size, z):
    h, w = img.shape
    r = int(min(max(r - size // 2, 0), h - size))
    c = int(min(max(c - size // 2, 0), w - size))
    return cv2.resize(img[r:r + size, c:c + size], None, fx=z, fy=z, interpolation=cv2.INTER_NEAREST)


def contact_sheets(out_dir):
    """Write docs/img/sim_*.png from one seeded 10 mm / 5.9 mm bench."""
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = get_preset("10mm-5.9")
    cam = perspective_camera(p, stage_xy_mm=(1.2, -0.8))
    field, glass = stepped_field(), glass_field()
    img, tr = render_target(cam, field, seed=1, artefacts=True)
    half = cv2.resize(img, (768, 768), interpolation=cv2.INTER_AREA)
    crop = _zoom(img, 1024, 1024, 384, 2)
    cv2.imwrite(str(out / "sim_stepped_field.png"),
                np.hstack([_label(half, "stepped field, 10mm-5.9, 2048 px at 3/8"),
                           _label(crop, "centre 384 px at 2x: square, triangle, cross")]))
    gc = glass.xyz.mean(axis=0)
    gimg, _ = render_target(cam, glass, seed=2, artefacts=True, artefact_density=0.3,
                            t_world_target=np.array([-gc[0], -gc[1], 0.5]))
    ghalf = cv2.resize(gimg, (768, 768), interpolation=cv2.INTER_AREA)
    gcrop = _zoom(gimg, 1024 + 80, 1024 + 80, 384, 2)
    cv2.imwrite(str(out / "sim_glass_field.png"),
                np.hstack([_label(ghalf, "glass field (chromium on glass), 3/8"),
                           _label(gcrop, "0.25 / 0.5 mm dots at 2x")]))
    board = chessboard_for(p)
    from microcal.geometry import rodrigues

    tilt = math.atan(p.dof_um / 1000 / (2048 * p.mm_per_px))
    Rb = rodrigues(np.array([0.8 * tilt, 0.3 * tilt, math.radians(6)]))
    hb = np.array([(board.cols - 1) / 2 * board.square_mm, -(board.rows - 1) / 2 * board.square_mm, 0])
    cimg, _ = render_target(cam, board, seed=3, R_world_target=Rb,
                            t_world_target=np.array([1.2, -0.8, 0.5]) - Rb @ hb, artefacts=True)
    chalf = cv2.resize(cimg, (768, 768), interpolation=cv2.INTER_AREA)
    ccrop = _zoom(cimg, 300, 300, 192, 4)
    cv2.imwrite(str(out / "sim_chessboard.png"),
                np.hstack([_label(chalf, f"chessboard {board.cols}x{board.rows} x {board.square_mm:g} mm,"
                                         f" tilt {math.degrees(0.85 * tilt):.1f} deg, 3/8"),
                           _label(ccrop, "corner of the board at 4x (defocus by tilt)")]))
    # artefacts close-up: one of each kind (from a dirtier image, density 3)
    img, tr = render_target(cam, field, seed=4, artefacts=True, artefact_density=3.0)
    tiles = []
    for kind in ("dust", "fibre", "scratch", "reflection", "sensor-dust"):
        uvm = np.array([[m["u"], m["v"]] for m in tr["markers"]])
        cand = [a for a in tr["artefacts"] if a["kind"] == kind
                and 100 < a["u"] < 1948 and 100 < a["v"] < 1948]
        if kind == "sensor-dust":  # it shows where it shades a bright mark
            cand = sorted(cand, key=lambda a: np.hypot(*(uvm - [a["u"], a["v"]]).T).min())[:1]
        if kind == "scratch" and cand:
            a = max(cand, key=lambda a: a["size_px"])
        elif cand:
            a = max(cand, key=lambda a: a["size_px"])
        else:
            continue
        size = 96 if kind != "sensor-dust" else 192
        z = 4 if kind != "sensor-dust" else 2
        t = _zoom(img, a["v"], a["u"], size, z)
        t = cv2.resize(t, (300, 300), interpolation=cv2.INTER_NEAREST)
        if kind == "sensor-dust":  # stretch the contrast of the bright mark
            t = np.clip((t.astype(np.float32) - 120) * 2.5, 0, 255).astype(np.uint8)
        tiles.append(_label(t, f"{kind} ({a['size_px']:.0f} px)"
                            + (", on a mark, contrast x2.5" if kind == "sensor-dust" else "")))
    cv2.imwrite(str(out / "sim_artefacts.png"), np.hstack(tiles))
    # defocus per level: one dot of each height level, 4x, noiseless
    nimg, ntr = render_target(cam, field, seed=1, noise=False, shading=False)
    tiles = []
    xyz = {int(i): x for i, x in zip(field.ids, field.xyz)}
    for z in (0.0, 0.5, 1.0):
        best = None
        for m in ntr["markers"]:
            if m["visible"] and m["kind"] == "dot" and abs(xyz[m["id"]][2] - z) < 1e-9:
                d = math.hypot(m["u"] - 1024, m["v"] - 1024)
                if best is None or d < best[0]:
                    best = (d, m)
        m = best[1]
        t = _zoom(nimg, m["v"], m["u"], 88, 4)
        t = _label(t, f"Z = {z:.1f} mm: blur circle {m['blur_px']:.1f} px")
        tiles.append(t)
    cv2.imwrite(str(out / "sim_defocus.png"), np.hstack(tiles))
    print(f"wrote contact sheets into {out}")


if __name__ == "__main__":
    import sys

    if "--sheets" in sys.argv:
        contact_sheets(sys.argv[sys.argv.index("--sheets") + 1])
    else:
        main()
