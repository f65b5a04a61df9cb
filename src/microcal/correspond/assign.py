"""Assignment of detected markers to target ids and nominal 3D coordinates (H Sec. 2.5.2).

The markers of every supported target lie on a 2D lattice in the image
(square lattice rotated by 45 degrees for the stepped field, square for the
glass field's classes and regular grids, hexagonal for BoofCV's hexagonal
grid). Instead of cutting lines at fixed pixel intervals, which breaks under
strong distortion and perspective, the lattice is grown from a seed marker:
every empty neighbour place is predicted by a local affine fit of the places
already found around it, and the nearest marker is taken only when it is
close and unambiguous. The grown lattice is then tied to the target:

- stepped field: the square is the origin, the triangle (or cross, or the
  detector's up direction) the +Y direction; line index j gives Z (H Eq. 16,
  read from the target), the position in the line gives X;
- glass field: size classes, then each class's lattice; the upper-left dot of
  the smallest dots is the origin (it must be seen to be the corner);
- planar circle grids: the whole grid must be visible; of the orientations
  the grid's symmetry allows, the one whose +X is closest to image +u is used.

A wrong id is worse than a missing one: every marker is checked by a
leave-one-out local affine prediction and a global low-order polynomial fit
(target XY(Z) -> image); markers that fail are dropped, and an image whose
assignment is inconsistent raises :class:`CorrespondenceError` naming it.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from microcal.camera.observations import Correspondences
from microcal.errors import CorrespondenceError, InputError

__all__ = [
    "Correspondences",
    "Lattice",
    "grow_lattice",
    "lattice_right_angle_triples",
    "lattice_lines",
    "assign",
    "assign_stepped_field",
    "assign_glass_field",
    "assign_grid",
    "assign_dot_target",
    "homography_residual_px",
    "circle_image_centres",
]

_NONE = np.iinfo(np.int64).min // 4


# ----------------------------------------------------------------------------- lattice growth


@dataclass
class Lattice:
    """A lattice grown over image points.

    Attributes
    ----------
    pq : (N, 2) int
        Lattice place of every input point; rows of unassigned points hold a
        large negative sentinel (use ``mask``).
    mask : (N,) bool
        Points that got a place.
    basis_px : (2, 2)
        Image vectors of the unit steps along p and q at the seed (rows).
    spacing_px : float
        Median nearest-neighbour distance.
    n_rejected : int
        Points removed by the leave-one-out check.
    """

    pq: np.ndarray
    mask: np.ndarray
    basis_px: np.ndarray
    spacing_px: float
    n_rejected: int = 0

    def sites(self) -> dict:
        return {(int(p), int(q)): int(k) for k, (p, q) in enumerate(self.pq) if self.mask[k]}


def _affine_fit(pq, uv, w=None, parity_at=None):
    """Weighted affine map pq -> uv; returns (A (2,2), b (2,)) or None if degenerate.

    ``parity_at``: a lattice place; the places of odd ``p + q`` parity (the
    other level of a staggered two-level plate) get their own shift, and
    ``b`` is the offset for the parity of ``parity_at`` (so ``A @ t + b``
    predicts place ``t``)."""
    pq = np.asarray(pq, float)
    if len(pq) < 3:
        return None
    if parity_at is not None:
        par = np.mod(pq.sum(axis=1), 2)
        if len(pq) >= 5 and 0 < par.sum() < len(pq):
            X = np.column_stack([pq, np.ones(len(pq)), par])
            q = pq - pq.mean(axis=0)
            cov = q.T @ q
            if cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2 < 1e-9 * max(np.trace(cov) ** 2, 1e-300):
                return None
            ww = np.ones(len(pq)) if w is None else w
            sw = np.sqrt(ww)[:, None]
            sol, *_ = np.linalg.lstsq(X * sw, uv * sw, rcond=None)
            pt = float(np.mod(parity_at[0] + parity_at[1], 2))
            return sol[:2].T, sol[2] + pt * sol[3]
    X = np.column_stack([pq, np.ones(len(pq))])
    q = X[:, :2] - X[:, :2].mean(axis=0)
    cov = q.T @ q
    if cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2 < 1e-9 * max(np.trace(cov) ** 2, 1e-300):
        return None  # collinear places
    if w is None:
        w = np.ones(len(pq))
    sw = np.sqrt(w)[:, None]
    sol, *_ = np.linalg.lstsq(X * sw, uv * sw, rcond=None)
    return sol[:2].T, sol[2]


def _local_affine(sites, uv, centre, exclude=None, radius=2, max_radius=4, min_pts=4, two_level=False):
    """Affine fit of the assigned places around lattice place ``centre``
    (``two_level``: with a shift between the two parities, :func:`_affine_fit`)."""
    cp, cq = centre
    for r in range(radius, max_radius + 1):
        pts, vals, w = [], [], []
        for dp in range(-r, r + 1):
            for dq in range(-r, r + 1):
                if dp == 0 and dq == 0:
                    continue
                k = sites.get((cp + dp, cq + dq))
                if k is None or k == exclude:
                    continue
                pts.append((cp + dp, cq + dq))
                vals.append(uv[k])
                w.append(1.0 / (dp * dp + dq * dq))
        if len(pts) >= min_pts:
            fit = _affine_fit(np.array(pts), np.array(vals), np.array(w), parity_at=centre if two_level else None)
            if fit is not None:
                return fit, len(pts)
    return None, 0


def grow_lattice(uv, *, tol: float = 0.33, seed_index: int | None = None, verify: bool = True,
                 two_level: bool = False) -> Lattice:
    """Grow an integer lattice over image points by local affine prediction.

    Parameters
    ----------
    uv : (N, 2) array_like
        Points of one lattice (one size class), px.
    tol : float
        A predicted place takes the nearest point only if it lies within
        ``tol`` local lattice steps and the second nearest is at least twice
        as far.
    seed_index : int or None
        Start point; by default the point with the most regular
        neighbourhood nearest the centroid.
    verify : bool
        Run the leave-one-out check afterwards (points whose position
        disagrees with the affine prediction of their neighbours by more than
        ``tol`` steps lose their place).
    two_level : bool
        The points form a staggered two-level lattice whose nearest
        neighbours lie on the other level: the local predictions carry a
        shift between the places of even and odd ``p + q`` (the parallax
        between the levels in an oblique view).

    Returns
    -------
    Lattice

    Raises
    ------
    CorrespondenceError
        Too few points or no regular neighbourhood to start from.
    """
    uv = np.asarray(uv, dtype=np.float64)
    n = len(uv)
    if n < 4:
        raise CorrespondenceError(f"lattice: only {n} markers")
    tree = cKDTree(uv)
    kk = min(9, n)
    dist, idx = tree.query(uv, k=kk)
    spacing = float(np.median(dist[:, 1]))
    if not spacing > 0:
        raise CorrespondenceError("lattice: markers coincide")
    cand = _seed_candidates(uv, dist, spacing, kk, seed_index)
    g = _Growth(uv=uv, tree=tree, idx=idx, kk=kk, tol=tol, two_level=two_level,
                lo=uv.min(axis=0) - 2 * spacing, hi=uv.max(axis=0) + 2 * spacing)
    # two levels: -a and -b lie on the other level, shifted by twice the
    # parallax; when no seed confirms its basis, a looser confirmation (the
    # rows of a multi-level plate seen obliquely shift against each other)
    for lim in ((0.5, 0.65) if two_level else (0.2, 0.45)):
        best_sites, basis = _grow_from_seeds(g, cand, n, lim)
        if best_sites is not None:
            break
    if best_sites is None:
        raise CorrespondenceError("lattice: could not find two independent neighbour directions at any seed")
    sites = best_sites
    a, b = basis
    n_rej = _verify_sites(sites, uv, tol, two_level) if verify else 0
    pq = np.full((n, 2), _NONE, dtype=np.int64)
    mask = np.zeros(n, dtype=bool)
    for t, k in sites.items():
        pq[k] = t
        mask[k] = True
    return Lattice(pq=pq, mask=mask, basis_px=np.array([a, b]), spacing_px=spacing, n_rejected=n_rej)


@dataclass
class _Growth:
    """What one lattice growth over image points works with."""

    uv: np.ndarray
    tree: cKDTree
    idx: np.ndarray
    kk: int
    tol: float
    two_level: bool
    lo: np.ndarray
    hi: np.ndarray


def _seed_candidates(uv, dist, spacing, kk, seed_index):
    """Seed points: 4 nearest neighbours at a regular distance; nearest the centroid first."""
    if seed_index is not None:
        return np.array([int(seed_index)])
    regular = (dist[:, 1:min(5, kk)] > 0.7 * spacing) & (dist[:, 1:min(5, kk)] < 1.45 * spacing)
    nreg = np.sum(np.cumprod(regular, axis=1), axis=1)
    c = np.median(uv, axis=0)
    top = min(4, kk - 1)
    cand = np.zeros(0, dtype=np.int64)
    for need in range(top, 1, -1):
        cand = np.nonzero(nreg >= need)[0]
        if cand.size:
            break
    if cand.size == 0:
        raise CorrespondenceError("lattice: no marker with a regular neighbourhood to start from")
    return cand[np.argsort(np.linalg.norm(uv[cand] - c, axis=1))]


def _basis_at(g: _Growth, s, lim):
    """Primitive basis (a, b) at seed ``s``, confirmed by points at -a, -b and
    a + b within ``lim`` of |a|; None when the seed has none."""
    uv, idx = g.uv, g.idx
    a_idx = idx[s, 1]
    a = uv[a_idx] - uv[s]
    b_idx, best = None, None
    for m in range(2, g.kk):
        v = uv[idx[s, m]] - uv[s]
        if np.linalg.norm(v) > 1.8 * np.linalg.norm(a):
            break
        ang = np.degrees(np.arccos(np.clip(v @ a / (np.linalg.norm(v) * np.linalg.norm(a)), -1, 1)))
        if 35 <= ang <= 145:
            score = np.linalg.norm(v)  # shortest independent neighbour: a primitive basis
            if best is None or score < best:
                best, b_idx = score, idx[s, m]
    if b_idx is None:
        return None
    b = uv[b_idx] - uv[s]
    extra = {}
    for w, place in ((-a, (-1, 0)), (-b, (0, -1)), (a + b, (1, 1))):
        dd, jj = g.tree.query(uv[s] + w)
        if dd > lim * np.linalg.norm(a):
            return None
        extra[place] = int(jj)
    if len(set(extra.values()) | {s, int(a_idx), int(b_idx)}) < 6:
        return None
    return int(a_idx), int(b_idx), a, b, extra


def _grow_from_seeds(g: _Growth, cand, n, lim):
    """The largest growth from the first seeds with a basis (at most 5 tried,
    stop once 60 % of the points are placed): (sites, (a, b)) or (None, None)."""
    best_sites, basis = None, None
    tries = 0
    for s in cand:
        bs = _basis_at(g, int(s), lim)
        if bs is None:
            continue
        tries += 1
        st = _grow_from(g, int(s), bs[0], bs[1], bs[4])
        if best_sites is None or len(st) > len(best_sites):
            best_sites, basis = st, (bs[2], bs[3])
        if len(best_sites) >= 0.6 * n or tries >= 5:
            break
    return best_sites, basis


def _grow_from(g: _Growth, s, a_idx, b_idx, extra):
    """Sites {place: point} grown from seed ``s`` by local affine prediction,
    most supported empty place first."""
    two_level = g.two_level
    sites = {(0, 0): s, (1, 0): a_idx, (0, 1): b_idx}
    if two_level:  # both parities from the start, so the shift between the levels is fitted
        sites.update(extra)
    owner = {k: t for t, k in sites.items()}
    failed = set()
    heap = []

    def support(t):
        return sum(((t[0] + e, t[1] + f) in sites) for e in (-1, 0, 1) for f in (-1, 0, 1))

    def push_neighbours(site):
        p, q = site
        for dp in (-1, 0, 1):
            for dq in (-1, 0, 1):
                t = (p + dp, q + dq)
                if t in sites or t in failed:
                    continue
                heapq.heappush(heap, (-support(t), abs(t[0]) + abs(t[1]), t))

    for st in list(sites):
        push_neighbours(st)
    while heap:
        negsup, _, t = heapq.heappop(heap)
        if t in sites or t in failed:
            continue
        sup = support(t)
        if sup != -negsup:
            heapq.heappush(heap, (-sup, abs(t[0]) + abs(t[1]), t))
            continue
        k = _predict_take(g, sites, owner, t)
        if k is None:
            failed.add(t)
            continue
        sites[t] = k
        owner[k] = t
        push_neighbours(t)
    return sites


def _predict_take(g: _Growth, sites, owner, t):
    """The point that lattice place ``t`` takes: the nearest to the local
    affine prediction, within ``tol`` steps, unambiguous and not placed yet."""
    fit, _ = _local_affine(sites, g.uv, t, min_pts=3, two_level=g.two_level)
    if fit is None:
        return None
    A, b0 = fit
    pred = A @ np.array(t, float) + b0
    step = float(min(np.linalg.norm(A[:, 0]), np.linalg.norm(A[:, 1])))
    if np.any(pred < g.lo) or np.any(pred > g.hi) or step <= 0:
        return None
    dd, ii = g.tree.query(pred, k=2)
    if dd[0] > g.tol * step or dd[1] < 2.0 * dd[0] or int(ii[0]) in owner:
        return None
    return int(ii[0])


def _verify_sites(sites, uv, tol, two_level):
    """Leave-one-out check, in place: points farther than ``tol`` steps from
    their neighbours' affine prediction lose their place (3 rounds). Returns
    the number removed."""
    n_rej = 0
    for _ in range(3):
        bad = []
        for t, k in sites.items():
            fit, _ = _local_affine(sites, uv, t, exclude=k, min_pts=4, two_level=two_level)
            if fit is None:
                bad.append(t)
                continue
            A, b0 = fit
            step = float(min(np.linalg.norm(A[:, 0]), np.linalg.norm(A[:, 1])))
            if np.linalg.norm(A @ np.array(t, float) + b0 - uv[k]) > tol * step:
                bad.append(t)
        if not bad:
            break
        for t in bad:
            del sites[t]
        n_rej += len(bad)
    return n_rej


def lattice_right_angle_triples(pq, mask, steps) -> np.ndarray:
    """Triples (centre, a, b) whose vectors are the lattice steps ``steps``.

    Parameters
    ----------
    pq : (N, 2) int
        Lattice places.
    mask : (N,) bool
        Which rows hold a place.
    steps : sequence of ((dp1, dq1), (dp2, dq2))
        Step pairs that are perpendicular on the target.

    Returns
    -------
    (M, 3) ndarray of int
    """
    sites = {(int(p), int(q)): k for k, (p, q) in enumerate(pq) if mask[k]}
    out = []
    for (p, q), k in sites.items():
        for s1, s2 in steps:
            a = sites.get((p + s1[0], q + s1[1]))
            b = sites.get((p + s2[0], q + s2[1]))
            if a is not None and b is not None:
                out.append((k, a, b))
    return np.array(out, dtype=np.int64).reshape(-1, 3)


def _square_steps(m=1):
    """Perpendicular step pairs of a square lattice, each step m places long."""
    e = [(m, 0), (0, m), (-m, 0), (0, -m)]
    return [(e[i], e[(i + 1) % 4]) for i in range(4)]


def lattice_lines(pq, mask, direction, min_points: int = 3) -> list:
    """Index arrays of the points on each lattice line along ``direction``.

    ``direction`` is a primitive lattice step such as (1, 0) or (1, 1); the
    points of a line are sorted along it.
    """
    d = np.asarray(direction, dtype=np.int64)
    nrm = np.array([-d[1], d[0]])
    keys = {}
    for k in np.nonzero(mask)[0]:
        key = int(pq[k] @ nrm)
        keys.setdefault(key, []).append(k)
    lines = []
    for key in sorted(keys):
        ks = np.array(keys[key])
        ks = ks[np.argsort(pq[ks] @ d)]
        if len(ks) >= min_points:
            lines.append(ks)
    return lines


# ----------------------------------------------------------------------------- target lattices


def _native(target, sel):
    """Integer target coordinates ``n`` with ``XY = XY0 + G @ n`` for rows ``sel``.

    Returns (native (M, 2) int, G (2, 2), XY0 (2,), neighbour steps (K, 2) int).
    """
    lay = target.layout or {}
    gen = lay.get("generator", target.name)
    lat = target.lattice[sel]
    if gen == "stepped-field":
        i, j = lat[:, 0], lat[:, 1]
        nat = np.stack([2 * i + np.mod(j, 2), j], axis=1)
    else:
        nat = lat.copy()
    xy = target.xyz[sel, :2]
    X = np.column_stack([nat.astype(float), np.ones(len(nat))])
    sol, *_ = np.linalg.lstsq(X, xy, rcond=None)
    G, xy0 = sol[:2].T, sol[2]
    if np.max(np.abs(X @ sol - xy)) > 1e-6 * max(1.0, np.max(np.abs(xy))):
        raise InputError(f"target {target.name}: marker coordinates are not a lattice (measured coordinates?)")
    # neighbour steps: native differences of the shortest XY distance
    tree = cKDTree(xy)
    d, ii = tree.query(xy, k=2)
    dmin = float(np.min(d[:, 1]))
    steps = set()
    pairs = tree.query_pairs(dmin * 1.45)
    for a, b in pairs:
        s = tuple(int(x) for x in (nat[b] - nat[a]))
        steps.add(s)
        steps.add((-s[0], -s[1]))
    return nat.astype(np.int64), G, xy0, np.array(sorted(steps), dtype=np.int64)


def _candidates(J, G, steps, x_dir=None, mirrored=False, max_metric=0.6):
    """Integer maps B (native = B pq + o) consistent with the lattice metric.

    Returns a list of (score, B, L) sorted by score, L = J (G B)^-1 mapping
    target XY steps to image px. With ``x_dir`` the score is the angle (deg)
    between the image direction of target +X and ``x_dir``; otherwise the
    metric mismatch (0 = similarity).
    """
    out = []
    for n1 in steps:
        for n2 in steps:
            B = np.column_stack([n1, n2]).astype(float)
            if abs(np.linalg.det(B)) < 0.5:
                continue
            GB = G @ B
            L = J @ np.linalg.inv(GB)
            det = np.linalg.det(L)
            if (det < 0) == bool(mirrored):
                continue
            # metric check: L should be close to a similarity (with reflection)
            M = L.T @ L
            sc = np.trace(M) / 2.0
            metric = float(np.linalg.norm(M / sc - np.eye(2)))
            if metric > max_metric:
                continue
            if x_dir is not None:
                ex = L @ np.array([1.0, 0.0])
                ang = float(np.degrees(np.arccos(np.clip(ex @ x_dir / np.linalg.norm(ex) / np.linalg.norm(x_dir), -1, 1))))
                out.append((ang, metric, B.astype(np.int64), L))
            else:
                out.append((metric, 0.0, B.astype(np.int64), L))
    out.sort(key=lambda t: (t[0], t[1]))
    return out


def _lattice_J(lat: Lattice, uv):
    """Global affine pq -> uv of a grown lattice (for orientation only)."""
    k = np.nonzero(lat.mask)[0]
    fit = _affine_fit(lat.pq[k], uv[k])
    if fit is None:
        raise CorrespondenceError("lattice: grown places are collinear")
    return fit


def _place_of(uv_point, lat: Lattice, uv, n_near=12):
    """Fractional lattice place of an image point from the nearest placed points."""
    k = np.nonzero(lat.mask)[0]
    d = np.linalg.norm(uv[k] - uv_point, axis=1)
    o = np.argsort(d)[: max(n_near, 4)]
    kk = k[o]
    w = 1.0 / np.maximum(d[o], 1e-9) ** 2
    fit = _affine_fit(lat.pq[kk], uv[kk], w)
    if fit is None:
        return None
    A, b0 = fit
    return np.linalg.solve(A, np.asarray(uv_point, float) - b0)


def _poly_design(xyz, with_z):
    x, y = xyz[:, 0], xyz[:, 1]
    cols = [np.ones_like(x), x, y, x * x, x * y, y * y, x ** 3, x * x * y, x * y * y, y ** 3]
    if with_z:
        z = xyz[:, 2]
        cols += [z, z * x, z * y]
    return np.column_stack(cols)


def _planar_base(xyz, uv, with_z):
    """For a plane (``with_z`` False) the projective part of target -> image:
    a least-squares homography whose prediction the polynomial then corrects."""
    if with_z or len(xyz) < 8:
        return np.zeros_like(uv)
    import cv2

    H, _ = cv2.findHomography(xyz[:, :2].astype(np.float64), uv.astype(np.float64), 0)
    if H is None:
        return np.zeros_like(uv)
    return cv2.perspectiveTransform(xyz[:, :2].reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)


def _global_check(xyz, uv, tol_px, with_z):
    """Robust cubic (+ Z terms) fit target -> image (on top of a homography for a
    plane); mask of points within tol_px.

    Returns (keep mask, rms residual px of the kept points).
    """
    uv = uv - _planar_base(xyz, uv, with_z)
    n = len(xyz)
    keep = np.ones(n, dtype=bool)
    s = np.max(np.abs(xyz[:, :2])) or 1.0
    xs = xyz / s
    D = _poly_design(xs, with_z)
    if n < D.shape[1] + 3:
        # too few for the cubic: affine + Z
        D = np.column_stack([np.ones(n), xs[:, 0], xs[:, 1]] + ([xs[:, 2]] if with_z else []))
    if n < D.shape[1] + 2:
        return keep, float("nan")
    for _ in range(10):
        sol, *_ = np.linalg.lstsq(D[keep], uv[keep], rcond=None)
        r = np.linalg.norm(D @ sol - uv, axis=1)
        worst = np.argmax(np.where(keep, r, -1))
        if r[worst] <= tol_px:
            break
        keep[worst] = False  # drop the worst one at a time
        if keep.sum() < D.shape[1] + 2:
            break
    sol, *_ = np.linalg.lstsq(D[keep], uv[keep], rcond=None)
    r = np.linalg.norm(D @ sol - uv, axis=1)
    keep &= r <= tol_px
    return keep, float(np.sqrt(np.mean(r[keep] ** 2))) if keep.any() else float("nan")


def _robust_tol(xyz, uv, tol_px, with_z, k_sigma=6.0, floor_frac=0.4, floor_px=0.5):
    """Tolerance of the global check: ``k_sigma`` robust sigmas of a first fit
    (median of the 2D residual / 1.1774 for a Rayleigh norm), at least
    ``floor_frac * tol_px`` and ``floor_px``, at most ``tol_px``."""
    s = np.max(np.abs(xyz[:, :2])) or 1.0
    D = _poly_design(xyz / s, with_z)
    if len(xyz) < D.shape[1] + 5:
        return tol_px
    uv = uv - _planar_base(xyz, uv, with_z)
    sol, *_ = np.linalg.lstsq(D, uv, rcond=None)
    r = np.linalg.norm(D @ sol - uv, axis=1)
    # refit on the better half to keep gross errors out of sigma
    good = r <= np.median(r)
    sol, *_ = np.linalg.lstsq(D[good], uv[good], rcond=None)
    r = np.linalg.norm(D @ sol - uv, axis=1)
    sigma = float(np.median(r)) / 1.1774
    return float(min(tol_px, max(k_sigma * sigma, floor_frac * tol_px, floor_px)))


def _drop_worst_iter(xyz, uv, tol_px, with_z, max_drop):
    """Iterated robust check: drop the worst point while any exceeds the
    tolerance (:func:`_robust_tol`, at most ``tol_px``)."""
    tol_px = _robust_tol(xyz, uv, tol_px, with_z)
    keep = np.ones(len(xyz), dtype=bool)
    n0 = len(xyz)
    rms = float("nan")
    while True:
        sub = np.nonzero(keep)[0]
        k2, rms = _global_check(xyz[sub], uv[sub], tol_px, with_z)
        if k2.all():
            break
        keep[sub[~k2]] = False
        if n0 - keep.sum() > max_drop:
            break
    return keep, rms


# ----------------------------------------------------------------------------- helpers on markers


def _get(markers, name, default=None):
    if isinstance(markers, dict):
        return markers.get(name, default)
    return getattr(markers, name, default)


def _marker_arrays(markers):
    uv = np.asarray(_get(markers, "uv"), dtype=np.float64).reshape(-1, 2)
    n = len(uv)
    kind = _get(markers, "kind")
    kind = np.full(n, "dot", dtype="<U8") if kind is None else np.asarray(kind).astype("<U8")
    area = _get(markers, "area_px")
    area = np.full(n, np.nan) if area is None else np.asarray(area, dtype=np.float64).reshape(n)
    axes = _get(markers, "axes_px")
    axes = np.full((n, 2), np.nan) if axes is None else np.asarray(axes, dtype=np.float64).reshape(n, 2)
    ang = _get(markers, "angle_deg")
    ang = np.full(n, np.nan) if ang is None else np.asarray(ang, dtype=np.float64).reshape(n)
    return uv, kind, area, axes, ang


def _name(markers):
    p = _get(markers, "path")
    return str(p) if p else "<image>"


def _build(markers, rows, ids, xyz, kinds, uv_corr, info, n_dropped, rms):
    uv, kind, area, axes, ang = _marker_arrays(markers)
    rows = np.asarray(rows, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    rows, ids, xyz, kinds = rows[order], np.asarray(ids)[order], np.asarray(xyz)[order], np.asarray(kinds)[order]
    return Correspondences(
        path=_get(markers, "path"),
        ids=np.asarray(ids, dtype=np.int64),
        uv=uv[rows],
        uv_corrected=uv_corr[rows],
        xyz=np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        kind=np.asarray(kinds).astype("<U8"),
        axes_px=axes[rows],
        angle_deg=ang[rows],
        n_markers=len(uv),
        n_dropped=int(n_dropped),
        lattice_residual_px=float(rms),
        info=info,
    )


def _corrected(markers, precorrection):
    uv = np.asarray(_get(markers, "uv"), dtype=np.float64).reshape(-1, 2)
    if precorrection is None:
        return uv
    uc = getattr(precorrection, "uv_corrected", None)
    if uc is not None and np.shape(uc) == uv.shape:
        return np.asarray(uc, dtype=np.float64)
    return precorrection.apply(uv)


# ----------------------------------------------------------------------------- stepped field


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def assign_stepped_field(markers, target, precorrection=None, *, up_direction=None, tol: float = 0.33,
                         check_tol: float = 0.25, mirrored: bool = False, lattice: Lattice | None = None):
    """Assign the markers of one image of the stepped 3D field (H Sec. 2.5.2).

    Parameters
    ----------
    markers : MarkerSet (or an object/dict with uv, kind, area_px, axes_px, angle_deg, path, up_direction)
    target : DotTarget
        ``stepped_field(...)`` (its layout gives the line and height rules).
    precorrection : PreCorrection or None
        Corrected positions are used for the lattice and the checks.
    up_direction : (2,) or None
        Image direction of the target's +Y, used when neither the triangle
        nor the cross is seen (e.g. from the other images of a stage series).
    tol, check_tol : float
        Lattice-growth tolerance and global-check tolerance, in lattice steps.
    mirrored : bool
        Image mirrored (never for a camera looking at the field's front).
    lattice : Lattice or None
        A lattice already grown over the dots (on the same positions).

    Returns
    -------
    Correspondences

    Raises
    ------
    CorrespondenceError
        No square seen, orientation unknown, or inconsistent special markers.
    """
    name = _name(markers)
    uv_obs, kind, area, axes, ang = _marker_arrays(markers)
    uvc = _corrected(markers, precorrection)
    sq = np.nonzero(kind == "square")[0]
    if sq.size == 0:
        raise CorrespondenceError(f"{name}: the square marker (field origin) is not visible; cannot assign the stepped field")
    if sq.size > 1:
        sq = sq[np.argsort(-np.nan_to_num(area[sq], nan=0.0))]
    sq = int(sq[0])
    dots = np.nonzero(kind == "dot")[0]
    if dots.size < 8:
        raise CorrespondenceError(f"{name}: only {dots.size} dots to assign")
    try:
        lat = lattice if lattice is not None else grow_lattice(uvc[dots], tol=tol)
    except CorrespondenceError as exc:
        raise CorrespondenceError(f"{name}: {exc}") from None
    sel = np.arange(len(target.ids))
    nat_t, G, xy0, steps = _native(target, sel)
    tri = np.nonzero(kind == "triangle")[0]
    crs = np.nonzero(kind == "cross")[0]
    ydir, src = _stepped_up(markers, target, uvc, sq, tri, crs, up_direction, name)
    xdir = np.array([-ydir[1], ydir[0]])
    if mirrored:
        xdir = -xdir
    uvd = uvc[dots]
    A, _ = _lattice_J(lat, uvd)
    cands = _candidates(A, G, steps, x_dir=xdir, mirrored=mirrored)
    if not cands or cands[0][0] > 30.0:
        raise CorrespondenceError(f"{name}: lattice directions do not fit the field orientation ({src})")
    B = cands[0][2]
    pos = _place_of(uvc[sq], lat, uvd)
    if pos is None or np.max(np.abs(pos - np.round(pos))) > 0.3:
        raise CorrespondenceError(f"{name}: the square does not sit on the dot lattice")
    pq_sq = np.round(pos).astype(np.int64)
    nat_sq = nat_t[target.kind[sel] == "square"]
    nat_sq = nat_sq[0] if len(nat_sq) else np.zeros(2, np.int64)
    o = nat_sq - B @ pq_sq
    lookup = {tuple(int(x) for x in nt): int(r) for nt, r in zip(nat_t, sel)}
    special_rows, special_t = _stepped_specials(target, uvc, lat, uvd, B, o, nat_t, sel, lookup, sq, nat_sq,
                                                tri, crs, name)
    rows, trows, n_out = _stepped_rows(target, lat, dots, B, o, lookup)
    for k, r in zip(special_rows, special_t):
        if r is not None:
            rows.append(int(k))
            trows.append(r)
    rows, trows, keep, rms = _checked(target, rows, trows, uvc, check_tol * lat.spacing_px, True, name)
    n_dropped = int((len(dots) - lat.mask.sum()) + n_out + (~keep).sum())
    rows, trows = rows[keep], trows[keep]
    info = {
        "target": "stepped-field",
        "orientation_from": src,
        "x_direction": xdir,
        "y_direction": ydir,
        "spacing_px": lat.spacing_px,
        "n_lattice": int(lat.mask.sum()),
        "n_outside_target": int(n_out),
        "n_failed_check": int((~keep).sum()),
    }
    return _build(markers, rows, target.ids[trows], target.xyz[trows], target.kind[trows], uvc, info, n_dropped, rms)


def _stepped_up(markers, target, uvc, sq, tri, crs, up_direction, name):
    """Image direction of the stepped field's +Y: triangle -> cross / square,
    else the detector's or the caller's up direction. Returns (ydir, source)."""
    lay = target.layout or {}
    tl, cl = int(lay.get("triangle_line", -2)), int(lay.get("cross_line", 2))
    ydir = None
    src = None
    if tri.size and crs.size:
        ydir, src = _unit(uvc[crs[0]] - uvc[tri[0]]) * np.sign(cl - tl), "triangle+cross"
    elif tri.size:
        ydir, src = _unit(uvc[sq] - uvc[tri[0]]) * np.sign(-tl), "triangle"
    elif crs.size:
        ydir, src = _unit(uvc[crs[0]] - uvc[sq]) * np.sign(cl), "cross"
    elif _get(markers, "up_direction") is not None:
        ydir, src = _unit(_get(markers, "up_direction")), "detector up_direction"
    elif up_direction is not None:
        ydir, src = _unit(up_direction), "given up_direction"
    if ydir is None or not np.all(np.isfinite(ydir)):
        raise CorrespondenceError(
            f"{name}: neither triangle nor cross visible and no up direction given; field orientation unknown"
        )
    return ydir, src


def _stepped_specials(target, uvc, lat, uvd, B, o, nat_t, sel, lookup, sq, nat_sq, tri, crs, name):
    """The square, triangle and cross rows with their target rows; the
    triangle and cross must sit on their own places (else CorrespondenceError)."""
    special_rows, special_t = [sq], [lookup.get(tuple(int(x) for x in nat_sq))]
    for kname, ks in (("triangle", tri), ("cross", crs)):
        want = nat_t[target.kind[sel] == kname]
        for k in ks[:1]:
            p = _place_of(uvc[k], lat, uvd)
            if p is None or not len(want):
                continue
            got = B @ np.round(p).astype(np.int64) + o
            if np.max(np.abs(p - np.round(p))) > 0.35 or not np.array_equal(got, want[0]):
                raise CorrespondenceError(
                    f"{name}: the {kname} is not where the square and lattice put it; refusing to assign"
                )
            special_rows.append(int(k))
            special_t.append(lookup.get(tuple(int(x) for x in want[0])))
    return special_rows, special_t


def _stepped_rows(target, lat, dots, B, o, lookup):
    """Marker and target rows of the lattice's dots on target dots (places
    outside the field or on a special marker are counted, not assigned)."""
    rows, trows = [], []
    n_out = 0
    for m in np.nonzero(lat.mask)[0]:
        nt = tuple(int(x) for x in (B @ lat.pq[m] + o))
        r = lookup.get(nt)
        if r is None or target.kind[r] != "dot":
            n_out += 1
            continue
        rows.append(int(dots[m]))
        trows.append(r)
    return rows, trows, n_out


# ----------------------------------------------------------------------------- glass field


def _size_groups(area, spacing_hint=None):
    """Split markers into size groups at jumps of the log area (factor >= 1.8)."""
    la = np.log2(np.maximum(area, 1e-9))
    o = np.argsort(la)
    gaps = np.diff(la[o])
    cut = np.nonzero(gaps > np.log2(1.8))[0]
    groups = np.split(o, cut + 1)
    return [g for g in groups if len(g)]


def assign_glass_field(markers, target, precorrection=None, *, x_direction=(1.0, 0.0), tol: float = 0.33,
                       check_tol: float = 0.25, mirrored: bool = False):
    """Assign the markers of one image of the 2D glass field (H Sec. 2.5.2).

    Markers are split by size (area jumps), the smallest group is class 0,
    the others are numbered by the ratio of their lattice spacing to class
    0's. Each class grows its own lattice; the field's +X is the lattice
    direction nearest ``x_direction`` (the field is set up square to the
    camera, H's normal case). The origin is class 0's upper-left dot, which
    must be seen to be the corner; the other classes are tied to class 0's
    centre.

    Raises
    ------
    CorrespondenceError
        No smallest dots, or their upper-left corner not visible, or
        inconsistent classes.
    """
    name = _name(markers)
    uv_obs, kind, area, axes, ang = _marker_arrays(markers)
    uvc = _corrected(markers, precorrection)
    dots = np.nonzero(kind == "dot")[0]
    if np.any(~np.isfinite(area[dots])):
        raise CorrespondenceError(f"{name}: marker areas missing; the glass field needs them for the size classes")
    groups = [dots[g] for g in _size_groups(area[dots])]
    groups = [g for g in groups if len(g) >= 6]
    if not groups:
        raise CorrespondenceError(f"{name}: no group of equally sized dots")
    pitches = list((target.layout or {}).get("pitches_mm", [0.5, 1.0, 2.0]))
    xdir = _unit(np.asarray(x_direction, dtype=np.float64))
    skipped = []
    groups, lats = _glass_lattices(groups, uvc, tol, name, skipped)
    s0 = lats[0].spacing_px
    classes = _glass_classes(lats, pitches, name)
    ctx = {"name": name, "target": target, "uvc": uvc, "uv_obs": uv_obs, "xdir": xdir, "mirrored": mirrored,
           "precorrection": precorrection, "img_size": _get(markers, "image_size"), "skipped": skipped}
    out_rows, out_trows = [], []
    centre_img = None
    n_out = 0
    class_info = {}
    for gi, (g, lat, c) in enumerate(sorted(zip(groups, lats, classes), key=lambda t: t[2])):
        res = _glass_class_rows(ctx, gi, g, lat, c, centre_img)
        if res is None:
            continue
        rows_c, trows_c, n_out_c, centre_img = res
        out_rows += rows_c
        out_trows += trows_c
        n_out += n_out_c
        class_info[str(c)] = {"n": len(rows_c), "spacing_px": lat.spacing_px}
    rows, trows = np.array(out_rows, np.int64), np.array(out_trows, np.int64)
    if len(rows) < 6:
        raise CorrespondenceError(f"{name}: only {len(rows)} markers could be assigned")
    # global check, tolerance by class spacing: use the smallest class's step in px
    tolpx = check_tol * s0
    keep, rms = _drop_worst_iter(target.xyz[trows], uvc[rows], tolpx, False, max_drop=max(3, len(rows) // 5))
    if keep.sum() < 0.8 * len(rows):
        raise CorrespondenceError(f"{name}: {len(rows) - keep.sum()} of {len(rows)} assigned markers fail the global check")
    n_dropped = int(len(dots) - len(rows) + (~keep).sum())
    rows, trows = rows[keep], trows[keep]
    info = {"target": "glass-field", "classes": class_info, "skipped": skipped, "x_direction": xdir, "n_failed_check": int((~keep).sum())}
    return _build(markers, rows, target.ids[trows], target.xyz[trows], target.kind[trows], uvc, info, n_dropped, rms)


def _glass_lattices(groups, uvc, tol, name, skipped):
    """A grown lattice per size group (a group other than the smallest that
    grows none is noted in ``skipped``). Returns (groups kept, lattices)."""
    lats, kept_groups = [], []
    for gi, g in enumerate(groups):
        try:
            lat = grow_lattice(uvc[g], tol=tol)
        except CorrespondenceError as exc:
            if gi == 0:
                raise CorrespondenceError(f"{name}: smallest dots ({len(g)}): {exc}") from None
            skipped.append(f"size group of {len(g)} dots not assigned: {exc}")
            continue
        lats.append(lat)
        kept_groups.append(g)
    return kept_groups, lats


def _glass_classes(lats, pitches, name):
    """Class of each size group from its lattice spacing against class 0's."""
    s0 = lats[0].spacing_px
    classes = [0]
    for lat in lats[1:]:
        ratio = lat.spacing_px / s0
        c = int(np.round(np.log2(ratio / (pitches[1] / pitches[0])) + 1)) if len(pitches) > 1 else -1
        classes.append(c)
    if len(set(classes)) != len(classes) or any(c < 0 or c >= len(pitches) for c in classes):
        raise CorrespondenceError(f"{name}: size groups do not match the field's classes (spacings {[l.spacing_px for l in lats]})")
    return classes


def _glass_class_rows(ctx, gi, g, lat, c, centre_img):
    """Marker and target rows of one size class (``gi``-th in class order):
    class 0 from its upper-left corner, the others tied to class 0's centre.
    Returns (rows, target rows, places outside the class, class 0's centre
    in the image) or None for a class left out (noted in ``skipped``)."""
    name, target, uvc = ctx["name"], ctx["target"], ctx["uvc"]
    sel = np.nonzero((target.classes == c) & (target.kind == "dot"))[0]
    nat_t, G, xy0, steps = _native(target, sel)
    uvg = uvc[g]
    A, b0 = _lattice_J(lat, uvg)
    cands = _candidates(A, G, steps, x_dir=ctx["xdir"], mirrored=ctx["mirrored"])
    if not cands or cands[0][0] > 40.0:
        if c == 0:
            raise CorrespondenceError(f"{name}: class 0 lattice does not fit the field orientation")
        ctx["skipped"].append(f"class {c}: lattice does not fit the field orientation")
        return None
    B = cands[0][2]
    placed = np.nonzero(lat.mask)[0]
    nat = lat.pq[placed] @ B.T
    if c == 0:
        if gi != 0:
            raise CorrespondenceError(f"{name}: the smallest dots (class 0) are not visible")
        o, centre_img = _glass_origin(ctx, lat, uvg, placed, nat, nat_t, B)
    else:
        if centre_img is None:
            raise CorrespondenceError(f"{name}: class {c} seen without the smallest dots")
        p = _place_of(centre_img, lat, uvg)
        ctr_nat = (nat_t.min(axis=0) + nat_t.max(axis=0)) / 2.0
        if p is None or np.max(np.abs(p - np.round(p))) > 0.3:
            ctx["skipped"].append(f"class {c}: lattice not centred on the smallest dots")
            return None
        o = np.round(ctr_nat).astype(np.int64) - B @ np.round(p).astype(np.int64)
    nat_all = nat + o
    lookup = {tuple(int(x) for x in nt): int(r) for nt, r in zip(nat_t, sel)}
    rows, trows, n_out = [], [], 0
    for m, nt in zip(placed, nat_all):
        r = lookup.get(tuple(int(x) for x in nt))
        if r is None:
            n_out += 1
            continue
        rows.append(int(g[m]))
        trows.append(r)
    return rows, trows, n_out, centre_img


def _glass_origin(ctx, lat, uvg, placed, nat, nat_t, B):
    """Offset of class 0's native places (its upper-left dot the origin, which
    must be seen to be the corner) and class 0's centre in the image."""
    name = ctx["name"]
    # corner: smallest native col and row (native row grows downwards in the image)
    cmin, rmin = nat[:, 0].min(), nat[:, 1].min()
    # is it the corner? the places left of / above it must be inside the image
    Bi = np.linalg.inv(B.astype(float))
    if ctx["img_size"] is None:
        w, h = ctx["uv_obs"].max(axis=0) + 1
    else:
        w, h = ctx["img_size"]
    sites = lat.sites()
    for axis_, val in ((0, cmin), (1, rmin)):
        edge = placed[nat[:, axis_] == val]
        for m in edge[:3]:
            nn = (B @ lat.pq[m]).astype(float)
            nn[axis_] -= 1
            pqo = Bi @ nn
            fit, _ = _local_affine(sites, uvg, tuple(np.round(pqo).astype(int)), min_pts=3, max_radius=4)
            if fit is None:
                raise CorrespondenceError(f"{name}: cannot check the corner of the smallest dots")
            pred_obs = fit[0] @ pqo + fit[1]
            if ctx["precorrection"] is not None:
                pred_obs = _uncorrect(ctx["precorrection"], pred_obs)
            marg = 0.5 * lat.spacing_px
            if not (marg <= pred_obs[0] <= w - 1 - marg and marg <= pred_obs[1] <= h - 1 - marg):
                raise CorrespondenceError(
                    f"{name}: the upper-left corner of the smallest dots is not visible; cannot fix the origin"
                )
    nat_min = nat_t.min(axis=0)
    o = nat_min - np.array([cmin, rmin])
    # class 0 centre in the image (target XY of the field centre)
    ctr_nat = (nat_t.min(axis=0) + nat_t.max(axis=0)) / 2.0
    pq_ctr = np.linalg.solve(B.astype(float), ctr_nat - o)
    fit, _ = _local_affine(lat.sites(), uvg, tuple(np.round(pq_ctr).astype(int)), min_pts=3, max_radius=6)
    if fit is None:
        raise CorrespondenceError(f"{name}: cannot locate the centre of the smallest dots")
    return o, fit[0] @ pq_ctr + fit[1]


def _uncorrect(pre, uvc, iters=20):
    """Invert the radial pre-correction for one or a few points (fixed point)."""
    uvc = np.asarray(uvc, dtype=np.float64)
    x = uvc.copy()
    for _ in range(iters):
        x = x + (uvc - pre.apply(x[None] if x.ndim == 1 else x).reshape(x.shape))
    return x


# ----------------------------------------------------------------------------- planar grids


def assign_grid(markers, target, precorrection=None, *, tol: float = 0.33, check_tol: float = 0.25,
                mirrored: bool = False, check: str = "poly"):
    """Assign a planar regular or hexagonal circle grid (BoofCV layout).

    The whole grid must be visible (its extent fixes the origin). Of the
    orientations the grid's symmetry allows, the one whose target +X points
    closest to image +u is chosen (a 180-degree symmetric grid has two
    equally valid labellings; BoofCV resolves the same ambiguity by a rule
    too).

    Parameters
    ----------
    check : "poly" or "homography"
        Global check model: cubic polynomial (absorbs lens distortion) or a
        plane homography (for pre-corrected or distortion-free views).

    Raises
    ------
    CorrespondenceError
        Not all dots seen, or an extent that fits no orientation.
    """
    name = _name(markers)
    uv_obs, kind, area, axes, ang = _marker_arrays(markers)
    uvc = _corrected(markers, precorrection)
    dots = np.nonzero(kind == "dot")[0]
    sel = np.nonzero(target.kind == "dot")[0]
    nat_t, G, xy0, steps = _native(target, sel)
    try:
        lat = grow_lattice(uvc[dots], tol=tol)
    except CorrespondenceError as exc:
        raise CorrespondenceError(f"{name}: {exc}") from None
    uvd = uvc[dots]
    A, _ = _lattice_J(lat, uvd)
    cands = _candidates(A, G, steps, x_dir=None, mirrored=mirrored, max_metric=np.inf)
    placed = np.nonzero(lat.mask)[0]
    if len(placed) < len(sel):
        raise CorrespondenceError(
            f"{name}: only {len(placed)} of the grid's {len(sel)} dots found on the lattice; the whole grid must be visible"
        )
    tset = {tuple(int(x) for x in nt): int(r) for nt, r in zip(nat_t, sel)}
    good = _grid_orientations(lat, placed, cands, nat_t, tset)
    flipped = False
    if not good:
        # the target file may describe the grid seen from its back (a mirrored
        # layout); for a plane that is the same points rotated 180 deg about Y
        cands = _candidates(A, G, steps, x_dir=None, mirrored=not mirrored, max_metric=np.inf)
        good = _grid_orientations(lat, placed, cands, nat_t, tset)
        flipped = bool(good)
    if not good:
        raise CorrespondenceError(f"{name}: the grown lattice fits the grid in no orientation")
    good.sort(key=lambda t: (round(t[0], 3), t[1]))
    angle, metric, B, o = good[0]
    nat = lat.pq[placed] @ B.T + o
    rows = dots[placed]
    trows = np.array([tset[tuple(int(x) for x in m)] for m in nat], dtype=np.int64)
    tolpx = check_tol * lat.spacing_px
    if check == "homography":
        keep, rms = _homography_check(target.xyz[trows, :2], uvc[rows], tolpx)
    else:
        keep, rms = _drop_worst_iter(target.xyz[trows], uvc[rows], tolpx, False, max_drop=max(3, len(rows) // 5))
    if keep.sum() < 0.8 * len(rows):
        raise CorrespondenceError(f"{name}: {len(rows) - keep.sum()} of {len(rows)} grid dots fail the global check")
    n_dropped = int(len(dots) - keep.sum())
    rows, trows = rows[keep], trows[keep]
    info = {"target": "circle-grid", "x_angle_deg": angle, "n_orientations": len(good), "check": check,
            "seen_from_back": flipped}
    return _build(markers, rows, target.ids[trows], target.xyz[trows], target.kind[trows], uvc, info, n_dropped, rms)


def _grid_orientations(lat, placed, cands, nat_t, tset):
    good = []
    for metric, _, B, L in cands:
        nat = lat.pq[placed] @ B.T
        o = nat_t.min(axis=0) - nat.min(axis=0)
        o2 = nat_t.max(axis=0) - nat.max(axis=0)
        if not np.array_equal(o, o2):
            continue
        mapped = nat + o
        if all(tuple(int(x) for x in m) in tset for m in mapped):
            ex = L @ np.array([1.0, 0.0])
            angle = float(np.degrees(np.arccos(np.clip(ex[0] / np.linalg.norm(ex), -1, 1))))
            good.append((angle, metric, B, o))
    return good


def circle_image_centres(H, xy, radius):
    """Centres of the images of circles (centres ``xy``, ``radius``, plane
    units) under the plane homography ``H``: with ``G = H diag-shift`` the
    image of the unit circle, the dual conic ``a a^T + b b^T - c c^T`` of its
    columns has the ellipse centre ``a a_z + b b_z - c c_z`` (homogeneous)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    r = np.broadcast_to(np.asarray(radius, np.float64), (len(xy),))
    H = np.asarray(H, np.float64)
    a = H[:, 0][None] * r[:, None]
    b = H[:, 1][None] * r[:, None]
    c = xy @ H[:, :2].T + H[:, 2][None]
    m = a * a[:, 2:3] + b * b[:, 2:3] - c * c[:, 2:3]
    return m[:, :2] / m[:, 2:3]


def homography_residual_px(xy, uv, radius=None, iterations: int = 5):
    """Residuals (px) of a least-squares plane homography xy -> uv (DLT, normalised).

    ``radius`` (plane units): ``uv`` are the centres of circles' image
    outlines; the fit then compares them with the circles' image centres
    (:func:`circle_image_centres`), the perspective bias removed by
    ``iterations`` rounds of re-fitting."""
    import cv2

    xy = np.asarray(xy, np.float64)
    uv = np.asarray(uv, np.float64)
    uvc = uv
    for _ in range(int(iterations) if radius is not None else 0):
        H, _ = cv2.findHomography(xy, uvc, 0)
        if H is None:
            return np.full(len(xy), np.inf)
        p = cv2.perspectiveTransform(xy.reshape(-1, 1, 2), H).reshape(-1, 2)
        uvc = uv - (circle_image_centres(H, xy, radius) - p)
    H, _ = cv2.findHomography(xy, uvc, 0)
    if H is None:
        return np.full(len(xy), np.inf)
    if radius is not None:
        return np.linalg.norm(circle_image_centres(H, xy, radius) - uv, axis=1)
    p = cv2.perspectiveTransform(xy.reshape(-1, 1, 2), H).reshape(-1, 2)
    return np.linalg.norm(p - uv, axis=1)


def _homography_check(xy, uv, tol_px):
    keep = np.ones(len(xy), dtype=bool)
    for _ in range(len(xy)):
        r = homography_residual_px(xy[keep], uv[keep])
        if r.max() <= tol_px:
            break
        idx = np.nonzero(keep)[0]
        keep[idx[np.argmax(r)]] = False
    r = homography_residual_px(xy[keep], uv[keep])
    return keep, float(np.sqrt(np.mean(r ** 2)))


# ----------------------------------------------------------------------------- dispatch


def assign(markers, target, precorrection=None, **options) -> Correspondences:
    """Assign one image's markers to ``target`` ids and nominal coordinates.

    Dispatches on the target's generator: stepped field, glass field,
    planar circle grid, and every other dot target (two-level plates,
    hexagonal plates, explicit marker lists) to :func:`assign_dot_target`.

    Raises
    ------
    CorrespondenceError
        The assignment cannot be made safely; the message names the image.
    """
    gen = (getattr(target, "layout", None) or {}).get("generator", getattr(target, "name", ""))
    if gen == "stepped-field":
        return assign_stepped_field(markers, target, precorrection, **options)
    if gen == "glass-field":
        return assign_glass_field(markers, target, precorrection, **options)
    if gen == "circle-grid":
        return assign_grid(markers, target, precorrection, **options)
    if hasattr(target, "kind") and hasattr(target, "lattice"):
        return assign_dot_target(markers, target, precorrection, **options)
    raise InputError(f"assign: target {getattr(target, 'name', target)!r} is not a dot target "
                     "(chessboards go to the Zhang baseline's corner detector)")


# ----------------------------------------------------------------------------- any dot target


def _target_layout(target):
    from microcal.targets.layout import cached_layout

    return cached_layout(target)




def _hypotheses(lat, uvd, uvc, kind, cands, frame, specials):
    """(B, o) labellings fixed by a detected special marker on a target special
    of its kind (``frame``: the lattice's ``basis_mm`` and ``origin_mm``)."""
    Gi = np.linalg.inv(frame.basis_mm.T)
    t_nat = {s.row: Gi @ (s.xy_mm - frame.origin_mm) for s in specials}
    hyps = {}
    for k in np.nonzero(kind != "dot")[0]:
        p = _place_of(uvc[k], lat, uvd)
        if p is None:
            continue
        for _metric, _x, B, L in cands:
            nk = B @ p
            for s in specials:
                if s.kind != kind[k]:
                    continue
                o = t_nat[s.row] - nk
                if np.max(np.abs(o - np.round(o))) > 0.3:
                    continue
                key = (tuple(B.ravel().tolist()), tuple(int(v) for v in np.round(o)))
                hyps.setdefault(key, (B, np.round(o).astype(np.int64), L))
    return list(hyps.values()), t_nat


def _score(h, lat, uvd, uvc, kind, specials, t_nat, lookup, up):
    B, o, L = h
    placed = np.nonzero(lat.mask)[0]
    nat = lat.pq[placed] @ B.T + o
    hits = sum(1 for m in nat if tuple(int(x) for x in m) in lookup)
    sp = []
    for k in np.nonzero(kind != "dot")[0]:
        p = _place_of(uvc[k], lat, uvd)
        if p is None:
            continue
        nk = B @ p + o
        for s in specials:
            if s.kind == kind[k] and np.max(np.abs(nk - t_nat[s.row])) < 0.3:
                sp.append((int(k), s.row))
                break
    y = L @ np.array([0.0, 1.0])
    up_ok = None if up is None else bool(np.dot(_unit(y), _unit(up)) > 0.8)
    return len({r for _, r in sp}), up_ok, hits, sp


def _x_angle_deg(L):
    ex = L @ np.array([1.0, 0.0])
    return float(np.degrees(np.arccos(np.clip(ex[0] / np.linalg.norm(ex), -1, 1))))


def _choose_labelling(scored, specials, name, up):
    """The best scored labelling, or CorrespondenceError when another explains
    the image as well (a single symmetric special marker: target +X nearest
    image +u). Returns (best, how the orientation was fixed)."""
    scored.sort(key=lambda t: t[0], reverse=True)
    best = scored[0]
    src = "special markers" + (" and the triangle's apex" if up is not None else "")
    if len(scored) < 2:
        return best, src
    second = scored[1]
    if not (second[0][:2] == best[0][:2] and second[0][2] >= best[0][2] - 1):
        return best, src
    rivals = [s for s in scored if s[0][:2] == best[0][:2] and s[0][2] >= best[0][2] - 1]
    single = len(specials) == 1 and specials[0].kind != "triangle"
    if not single:
        raise CorrespondenceError(
            f"{name}: {len(rivals)} labellings of the lattice explain the special markers equally well "
            f"(symmetric special markers?); refusing to guess")
    # one symmetric marker: target +X nearest image +u (as for circle grids)
    rivals.sort(key=lambda s: _x_angle_deg(s[1][2]))
    if len(rivals) > 1 and abs(_x_angle_deg(rivals[1][1][2]) - _x_angle_deg(rivals[0][1][2])) < 30:
        raise CorrespondenceError(f"{name}: the {specials[0].kind} and the lattice leave the orientation "
                                  "open and the image axes do not decide it; refusing to guess")
    return rivals[0], f"the {specials[0].kind} plus the lattice, symmetry resolved by target +X nearest image +u"


def _label_rows(lat, dots, B, o, lookup):
    """Marker rows and target rows of the placed dots under native = B pq + o."""
    rows, trows = [], []
    n_out = 0
    for m in np.nonzero(lat.mask)[0]:
        r = lookup.get(tuple(int(x) for x in (B @ lat.pq[m] + o)))
        if r is None:
            n_out += 1
            continue
        rows.append(int(dots[m]))
        trows.append(r)
    return rows, trows, n_out


def _checked(target, rows, trows, uvc, tol_px, with_z, name):
    """:func:`_drop_worst_iter` over the assigned markers; refuses an assignment
    of which more than a fifth fails. Returns (rows, trows, keep, rms)."""
    rows, trows = np.array(rows, dtype=np.int64), np.array(trows, dtype=np.int64)
    if len(rows) < 6:
        raise CorrespondenceError(f"{name}: only {len(rows)} markers could be assigned")
    keep, rms = _drop_worst_iter(target.xyz[trows], uvc[rows], tol_px, with_z, max_drop=max(3, len(rows) // 5))
    if keep.sum() < 0.8 * len(rows):
        raise CorrespondenceError(
            f"{name}: {len(rows) - keep.sum()} of {len(rows)} assigned markers fail the global check; refusing to assign")
    return rows, trows, keep, rms


def _orientation_candidates(lat, uvd, frame, mirrored, name, what):
    A, _ = _lattice_J(lat, uvd)
    cands = [c for c in _candidates(A, frame.basis_mm.T, frame.steps, x_dir=None, mirrored=mirrored, max_metric=0.9)
             if abs(round(np.linalg.det(c[2]))) == 1]
    if not cands:
        raise CorrespondenceError(f"{name}: the grown lattice matches the target's {what} lattice in no orientation")
    return cands


def _label_lattice(lat, uvd, uvc, kind, frame, specials, lookup, up, mirrored, name, what):
    """Best labelling (B, o, L) of one grown lattice by the special markers,
    with the special markers it explains; None when no special marker of
    ``specials`` is seen on it."""
    cands = _orientation_candidates(lat, uvd, frame, mirrored, name, what)
    hyps, t_nat = _hypotheses(lat, uvd, uvc, kind, cands, frame, specials)
    if not hyps:
        return None
    scored = []
    for h in hyps:
        n_sp, up_ok, hits, sp = _score(h, lat, uvd, uvc, kind, specials, t_nat, lookup, up)
        scored.append(((n_sp, 0 if up_ok is False else 1, hits), h, sp))
    best, src = _choose_labelling(scored, specials, name, up)
    return best[1], best[2], src, len(scored)


def assign_dot_target(markers, target, precorrection=None, *, tol: float = 0.33, check_tol: float = 0.08,
                      mirrored: bool = False, up_direction=None, lattice: Lattice | None = None, levels=None):
    """Assign the markers of one image of any dot target (two-level plates,
    square and hexagonal lattices, explicit marker lists).

    The dots grow one lattice (:func:`grow_lattice`; in a staggered
    two-level plate the nearest neighbours lie on the other level, so the
    lattice runs through both levels). The target's own lattice
    (:func:`microcal.targets.layout.describe`, derived from its coordinates)
    gives the labellings the lattice's symmetry allows; every detected
    special marker, placed at its fractional lattice place, proposes the
    offsets that put it on a target special marker of its kind. A labelling
    is scored by the special markers it explains, by the agreement of its
    +Y with the triangle's apex (``markers.up_direction``), and by the dots
    it puts on target dots. Two labellings that explain the image equally
    well are refused (never guessed), except for a single symmetric special
    marker (a square), where the target +X nearest image +u is taken, as
    for circle grids. Then the global check of the other targets
    (target XY(Z) -> image polynomial) drops outliers, here with
    ``check_tol`` 0.08 lattice steps (the plates' steps are 100 px and more:
    a quarter step would keep a centre 10 px off).

    A target whose levels have their own lattices (a different pitch per
    level) goes to :func:`_assign_per_level`; ``levels`` are its
    :func:`microcal.correspond.levels.split_levels` (from the pre-correction).

    Raises
    ------
    CorrespondenceError
        No special marker visible, an ambiguous labelling, too few dots, or
        an assignment that fails the global check.
    """
    name = _name(markers)
    uv_obs, kind, area, axes, ang = _marker_arrays(markers)
    uvc = _corrected(markers, precorrection)
    lay = _target_layout(target)
    dots = np.nonzero(kind == "dot")[0]
    if dots.size < 6:
        raise CorrespondenceError(f"{name}: only {dots.size} dots to assign")
    if not lay.specials:
        # no special marker at all: the whole grid must be seen, as for a circle grid
        import dataclasses

        grid = dataclasses.replace(target.subset(lay.dot_rows), lattice=lay.native,
                                   layout={"generator": "circle-grid"})
        return assign_grid(markers, grid, precorrection, tol=tol, mirrored=mirrored)
    if not np.any(kind != "dot"):
        raise CorrespondenceError(f"{name}: no special marker visible; the origin of target {target.name!r} is unknown")
    up = _get(markers, "up_direction")
    if up is None:
        up = up_direction
    if lay.level_lattices:
        return _assign_per_level(markers, target, lay, uvc, kind, dots, axes, ang, name, up,
                                 tol=tol, check_tol=check_tol, mirrored=mirrored, levels=levels)
    try:
        lat = lattice if lattice is not None else grow_lattice(
            uvc[dots], tol=tol, two_level=lay.lattice_kind == "staggered-two-level")
    except CorrespondenceError as exc:
        raise CorrespondenceError(f"{name}: {exc}") from None
    uvd = uvc[dots]
    lookup = {tuple(int(x) for x in n): int(r) for n, r in zip(lay.native, lay.dot_rows)}
    res = _label_lattice(lat, uvd, uvc, kind, lay, lay.specials, lookup, up, mirrored, name, lay.lattice_kind)
    if res is None:
        raise CorrespondenceError(f"{name}: no special marker sits where the target's lattice has one; refusing to assign")
    (B, o, L), sp, src, n_lab = res
    rows, trows, n_out = _label_rows(lat, dots, B, o, lookup)
    for k, r in sp:
        rows.append(k)
        trows.append(r)
    rows, trows, keep, rms = _checked(target, rows, trows, uvc, check_tol * lat.spacing_px, lay.n_levels > 1, name)
    n_dropped = int((len(dots) - lat.mask.sum()) + n_out + (~keep).sum())
    rows, trows = rows[keep], trows[keep]
    info = {
        "target": target.name,
        "lattice": lay.lattice_kind,
        "levels_z_mm": lay.level_z_mm,
        "orientation_from": src,
        "x_direction": _unit(L @ np.array([1.0, 0.0])),
        "y_direction": _unit(L @ np.array([0.0, 1.0])),
        "special_markers": [{"kind": str(kind[k]), "id": int(target.ids[r])} for k, r in sp],
        "n_labellings": n_lab,
        "spacing_px": lat.spacing_px,
        "n_lattice": int(lat.mask.sum()),
        "n_outside_target": int(n_out),
        "n_failed_check": int((~keep).sum()),
    }
    return _build(markers, rows, target.ids[trows], target.xyz[trows], target.kind[trows], uvc, info, n_dropped, rms)


# ----------------------------------------------------------------------------- a lattice per level


def _transfer_labelling(lat, uvd, ll, cands, ref, name):
    """Labelling (B, o, L) of a level that shows no special marker of its own,
    from a labelled level: the image -> target (X, Y) map of the labelled
    dots (quadratic) places this level's dots; their common offset from the
    level's lattice is the parallax between the levels, which must stay below
    a third of this level's pitch (else the level is left out: None)."""
    uv_ref, xy_ref, L_ref = ref
    c = uv_ref.mean(axis=0)
    s = float(np.max(np.abs(uv_ref - c))) or 1.0

    def design(u):
        x, y = ((u - c) / s).T
        return np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])

    sol, *_ = np.linalg.lstsq(design(uv_ref), xy_ref, rcond=None)
    placed = np.nonzero(lat.mask)[0]
    xy = design(uvd[placed]) @ sol
    frac = (xy - ll.origin_mm) @ np.linalg.inv(ll.basis_mm.T).T
    best = min(cands, key=lambda t: np.linalg.norm(t[3] - L_ref) / np.linalg.norm(L_ref))
    B, L = best[2], best[3]
    o_frac = np.median(frac - lat.pq[placed] @ B.T, axis=0)
    o = np.round(o_frac).astype(np.int64)
    if np.max(np.abs(o_frac - o)) > 1.0 / 3.0:
        return None
    return B, o, L


def _assign_per_level(markers, target, lay, uvc, kind, dots, axes, ang, name, up, *, tol, check_tol, mirrored,
                      levels=None):
    """:func:`assign_dot_target` for a target whose levels have their own
    lattices: the dots are split into levels (:func:`~microcal.correspond.levels.split_levels`),
    each level's lattice is labelled by the special markers on that level
    (same-level steps carry no parallax), a level without one of its own
    seen is labelled from a labelled level (:func:`_transfer_labelling`),
    and the global check runs over all levels together."""
    from microcal.correspond.levels import split_levels

    if levels is None:
        try:
            levels = split_levels(uvc[dots], axes[dots], ang[dots], lay, grow_lattice, grow_tol=tol, name=name)
        except CorrespondenceError as exc:
            raise CorrespondenceError(f"{name}: {exc}") from None
    by_level = {ll.level: ll for ll in lay.level_lattices}
    labelled, pending, srcs = {}, [], []
    for sp_ in levels:
        ll = by_level[sp_.level]
        lookup = {tuple(int(x) for x in n): int(r) for n, r in zip(ll.native, ll.dot_rows)}
        uvd = uvc[dots[sp_.index]]
        specials = [s for s in lay.specials if s.level == ll.level]
        what = f"level {ll.level} {ll.lattice_kind}"
        res = _label_lattice(sp_.lattice, uvd, uvc, kind, ll, specials, lookup, up, mirrored, name, what) \
            if specials else None
        if res is None:
            pending.append((sp_, ll, lookup, uvd))
            continue
        (B, o, L), sp, src, _ = res
        labelled[ll.level] = (sp_, ll, lookup, B, o, L, sp)
        srcs.append(f"level {ll.level}: {src}")
    if not labelled:
        raise CorrespondenceError(f"{name}: no special marker sits where the target's levels have one; refusing to assign")
    rows, trows, n_out, sp_all = [], [], 0, []
    for sp_, ll, lookup, B, o, L, sp in labelled.values():
        r, t, n = _label_rows(sp_.lattice, dots[sp_.index], B, o, lookup)
        rows += r
        trows += t
        n_out += n
        sp_all += sp
    ref = (uvc[rows], target.xyz[trows, :2], next(iter(labelled.values()))[5])
    skipped = []
    for sp_, ll, lookup, uvd in pending:
        cands = _orientation_candidates(sp_.lattice, uvd, ll, mirrored, name, f"level {ll.level} {ll.lattice_kind}")
        h = _transfer_labelling(sp_.lattice, uvd, ll, cands, ref, name)
        if h is None:
            skipped.append(f"level {ll.level}: no special marker of its own and a parallax near half its pitch")
            continue
        r, t, n = _label_rows(sp_.lattice, dots[sp_.index], h[0], h[1], lookup)
        rows += r
        trows += t
        n_out += n
        srcs.append(f"level {ll.level}: from the labelled levels")
    for k, r in sp_all:
        rows.append(k)
        trows.append(r)
    spacing = min(float(sp_.lattice.spacing_px) for sp_ in levels)
    rows, trows, keep, rms = _checked(target, rows, trows, uvc, check_tol * spacing, True, name)
    n_dropped = int(len(dots) - (len(rows) - len(sp_all)) + (~keep).sum())
    rows, trows = rows[keep], trows[keep]
    L = next(iter(labelled.values()))[5]
    info = {
        "target": target.name,
        "lattice": lay.lattice_kind,
        "levels_z_mm": lay.level_z_mm,
        "level_lattices": [{"level": int(s.level), "n_lattice": int(s.lattice.mask.sum()),
                            "spacing_px": float(s.lattice.spacing_px)} for s in levels],
        "orientation_from": "; ".join(srcs),
        "x_direction": _unit(L @ np.array([1.0, 0.0])),
        "y_direction": _unit(L @ np.array([0.0, 1.0])),
        "special_markers": [{"kind": str(kind[k]), "id": int(target.ids[r])} for k, r in sp_all],
        "skipped": skipped,
        "spacing_px": spacing,
        "n_outside_target": int(n_out),
        "n_failed_check": int((~keep).sum()),
    }
    return _build(markers, rows, target.ids[trows], target.xyz[trows], target.kind[trows], uvc, info, n_dropped, rms)
