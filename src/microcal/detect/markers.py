"""Marker detection for H's 3D stepped field and 2D glass field (H Sec. 2.4,
Fig. 4): scale space, property filter, special markers (square, triangle,
cross), the k-nearest-neighbour geometric filter (H Eqs. 7-14), size classes,
sub-pixel centres, and the :class:`MarkerSet` every later stage reads.

Pixels in, markers out; nothing here knows a camera model.  Coordinates
follow docs/conventions.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from microcal.errors import DetectionError
from microcal.targets import load_target
from microcal.targets.layout import cached_layout

from microcal.detect import preprocess as pp
from microcal.detect.centres import SubpixelResult, refine_markers
from microcal.detect.grid import detect_dot_grid, estimate_dot_diameter_px
from microcal.detect.markerset import CENTRE_NOTE, MarkerSet, _finish
from microcal.detect.regions import Regions, property_filter, region_properties
from microcal.detect.specials import classify_generic

__all__ = ["MarkerSet", "CENTRE_NOTE"]


def _take_sub(sub, m):
    return SubpixelResult(*(getattr(sub, f)[m] for f in (
        "uv_ellipse", "uv_centroid", "axes_px", "angle_deg", "fit_rms_px", "contrast", "n_edge")))


# =========================================================================== detection

__all__ += [
    "detect_markers", "find_square", "find_triangle_and_cross", "triangle_orientation", "knn_filter",
    "lattice_model", "size_classes", "shape_descriptors",
]

DEFAULTS = {
    "polarity": None,          # None: the target's
    "method": "ellipse",       # default centre estimator (measured more accurate, docs/detection.md)
    "n_scales": 5,
    "start_scale": None,       # None: the first level where dots are <= 24 px (>= 12 px), then coarser, then finer
    "k_neighbours": 8,         # kNN filter (H Eqs. 9-14); H uses 5 (2D) and 30-40 (3D)
    "angle_tol_deg": 10.0,     # H: +-10 deg
    "ratio_tol": 0.2,          # H: +-0.2
    "min_pairs": 2,            # H: at least two pairs of neighbour vectors at the model angle
    "grow": True,              # then grow to the edges of the view (markers.knn_filter)
    "min_markers": None,       # too few -> next scale; default 30 (3D, H Sec. 4) / 12 (2D), at most half the view's
    "max_eccentricity": 0.9,
    "min_area_px": 10.0,
    "blur_px": 1.5,
    "refine_scale": 0,         # scale-space level of the sub-pixel fit (0 = full resolution, most accurate);
                               # None: coarsest level with dots >= refine_min_px (faster, see docs/detection.md)
    "refine_min_px": 32.0,
    "reflection_px": None,     # opening element of the mask; default ~ dot diameter / 6
    "use_rel_v": False,        # check H Eq. 10's Rel_v (min/max norm of the k vectors): measured no gain (bench 5)
}


def _target(target):
    if isinstance(target, str) or hasattr(target, "__fspath__"):
        return load_target(target)
    return target


# --------------------------------------------------------------------------- shapes
def shape_descriptors(labels: np.ndarray, reg: Regions, rows) -> dict:
    """Solidity, ellipse fill and minimum-rectangle fill of regions ``rows``.

    ``solidity`` = area / convex hull area (cross ~0.65, others ~1);
    ``ellipse_fill`` = area / (pi/4 major minor) of the moment ellipse
    (disc 1, square 0.95, triangle 0.83, cross 0.73);
    ``rect_fill`` = area / minimum-area rectangle (square ~1, disc 0.79).
    """
    sol, ef, rf = [], [], []
    for r in rows:
        u0, v0, w, h = reg.bbox[r]
        crop = (labels[v0:v0 + h, u0:u0 + w] == reg.label[r]).astype(np.uint8)
        cs, _ = cv2.findContours(crop, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not cs:
            sol.append(np.nan); ef.append(np.nan); rf.append(np.nan)
            continue
        c = max(cs, key=len)
        hull = cv2.convexHull(c)
        # contour areas are of pixel-centre polygons: add half a pixel around
        per = cv2.arcLength(hull, True)
        ha = cv2.contourArea(hull) + 0.5 * per + 1.0
        (_, _), (rw, rh), _ = cv2.minAreaRect(c)
        ra = (rw + 1.0) * (rh + 1.0)
        a = reg.area[r]
        sol.append(a / ha if ha > 0 else np.nan)
        rf.append(a / ra if ra > 0 else np.nan)
        ef.append(a / (np.pi / 4 * reg.major[r] * reg.minor[r]) if reg.minor[r] > 0 else np.nan)
    return {"solidity": np.array(sol), "ellipse_fill": np.array(ef), "rect_fill": np.array(rf)}


# --------------------------------------------------------------------------- lattice model
_MODEL_CACHE: dict = {}


def _cached_model(xy_mm: np.ndarray, k: int) -> dict:
    key = (xy_mm.shape, hash(np.ascontiguousarray(xy_mm[:, :2]).tobytes()), int(k))
    if key not in _MODEL_CACHE:
        if len(_MODEL_CACHE) > 64:
            _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = lattice_model(xy_mm, k)
    return _MODEL_CACHE[key]


def lattice_model(xy_mm: np.ndarray, k: int = 8) -> dict:
    """Neighbour geometry of a marker layout, the reference of the kNN filter.

    From the markers' (X, Y) in mm: the nearest-neighbour distance ``d_nn``,
    the angles between first-shell neighbour vectors (the "90 degrees" of H
    Eq. 13/14, 60 for hexagonal grids), and H Eq. 10's ``Rel_v`` (min/max
    norm of the k neighbour vectors) of an interior marker.
    """
    xy = np.asarray(xy_mm, float)[:, :2]
    n = xy.shape[0]
    kk = min(k, n - 1)
    tree = cKDTree(xy)
    d, idx = tree.query(xy, k=kk + 1)
    d, idx = d[:, 1:], idx[:, 1:]
    d_nn = float(np.median(d[:, 0]))
    # interior markers: those whose k-th neighbour is no further than the median
    inner = d[:, -1] <= np.median(d[:, -1]) + 1e-9
    shell = d <= 1.05 * d_nn
    angles = set()
    for i in np.nonzero(inner)[0][:: max(1, int(inner.sum()) // 40)]:
        vs = xy[idx[i][shell[i]]] - xy[i]
        for a in range(len(vs)):
            for b in range(a + 1, len(vs)):
                cosv = np.dot(vs[a], vs[b]) / (np.linalg.norm(vs[a]) * np.linalg.norm(vs[b]))
                ang = float(np.degrees(np.arccos(np.clip(cosv, -1, 1))))
                if ang < 170:
                    angles.add(round(ang))
    rel_v = float(np.median(d[inner, 0] / d[inner, -1]))
    return {"d_nn_mm": d_nn, "angles_deg": sorted(angles), "rel_v": rel_v, "k": kk}


def knn_filter(
    uv: np.ndarray,
    model: dict,
    k: int = 8,
    unit_px: float | None = None,
    angle_tol_deg: float = 10.0,
    ratio_tol: float = 0.2,
    min_pairs: int = 2,
    use_rel_v: bool = False,
    candidates: np.ndarray | None = None,
    grow: bool = True,
    seeds: np.ndarray | None = None,
) -> np.ndarray:
    """The k-nearest-neighbour geometric filter of H Eqs. 9-14, from a layout model.

    For each point the vectors ``v_i`` to its ``k`` nearest neighbours
    (scipy cKDTree) are formed; it is a marker if at least ``min_pairs``
    pairs ``(v_i, v_j)`` of first-shell vectors make one of the model's
    angles within ``angle_tol_deg`` (H Eq. 9, 13, 14: 90 +- 10 degrees) with
    a norm ratio ``min/max`` within ``ratio_tol`` of 1 (H Eq. 10/13:
    0.8..1.2).  The first shell are the vectors whose norm is within
    ``1 +- ratio_tol`` of ``unit_px`` (= ``d_nn`` in px: H's Rel_o, Eq. 12,
    relative to the field direction vector found at the square) or, without
    ``unit_px``, of the point's shortest vector (a closer artefact does not
    veto a marker: only first-shell vectors enter the angle test).  With ``use_rel_v`` H Eq.
    10's ``Rel_v = min |v_i| / max |v_i|`` over all ``k`` vectors must also
    be within ``ratio_tol`` of the model's.

    Parameters
    ----------
    uv : (N, 2) all candidate centres (artefacts included)
    model : dict from :func:`lattice_model`
    candidates : (N,) bool, optional
        Points to test (default all); all points serve as neighbours.
    grow : bool
        Then accept, repeatedly, candidates at the edge of the view that
        have one accepted first-shell neighbour whose own accepted
        first-shell vectors make a model angle (or 180 deg) with theirs
        (H's "two pairs" cannot hold where the view cuts the lattice).
    seeds : (N,) bool, optional
        Points accepted a priori as growth seeds (the special markers, which
        take lattice places); they are not returned as accepted unless they
        are also candidates.

    Returns
    -------
    (N,) bool
    """
    n = uv.shape[0]
    ok = np.zeros(n, bool)
    if n < 3:
        return ok
    kk = min(k, n - 1)
    d, idx = cKDTree(uv).query(uv, k=kk + 1)
    d, idx = d[:, 1:], idx[:, 1:]
    angs = np.asarray(model["angles_deg"], float)
    test = np.arange(n) if candidates is None else np.nonzero(candidates)[0]
    # all tested points at once: first-shell vectors (n_t, k, 2), their pairwise angles and norm ratios
    dt = d[test]
    ref = np.full(len(test), float(unit_px)) if unit_px is not None else dt[:, 0]
    sh = np.abs(dt / ref[:, None] - 1.0) <= ratio_tol
    if use_rel_v:
        sh &= (np.abs(dt[:, 0] / dt[:, -1] - model["rel_v"]) <= ratio_tol)[:, None]  # H Rel_v (Eq. 10)
    sel = sh.sum(axis=1) >= 2
    ti, shi = test[sel], sh[sel]
    if ti.size:
        V = uv[idx[ti]] - uv[ti][:, None, :]
        nv = np.linalg.norm(V, axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            cosm = np.einsum("nid,njd->nij", V, V) / (nv[:, :, None] * nv[:, None, :])
            A = np.degrees(np.arccos(np.clip(cosm, -1.0, 1.0)))
            R = np.minimum(nv[:, :, None], nv[:, None, :]) / np.maximum(nv[:, :, None], nv[:, None, :])
        iu = np.triu_indices(kk, 1)
        a, r = A[:, iu[0], iu[1]], R[:, iu[0], iu[1]]
        both = shi[:, iu[0]] & shi[:, iu[1]]
        good = (np.min(np.abs(a[:, :, None] - angs[None, None, :]), axis=2) <= angle_tol_deg) & (r >= 1.0 - ratio_tol) & both
        ok[ti[good.sum(axis=1) >= min_pairs]] = True
    if grow:
        if seeds is not None:
            ok = ok | seeds
        ok = _grow(uv, ok, d, idx, angs, unit_px, angle_tol_deg, ratio_tol, test)
        if seeds is not None:
            ok &= ~seeds | (candidates if candidates is not None else True)
    return ok


def _grow(uv, ok, d, idx, angs, unit_px, angle_tol_deg, ratio_tol, test):
    """Accept markers at the edge of the field of view: a candidate whose
    first-shell vector ``w`` from an accepted marker ``a`` makes a model
    angle (or 180 degrees) with one of ``a``'s first-shell vectors (to
    accepted or candidate dots).

    Tolerances are 1.5 x H's (+-15 deg, +-0.3): in the corners of a short
    focal length view the parallax of the 0.5 mm steps (r dZ / D, up to
    ~25 % of the neighbour distance) and the distortion bend the lattice
    more than H's +-10 deg / +-0.2 allow; size and shape gates still apply.
    """
    cand = np.zeros(ok.shape, bool)
    cand[test] = True
    angs2 = np.concatenate([angs, [180.0]])
    for _ in range(20):
        changed = False
        for i in np.nonzero(cand & ~ok)[0]:
            for q in range(idx.shape[1]):
                a = idx[i, q]
                if not ok[a]:
                    continue
                # a's accepted first-shell vectors, the local reference (magnification and
                # distortion vary over the view: the global unit is only a loose gate here)
                g = unit_px if unit_px is not None else d[a, 0]
                sh = (ok[idx[a]] | cand[idx[a]]) & (np.abs(d[a] / g - 1.0) <= 1.75 * ratio_tol) & (idx[a] != i)
                if not sh.any():
                    continue
                ref = float(np.median(d[a][sh]))
                if abs(d[i, q] / ref - 1.0) > 1.5 * ratio_tol:
                    continue
                w = uv[i] - uv[a]
                V = uv[idx[a][sh]] - uv[a]
                c = V @ w / (np.linalg.norm(V, axis=1) * np.linalg.norm(w))
                A = np.degrees(np.arccos(np.clip(c, -1, 1)))
                nr = np.linalg.norm(V, axis=1) / np.linalg.norm(w)
                r = np.minimum(nr, 1 / nr)
                if np.any((np.min(np.abs(A[:, None] - angs2[None, :]), axis=1) <= 1.5 * angle_tol_deg)
                          & (r >= 1 - 1.5 * ratio_tol)):
                    ok[i] = True
                    changed = True
                    break
        if not changed:
            break
    return ok


# --------------------------------------------------------------------------- special markers
def find_square(uv, reg: Regions, shapes: dict, dot_area: float, target, px_hint=None):
    """The square marker: the largest region passing H Eq. 8 (and a square shape).

    H Eq. 8: with N1, N2 two nearest markers on opposite sides
    (``|v_s| / |v_l| < 0.1``), ``r_a(R) < 3 r_a(N)`` and ``|v_l|, |v_r| <
    1.5 r_a(R)`` (scaled by our layout's pitch / square size).  The
    neighbour pair is searched among the 6 nearest regions (the built-in
    field has four at equal distance: two dots on the square's line and the
    triangle and cross).  Returns ``(row, n1, n2)`` or ``None``.
    """
    lay = target.layout
    sq_mm = float(lay.get("square_mm") or 0)
    pitch = float(lay.get("pitch_mm", 2.5))
    dot_mm = float(lay.get("dot_diameter_mm", np.median(target.diameter[target.kind == "dot"])))
    exp_ratio = sq_mm**2 / (np.pi / 4 * dot_mm**2)
    ra_mm = 4.0 * np.sqrt(sq_mm**2 / 12.0)  # major axis of the square's moment ellipse
    n = len(reg)
    if n < 3:
        return None
    tree = cKDTree(uv)
    order = np.argsort(-reg.area)
    for r in order:
        a = reg.area[r]
        if a < 0.45 * exp_ratio * dot_area:
            break
        if a > 2.2 * exp_ratio * dot_area:
            continue
        if not (shapes["solidity"][r] > 0.88 and shapes["rect_fill"][r] > 0.8):
            continue
        ra = reg.major[r]
        d, nb = tree.query(uv[r], k=min(7, n))
        d, nb = d[1:], nb[1:]
        exp_v = pitch / ra_mm * ra
        best = None
        for x in range(len(nb)):
            for y in range(x + 1, len(nb)):
                vl = uv[r] - uv[nb[x]]
                vr = uv[r] - uv[nb[y]]
                nl, nr = np.linalg.norm(vl), np.linalg.norm(vr)
                vs = np.linalg.norm(vl + vr)
                if not (vs / nl < 0.1 and vs / nr < 0.1):
                    continue
                if not (ra < 3 * reg.major[nb[x]] and ra < 3 * reg.major[nb[y]]):
                    continue
                if not (abs(nl / exp_v - 1) < 0.3 and abs(nr / exp_v - 1) < 0.3):
                    continue
                # the pair should be dots (similar size, round)
                if not all(0.4 < reg.area[q] / dot_area < 2.5 and shapes["ellipse_fill"][q] > 0.9 for q in (nb[x], nb[y])):
                    continue
                score = vs / nl
                if best is None or score < best[0]:
                    best = (score, int(nb[x]), int(nb[y]))
        if best is not None:
            return int(r), best[1], best[2]
    return None


def triangle_orientation(labels, reg: Regions, row: int, line_dir: np.ndarray) -> np.ndarray:
    """Unit vector from the triangle's base towards its apex (H Fig. 3e).

    ``reg`` are the regions of the scale ``labels`` belongs to.  The
    triangle's pixels are rotated into the field frame (u along
    ``line_dir``); the bounding box there gives the centres of its four edges
    and the distances ``d1..d4`` from the triangle's centroid; the smallest
    distance marks the base, the apex is opposite.
    """
    u0, v0, w, h = reg.bbox[row]
    crop = labels[v0:v0 + h, u0:u0 + w] == reg.label[row]
    rr, cc = np.nonzero(crop)
    p = np.stack([cc + u0, rr + v0], axis=1).astype(float)
    c = p.mean(axis=0)
    e1 = line_dir / np.linalg.norm(line_dir)
    e2 = np.array([-e1[1], e1[0]])
    q = (p - c) @ np.stack([e1, e2], axis=1)
    lo, hi = q.min(axis=0) - 0.5, q.max(axis=0) + 0.5
    mid = 0.5 * (lo + hi)
    # edge centres: (lo0, mid1), (hi0, mid1), (mid0, lo1), (mid0, hi1); centroid at 0
    cands = [np.array([lo[0], mid[1]]), np.array([hi[0], mid[1]]), np.array([mid[0], lo[1]]), np.array([mid[0], hi[1]])]
    dists = [np.linalg.norm(x) for x in cands]
    base = cands[int(np.argmin(dists))]
    up_local = -base / np.linalg.norm(base)
    up = up_local[0] * e1 + up_local[1] * e2
    return up / np.linalg.norm(up)


def find_triangle_and_cross(uv, reg, shapes, labels, sq, line_dir, px_per_mm, target, dot_area, reg_labels=None):
    """Locate the triangle and the cross where the layout puts them relative to the square.

    The triangle is the region, of the shape of a triangle (solidity > 0.85,
    moment-ellipse fill < 0.93) and larger than the dots, nearest the place
    the layout predicts on either side of the square's line (H: the second
    largest region passing Eq. 8); its orientation (``up``, from d1..d4)
    decides which side is +Y.  The cross is the non-convex region
    (solidity < 0.82) at its predicted place.  Returns ``(tri_row, cross_row,
    up)``; rows are ``None`` when absent.
    """
    kinds = target.kind
    xyz = target.xyz
    sq_xy = xyz[kinds == "square"][0, :2]
    e1 = line_dir / np.linalg.norm(line_dir)
    e2 = np.array([-e1[1], e1[0]])  # image direction of +Y if not mirrored... sign resolved below
    tree = cKDTree(uv)

    def near(pred, tol):
        d, j = tree.query(pred, k=min(3, len(uv)))
        return [int(jj) for dd, jj in zip(np.atleast_1d(d), np.atleast_1d(j)) if dd < tol]

    tol = 0.35 * float(target.layout.get("pitch_mm", 2.5)) * px_per_mm
    tri_row = cross_row = None
    up = None
    res = {}
    for name in ("triangle", "cross"):
        if not np.any(kinds == name):
            continue
        off = xyz[kinds == name][0, :2] - sq_xy  # mm, (X, Y)
        for sign in (1.0, -1.0):
            # +Y maps to sign * e2 (up), +X to -sign... X = rot(up) -> for sign=+1, X = e1
            upv = sign * e2
            xv = np.array([-upv[1], upv[0]])
            pred = uv[sq] + px_per_mm * (off[0] * xv + off[1] * upv)
            for j in near(pred, tol):
                if j == sq:
                    continue
                s_ok = shapes["solidity"][j]
                a_ok = reg.area[j] / dot_area
                if name == "triangle" and s_ok > 0.85 and shapes["ellipse_fill"][j] < 0.93 and a_ok > 1.1:
                    res.setdefault(name, []).append((j, sign))
                if name == "cross" and s_ok < 0.82 and a_ok > 0.8:
                    res.setdefault(name, []).append((j, sign))
    if "triangle" in res:
        # orientation from d1..d4 picks the sign
        for j, sign in res["triangle"]:
            u = triangle_orientation(labels, reg_labels if reg_labels is not None else reg, j, e1)
            if np.dot(u, sign * e2) > 0.7:
                tri_row, up = j, sign * e2
                break
        if tri_row is None:
            j, sign = res["triangle"][0]
            tri_row, up = j, triangle_orientation(labels, reg_labels if reg_labels is not None else reg, j, e1)
    if "cross" in res:
        for j, sign in res["cross"]:
            if up is None or np.dot(sign * e2, up) > 0:
                cross_row = j
                if up is None:
                    up = sign * e2
                break
    if up is not None:
        up = up / np.linalg.norm(up)
    return tri_row, cross_row, up


def size_classes(area: np.ndarray, class_diameters: np.ndarray, tol_log: float = 0.45):
    """Assign regions to the target's size classes by area (glass field).

    Finds the scale ``s`` (px^2 per mm^2) at which most areas match
    ``s * pi/4 d_c^2`` within ``exp(+-tol_log)``, then gives each region the
    class it matches (-1 = none).
    """
    la = np.log(np.maximum(area, 1e-9))
    ref = np.log(np.pi / 4 * np.asarray(class_diameters, float) ** 2)
    cand = (la[:, None] - ref[None, :]).ravel()
    best, best_n = None, -1
    for s in cand:
        n = int(np.sum(np.min(np.abs(la[:, None] - (ref[None, :] + s)), axis=1) < tol_log))
        if n > best_n:
            best, best_n = s, n
    dd = np.abs(la[:, None] - (ref[None, :] + best))
    cls = np.argmin(dd, axis=1)
    cls[np.min(dd, axis=1) >= tol_log] = -1
    # refine scale with the matched members and redo
    m = cls >= 0
    if m.any():
        best = float(np.median(la[m] - ref[cls[m]]))
        dd = np.abs(la[:, None] - (ref[None, :] + best))
        cls = np.argmin(dd, axis=1)
        cls[np.min(dd, axis=1) >= tol_log] = -1
    return cls, float(np.exp(best))


# --------------------------------------------------------------------------- per scale
def _candidates(level_img, scale, dot_px_est, opts, full_shape):
    """Regions of one scale-space level, in full-resolution coordinates."""
    f = 2**scale
    d_s = dot_px_est / f if dot_px_est else None
    flat, _ = pp.shading_correction(level_img, (d_s * opts["_max_marker_ratio"]) if d_s else None)
    mask, thr = pp.otsu_mask(flat, sample=2 if flat.size > 1e6 else 1)
    rp = opts["reflection_px"]
    if rp is None:
        rp = int(np.clip(round(d_s / 6.0), 1, 5)) if d_s else 3
    mask = pp.remove_small_reflections(mask, rp)
    reg = region_properties(mask, flat, min_area_px=opts["min_area_px"])
    keep = property_filter(reg, min_area_px=opts["min_area_px"], max_eccentricity=1.0, drop_border=False)
    reg = reg.take(np.nonzero(keep)[0])
    labels = reg.labels
    # to full resolution
    full = Regions(
        label=reg.label, area=reg.area * f * f, centroid=reg.centroid * f, weighted_centroid=reg.weighted_centroid * f,
        bbox=np.stack([reg.bbox[:, 0] * f - f // 2, reg.bbox[:, 1] * f - f // 2, reg.bbox[:, 2] * f, reg.bbox[:, 3] * f], axis=1)
        if len(reg) else reg.bbox,
        major=reg.major * f, minor=reg.minor * f, angle_deg=reg.angle_deg, eccentricity=reg.eccentricity,
        mean_intensity=reg.mean_intensity, touches_border=reg.touches_border, labels=None,
    )
    return full, reg, labels, flat


def _estimate_dot_px(img_bright, target):
    """Typical dot diameter (px) of the image (mode of blob sizes)."""
    try:
        return estimate_dot_diameter_px(img_bright, max_eccentricity=0.9)
    except DetectionError:
        return None


def _stepped_on_scale(full, reg_s, labels, scale, target, opts, model):
    """Classify the regions of one scale (stepped field). Returns dict or raises _Fail."""
    n = len(full)
    if n < 3:
        raise _Fail(f"only {n} regions after the property filter")
    shapes = shape_descriptors(labels, reg_s, range(len(reg_s)))
    uv = full.centroid
    roundish = (shapes["ellipse_fill"] > 0.88) & (full.eccentricity < opts["max_eccentricity"])
    dot_area = float(np.median(full.area[roundish])) if roundish.any() else float(np.median(full.area))
    has_sq = bool(np.any(target.kind == "square"))
    out = {"uv": uv, "kind": np.full(n, "", dtype="<U8"), "line_dir": None, "up": None, "px_per_mm": None}
    unit_px = None
    if has_sq:
        sq = find_square(uv, full, shapes, dot_area, target)
        if sq is None:
            n_round = int(roundish.sum())
            if n_round >= 20 and np.mean(np.abs(full.area[roundish] / dot_area - 1.0) < 0.5) > 0.8:
                raise _Fail(f"{_WRONG_TARGET} {n_round} round dots of one size but no square marker "
                            "passing H Eq. 8")
            raise _Fail("no square marker passing H Eq. 8")
        r, n1, n2 = sq
        out["kind"][r] = "square"
        v = uv[n2] - uv[n1]
        if v[0] < 0 or (v[0] == 0 and v[1] < 0):
            v = -v
        line_dir = v / np.linalg.norm(v)
        pitch = float(target.layout.get("pitch_mm", 2.5))
        px_per_mm = 0.5 * np.linalg.norm(uv[n2] - uv[n1]) / pitch
        out["px_per_mm"] = px_per_mm
        unit_px = model["d_nn_mm"] * px_per_mm
        tri, cro, up = find_triangle_and_cross(uv, full, shapes, labels, r, line_dir, px_per_mm, target, dot_area, reg_s)
        if np.any(target.kind == "triangle") and tri is None:
            raise _Fail("square found but no triangle where the layout puts it")
        if tri is not None:
            out["kind"][tri] = "triangle"
        if np.any(target.kind == "cross") and cro is not None:
            out["kind"][cro] = "cross"
        if up is not None:
            out["up"] = up
            out["line_dir"] = np.array([-up[1], up[0]])
        else:
            out["line_dir"] = line_dir
    dotlike = (
        (full.area > 0.35 * dot_area) & (full.area < 2.8 * dot_area) & (shapes["ellipse_fill"] > 0.85)
        & (full.eccentricity < opts["max_eccentricity"]) & (out["kind"] == "") & _not_cut(full, shapes, dot_area, scale)
    )
    ok = knn_filter(
        uv, model, k=opts["k_neighbours"], unit_px=unit_px, angle_tol_deg=opts["angle_tol_deg"],
        ratio_tol=opts["ratio_tol"], min_pairs=opts["min_pairs"], use_rel_v=opts["_use_rel_v"],
        candidates=dotlike, seeds=out["kind"] != "", grow=opts["grow"],
    )
    out["kind"][ok] = "dot"
    return out


def _glass_on_scale(full, reg_s, labels, scale, target, opts, model_by_class):
    n = len(full)
    if n < 3:
        raise _Fail(f"only {n} regions after the property filter")
    shapes = shape_descriptors(labels, reg_s, range(len(reg_s)))
    uv = full.centroid
    classes = np.asarray(target.classes)
    ucls = np.unique(classes)
    diam = np.array([np.median(target.diameter[classes == c]) for c in ucls])
    roundish = (shapes["ellipse_fill"] > 0.85) & (full.eccentricity < opts["max_eccentricity"])
    cls, s = size_classes(full.area, diam)
    if scale == 0:
        roundish &= ~full.touches_border
    else:  # a box touching the border at a coarse scale may still be inside at full resolution
        roundish &= ~full.touches_border | (shapes["ellipse_fill"] > 0.9)
    cls[~roundish] = -1
    px_per_mm = float(np.sqrt(s))
    kind = np.full(n, "", dtype="<U8")
    size_class = np.full(n, -1, int)
    for ci, c in enumerate(ucls):
        m = cls == ci
        if m.sum() < 3:
            continue
        sel = np.nonzero(m)[0]
        mod = model_by_class[int(c)]
        ok = knn_filter(
            uv[sel], mod, k=opts["k_neighbours"], unit_px=mod["d_nn_mm"] * px_per_mm,
            angle_tol_deg=opts["angle_tol_deg"], ratio_tol=opts["ratio_tol"], min_pairs=opts["min_pairs"],
            use_rel_v=False, grow=opts["grow"],
        )
        if not ok.any() and len(sel) >= 3:
            # a class seen only as one line at the edge of the view: no 90 degree pair exists;
            # accept straight runs at the class's pitch (180 deg pairs, norms +-0.2 of d_nn)
            line_mod = dict(mod, angles_deg=[180.0])
            ok = knn_filter(
                uv[sel], line_mod, k=opts["k_neighbours"], unit_px=mod["d_nn_mm"] * px_per_mm,
                angle_tol_deg=opts["angle_tol_deg"], ratio_tol=opts["ratio_tol"], min_pairs=1,
                use_rel_v=False, grow=opts["grow"],
            )
        kind[sel[ok]] = "dot"
        size_class[sel[ok]] = int(c)
    counts = [int(np.sum(size_class == c)) for c in ucls]
    if sum(1 for x in counts if x >= 4) < min(2, len(ucls)):
        raise _Fail(f"dots per size class {counts}: the glass field needs at least 4 in two classes")
    return {"uv": uv, "kind": kind, "size_class": size_class, "line_dir": None, "up": None, "px_per_mm": px_per_mm,
            "class_counts": counts}


def _not_cut(full, shapes, dot_area, scale):
    """H's border rule: drop regions whose box touches the image border.  On a
    coarse scale a box can touch while the marker is inside at full
    resolution: keep those that look whole there (the full-resolution ellipse
    is checked against the border after the sub-pixel fit)."""
    if scale == 0:
        return ~full.touches_border
    whole = (shapes["ellipse_fill"] > 0.9) & (full.area > 0.75 * dot_area)
    return ~full.touches_border | whole


def _inside_image(uv, axes, angle_deg, image_shape, margin_px: float = 0.3):
    """True where the ellipse (centre, full axes, angle) lies inside the image's pixel
    edges by ``margin_px`` (the half-contrast outline is ~0.1-0.2 px smaller than the
    geometric one under blur)."""
    a = 0.5 * axes[:, 0]
    b = 0.5 * axes[:, 1]
    t = np.radians(angle_deg)
    hu = np.sqrt((a * np.cos(t)) ** 2 + (b * np.sin(t)) ** 2)
    hv = np.sqrt((a * np.sin(t)) ** 2 + (b * np.cos(t)) ** 2)
    h, w = image_shape
    with np.errstate(invalid="ignore"):
        lo = -0.5 + margin_px
        return (uv[:, 0] - hu >= lo) & (uv[:, 0] + hu <= w - 1 - lo) & (uv[:, 1] - hv >= lo) & (uv[:, 1] + hv <= h - 1 - lo)


def _default_min_markers(target, px_per_mm, shape, is_glass):
    """H Sec. 4: "at least 30 markers" (3D field; 12 for the glass field), but
    no more than half of what the view can hold at the measured scale (small
    sensor crops, large magnification), and at least 8."""
    base = 12 if is_glass else 30
    if not px_per_mm:
        return base
    xy = np.asarray(target.xyz)[:, :2]
    ext = np.ptp(xy, axis=0) * px_per_mm  # field extent in px
    area = min(shape[1], ext[0]) * min(shape[0], ext[1])
    density = len(xy) / max(float(np.prod(np.ptp(xy, axis=0))), 1e-9) / px_per_mm**2
    return int(max(8, min(base, 0.5 * density * area)))


_WRONG_TARGET = "target mismatch:"


def _lattice_instead(img) -> list[str]:
    """``[reason]`` when the image holds a plain lattice of >= 50 dots (a
    circle grid, say) though the field's markers were not found, else []."""
    try:
        n = len(detect_dot_grid(img).uv)
    except DetectionError:
        return []
    return [f"{_WRONG_TARGET} a lattice of {n} dots that the target's markers do not fit"] if n >= 50 else []


