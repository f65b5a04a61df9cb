"""Sub-pixel marker centres: the direct least-squares ellipse fit of
Fitzgibbon et al. (H ref. 21, in Halir and Flusser's stable form) on
sub-pixel iso-level edge points, the intensity-weighted centroid, and the
Cramer-Rao bound of a blurred disc's centre.

All work is done in small regions of interest (ROIs) around candidates, in
full-resolution pixel coordinates (docs/conventions.md).  The image-space
centre of an ellipse is the centre of the marker's *outline*; under
perspective or distortion it is biased against the projection of the
circle's centre (a calibration with conic projection corrects that), which
is why every marker also carries its conic (axes, angle).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import pi, sqrt

import cv2
import numpy as np

__all__ = [
    "fit_ellipse",
    "fit_ellipses_batch",
    "conics_to_ellipses",
    "conic_to_ellipse",
    "SubpixelResult",
    "refine_markers",
    "crb_disc_centre_px",
    "crb_disc_centre_numeric_px",
]


# --------------------------------------------------------------------------- ellipse fit
def fit_ellipse(xy: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray | None:
    """Direct least-squares ellipse fit (Fitzgibbon, Pilu, Fisher 1999; Halir-Flusser 1998).

    Parameters
    ----------
    xy : (N, 2) ndarray, N >= 6
        Points (u, v).
    weights : (N,) ndarray, optional
        Weights of the points' algebraic residuals (e.g. inverse variances).

    Returns
    -------
    conic : (6,) ndarray ``(A, B, C, D, E, F)`` of ``A u^2 + B uv + C v^2 + D u + E v + F = 0``
        in the input coordinates, or ``None`` when the fit is degenerate.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape[0] < 6:
        return None
    m = xy.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((xy - m) ** 2, axis=1))))
    if not s > 0:
        return None
    x = (xy[:, 0] - m[0]) / s
    y = (xy[:, 1] - m[1]) / s
    D1 = np.stack([x * x, x * y, y * y], axis=1)
    D2 = np.stack([x, y, np.ones_like(x)], axis=1)
    if weights is not None:
        sw = np.sqrt(np.asarray(weights, float))[:, None]
        D1 = D1 * sw
        D2 = D2 * sw
    S1 = D1.T @ D1
    S2 = D1.T @ D2
    S3 = D2.T @ D2
    try:
        T = -np.linalg.solve(S3, S2.T)
    except np.linalg.LinAlgError:
        return None
    M = S1 + S2 @ T
    M = np.array([M[2] / 2.0, -M[1], M[0] / 2.0])
    try:
        w, v = np.linalg.eig(M)
    except np.linalg.LinAlgError:
        return None
    v = np.real(v)
    cond = 4.0 * v[0] * v[2] - v[1] ** 2
    ok = np.nonzero(cond > 0)[0]
    if ok.size == 0:
        return None
    a1 = v[:, ok[0]]
    a2 = T @ a1
    A, B, C = a1
    D, E, F = a2
    # undo normalisation: x = (u - m0)/s, y = (v - m1)/s
    u0, v0 = m
    A2, B2, C2 = A / s**2, B / s**2, C / s**2
    D2_ = D / s - 2 * A2 * u0 - B2 * v0
    E2_ = E / s - 2 * C2 * v0 - B2 * u0
    F2_ = F + A2 * u0**2 + B2 * u0 * v0 + C2 * v0**2 - D / s * u0 - E / s * v0
    conic = np.array([A2, B2, C2, D2_, E2_, F2_])
    n = np.linalg.norm(conic)
    return conic / n if n > 0 else None


def _mono_idx() -> np.ndarray:
    exps = [(4, 0), (3, 1), (2, 2), (1, 3), (0, 4), (3, 0), (2, 1), (1, 2), (0, 3),
            (2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0)]
    row = [(2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0)]
    return np.array([[exps.index((a[0] + b[0], a[1] + b[1])) for b in row] for a in row])


_MONO_IDX = _mono_idx()


def fit_ellipses_batch(xy: np.ndarray, seg: np.ndarray, n_seg: int) -> np.ndarray:
    """:func:`fit_ellipse` for many point sets at once (vectorised over sets).

    Parameters
    ----------
    xy : (N, 2) points of all sets
    seg : (N,) int, set index of each point in ``0 .. n_seg - 1``
    n_seg : int

    Returns
    -------
    conics : (n_seg, 6), NaN rows where a set has < 6 points or is degenerate.
    """
    st = _scatter_state(xy, seg, n_seg)
    if st is None:
        return np.full((n_seg, 6), np.nan)
    return _conics_from_sums(st["sums"], st["good"], st["mean"], st["scale"])


