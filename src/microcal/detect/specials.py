"""Special markers identified from the target's own geometry, and the
classification of one scale's regions for any dot target a target file can
describe (two-level staggered plates, square and hexagonal lattices, special
markers in gaps or in place of a dot).

The rule ("target geometry"): from the target, each special marker's
neighbourhood is known (:class:`microcal.targets.layout.SpecialSignature`:
the vectors to its first shell of dots, their levels, its area relative to
a dot's). In the image, the local map from the target plane to pixels is
measured at the nearest dot from that dot's own first shell, as an unknown
affine map plus a shift between levels (the parallax of the levels in an
oblique view); every candidate region of the right size and shape is tested
by predicting its neighbours' image vectors through each of the maps the
lattice's symmetry allows and comparing them with what is there. A triangle
also fixes the map's rotation: its pixels, taken back to the target plane,
must point their apex to +Y. H Eq. 8 stays the rule for H's stepped field
(:func:`microcal.detect.markers.find_square`).

Pixels in, markers out; no camera model.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["RULE", "first_shell_mm", "local_maps", "signature_maps", "ellipse_metric", "find_specials_geometry",
           "dark_ring", "classify_generic"]

RULE = "target geometry"

#: moment-ellipse fill (area / (pi/4 major minor)): affine invariant, so it
#: holds in oblique views; disc 1.0, square 0.955, triangle 0.83, cross ~0.7
_FILL = {"square": (0.88, 0.985), "triangle": (0.70, 0.91), "cross": (0.45, 0.85)}


def first_shell_mm(lay, target) -> np.ndarray:
    """Vectors (mm) from an interior dot to its first shell of dots."""
    xy = target.xyz[lay.dot_rows, :2]
    c = int(np.argmin(np.linalg.norm(xy - np.median(xy, axis=0), axis=1)))
    v = xy - xy[c]
    d = np.linalg.norm(v, axis=1)
    return v[(d > 0) & (d <= 1.05 * lay.d_nn_mm)]


def _angle_order(v, flip_v):
    return np.argsort(np.arctan2(-v[:, 1] if flip_v else v[:, 1], v[:, 0]))


def local_maps(W_px: np.ndarray, T_mm: np.ndarray, max_res: float = 0.15):
    """Affine maps (L, shift) with ``W ~ T L^T + shift`` for each cyclic pairing.

    ``W_px`` are the image vectors from a dot to its nearest dots, ``T_mm``
    the target's first-shell vectors (same count). Pairings follow the
    angular order (the image's v axis points down, so a view of the target's
    front reverses it; mirrored maps are not returned). ``shift`` is the
    parallax between the dot's level and its neighbours' when they lie on
    the other level. Returns a list of ``(L (2, 2), shift (2,), residual)``.
    """
    k = len(T_mm)
    if len(W_px) != k or k < 3:
        return []
    W = W_px[_angle_order(W_px, True)]
    T = T_mm[_angle_order(T_mm, False)]
    out = []
    scale = float(np.sqrt(np.mean(np.sum(W ** 2, axis=1))))
    for s in range(k):
        Tm = np.roll(T, s, axis=0)
        X = np.column_stack([Tm, np.ones(k)])
        sol, *_ = np.linalg.lstsq(X, W, rcond=None)
        L, sh = sol[:2].T, sol[2]
        r = float(np.sqrt(np.mean(np.sum((X @ sol - W) ** 2, axis=1)))) / scale
        if np.linalg.det(L) < 0 and r <= max_res:
            out.append((L, sh, r))
    return out


def _triangle_up_score(pix_uv, centre, L):
    """How well the triangle's pixels, mapped back to the target plane, point
    their apex to +Y: the cosine between +Y and the mean direction of the
    pixels farthest from the centroid (the apex of an isosceles triangle
    taller than its base is its farthest point)."""
    q = np.linalg.solve(L, (pix_uv - centre).T).T
    q -= q.mean(axis=0)
    r = np.linalg.norm(q, axis=1)
    far = q[r >= np.quantile(r, 0.97)]
    m = far.mean(axis=0)
    n = np.linalg.norm(m)
    return float(m[1] / n) if n > 0 else -1.0


def ellipse_metric(major, minor, angle_deg) -> np.ndarray:
    """Shape matrices ``(N, 2, 2)`` of moment ellipses (full axis lengths,
    major axis ``angle_deg`` from +u towards +v): a disc of radius r seen
    through the local affine map ``L`` images as ``L L^T r^2``."""
    t = np.radians(np.asarray(angle_deg, float))
    c, s = np.cos(t), np.sin(t)
    a2, b2 = (0.5 * np.asarray(major, float)) ** 2, (0.5 * np.asarray(minor, float)) ** 2
    return np.stack([np.stack([a2 * c * c + b2 * s * s, (a2 - b2) * c * s], -1),
                     np.stack([(a2 - b2) * c * s, a2 * s * s + b2 * c * c], -1)], -2)


def signature_maps(Wc, sig, E_px, radius_mm, max_res: float = 0.15, max_metric: float = 0.3):
    """Local maps ``(L, shift)`` fitted to a candidate's own neighbourhood.

    For targets whose levels have their own lattices (no common first shell
    to measure the map at a dot): the image vectors ``Wc`` from the
    candidate to its ``K`` nearest dots are paired, in angular order, with
    the signature's ``K`` vectors; an affine map plus one shift for the
    neighbours on the other level (the parallax) is fitted, and kept when
    the fit is close (``max_res`` of the vectors' length, where the fit has
    spare equations) and the map's metric agrees with the dots' own image
    shape ``E_px`` (:func:`ellipse_metric` of a dot of radius ``radius_mm``)
    within ``max_metric``. The shift must stay below half the shortest
    neighbour vector. Mirrored maps are not returned.
    """
    V = sig.vectors_mm
    K = len(V)
    if len(Wc) != K or K < 3:
        return []
    other = (sig.neighbour_levels != sig.level).astype(float)
    W = Wc[_angle_order(Wc, True)]
    oV = _angle_order(V, False)
    V, other = V[oV], other[oV]
    scale = float(np.sqrt(np.mean(np.sum(W ** 2, axis=1))))
    w, U = np.linalg.eigh(E_px)
    E_isqrt = U @ np.diag(1.0 / np.sqrt(np.maximum(w, 1e-12))) @ U.T
    out = []
    for r in range(K):
        Vm, om = np.roll(V, r, axis=0), np.roll(other, r)
        cols = [Vm] + ([om[:, None]] if 0 < om.sum() else [])
        X = np.column_stack(cols)
        sol, *_ = np.linalg.lstsq(X, W, rcond=None)
        L = sol[:2].T
        sh = sol[2] if X.shape[1] == 3 else np.zeros(2)
        res = float(np.sqrt(np.mean(np.sum((X @ sol - W) ** 2, axis=1)))) / scale
        if np.linalg.det(L) >= 0 or (2 * K > 2 * X.shape[1] and res > max_res):
            continue
        M = E_isqrt @ (L @ L.T * radius_mm ** 2) @ E_isqrt
        if np.linalg.norm(M - np.eye(2)) > max_metric:
            continue
        if np.linalg.norm(sh) > 0.5 * float(np.min(np.linalg.norm(Vm @ L.T, axis=1))):
            continue
        out.append((L, sh, res))
    return out


def _region_pixels(labels, reg_s, row, f):
    u0, v0, w, h = reg_s.bbox[row]
    rr, cc = np.nonzero(labels[v0:v0 + h, u0:u0 + w] == reg_s.label[row])
    return np.stack([(cc + u0) * f, (rr + v0) * f], axis=1).astype(float)


def find_specials_geometry(uv, area, fill, is_dot, lay, target, dot_area, *, labels=None, reg_s=None, f=1,
                           tol: float = 0.3, shapes=None):
    """Special markers by the target-geometry rule (module docstring).

    Parameters
    ----------
    uv : (N, 2) region centres (full resolution)
    area : (N,) region areas (full resolution)
    fill : (N,) moment-ellipse fill of each region
    is_dot : (N,) bool, the regions accepted as dots
    lay : TargetLayout
    target : DotTarget
    dot_area : float
        Typical dot area (px).
    labels, reg_s, f : optional
        Label image, regions and factor of the scale (for the triangle's pixels).
    tol : float
        Largest mismatch of a predicted neighbour vector, relative to its length.
    shapes : (major, minor, angle_deg) arrays, optional
        The regions' moment ellipses; needed for a target whose levels have
        their own lattices (:func:`signature_maps`).

    Returns
    -------
    list of dict
        ``{"region", "row", "kind", "score", "L", "up"}`` per special marker
        found (``up``: image direction of the target's +Y when the marker is
        a triangle, else None).
    """
    dots = np.nonzero(is_dot)[0]
    if len(dots) < 4 or not lay.specials:
        return []
    per_level = bool(getattr(lay, "level_lattices", ()))
    if per_level and shapes is None:
        return []
    T = None if per_level else first_shell_mm(lay, target)
    ctx = {"uv": uv, "area": area, "dots": dots, "tree": cKDTree(uv[dots]), "T": T, "per_level": per_level,
           "E_dots": ellipse_metric(*(np.asarray(a)[dots] for a in shapes)) if per_level else None,
           "r_mm": 0.5 * float(np.median(target.diameter[lay.dot_rows])), "tol": tol,
           "labels": labels, "reg_s": reg_s, "f": f}
    found = []
    used = set()
    for sig in lay.specials:
        lo_f, hi_f = _FILL.get(sig.kind, (0.0, 1.0))
        exp_area = sig.area_ratio * dot_area
        cands = np.nonzero((area > 0.5 * exp_area) & (area < 2.0 * exp_area) & (fill >= lo_f) & (fill <= hi_f))[0]
        cands = [int(c) for c in cands if int(c) not in used]
        best = None
        # first with exactly the signature's neighbours; when no candidate
        # passes, with two more image neighbours (a steep view's parallax can
        # bring a dot of the other level nearer than one of the first shell)
        for wide in (False, True):
            for c in cands:
                res = _test_candidate(c, sig, ctx, wide)
                if res is not None and (best is None or res["score"] < best["score"]):
                    best = res
            if best is not None or per_level:
                break
        if best is not None:
            used.add(best["region"])
            found.append(best)
    return found


def _subset_maps(W, T):
    """:func:`local_maps` over every choice of ``len(T)`` of the vectors ``W``."""
    from itertools import combinations

    out = []
    for comb in combinations(range(len(W)), len(T)):
        out += local_maps(W[list(comb)], T)
    return out


def _candidate_maps(c, sig, ctx, wide):
    """(image vectors from candidate ``c`` to its nearest dots, local maps, shift signs)."""
    uv, dots, tree = ctx["uv"], ctx["dots"], ctx["tree"]
    K = len(sig.vectors_mm)
    extra = 2 if wide else 0
    _, jc = tree.query(uv[c], k=min(K + 1 + extra, len(dots)))
    jc = [j for j in np.atleast_1d(jc) if dots[j] != c][:K + extra]
    if len(jc) < K:
        return None, [], ()
    Wc = uv[dots[jc]] - uv[c]
    if ctx["per_level"]:
        return Wc, signature_maps(Wc, sig, np.median(ctx["E_dots"][jc], axis=0), ctx["r_mm"]), (1.0,)
    # local maps at the nearest dot (from its own first shell); the candidate
    # itself is never its own neighbour
    k = len(ctx["T"])
    d0 = dots[jc[0]]
    _, jj = tree.query(uv[d0], k=min(k + 2 + extra, len(dots)))
    jj = [j for j in np.atleast_1d(jj) if dots[j] != c and dots[j] != d0][:k + extra]
    W = uv[dots[jj]] - uv[d0]
    maps = _subset_maps(W, ctx["T"]) if wide else local_maps(W, ctx["T"])
    return Wc, maps, (0.0, 1.0, -1.0)


def _test_candidate(c, sig, ctx, wide):
    """The best match of candidate region ``c`` to special marker ``sig``
    (the dict of :func:`find_specials_geometry`), or None."""
    Wc, maps, signs = _candidate_maps(c, sig, ctx, wide)
    if not maps:
        return None
    K = len(sig.vectors_mm)
    other = (sig.neighbour_levels != sig.level).astype(float)
    best = None
    for L, sh, _r in maps:
        for sgn in signs:
            P = sig.vectors_mm @ L.T + sgn * other[:, None] * sh[None, :]
            pn = np.linalg.norm(P, axis=1)
            cost = np.linalg.norm(Wc[:, None, :] - P[None, :, :], axis=2) / pn[None, :]
            # each predicted neighbour must be matched by a distinct image neighbour
            m = np.argmin(cost, axis=0)
            if len(set(m.tolist())) < K:
                continue
            score = float(np.max(cost[m, np.arange(K)]))
            if score > ctx["tol"]:
                continue
            # the size of the marker under this map
            ar = ctx["area"][c] / (abs(np.linalg.det(L)) * sig.area_ratio * np.pi * ctx["r_mm"] ** 2)
            if not 0.5 < ar < 2.0:
                continue
            up = None
            if sig.kind == "triangle":
                if ctx["labels"] is None:
                    continue
                pix = _region_pixels(ctx["labels"], ctx["reg_s"], int(c), ctx["f"])
                cos = _triangle_up_score(pix, ctx["uv"][c], L)
                if cos < 0.8:
                    continue
                y = L @ np.array([0.0, 1.0])
                up = y / np.linalg.norm(y)
            if best is None or score < best["score"]:
                best = {"region": int(c), "row": int(sig.row), "kind": sig.kind, "score": score, "L": L, "up": up}
    return best


def dark_ring(level_img, uv_s, r_s) -> np.ndarray:
    """True where a round region sits inside a ring darker than the ground
    around it (a drilled hole's wall around its bright bore, not a dot).

    ``level_img``: the (bright-marker) image of the scale; ``uv_s``, ``r_s``:
    centres and radii there. The ring is 1.15-1.5 radii, the ground
    1.8-2.4 radii (its median); a hole when the ground exceeds the ring by
    more than 5 % of the region's contrast against the ground.
    """
    h, w = level_img.shape
    out = np.zeros(len(uv_s), bool)
    for k, ((u, v), r) in enumerate(zip(uv_s, r_s)):
        R = int(np.ceil(2.4 * r)) + 1
        u0, v0, u1, v1 = int(u) - R, int(v) - R, int(u) + R + 1, int(v) + R + 1
        if u0 < 0 or v0 < 0 or u1 > w or v1 > h:
            continue
        crop = level_img[v0:v1, u0:u1]
        yy, xx = np.mgrid[v0:v1, u0:u1]
        d = np.hypot(xx - u, yy - v) / max(r, 1e-9)
        inner = float(np.mean(crop[d <= 0.7]))
        ring = float(np.mean(crop[(d >= 1.15) & (d <= 1.5)]))
        ground = float(np.median(crop[(d >= 1.8) & (d <= 2.4)]))
        out[k] = ground - ring > 0.05 * max(inner - ground, 1e-9)
    return out


def _neighbour_gap_mm(lay, target) -> float:
    """Distance (mm) within which every dot of the target has two neighbours:
    the nearest-neighbour distance of a shared lattice; for levels with their
    own lattices the largest second-nearest distance of any dot."""
    if not getattr(lay, "level_lattices", ()):
        return float(lay.d_nn_mm)
    xy = target.xyz[lay.dot_rows, :2]
    d, _ = cKDTree(xy).query(xy, k=3)
    return float(np.max(d[:, 2]))


def classify_generic(full, shapes, labels, reg_s, scale, target, lay, opts, not_cut, level_img=None):
    """Dots and special markers of one scale for any dot target.

    Dots: round regions of the dots' typical size, not inside a dark ring
    (:func:`dark_ring`: a drilled hole), that belong to the largest
    group of mutually similar neighbours within 1.5 nearest-neighbour
    distances of the target (:func:`microcal.detect.grid.grid_consistency_filter`,
    affine-invariant, so oblique views keep their dots); special markers by
    :func:`find_specials_geometry`. Returns the per-scale dict of
    :func:`microcal.detect.markers.detect_markers` (``kind``, ``rule``,
    ``up``, ``px_per_mm``, ``specials``).
    """
    from microcal.detect.grid import grid_consistency_filter

    n = len(full)
    uv = full.centroid
    fill = shapes["ellipse_fill"]
    roundish = (fill > 0.9) & (full.eccentricity < opts["max_eccentricity"])
    dot_area = float(np.median(full.area[roundish])) if roundish.any() else float(np.median(full.area))
    cand = roundish & (full.area > 0.45 * dot_area) & (full.area < 2.2 * dot_area) & not_cut
    kind = np.full(n, "", dtype="<U8")
    rule = np.full(n, "", dtype="<U16")
    sel = np.nonzero(cand)[0]
    n_holes = 0
    if level_img is not None and len(sel):
        f = 2 ** scale
        hole = dark_ring(level_img, uv[sel] / f, np.sqrt(full.area[sel] / np.pi) / f)
        n_holes = int(hole.sum())
        sel = sel[~hole]
    dot_mm = float(np.median(target.diameter[lay.dot_rows]))
    if len(sel) >= 3:
        diam = 0.5 * (full.major[sel] + full.minor[sel])
        good = grid_consistency_filter(uv[sel], diam, full.area[sel], max_gap=1.5 * _neighbour_gap_mm(lay, target) / dot_mm,
                                       min_neighbours=2, area_ratio=2.2)
        kind[sel[good]] = "dot"
    specials = find_specials_geometry(uv, full.area, fill, kind == "dot", lay, target, dot_area,
                                      labels=labels, reg_s=reg_s, f=2 ** scale,
                                      shapes=(full.major, full.minor, full.angle_deg))
    up = None
    for s in specials:
        kind[s["region"]] = s["kind"]
        rule[s["region"]] = RULE
        if s["up"] is not None and up is None:
            up = s["up"]
    rule[kind == "dot"] = "grid consistency"
    d = np.sqrt(dot_area / np.pi) * 2
    return {"uv": uv, "kind": kind, "rule": rule, "line_dir": None if up is None else np.array([-up[1], up[0]]),
            "up": up, "px_per_mm": d / dot_mm, "specials": specials, "n_dark_ring": n_holes}