class _Fail(Exception):
    pass


#: which rule found each marker on H's fields (the markers JSON's "rule" key)
_H_RULES = {"square": "H Eq. 8", "triangle": "H Fig. 3e", "cross": "H layout", "dot": "H Eqs. 9-14"}
_H_RULES_GLASS = {"dot": "H Eqs. 9-14"}


def detect_markers(image, target="stepped-field", path: str | None = None, **options) -> MarkerSet:
    """Detect the markers of a dot field in one image (H Sec. 2.4, Fig. 4).

    Steps: validation, polarity (markers made bright), scale space of up to
    five levels (Gaussian + down-sampling by two); on each level from
    ``start_scale``: shading correction, Otsu threshold, small-reflection
    removal, regions and the property filter; then, for a stepped field, the
    square (H Eq. 8), triangle (orientation from d1..d4) and cross, and the
    kNN geometric filter (H Eqs. 9-14) with the layout's own neighbour
    geometry; for the glass field the three size classes each filtered
    alone; for a circle grid :func:`microcal.detect.grid.detect_dot_grid`.
    If no square, or fewer than ``min_markers`` markers, are found on a
    level, the next level is tried.  Sub-pixel centres are computed at full
    resolution (:func:`microcal.detect.centres.refine_markers`).

    Parameters
    ----------
    image : (M, N) ndarray
        Grey image, uint8/uint16/float.
    target : DotTarget or str
        A target or a built-in name / target file (``microcal.targets.load_target``).
    path : str, optional
        Image path, for messages and the result.
    **options
        See ``microcal.detect.markers.DEFAULTS``.

    Returns
    -------
    MarkerSet

    Raises
    ------
    DetectionError
        ``"poor image quality: ..."`` with the reason of every scale's failure.
    """
    t_start = time.perf_counter()
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise DetectionError(f"unknown detect_markers option(s): {sorted(unknown)}")
    opts = dict(DEFAULTS)
    opts.update(options)
    target = _target(target)
    gen = (getattr(target, "layout", {}) or {}).get("generator", getattr(target, "name", ""))
    if gen == "circle-grid" or getattr(target, "name", "") == "circle-grid":
        lay = target.layout
        return detect_dot_grid(
            image, rows=lay.get("rows"), cols=lay.get("cols"), hexagonal=bool(lay.get("hexagonal")),
            polarity=opts["polarity"] or "auto", method=opts["method"], path=path,
        )
    if not hasattr(target, "kind"):
        raise DetectionError(f"detect_markers: target {getattr(target, 'name', target)!r} is not a dot target "
                             "(chessboards go to the Zhang baseline's corner detector)")
    job = _DetectJob.start(image, target, gen, path, opts)
    t_pre = time.perf_counter()
    timings = {"validate_s": t_pre - t_start}
    found, reasons = _search_scales(job, timings)
    if found is None:
        raise _no_markers_error(job, reasons)
    s, full, res, _ = found
    t1 = time.perf_counter()
    sel = np.nonzero(res["kind"] != "")[0]
    regs = full.take(sel)
    t2 = time.perf_counter()
    rs, sub = _refine_at_scale(job, regs, s)
    t3 = time.perf_counter()
    ms = _finish(regs, sub, opts["method"], s, {}, path, job.img.shape, kind=res["kind"][sel])
    ms, sub, regs, sel, n_bad_fit = _drop_unclean(job, ms, sub, regs, res["kind"][sel] == "dot", sel)
    _annotate(job, ms, sub, regs, res, sel, rs, reasons, n_bad_fit)
    timings.update({"classify_s": t1 - t_pre, "subpixel_s": t3 - t2,
                    "total_s": time.perf_counter() - t_start})
    ms.timings_s = timings
    return ms