def _scatter_state(xy, seg, n_seg):
    """Per-set normalisation (centroid, rms radius), the 15 monomials of every point
    and their per-set sums (None when no set has >= 6 points)."""
    xy = np.asarray(xy, float)
    seg = np.asarray(seg, int)
    cnt = np.bincount(seg, minlength=n_seg).astype(float)
    good = cnt >= 6
    if not good.any():
        return None
    c = np.maximum(cnt, 1.0)
    pu, pv = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    mu, mv = np.bincount(seg, pu, n_seg) / c, np.bincount(seg, pv, n_seg) / c
    m = np.stack([mu, mv], 1)
    du, dv = pu - mu[seg], pv - mv[seg]
    sc = np.sqrt(np.bincount(seg, du * du + dv * dv, n_seg) / c)
    good &= sc > 0
    sc = np.where(sc > 0, sc, 1.0)
    isc = sc[seg]
    x = du / isc
    y = dv / isc
    # the scatter matrix of the rows (x^2, xy, y^2, x, y, 1): its 36 entries are sums
    # of the 15 monomials x^a y^b, a + b <= 4, summed per set
    return {"sums": _seg_sums(x, y, seg, n_seg), "good": good, "mean": m, "scale": sc, "x": x, "y": y, "count": cnt}


def _seg_sums(x, y, seg, n_seg):
    """Per-set sums of the 15 monomials ``x^a y^b`` (a + b <= 4, order of ``_MONO_IDX``) -> (n_seg, 15)."""
    Ms = np.zeros((n_seg, 15))
    if seg.size == 0:
        return Ms
    x2, xy_, y2 = x * x, x * y, y * y
    cols = (x2 * x2, x2 * xy_, x2 * y2, xy_ * y2, y2 * y2, x2 * x, x2 * y, x * y2, y2 * y, x2, xy_, y2, x, y)
    if np.all(seg[1:] >= seg[:-1]):  # sets contiguous: reduceat per monomial
        starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
        at = seg[starts]
        for c, col in enumerate(cols):
            Ms[at, c] = np.add.reduceat(col, starts)
        Ms[at, 14] = np.diff(np.r_[starts, seg.size])
    else:
        for c, col in enumerate(cols):
            Ms[:, c] = np.bincount(seg, col, n_seg)
        Ms[:, 14] = np.bincount(seg, minlength=n_seg)
    return Ms


def _conics_from_sums(Ms, good, m, sc):
    """Halir-Flusser solution of every set from its monomial sums (normalised frame
    ``(p - m) / sc``), mapped back to image coordinates; NaN rows where not ``good``
    or degenerate."""
    n_seg = Ms.shape[0]
    out = np.full((n_seg, 6), np.nan)
    S = Ms[:, _MONO_IDX]                                               # (n_seg, 6, 6)
    S1, S2, S3 = S[:, :3, :3], S[:, :3, 3:], S[:, 3:, 3:]
    g = np.nonzero(good)[0]
    if g.size == 0:
        return out
    S1, S2, S3 = S1[g], S2[g], S3[g]
    det = np.linalg.det(S3)
    okd = np.abs(det) > 1e-12 * np.abs(S3).max(axis=(1, 2)) ** 3
    S3 = np.where(okd[:, None, None], S3, np.eye(3))
    T = -np.linalg.solve(S3, np.transpose(S2, (0, 2, 1)))              # (G, 3, 3)
    M = S1 + S2 @ T
    M = np.stack([M[:, 2] / 2.0, -M[:, 1], M[:, 0] / 2.0], axis=1)
    w, v = np.linalg.eig(M)
    v = np.real(v)
    cond = 4.0 * v[:, 0, :] * v[:, 2, :] - v[:, 1, :] ** 2             # (G, 3) per eigenvector
    has = (cond > 0).any(axis=1) & okd
    pick = np.argmax(cond > 0, axis=1)
    a1 = v[np.arange(len(g)), :, pick]                                 # (G, 3)
    a2 = np.einsum("gij,gj->gi", T, a1)
    A, B, C = a1.T
    Dd, E, F = a2.T
    u0, v0 = m[g, 0], m[g, 1]
    s_ = sc[g]
    A2, B2, C2 = A / s_**2, B / s_**2, C / s_**2
    D2_ = Dd / s_ - 2 * A2 * u0 - B2 * v0
    E2_ = E / s_ - 2 * C2 * v0 - B2 * u0
    F2_ = F + A2 * u0**2 + B2 * u0 * v0 + C2 * v0**2 - Dd / s_ * u0 - E / s_ * v0
    con = np.stack([A2, B2, C2, D2_, E2_, F2_], axis=1)
    nrm = np.linalg.norm(con, axis=1, keepdims=True)
    con = con / np.where(nrm > 0, nrm, 1.0)
    con[~has] = np.nan
    out[g] = con
    return out


