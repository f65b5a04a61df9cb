"""Shared helpers of the detection tests (and bench/bench_detect.py): render
a target with the simulator and score a MarkerSet against its truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

# the real photographs of tests/data/real (MICROCAL_REAL_DATA: another folder of the same layout)
REAL = __import__("pathlib").Path(__import__("os").environ.get("MICROCAL_REAL_DATA")
                                  or __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "real")


_CACHE: dict = {}


def render(preset="10mm-5.9", target="stepped-field", seed=0, artefacts=False, noise=True, **kw):
    """(image, truth, target) of ``target`` through the bench camera of ``preset``
    (named targets are cached per process: tests share images)."""
    key = None
    if isinstance(target, str):
        key = (preset, target, seed, artefacts, noise, tuple(sorted((k, str(v)) for k, v in kw.items())))
        if key in _CACHE:
            img, truth, tg = _CACHE[key]
            return img.copy(), truth, tg
    out = _render(preset, target, seed, artefacts, noise, **kw)
    if key is not None:
        if len(_CACHE) > 8:
            _CACHE.clear()
        _CACHE[key] = out
    return out[0].copy(), out[1], out[2]


def _render(preset, target, seed, artefacts, noise, **kw):
    sim = pytest.importorskip("microcal.simulate.scenes")
    from microcal.targets import load_target

    tg = load_target(target) if isinstance(target, str) else target
    cam = sim.perspective_camera(preset, **{k: kw.pop(k) for k in list(kw) if k in ("stage_xy_mm", "image_size", "tilt_rvec_deg", "roll_deg")})
    img, truth = sim.render_target(cam, tg, seed=seed, artefacts=artefacts, noise=noise, optics=preset, **kw)
    return img, truth, tg


def score(ms, truth, tol_px=None):
    """Match detected markers to the visible truth markers.

    Returns a dict: n_visible, found (visible truth markers matched), false
    (detections matching no visible truth marker; markers whose outline lies
    within 0.5 px of the image border either way are ambiguous and excluded
    from both counts, ``n_ambiguous``), wrong_kind (matched with
    another kind), missed (list of truth markers), err (matched dots' uv - truth uv),
    err_ell / err_cen for both estimators.
    """
    W, H = truth.get("image_size", (None, None)) if isinstance(truth.get("image_size"), (list, tuple)) else (None, None)
    if W is None:
        W, H = ms.image_size

    def edge_gap(m):  # distance of the outline to the image's pixel edge (px), dots only
        r = float(np.sqrt(max(m.get("area_px", 0.0), 0.0) / np.pi))
        return min(m["u"] + 0.5, m["v"] + 0.5, W - 0.5 - m["u"], H - 0.5 - m["v"]) - r

    # markers whose outline is within 0.5 px of the border (either side) are ambiguous:
    # their blurred edge is cut; a detection of one is neither found nor false
    amb = [m for m in truth["markers"] if np.isfinite(m.get("u", np.nan)) and abs(edge_gap(m)) < 0.5]
    au = np.array([[m["u"], m["v"]] for m in amb], float).reshape(-1, 2)
    vis = [m for m in truth["markers"] if m.get("visible") and not (np.isfinite(m["u"]) and abs(edge_gap(m)) < 0.5)]
    tu = np.array([[m["u"], m["v"]] for m in vis], float).reshape(-1, 2)
    tk = np.array([m["kind"] for m in vis])
    if tol_px is None:
        tol_px = 0.25 * float(np.median(ms.axes_px[:, 1])) if len(ms) else 1.0
    out = {"n_visible": len(vis), "n_detected": len(ms)}
    if len(ms) == 0 or len(vis) == 0:
        out.update(found=0, false=len(ms), wrong_kind=0, missed=vis, err=np.zeros((0, 2)))
        return out
    d, i = cKDTree(tu).query(ms.uv)
    hit = d < tol_px
    if len(au):
        da, _ = cKDTree(au).query(ms.uv)
        ignore = (da < tol_px) & ~hit
    else:
        ignore = np.zeros(len(ms), bool)
    out["n_ambiguous"] = len(amb)
    # each truth marker matched at most once
    uniq, cnt = np.unique(i[hit], return_counts=True)
    dup = int(np.sum(cnt - 1))
    # detections of markers that are not 'visible' in truth but inside (partly cut) count as false
    out["found"] = int(uniq.size)
    out["false"] = int(np.sum(~hit & ~ignore)) + dup
    out["wrong_kind"] = int(np.sum(ms.kind[hit] != tk[i[hit]]))
    out["missed"] = [vis[j] for j in sorted(set(range(len(vis))) - set(uniq.tolist()))]
    dots = hit & (ms.kind == "dot")
    out["err"] = ms.uv[dots] - tu[i[dots]]
    if ms.uv_ellipse is not None:
        out["err_ell"] = ms.uv_ellipse[dots] - tu[i[dots]]
    if ms.uv_centroid is not None:
        out["err_cen"] = ms.uv_centroid[dots] - tu[i[dots]]
    out["truth_rows"] = i[dots]
    return out


def rms(e):
    e = np.asarray(e, float).reshape(-1, 2)
    e = e[np.isfinite(e).all(axis=1)]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")


def rms_axis(e):
    """RMS per axis (the CRB is per axis)."""
    e = np.asarray(e, float).reshape(-1, 2)
    e = e[np.isfinite(e).all(axis=1)]
    return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")