@dataclass
class _DetectJob:
    """One image's detection: the image, the target facts and the scale space."""

    target: Any
    name: str
    opts: dict
    generic: bool
    lay: Any
    img: np.ndarray
    bright: np.ndarray
    polarity: str
    is_glass: bool
    models: Any
    dot_px: float | None
    pyr: list

    @classmethod
    def start(cls, image, target, gen, path, opts) -> "_DetectJob":
        """Validation, polarity, the marker models and the dot-size estimate."""
        name = path or "image"
        generic = gen not in ("stepped-field", "glass-field")
        lay = cached_layout(target) if generic else None
        raw = None if image is None else np.asarray(image)
        img = pp.as_grey_float(raw, name)
        fs = pp.full_scale(raw.dtype) if raw.dtype.kind in "ui" else max(1.0, float(img.max()))
        pp.check_image_quality(img, fs, name)
        polarity = opts["polarity"] or getattr(target, "polarity", "bright")
        bright = pp.to_bright_on_dark(img, polarity)
        is_glass = not generic and (gen == "glass-field" or (len(np.unique(target.classes)) > 1
                                                             and not np.any(target.kind == "square")))
        kinds = np.asarray(target.kind)
        dotsel = kinds == "dot"
        opts["_max_marker_ratio"] = 2.5 * float(np.max(target.diameter)) / float(np.min(target.diameter[dotsel]))
        k = int(opts["k_neighbours"])
        opts["_use_rel_v"] = (k <= 8) if opts["use_rel_v"] is None else bool(opts["use_rel_v"])
        if generic:
            models = None
        elif is_glass:
            models = {int(c): _cached_model(target.xyz[target.classes == c], k) for c in np.unique(target.classes)}
        else:
            models = _cached_model(target.xyz[kinds != "cross"], k)  # specials take lattice places
        pyr = [bright]  # scale space; the dot-size estimate's levels are its first ones
        small, f_est, share = bright, 1, True
        while max(small.shape) > 1024:
            share = share and min(small.shape) >= 64  # as level() builds them
            small = cv2.pyrDown(small)
            if share:
                pyr.append(small)
            f_est *= 2
        dot_px = _estimate_dot_px(small, target)
        if dot_px is not None:
            dot_px *= f_est
        return cls(target, name, opts, generic, lay, img, bright, polarity, is_glass, models, dot_px, pyr)

    def level(self, s: int):
        """Scale-space level ``s`` (built on demand), None below 64 px."""
        while len(self.pyr) <= s:
            if min(self.pyr[-1].shape) < 64:
                return None
            self.pyr.append(cv2.pyrDown(self.pyr[-1]))
        return self.pyr[s]

    def scale_order(self) -> list[int]:
        """The levels to try: from the start scale down, then the finer ones."""
        n_levels = int(self.opts["n_scales"])
        s0 = self.opts["start_scale"]
        if s0 is None:
            s0 = 0
            if self.dot_px is not None:
                # the smallest marker class must stay >= 8 px (the mode may be any class)
                t = self.target
                small_px = (self.dot_px * float(np.min(t.diameter)) / float(np.max(t.diameter[t.kind == "dot"]))
                            if self.is_glass else self.dot_px)
                need = 8.0 if self.is_glass else 12.0
                while s0 + 1 < n_levels and small_px / 2 ** (s0 + 1) >= need:
                    s0 += 1
        return list(range(int(s0), n_levels)) + list(range(int(s0) - 1, -1, -1))