def conics_to_ellipses(conics: np.ndarray):
    """Vectorised :func:`conic_to_ellipse`: (centres (K, 2), major (K,), minor (K,), angle_deg (K,)),
    NaN where a conic is not a real ellipse."""
    A, B, C, D, E, F = np.asarray(conics, float).T
    with np.errstate(invalid="ignore", divide="ignore"):
        den = B * B - 4 * A * C
        u0 = (2 * C * D - B * E) / den
        v0 = (2 * A * E - B * D) / den
        Fc = A * u0 * u0 + B * u0 * v0 + C * v0 * v0 + D * u0 + E * v0 + F
        tr = A + C
        disc = np.sqrt(np.maximum((A - C) ** 2 + B * B, 0.0))
        l1 = 0.5 * (tr - disc)
        l2 = 0.5 * (tr + disc)
        a2 = -Fc / l1
        b2 = -Fc / l2
        ok = (den < 0) & (a2 > 0) & (b2 > 0) & np.isfinite(a2) & np.isfinite(b2)
        semi_a = np.sqrt(np.where(ok, a2, np.nan))
        semi_b = np.sqrt(np.where(ok, b2, np.nan))
        major = 2 * np.maximum(semi_a, semi_b)
        minor = 2 * np.minimum(semi_a, semi_b)
        # direction of the major axis: eigenvector of [[A, B/2], [B/2, C]] with the smaller |eigenvalue| ratio
        lam_major = np.where(semi_a >= semi_b, l1, l2)
        ang = np.degrees(np.arctan2(lam_major - A, B / 2.0))
        ang = np.where(np.abs(B) < 1e-300, np.where(np.abs(lam_major - A) <= np.abs(lam_major - C), 0.0, 90.0), ang)
        ang = (ang + 90.0) % 180.0 - 90.0
    cen = np.stack([u0, v0], axis=1)
    cen[~ok] = np.nan
    ang = np.where(ok, ang, np.nan)
    return cen, major, minor, ang


def conic_to_ellipse(conic: np.ndarray) -> tuple[np.ndarray, float, float, float] | None:
    """Centre, full axis lengths and angle of the ellipse of a conic.

    Returns
    -------
    (centre (2,), major, minor, angle_deg) or ``None`` if the conic is not a real ellipse.
    ``angle_deg`` is the major axis direction, degrees from +u towards +v.
    """
    A, B, C, D, E, F = conic
    den = B * B - 4 * A * C
    if not den < 0:
        return None
    u0 = (2 * C * D - B * E) / den
    v0 = (2 * A * E - B * D) / den
    # value at centre
    Fc = A * u0 * u0 + B * u0 * v0 + C * v0 * v0 + D * u0 + E * v0 + F
    Mq = np.array([[A, B / 2], [B / 2, C]])
    lam, vec = np.linalg.eigh(Mq)
    if Fc == 0:
        return None
    ax2 = -Fc / lam
    if np.any(ax2 <= 0):
        return None
    semi = np.sqrt(ax2)
    i_major = int(np.argmax(semi))
    d = vec[:, i_major]
    ang = float(np.degrees(np.arctan2(d[1], d[0])))
    ang = (ang + 90.0) % 180.0 - 90.0
    return np.array([u0, v0]), float(2 * semi.max()), float(2 * semi.min()), ang


# --------------------------------------------------------------------------- per-ROI refinement
@dataclass
class SubpixelResult:
    """Sub-pixel results for N candidates (NaN rows where a fit failed).

    Attributes
    ----------
    uv_ellipse : (N, 2)  ellipse-fit centre of the half-contrast outline
    uv_centroid : (N, 2) intensity-weighted centroid (local plane background removed)
    axes_px : (N, 2)     (major, minor) full lengths of the fitted ellipse
    angle_deg : (N,)     major axis direction
    fit_rms_px : (N,)    rms geometric residual of the edge points
    contrast : (N,)      marker level above the local background (DN)
    n_edge : (N,) int    edge points used
    """

    uv_ellipse: np.ndarray
    uv_centroid: np.ndarray
    axes_px: np.ndarray
    angle_deg: np.ndarray
    fit_rms_px: np.ndarray
    contrast: np.ndarray
    n_edge: np.ndarray


_EL3 = np.ones((3, 3), np.uint8)


def _fit_batch(P, sg, K, w=None):
    if w is None:
        return fit_ellipses_batch(P, sg, K)
    # weighted: scale the rows (rare path, loop)
    out = np.full((K, 6), np.nan)
    for k in np.unique(sg):
        m = sg == k
        c = fit_ellipse(P[m], w[m])
        if c is not None:
            out[k] = c
    return out


def _residuals_batch(con, P, sg):
    """Geometric (Sampson-like) residual of each point to its set's conic."""
    ct = np.ascontiguousarray(np.asarray(con, float).T)
    u, v = P[:, 0], P[:, 1]
    A, B, C, D, E, F = (ct[i][sg] for i in range(6))
    val = A * u * u + B * u * v + C * v * v + D * u + E * v + F
    gu = 2 * A * u + B * v + D
    gv = B * u + 2 * C * v + E
    with np.errstate(invalid="ignore", divide="ignore"):
        return val / np.sqrt(gu * gu + gv * gv)


