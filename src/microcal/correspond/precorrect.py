"""Geometry-based distortion pre-correction of marker positions (H Sec. 2.5.1, Eq. 15).

Radial coefficients k1..kn are estimated around a principal-point estimate
(the image centre by default) without any camera model or 3D coordinate:

- :func:`precorrect` minimises the sum over neighbour pairs of
  ``|alpha_ij - 90 deg|^2`` (H Eq. 15), alpha_ij being the angle at a marker
  between the vectors to two neighbours that are perpendicular on the target;
- :func:`precorrect_lines` minimises the distance of markers from the
  straight lines they lie on (the criterion discorpy uses), for planar
  regular grids.

The correction is H Eq. 4 on normalised radii,
``uv_corr = centre + d * (1 + k1 rho^2 + k2 rho^4 + ...)`` with
``d = uv - centre`` and ``rho = |d| / scale_px``. The coefficients are only a
starting point for a calibration, never a calibration result.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from microcal.errors import DegenerateGeometryError, InputError

__all__ = [
    "PreCorrection",
    "apply_radial",
    "angle_errors_deg",
    "right_angle_triples_knn",
    "straightness_px",
    "precorrect",
    "precorrect_lines",
]

NOTE = (
    "pre-correction coefficients are a starting point only: they come from the "
    "marker geometry (H Eq. 15), not from a calibration"
)


@dataclass
class PreCorrection:
    """Result of a geometry-based pre-correction (one image).

    Attributes
    ----------
    k : tuple of float
        Radial coefficients on ``rho = r / scale_px`` (H Eq. 4 form,
        observed -> corrected).
    centre_px : (2,) ndarray
        Centre of the correction (principal-point estimate), px.
    scale_px : float
        Normalising radius, px.
    angle_error_deg : list of float
        Mean ``|alpha - 90 deg|`` over the pairs, before (entry 0) and after
        each iteration (best value so far). For :func:`precorrect_lines` the
        angle error of the right-angle triples if given, else empty.
    uv_corrected : (N, 2) ndarray
        Corrected marker positions, px.
    criterion : str
        ``"angles"`` (H Eq. 15) or ``"straightness"``.
    n_pairs : int
        Number of neighbour pairs (or line points) used.
    straightness_px : list of float
        RMS distance of the markers from their lines before/after (line
        criterion only; otherwise empty).
    iterations : int
        Number of solver iterations (residual evaluations).
    time_s : float
        Wall time of the estimation.
    note : str
        Says the coefficients are a starting point for calibration only.
    """

    k: tuple
    centre_px: np.ndarray
    scale_px: float
    angle_error_deg: list
    uv_corrected: np.ndarray
    criterion: str = "angles"
    n_pairs: int = 0
    straightness_px: list = field(default_factory=list)
    iterations: int = 0
    time_s: float = 0.0
    note: str = NOTE

    def apply(self, uv) -> np.ndarray:
        """Correct other points ``uv`` (N, 2) with the same coefficients."""
        return apply_radial(uv, self.k, self.centre_px, self.scale_px)

    def as_distortion(self, principal_distance_px: float):
        """The coefficients as a :class:`microcal.camera.distortion.Distortion`
        (``convention="undistort"``, normalised by ``principal_distance_px``).

        Only a starting point: the centre is a principal-point estimate.
        """
        from microcal.camera.distortion import Distortion

        q = float(principal_distance_px) / float(self.scale_px)
        k = tuple(float(kn) * q ** (2 * (n + 1)) for n, kn in enumerate(self.k))
        return Distortion(k=k, convention="undistort")

    def to_dict(self) -> dict:
        return {
            "criterion": self.criterion,
            "k": [float(x) for x in self.k],
            "centre_px": [float(x) for x in self.centre_px],
            "scale_px": float(self.scale_px),
            "angle_error_deg": [float(x) for x in self.angle_error_deg],
            "straightness_px": [float(x) for x in self.straightness_px],
            "n_pairs": int(self.n_pairs),
            "iterations": int(self.iterations),
            "time_s": float(self.time_s),
            "note": self.note,
        }

    @classmethod
    def from_dict(cls, d: dict, uv_corrected=None) -> "PreCorrection":
        try:
            return cls(
                k=tuple(float(x) for x in d["k"]),
                centre_px=np.asarray(d["centre_px"], dtype=np.float64),
                scale_px=float(d["scale_px"]),
                angle_error_deg=list(d.get("angle_error_deg", [])),
                uv_corrected=np.zeros((0, 2)) if uv_corrected is None else np.asarray(uv_corrected, float),
                criterion=d.get("criterion", "angles"),
                n_pairs=int(d.get("n_pairs", 0)),
                straightness_px=list(d.get("straightness_px", [])),
                iterations=int(d.get("iterations", 0)),
                time_s=float(d.get("time_s", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"precorrection: bad dictionary ({exc})") from None


def _as_uv(uv, name="uv") -> np.ndarray:
    a = np.asarray(uv, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"{name}: expected an (N, 2) array, got shape {a.shape}")
    return a


def apply_radial(uv, k, centre_px, scale_px) -> np.ndarray:
    """H Eq. 4 on normalised radii: ``centre + d (1 + sum k_n rho^(2n))``.

    Parameters
    ----------
    uv : (N, 2) array_like
        Observed positions, px.
    k : sequence of float
        Coefficients k1..kn.
    centre_px : (2,) array_like
        Centre, px.
    scale_px : float
        Normalising radius, px.

    Returns
    -------
    (N, 2) ndarray
        Corrected positions, px.
    """
    uv = np.asarray(uv, dtype=np.float64)
    c = np.asarray(centre_px, dtype=np.float64)
    d = uv - c
    rho2 = np.sum(d * d, axis=-1) / float(scale_px) ** 2
    f = np.ones_like(rho2)
    p = np.ones_like(rho2)
    for kn in k:
        p = p * rho2
        f = f + kn * p
    return c + d * f[..., None]


def angle_errors_deg(uv, triples) -> np.ndarray:
    """Signed ``alpha - 90 deg`` for each triple (centre, a, b) (H Eq. 9).

    alpha is the angle at ``uv[centre]`` between the vectors to ``uv[a]``
    and ``uv[b]``.
    """
    uv = np.asarray(uv, dtype=np.float64)
    t = np.asarray(triples, dtype=np.int64)
    v1 = uv[t[:, 1]] - uv[t[:, 0]]
    v2 = uv[t[:, 2]] - uv[t[:, 0]]
    c = np.sum(v1 * v2, axis=1) / (np.linalg.norm(v1, axis=1) * np.linalg.norm(v2, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0))) - 90.0


def right_angle_triples_knn(uv, k_neighbours: int = 8, tol_deg: float = 10.0, ratio_tol: float = 0.2) -> np.ndarray:
    """Neighbour pairs that form a right angle at a marker (H Eqs. 9, 10, 13).

    For every marker and every pair of its ``k_neighbours`` nearest
    neighbours, keep the pair when the two vectors have nearly equal length
    (``1 - ratio_tol <= |v_a| / |v_b| <= 1 + ratio_tol``) and form an angle
    within ``90 +- tol_deg`` degrees. Suited to square lattices (2D field,
    regular grids); the stepped field and hexagonal grids should use the
    lattice-based triples of :mod:`microcal.correspond.assign`.

    Returns
    -------
    (M, 3) ndarray of int
        Rows (centre, a, b) with a < b.
    """
    uv = _as_uv(uv)
    n = len(uv)
    if n < 5:
        raise DegenerateGeometryError(f"right-angle pairs: only {n} markers, need at least 5")
    kk = min(k_neighbours + 1, n)
    dist, idx = cKDTree(uv).query(uv, k=kk)
    out = []
    lo, hi = 1.0 - ratio_tol, 1.0 + ratio_tol
    for a in range(1, kk):
        for b in range(a + 1, kk):
            ia, ib = idx[:, a], idx[:, b]
            v1 = uv[ia] - uv
            v2 = uv[ib] - uv
            n1 = np.linalg.norm(v1, axis=1)
            n2 = np.linalg.norm(v2, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                r = n1 / n2
                ang = np.degrees(np.arccos(np.clip(np.sum(v1 * v2, axis=1) / (n1 * n2), -1, 1)))
            ok = (r >= lo) & (r <= hi) & (np.abs(ang - 90.0) <= tol_deg) & (n1 > 0) & (n2 > 0)
            ok &= np.isfinite(dist[:, a]) & np.isfinite(dist[:, b])
            c = np.nonzero(ok)[0]
            out.append(np.stack([c, np.minimum(ia[c], ib[c]), np.maximum(ia[c], ib[c])], axis=1))
    t = np.concatenate(out, axis=0) if out else np.zeros((0, 3), np.int64)
    if len(t):
        t = np.unique(t, axis=0)
    return t.astype(np.int64)


def _line_index(lines):
    """Concatenated indices, segment id per point and segment starts of a line list."""
    lines = [np.asarray(ln, dtype=np.int64) for ln in lines]
    if not lines:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    idx = np.concatenate(lines)
    seg = np.concatenate([np.full(len(ln), i) for i, ln in enumerate(lines)])
    return idx, seg, len(lines)


def _straightness(uv, idx, seg, nseg):
    p = uv[idx]
    cnt = np.bincount(seg, minlength=nseg).astype(float)
    mx = np.bincount(seg, p[:, 0], nseg) / cnt
    my = np.bincount(seg, p[:, 1], nseg) / cnt
    qx, qy = p[:, 0] - mx[seg], p[:, 1] - my[seg]
    sxx = np.bincount(seg, qx * qx, nseg)
    syy = np.bincount(seg, qy * qy, nseg)
    sxy = np.bincount(seg, qx * qy, nseg)
    th = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of the line (largest spread)
    return -qx * np.sin(th)[seg] + qy * np.cos(th)[seg]


def straightness_px(uv, lines) -> np.ndarray:
    """Signed perpendicular distance (px) of each line point from the
    total-least-squares line through its line's points.

    Parameters
    ----------
    uv : (N, 2) array_like
    lines : list of int arrays
        Indices of the points on each line (at least 3 each).

    Returns
    -------
    ndarray
        Distances concatenated over the lines, in the order given.
    """
    uv = np.asarray(uv, dtype=np.float64)
    idx, seg, nseg = _line_index(lines)
    if nseg == 0:
        return np.zeros(0)
    return _straightness(uv, idx, seg, nseg)


def _line_spacing(uv, idx, seg, nseg):
    p = uv[idx]
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    same = seg[1:] == seg[:-1]
    return np.bincount(seg[1:][same], d[same], nseg) / np.maximum(np.bincount(seg[1:][same], minlength=nseg), 1)


def _default_centre_scale(uv, image_size, centre):
    if image_size is not None:
        w, h = float(image_size[0]), float(image_size[1])
        c0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        scale = 0.5 * np.hypot(w, h)
    else:
        c0 = uv.mean(axis=0)
        scale = float(np.max(np.linalg.norm(uv - c0, axis=1)))
    if centre is not None:
        c0 = np.asarray(centre, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(c0)) or scale <= 0:
        raise InputError("precorrect: bad centre or image size")
    return c0, float(scale)


class _Recorder:
    """Residual wrapper that records the mean angle error of every evaluation."""

    def __init__(self, fn, metric):
        self.fn = fn
        self.metric = metric
        self.history = []

    def __call__(self, x):
        r = self.fn(x)
        self.history.append(self.metric(x, r))
        return r


def _fd_jacobian(fn, x, h=1e-6):
    r0 = fn(x)
    J = np.empty((r0.size, x.size))
    for i in range(x.size):
        xp = x.copy()
        step = h * max(1.0, abs(x[i]))
        xp[i] += step
        J[:, i] = (fn(xp) - r0) / step
    return J


def _solver_options(n_k, fit_centre):
    """Levenberg-Marquardt for k only; with the centre, a trust region that keeps the
    centre within 0.2 normalising radii of its estimate (a far-away centre with large
    k can also straighten lines: a spurious minimum)."""
    if not fit_centre:
        return {"method": "lm"}
    lo = np.r_[np.full(n_k, -np.inf), -2.0, -2.0]
    hi = np.r_[np.full(n_k, np.inf), 2.0, 2.0]
    return {"method": "trf", "bounds": (lo, hi)}


def precorrect(
    uv,
    image_size=None,
    n_k: int = 4,
    centre=None,
    neighbours="auto",
    *,
    fit_centre: bool = False,
    reselect: int = 2,
    max_iterations: int = 50,
) -> PreCorrection:
    """Estimate radial pre-correction coefficients from right angles (H Eq. 15).

    Parameters
    ----------
    uv : (N, 2) array_like
        Observed marker centres, px.
    image_size : (width, height) or None
        Sets the default centre (image centre) and the normalising radius
        (half the image diagonal).
    n_k : int
        Number of radial coefficients (0..4; 0 only reports the angle error).
    centre : (2,) array_like or None
        Principal-point estimate; the image centre if None.
    neighbours : "auto" or (M, 3) int array
        "auto": right-angle pairs of nearest neighbours selected as H Eq. 13
        (:func:`right_angle_triples_knn`), selected again on the corrected
        positions ``reselect`` times. An array: triples (centre, a, b) whose
        vectors are perpendicular on the target (e.g. from
        :func:`microcal.correspond.assign.lattice_right_angle_triples`).
    fit_centre : bool
        Also estimate the centre (off by default, as H).
    reselect : int
        Rounds of pair re-selection for ``neighbours="auto"``.
    max_iterations : int
        Iteration limit of the least-squares solver per round.

    Returns
    -------
    PreCorrection
        ``angle_error_deg[0]`` is the mean error before, the following
        entries the best value after each solver iteration.

    Raises
    ------
    DegenerateGeometryError
        Fewer than ``n_k + 2`` right-angle pairs.
    """
    import time

    t0 = time.perf_counter()
    uv = _as_uv(uv)
    if not 0 <= int(n_k) <= 4:
        raise InputError(f"precorrect: n_k must be 0..4, got {n_k}")
    n_k = int(n_k)
    c0, scale = _default_centre_scale(uv, image_size, centre)
    auto = isinstance(neighbours, str)
    if auto and neighbours != "auto":
        raise InputError(f"precorrect: neighbours must be 'auto' or an (M, 3) array, got {neighbours!r}")
    triples = right_angle_triples_knn(uv) if auto else np.asarray(neighbours, dtype=np.int64).reshape(-1, 3)
    n_par = n_k + (2 if fit_centre else 0)
    if len(triples) < max(n_par + 2, 3):
        raise DegenerateGeometryError(
            f"precorrect: only {len(triples)} right-angle neighbour pairs, need at least {max(n_par + 2, 3)}"
        )
    x = np.zeros(n_par)

    def unpack(x):
        k = tuple(x[:n_k])
        c = c0 + x[n_k:] * scale * 0.1 if fit_centre else c0
        return k, c

    history = []
    iterations = 0
    rounds = (reselect + 1) if auto else 1
    for rnd in range(rounds):
        tri = triples

        def fun(x, tri=tri):
            k, c = unpack(x)
            return angle_errors_deg(apply_radial(uv, k, c, scale), tri)

        def metric(x, r):
            return float(np.mean(np.abs(r)))

        if rnd == 0:
            history.append(metric(x, fun(x)))
        if n_par:
            rec = _Recorder(fun, metric)
            res = least_squares(rec, x, jac=lambda x, fun=fun: _fd_jacobian(fun, x), max_nfev=max_iterations,
                                **_solver_options(n_k, fit_centre))
            x = res.x
            iterations += len(rec.history)
            best = history[-1] if history else np.inf
            for h in rec.history:
                best = min(best, h)
                history.append(best)
        if auto and rnd + 1 < rounds:
            k, c = unpack(x)
            new = right_angle_triples_knn(apply_radial(uv, k, c, scale))
            if len(new) == len(triples) and np.array_equal(new, triples):
                break
            if len(new) >= max(n_par + 2, 3):
                triples = new
                # restart the history on the new pair set: report its error at the current x
                history.append(float(np.mean(np.abs(angle_errors_deg(apply_radial(uv, k, c, scale), triples)))))
    k, c = unpack(x)
    return PreCorrection(
        k=tuple(float(v) for v in k),
        centre_px=np.asarray(c, dtype=np.float64),
        scale_px=scale,
        angle_error_deg=history,
        uv_corrected=apply_radial(uv, k, c, scale),
        criterion="angles",
        n_pairs=int(len(triples)),
        iterations=iterations,
        time_s=time.perf_counter() - t0,
    )


def precorrect_lines(
    uv,
    lines,
    image_size=None,
    n_k: int = 4,
    centre=None,
    *,
    fit_centre: bool = False,
    triples=None,
    max_iterations: int = 100,
) -> PreCorrection:
    """Estimate radial coefficients that make the given lines straight.

    The straightness variant for planar regular grids (the criterion of
    discorpy): minimises the perpendicular distance of each point from the
    best line through its line's points, divided by the line's mean point
    spacing (so that shrinking the image is no solution).

    Parameters
    ----------
    uv : (N, 2) array_like
        Observed positions, px.
    lines : list of int arrays
        Indices of the points of each straight target line (>= 3 points).
    image_size, n_k, centre, fit_centre
        As :func:`precorrect`.
    triples : (M, 3) int array or None
        Right-angle triples, only to report the angle error before/after.
    max_iterations : int
        Solver iteration limit.

    Returns
    -------
    PreCorrection
        ``criterion="straightness"``; ``straightness_px`` holds the RMS
        distance before and after (in px at the scale of the input).
    """
    import time

    t0 = time.perf_counter()
    uv = _as_uv(uv)
    if not 0 <= int(n_k) <= 4:
        raise InputError(f"precorrect_lines: n_k must be 0..4, got {n_k}")
    n_k = int(n_k)
    lines = [np.asarray(ln, dtype=np.int64) for ln in lines if len(ln) >= 3]
    npts = sum(len(ln) for ln in lines)
    if len(lines) < 3 or npts < n_k + 5:
        raise DegenerateGeometryError(f"precorrect_lines: only {len(lines)} lines of >= 3 points")
    c0, scale = _default_centre_scale(uv, image_size, centre)
    n_par = n_k + (2 if fit_centre else 0)
    idx, seg, nseg = _line_index(lines)
    spacing0 = _line_spacing(uv, idx, seg, nseg)

    def unpack(x):
        k = tuple(x[:n_k])
        c = c0 + x[n_k:] * scale * 0.1 if fit_centre else c0
        return k, c

    def fun(x):
        k, c = unpack(x)
        p = apply_radial(uv, k, c, scale)
        sp = _line_spacing(p, idx, seg, nseg)
        return _straightness(p, idx, seg, nseg) / sp[seg] * spacing0[seg]

    x = np.zeros(n_par)
    s_before = float(np.sqrt(np.mean(fun(x) ** 2)))
    iterations = 0
    if n_par:
        rec = _Recorder(fun, lambda x, r: float(np.sqrt(np.mean(r * r))))
        res = least_squares(rec, x, jac=lambda x: _fd_jacobian(fun, x), max_nfev=max_iterations,
                            **_solver_options(n_k, fit_centre))
        x = res.x
        iterations = len(rec.history)
    k, c = unpack(x)
    corr = apply_radial(uv, k, c, scale)
    s_after = float(np.sqrt(np.mean(fun(x) ** 2)))
    ang = []
    if triples is not None and len(triples):
        ang = [float(np.mean(np.abs(angle_errors_deg(uv, triples)))),
               float(np.mean(np.abs(angle_errors_deg(corr, triples))))]
    return PreCorrection(
        k=tuple(float(v) for v in k),
        centre_px=np.asarray(c, dtype=np.float64),
        scale_px=scale,
        angle_error_deg=ang,
        uv_corrected=corr,
        criterion="straightness",
        n_pairs=int(npts),
        straightness_px=[s_before, s_after],
        iterations=iterations,
        time_s=time.perf_counter() - t0,
    )