def _classify_on_scale(job: _DetectJob, lv, s: int):
    """Candidates of one level, classified; raises _Fail when too few pass."""
    opts, target = job.opts, job.target
    full, reg_s, labels, flat_s = _candidates(lv, s, job.dot_px, opts, job.bright.shape)
    if job.generic:
        shapes = shape_descriptors(labels, reg_s, range(len(reg_s)))
        res = classify_generic(full, shapes, labels, reg_s, s, target, job.lay, opts,
                               _not_cut(full, shapes, float(np.median(full.area)) if len(full) else 0.0, s),
                               level_img=lv)
    elif job.is_glass:
        res = _glass_on_scale(full, reg_s, labels, s, target, opts, job.models)
    else:
        res = _stepped_on_scale(full, reg_s, labels, s, target, opts, job.models)
    nm = int(np.sum(res["kind"] != ""))
    need = opts["min_markers"]
    if need is None:
        need = _default_min_markers(target, res.get("px_per_mm"), job.bright.shape, job.is_glass)
    if nm < need:
        raise _Fail(f"only {nm} markers pass the geometric filter (need {need})")
    return full, res, flat_s


def _search_scales(job: _DetectJob, timings: dict):
    """The first level whose markers pass: ``((s, full, res, flat), reasons)``
    or ``(None, reasons)`` with why each level failed."""
    reasons = []
    for s in job.scale_order():
        t0 = time.perf_counter()
        if job.dot_px is not None and job.dot_px / 2**s < 3.0:
            reasons.append(f"scale {s}: dots below 3 px")
            continue
        lv = job.level(s)
        if lv is None:
            continue
        try:
            full, res, flat_s = _classify_on_scale(job, lv, s)
        except _Fail as e:
            reasons.append(f"scale {s}: {e}")
            timings[f"scale{s}_s"] = time.perf_counter() - t0
            continue
        timings[f"scale{s}_s"] = time.perf_counter() - t0
        return (s, full, res, flat_s), reasons
    return None, reasons