def _seg_median(vals, sg, K):
    """Lower median of ``vals`` per segment (NaN-free segments; empty -> NaN)."""
    out = np.full(K, np.nan)
    fin = np.isfinite(vals)
    v, s_ = vals[fin], sg[fin]
    if not v.size:
        return out
    starts = np.flatnonzero(np.r_[True, s_[1:] != s_[:-1]]) if np.all(s_[1:] >= s_[:-1]) else None
    if starts is not None and 200 * starts.size < v.size:
        # long contiguous segments: one partition of each segment's slice (exact)
        ends = np.r_[starts[1:], v.size]
        for k, a, b in zip(s_[starts].tolist(), starts.tolist(), ends.tolist()):
            q = (b - a - 1) // 2
            out[k] = np.partition(v[a:b], q)[q]
        return out
    # one float sort: segment index + a monotone map of the value into (0, 1)
    key = np.sort(s_ + (0.5 + np.arctan(v) / np.pi))
    s_ = np.floor(key).astype(int)
    v = np.tan((key - s_ - 0.5) * np.pi)
    cnt = np.bincount(s_, minlength=K)
    start = np.cumsum(cnt) - cnt
    has = cnt > 0
    out[has] = v[start[has] + (cnt[has] - 1) // 2]
    return out


def _quantile(a: np.ndarray, q: float) -> float:
    k = int(min(a.size - 1, max(0, round(q * (a.size - 1)))))
    return float(np.partition(a, k)[k])


def _outer_filled(me: np.ndarray) -> np.ndarray:
    """Region ``me`` with its holes filled (outer boundary only)."""
    cs, _ = cv2.findContours(me, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if len(cs) <= 1:
        return me
    filled = np.zeros_like(me)
    cs2, _ = cv2.findContours(me, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(filled, [max(cs2, key=cv2.contourArea)], -1, 1, -1)
    return filled


def _edge_crossings(r: np.ndarray, level: float, band: np.ndarray, weights: bool = False):
    """Sub-pixel points where ``r`` crosses ``level`` between 4-neighbour pixels
    whose both pixels lie in ``band`` (a ring around the marker's outer
    boundary), as (u, v) in ROI coordinates."""
    a = r - level
    pos = a >= 0
    out = []
    # horizontal neighbours (i, j) - (i, j + 1)
    m = (pos[:, :-1] != pos[:, 1:]) & band[:, :-1] & band[:, 1:]
    ii, jj = np.nonzero(m)
    wts = []
    if ii.size:
        a1, a2 = a[ii, jj], a[ii, jj + 1]
        t = a1 / (a1 - a2)
        out.append(np.stack([jj + t, ii.astype(float)], axis=1))
        if weights:
            wts.append((a1 - a2) ** 2)
    m = (pos[:-1, :] != pos[1:, :]) & band[:-1, :] & band[1:, :]
    ii, jj = np.nonzero(m)
    if ii.size:
        a1, a2 = a[ii, jj], a[ii + 1, jj]
        t = a1 / (a1 - a2)
        out.append(np.stack([jj.astype(float), ii + t], axis=1))
        if weights:
            wts.append((a1 - a2) ** 2)
    if not out:
        return None, None
    pts = np.concatenate(out, axis=0)
    if pts.shape[0] < 6:
        return None, None
    if not weights:
        return pts, None
    w = np.concatenate(wts).astype(np.float64)
    w /= max(float(w.mean()), 1e-300)
    return pts, w


def _closed_contour_around(contours, p):
    best = None
    best_len = 0
    for c in contours:
        if c.shape[0] < 6:
            continue
        if np.abs(c[0] - c[-1]).max() > 1e-6:
            continue  # open contour (touches the ROI border)
        # contains p ? (row, col) coordinates
        cc = c[:, ::-1].astype(np.float32)
        if cv2.pointPolygonTest(cc.reshape(-1, 1, 2), (float(p[0]), float(p[1])), False) < 0:
            continue
        if c.shape[0] > best_len:
            best, best_len = c, c.shape[0]
    return best


def conic_sampson_distance(conic, xy):
    """First-order geometric (Sampson) distance of points ``xy`` (N, 2) to the
    conic ``(A, B, C, D, E, F)``: its value over its gradient's length, signed."""
    A, B, C, D, E, F = conic
    u, v = xy[:, 0], xy[:, 1]
    val = A * u * u + B * u * v + C * v * v + D * u + E * v + F
    gu = 2 * A * u + B * v + D
    gv = B * u + 2 * C * v + E
    g = np.sqrt(gu * gu + gv * gv)
    return val / np.maximum(g, 1e-300)


def refine_markers(
    flat: np.ndarray,
    boxes: np.ndarray,
    seeds_uv: np.ndarray,
    margin_px: float | None = None,
    blur_px: float = 1.0,
    robust: bool = True,
    smooth_px: float = 1.0,
    weighted: bool = False,
) -> SubpixelResult:
    """Sub-pixel centres of bright markers in a shading-corrected image.

    For each candidate a ROI (its bounding box grown by ``margin_px``) is cut
    out; a plane fitted to the ground pixels of the ROI's border frame is subtracted, the marker
    level is the median of its inner pixels, and

    * the **ellipse** centre is the Fitzgibbon fit to the sub-pixel
      half-contrast iso-level crossings between neighbouring pixels (the
      points marching squares would give) in a band around the marker's outer
      boundary, with
      one robust re-fit that drops edge points more than
      ``max(3 x 1.4826 MAD, 0.15 px)`` from the first ellipse (dust, scratch
      bumps);
    * the **centroid** is the intensity-weighted centroid of
      ``clip(I / level, 0, 1)`` over the marker's region grown by the blur
      margin.

    Parameters
    ----------
    flat : (M, N) float32 ndarray
        Bright markers, ground roughly flat (see ``preprocess.shading_correction``).
    boxes : (K, 4) ndarray
        Full-resolution (u0, v0, w, h) boxes of the candidates.
    seeds_uv : (K, 2) ndarray
        A point inside each marker (e.g. its centroid).
    margin_px : float, optional
        ROI growth; default ``max(3 blur_px + 3, 0.12 x box size)``.
    blur_px : float
        Expected edge blur (Gaussian sigma, px); sets the margins.
    robust : bool
        Do the outlier-rejecting re-fit.
    smooth_px : float
        Gaussian sigma applied to the ROI before the edge crossings are
        interpolated (default 1 px, measured best on discs of 4-16 px radius
        with 0.5-1 px blur; 0 = none); a symmetric filter, it moves no centre but
        makes linear interpolation of sharp (under-sampled) edges exact-er.

    weighted : bool
        Weight each crossing by the squared intensity step across its pixel
        pair (its inverse variance, up to a constant: a crossing along a pair
        nearly parallel to the edge is poorly determined).  Measured worse on
        the simulator (0.0057 vs 0.0050 px on 10mm-2.4), so off by default.

    Returns
    -------
    SubpixelResult

    Notes
    -----
    Levels, plane, band and centroid are computed per ROI; the edge crossings
    of all markers at once on mosaics of the equal-width ROIs
    (:func:`_mosaic_crossings`) and the ellipse fits vectorised over markers
    (speed, docs/detection.md section 4).
    """
    K = boxes.shape[0]
    uv_c = np.full((K, 2), np.nan)
    contrast = np.full(K, np.nan)
    grow = int(np.ceil(2 * blur_px + 1))
    el_grow = _ellipse_el(grow)
    A0, B0, RW, RH, geo, usable = _roi_geometry(flat.shape, boxes, seeds_uv, margin_px, blur_px)
    # edge-crossing mosaics: the ROIs of equal width stacked with one empty row between
    # them, so the crossings of all markers come from a few whole-array operations
    groups: dict = {}
    row_off = np.zeros(K, np.int64)
    if not weighted:
        for k in np.nonzero(usable)[0]:
            g = groups.setdefault(int(RW[k]), [0, []])
            row_off[k] = g[0]
            g[0] += int(RH[k]) + 1
            g[1].append(k)
        mosaic = {w: (np.zeros((n, w), np.float32), np.zeros((n, w), bool)) for w, (n, _) in groups.items()}
    all_pts, all_seg, all_w = [], [], []
    frames: dict = {}
    xs_all = np.arange(max(flat.shape) + 1, dtype=np.float64)
    for k in np.nonzero(usable)[0].tolist():
        a0, b0, a1, b1, m, si, sj = geo[k]
        lv = _roi_level(flat[b0:b1, a0:a1], si, sj, m, el_grow, frames, xs_all)
        if lv is None:
            continue
        r, level, me_d, inner = lv
        rh = r.shape[0]
        contrast[k] = level
        # intensity-weighted centroid over the grown region
        wgt = np.multiply(r, np.float32(1.0 / level))
        np.clip(wgt, 0.0, 1.0, out=wgt)
        wgt *= me_d
        mo = cv2.moments(wgt)
        if mo["m00"] > 0:
            uv_c[k] = (mo["m10"] / mo["m00"] + a0, mo["m01"] / mo["m00"] + b0)
        # sub-pixel half-contrast edge points (the crossings marching squares would give)
        rc = cv2.GaussianBlur(r, (0, 0), smooth_px) if smooth_px > 0 else r
        if weighted:
            band = (me_d > 0) & (inner == 0)
            pts, pw = _edge_crossings(rc, 0.5 * level, band, weighted)
            if pts is None:
                continue
            all_pts.append(pts + (a0, b0))
            all_seg.append(np.full(pts.shape[0], k))
            all_w.append(pw)
        else:
            am, bm = mosaic[r.shape[1]]
            o = int(row_off[k])
            np.subtract(rc, np.float32(0.5 * level), out=am[o:o + rh])
            np.greater(me_d, inner, out=bm[o:o + rh])
    if not weighted and groups:
        P, sg = _mosaic_crossings(groups, mosaic, row_off, A0, B0, K)
        if P is not None:
            all_pts, all_seg = [P], [sg]
    uv_e, axes, ang, rms, n_edge = _fit_outlines(all_pts, all_seg, all_w, weighted, robust, K)
    return SubpixelResult(uv_e, uv_c, axes, ang, rms, contrast, n_edge)


def _roi_geometry(shape, boxes, seeds_uv, margin_px, blur_px):
    """ROI of every candidate (vectorised): ``(A0, B0, RW, RH, geo, usable)``
    with ``geo[k] = [a0, b0, a1, b1, margin, seed row, seed col]``."""
    H, W = shape
    K = boxes.shape[0]
    bx = np.asarray(boxes).astype(np.int64).reshape(-1, 4)
    if margin_px is not None:
        mm = np.full(K, int(np.ceil(margin_px)), np.int64)
    else:
        mm = np.ceil(np.maximum(3.0 * blur_px + 3, 0.12 * np.maximum(bx[:, 2], bx[:, 3]))).astype(np.int64)
    A0 = np.maximum(0, bx[:, 0] - mm)
    B0 = np.maximum(0, bx[:, 1] - mm)
    A1 = np.minimum(W, bx[:, 0] + bx[:, 2] + mm)
    B1 = np.minimum(H, bx[:, 1] + bx[:, 3] + mm)
    RW, RH = A1 - A0, B1 - B0
    usable = (RW >= 5) & (RH >= 5)
    seeds = np.asarray(seeds_uv, float).reshape(-1, 2)
    SI = np.clip(np.round(seeds[:, 1] - B0), 0, np.maximum(RH - 1, 0)).astype(np.int64)
    SJ = np.clip(np.round(seeds[:, 0] - A0), 0, np.maximum(RW - 1, 0)).astype(np.int64)
    geo = np.stack([A0, B0, A1, B1, mm, SI, SJ], 1).tolist()
    return A0, B0, RW, RH, geo, usable


def _roi_level(roi, si, sj, m, el_grow, frames, xs_all):
    """One ROI with its ground plane removed: ``(r, level, grown mask, inner
    mask)``, or None when the marker has no contrast there."""
    rh, rw = roi.shape
    # first split: halfway between the ROI's 5 % and 98 % grey levels
    qq = roi.flatten()  # own copy, partitioned in place
    n_roi = qq.size
    k05 = int(round(0.05 * (n_roi - 1)))
    k98 = int(round(0.98 * (n_roi - 1)))
    qq.partition(k05)
    lo = float(qq[k05])
    if k98 > k05:
        up = qq[k05 + 1:]  # the values above the 5 % level, a view
        up.partition(k98 - k05 - 1)
        hi = float(up[k98 - k05 - 1])
    else:
        hi = lo
    if not hi > lo:
        return None
    fg = np.greater(roi, 0.5 * (lo + hi)).view(np.uint8)
    ncc, lab = cv2.connectedComponents(fg, connectivity=8)
    lid = lab[si, sj]
    if lid == 0:
        # seed on a hole/edge: take the component with most pixels
        if ncc <= 1:
            return None
        lid = 1 + int(np.argmax(np.bincount(lab.ravel(), minlength=ncc)[1:]))
    me = np.equal(lab, lid).view(np.uint8)
    any_fg = cv2.dilate(fg, _EL3)
    # ground plane from a frame of width fw along the ROI border (markers excluded)
    fw = max(2, m // 2)
    key = (rh, rw, fw)
    frame = frames.get(key)
    if frame is None:
        frame = np.zeros(fg.shape, np.uint8)
        frame[:fw] = frame[-fw:] = 1
        frame[:, :fw] = frame[:, -fw:] = 1
        frames[key] = frame
    ground = np.greater(frame, any_fg).view(np.uint8)
    mg = cv2.moments(ground, binaryImage=True)
    if mg["m00"] < 12:
        ground = 1 - fg
        mg = cv2.moments(ground, binaryImage=True)
    r = None
    if mg["m00"] >= 12:
        mz = cv2.moments(roi * ground, binaryImage=False)
        # plane z = c0 + c1 x + c2 y (x, y pixel indices) by the normal equations from moments
        coef = _plane_from_moments(mg, mz)
        if coef is not None:
            plane = np.add((coef[0] + coef[1] * xs_all[:rw])[None, :], (coef[2] * xs_all[:rh])[:, None],
                           dtype=np.float32, casting="unsafe")
            r = np.subtract(roi, plane, out=plane)
    if r is None:
        r = roi - np.float32(lo)
    filled = _outer_filled(me)
    me_d = cv2.dilate(filled, el_grow)
    inner = cv2.erode(filled, el_grow)
    if ncc > 2:
        others = cv2.dilate(fg & (1 - me), _EL3) & (1 - me_d)
        if others.any():
            ob = others > 0
            r[ob] = np.minimum(r[ob], 0.0)
    innb = inner.view(bool)
    if innb.any():
        level = _quantile(r[innb], 0.5)
    else:
        level = float(np.max(r[me > 0]))
    if not level > 0:
        return None
    return r, level, me_d, inner


def _fit_outlines(all_pts, all_seg, all_w, weighted, robust, K):
    """Ellipse fits of all markers' edge points at once (vectorised), with one
    robust re-fit: ``(centres, axes, angles, rms, n_edge)``."""
    uv_e = np.full((K, 2), np.nan)
    axes = np.full((K, 2), np.nan)
    ang = np.full(K, np.nan)
    rms = np.full(K, np.nan)
    n_edge = np.zeros(K, int)
    if not all_pts:
        return uv_e, axes, ang, rms, n_edge
    P = np.concatenate(all_pts)
    sg = np.concatenate(all_seg)
    Wt = np.concatenate(all_w) if weighted else None
    st = None if weighted else _scatter_state(P, sg, K)
    if weighted:
        con = _fit_batch(P, sg, K, Wt)
    elif st is None:
        con = np.full((K, 6), np.nan)
    else:
        con = _conics_from_sums(st["sums"], st["good"], st["mean"], st["scale"])
    if robust:
        res = _residuals_batch(con, P, sg)
        med = _seg_median(res, sg, K)
        dev = np.abs(res - med[sg])
        mad = 1.4826 * _seg_median(dev, sg, K)
        keep = dev <= np.maximum(3.0 * mad, 0.15)[sg]
        keep |= ~np.isfinite(res)
        nk = np.bincount(sg[keep], minlength=K)
        redo = (nk >= 6) & (nk < np.bincount(sg, minlength=K))
        if redo.any():
            if st is None:
                sel = keep & redo[sg]
                con2 = _fit_batch(P[sel], sg[sel], K, None if Wt is None else Wt[sel])
            else:
                # the re-fit's sums are the first fit's minus those of the dropped points
                # (same normalisation frame: the direct fit is similarity-invariant)
                dr = ~keep & redo[sg]
                sums = st["sums"] - _seg_sums(st["x"][dr], st["y"][dr], sg[dr], K)
                con2 = _conics_from_sums(sums, redo & st["good"], st["mean"], st["scale"])
            ok2 = redo & np.isfinite(con2).all(axis=1)
            con[ok2] = con2[ok2]
            drop = ~keep & ok2[sg]
            P, sg = P[~drop], sg[~drop]
    cen, maj, mino, an = conics_to_ellipses(con)
    good = np.isfinite(cen).all(axis=1)
    uv_e[good] = cen[good]
    axes[good, 0] = maj[good]
    axes[good, 1] = mino[good]
    ang[good] = an[good]
    res = _residuals_batch(con, P, sg)
    fin = np.isfinite(res)
    cnt = np.bincount(sg[fin], minlength=K)
    ss = np.bincount(sg[fin], res[fin] ** 2, minlength=K)
    with np.errstate(invalid="ignore", divide="ignore"):
        r_ = np.sqrt(ss / cnt)
    rms[good] = r_[good]
    n_edge[good] = cnt[good]
    return uv_e, axes, ang, rms, n_edge


_EL_CACHE: dict = {}


def _ellipse_el(grow: int) -> np.ndarray:
    el = _EL_CACHE.get(grow)
    if el is None:
        el = _EL_CACHE[grow] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
    return el


def _plane_from_moments(mg: dict, mz: dict):
    """Least-squares plane ``z = c0 + c1 x + c2 y`` over a mask from ``cv2.moments`` of the
    mask (``mg``) and of the masked image (``mz``): the normal equations in coordinates
    centred on the mask's centroid, where they decouple into 1 + 2 x 2 (None when singular)."""
    n = mg["m00"]
    xm, ym = mg["m10"] / n, mg["m01"] / n
    a, b, c = mg["mu20"], mg["mu11"], mg["mu02"]
    det = a * c - b * b
    if not det > 1e-12 * max(a * c, 1e-300):
        return None
    z0 = mz["m00"]
    z1 = mz["m10"] - xm * z0  # sum (x - xm) z
    z2 = mz["m01"] - ym * z0
    c1 = (c * z1 - b * z2) / det
    c2 = (a * z2 - b * z1) / det
    return (z0 / n - c1 * xm - c2 * ym, c1, c2)


def _mosaic_crossings(groups, mosaic, row_off, A0, B0, K):
    """Half-level crossings of every marker from the width-grouped mosaics.

    Each mosaic holds ``a = smoothed ROI - level`` and the band of its markers,
    one empty (band-free) row between markers; a crossing is a 4-neighbour pair
    with a sign change whose both pixels are in the band.  Returns all points in
    image coordinates, each marker's horizontal crossings (row-major) then its
    vertical ones, as :func:`_edge_crossings` gives them per ROI, and markers
    with fewer than 6 points left out.
    """
    pts, seg, typ = [], [], []
    for w, (n, ks) in groups.items():
        a, band = mosaic[w]
        ks = np.asarray(ks, np.int64)
        rows_k = np.repeat(ks, np.diff(np.r_[row_off[ks], n]))  # marker of each mosaic row
        af = a.ravel()
        bf = band.ravel()
        pos = af >= 0
        # horizontal pairs (f, f + 1) on the flat mosaic, none across a row end
        m = (pos[:-1] != pos[1:]) & bf[:-1] & bf[1:]
        m[w - 1::w] = False
        f = np.flatnonzero(m)
        if f.size:
            ii, jj = np.divmod(f, w)
            a1, a2 = af[f], af[f + 1]
            t = a1 / (a1 - a2)
            kk = rows_k[ii]
            pts.append(np.stack([jj + t + A0[kk], (ii - row_off[kk] + B0[kk]).astype(float)], axis=1))
            seg.append(kk)
            typ.append(np.zeros(f.size, np.int8))
        # vertical pairs (f, f + w)
        m = (pos[:-w] != pos[w:]) & bf[:-w] & bf[w:]
        f = np.flatnonzero(m)
        if f.size:
            ii, jj = np.divmod(f, w)
            a1, a2 = af[f], af[f + w]
            t = a1 / (a1 - a2)
            kk = rows_k[ii]
            pts.append(np.stack([(jj + A0[kk]).astype(float), ii + t - row_off[kk] + B0[kk]], axis=1))
            seg.append(kk)
            typ.append(np.ones(f.size, np.int8))
    if not pts:
        return None, None
    P = np.concatenate(pts)
    sg = np.concatenate(seg)
    ty = np.concatenate(typ)
    order = np.lexsort((ty, sg))  # stable: per marker horizontal then vertical, each row-major
    P, sg = P[order], sg[order]
    cnt = np.bincount(sg, minlength=K)
    ok = cnt[sg] >= 6
    if not ok.all():
        P, sg = P[ok], sg[ok]
    return (P, sg) if sg.size else (None, None)


# --------------------------------------------------------------------------- Cramer-Rao bound
def crb_disc_centre_px(radius_px: float, blur_sigma_px: float, contrast_dn: float, noise_dn: float) -> float:
    """Cramer-Rao bound (standard deviation, px, per axis) of the centre of a blurred disc.

    Model: ``I(x) = b + A Phi((R - |x - x0|) / s)`` (a disc of radius R
    blurred by a Gaussian of sigma s, plus white Gaussian noise of sigma
    ``n`` per pixel, unit pixels, s << R).  With
    ``dI/du0 = (A / s) phi((R - r) / s) cos(theta)`` the Fisher information is

        F = (1 / n^2) sum_pixels (dI/du0)^2
          ~ (A^2 / n^2) (pi R / s^2) integral phi(t/s)^2 dt
          = sqrt(pi) A^2 R / (2 s n^2),

    so ``sigma_u0 >= n / A * sqrt(2 s / (sqrt(pi) R))``.  The nuisance
    parameters (A, b, R, s) are radially symmetric and decouple from u0.
    Pixel integration adds 1/12 px^2 to ``s^2`` (box of one pixel).

    Parameters
    ----------
    radius_px, blur_sigma_px, contrast_dn, noise_dn : float
    """
    s = sqrt(blur_sigma_px**2 + 1.0 / 12.0)
    return noise_dn / contrast_dn * sqrt(2.0 * s / (sqrt(pi) * radius_px))


def crb_disc_centre_numeric_px(
    radius_px: float, blur_sigma_px: float, contrast_dn: float, noise_dn: float, oversample: int = 8
) -> float:
    """The same bound by summing ``(dI/du0)^2`` over a pixel grid (pixel-integrated model).

    Checks the closed form of :func:`crb_disc_centre_px` without its
    large-radius approximation.
    """
    half = int(np.ceil(radius_px + 6 * blur_sigma_px + 3))
    n = 2 * half + 1
    o = oversample
    t = (np.arange(n * o) + 0.5) / o - 0.5 - half
    X, Y = np.meshgrid(t, t)
    r = np.hypot(X, Y)
    s = max(blur_sigma_px, 1e-6)
    phi = np.exp(-0.5 * ((radius_px - r) / s) ** 2) / (sqrt(2 * pi) * s)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(r > 0, contrast_dn * phi * X / r, 0.0)
    dpix = d.reshape(n, o, n, o).mean(axis=(1, 3))
    F = float(np.sum(dpix**2)) / noise_dn**2
    return 1.0 / sqrt(F)