def _no_markers_error(job: _DetectJob, reasons) -> DetectionError:
    """The DetectionError when no level passed: a wrong target, or poor quality."""
    target, name = job.target, job.name
    wrong = [r for r in reasons if _WRONG_TARGET in r] or _lattice_instead(job.img)
    if wrong:
        tname = getattr(target, "name", "the target")
        if not job.is_glass and "square" not in wrong[0]:
            wrong = [wrong[0] + " (no square marker passing H Eq. 8)"]
        return DetectionError(f"wrong target? {name} holds a regular lattice but not "
                              f"{tname!r} ({wrong[0].split(_WRONG_TARGET, 1)[1].strip()}); "
                              "give the target the image shows (--target, or the manifest's 'target')")
    return DetectionError(f"poor image quality: {name}: " + "; ".join(reasons or ["no scale to try"])
                          + f" (is target {getattr(target, 'name', '?')!r} the one in the image?)")


def _refine_at_scale(job: _DetectJob, regs, s: int):
    """Sub-pixel centres of the selected regions, ``(refine scale, result)``;
    each ROI removes its own background plane."""
    opts, dot_px = job.opts, job.dot_px
    rs = opts["refine_scale"]
    if rs is None:  # refine where the dots are still >= refine_min_px across (speed; docs/detection.md)
        rs = 0
        while dot_px is not None and dot_px / 2 ** (rs + 1) >= opts["refine_min_px"] and rs + 1 <= s:
            rs += 1
    lv = job.level(int(rs))
    f = 2 ** int(rs)
    if f == 1:
        return rs, refine_markers(job.bright, regs.bbox, regs.centroid, blur_px=opts["blur_px"])
    bb = regs.bbox.astype(float)
    boxes = np.stack([np.floor(bb[:, 0] / f), np.floor(bb[:, 1] / f), np.ceil(bb[:, 2] / f) + 1,
                      np.ceil(bb[:, 3] / f) + 1], 1)
    sub = refine_markers(lv, boxes.astype(int), regs.centroid / f, blur_px=max(0.7, opts["blur_px"] / f))
    sub.uv_ellipse *= f
    sub.uv_centroid *= f
    sub.axes_px *= f
    sub.fit_rms_px *= f
    return rs, sub


def _drop_unclean(job: _DetectJob, ms, sub, regs, is_dot, sel):
    """Drop dots cut by the image border (H's rule, at full resolution) and,
    for any target, dots whose outline is no clean ellipse.

    Returns ``(ms, sub, regs, sel, n_bad_fit)``.
    """
    if len(ms):
        cut = is_dot & ~_inside_image(ms.uv_ellipse, sub.axes_px, sub.angle_deg, job.img.shape)
        if cut.any():
            keep = ~cut
            ms, sub, regs, is_dot, sel = ms.take(keep), _take_sub(sub, keep), regs.take(np.nonzero(keep)[0]), is_dot[keep], sel[keep]
    n_bad_fit = 0
    if job.generic and len(ms) and sub.fit_rms_px is not None:
        # a dot whose outline is no ellipse (a scratch or a speck across it) is not a clean dot:
        # its centre would be off by up to px; counted in extra["n_dropped_fit"]
        fr = np.asarray(sub.fit_rms_px, float)
        med = float(np.nanmedian(fr[is_dot])) if is_dot.any() else 0.0
        # ... or whose fitted outline is not the region's (a saturated glint on its edge
        # takes the half-contrast contour): fitted and moment axes disagree by > 25 %
        with np.errstate(invalid="ignore", divide="ignore"):
            ax_ratio = np.asarray(sub.axes_px[:, 0], float) / np.asarray(regs.major, float)
        bad = is_dot & ((np.isfinite(fr) & (fr > max(0.2, 5.0 * med))) | ~(np.abs(np.log(ax_ratio)) < np.log(1.25)))
        n_bad_fit = int(bad.sum())
        if n_bad_fit:
            keep = ~bad
            ms, sub, regs, is_dot, sel = ms.take(keep), _take_sub(sub, keep), regs.take(np.nonzero(keep)[0]), is_dot[keep], sel[keep]
    return ms, sub, regs, sel, n_bad_fit


def _annotate(job: _DetectJob, ms, sub, regs, res, sel, rs, reasons, n_bad_fit) -> None:
    """Special markers' centres, classes, rules, directions and ``extra`` (in place)."""
    target = job.target
    spec = ms.kind != "dot"
    if spec.any():  # special markers: the centroid is their centre (not ellipses)
        ms.uv[spec] = np.where(np.isfinite(sub.uv_centroid[spec]), sub.uv_centroid[spec], regs.weighted_centroid[spec])
    if "size_class" in res:
        ms.size_class = res["size_class"][sel].astype(int)
    if "rule" in res:
        ms.rule = res["rule"][sel]
    else:
        names = _H_RULES_GLASS if job.is_glass else _H_RULES
        ms.rule = np.array([names.get(str(kk), "") for kk in ms.kind], dtype="<U16")
    ms.field_direction = None if res["line_dir"] is None else np.asarray(res["line_dir"], float)
    ms.up_direction = None if res["up"] is None else np.asarray(res["up"], float)
    ms.extra = {"refine_scale": int(rs), "polarity": job.polarity, "dot_diameter_px": job.dot_px,
                "px_per_mm": res.get("px_per_mm"), "scale_failures": reasons, "target": getattr(target, "name", None)}
    if "class_counts" in res:
        ms.extra["class_counts"] = res["class_counts"]
    if job.generic:
        lay = job.lay
        ms.extra["n_dropped_fit"] = n_bad_fit
        ms.extra["n_dark_ring"] = int(res.get("n_dark_ring", 0))
        ms.extra["special_rule"] = lay.special_rule
        ms.extra["lattice"] = lay.lattice_kind
        ms.extra["special_scores"] = [{"kind": sp["kind"], "target_id": int(target.ids[sp["row"]]),
                                       "score": round(float(sp["score"]), 4)} for sp in res.get("specials", [])]
