"""Brown–Conrady lens distortion (radial k1..k4, tangential t1, t2) on
normalised image coordinates, in both directions and both conventions.

Coordinates are normalised as in docs/conventions.md:
``x = (u - h_x - s y) / c_x``, ``y = (v - h_y) / c_y``.  With
``r2 = x**2 + y**2`` and ``g = 1 + k1 r2 + k2 r2**2 + k3 r2**3 + k4 r2**4``
the two conventions are

``"undistort"`` (H Eq. 6, observed -> ideal), evaluated on the *observed*
point ``(x, y)``::

    x_ideal = x g + t1 (3 x**2 + y**2) + 2 t2 x y
    y_ideal = y g + 2 t1 x y + t2 (x**2 + 3 y**2)

``"opencv"`` (the forward model of ``cv2.projectPoints``, ideal -> observed),
evaluated on the *ideal* point, with ``p1 = t1``, ``p2 = t2``::

    x_obs = x g + 2 p1 x y + p2 (r2 + 2 x**2)
    y_obs = y g + p1 (r2 + 2 y**2) + 2 p2 x y

``k4`` (the ``r**8`` term) is our extension of OpenCV's polynomial; OpenCV's
own ``k4..k6`` are the rational model's denominator and are not supported.

The two tangential forms are the same polynomials with the coefficients
swapped: H's ``t1`` multiplies ``3 x**2 + y**2`` in x, which is what OpenCV's
``p2`` does, and H's ``t2`` acts like OpenCV's ``p1``.  So a ``t`` tuple means
``(t1, t2)`` of H Eq. 5 under ``"undistort"`` and ``(p1, p2)`` of OpenCV
under ``"opencv"``; :func:`convert` maps between them.

``distort`` always means ideal -> observed and ``undistort`` observed ->
ideal.  The direction a convention lacks is solved by a vectorised, damped
Newton iteration with the analytic 2x2 Jacobian, started from the inverse of
the radial factor.  A point is accepted when the polynomial reproduces its
target to ``tol`` (normalised units, default ``1e-14 * max(1, |x|)``, i.e.
2.6e-11 px at a principal distance of 2600 px), the map is orientation
preserving there (``det J > 0``) and the solution lies inside the radius
where the radial map ``r g(r^2)`` still increases (:meth:`Distortion.fold_r2`);
a point that lands behind a fold is restarted from the radial solution found
by bisection inside that radius.  Targets with no such preimage (beyond the
fold of a strong lens) raise :class:`~microcal.errors.ConvergenceError`, or
give NaN rows with ``on_fail="nan"``.  Measured (tests/camera): round trips
within 1.3e-10 px wherever the distortion is below 10 % of the radius and
the map does not fold.

Examples
--------
>>> import numpy as np
>>> d = Distortion(k=(-0.2, 0.05), t=(1e-4, -2e-4), convention="opencv")
>>> xy = np.array([[0.1, -0.2], [0.3, 0.25]])
>>> back = d.undistort(d.distort(xy))          # Newton for the inverse
>>> bool(np.abs(back - xy).max() < 1e-14)
True
>>> h = Distortion.from_pixel_coefficients(k_px=(1e-8,), t_px=(0.0, 0.0),
...                                         c=2600.0, convention="undistort")
>>> round(h.k[0], 6)                            # k1 scales with c**2
0.0676
>>> Distortion(k=(1, 2, 3, 4, 5))
Traceback (most recent call last):
...
microcal.errors.InputError: distortion k: expected 0 to 4 radial coefficients, got 5
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from microcal.errors import ConvergenceError, InputError

__all__ = [
    "CONVENTIONS",
    "PARAM_NAMES",
    "Distortion",
    "brown_polynomial",
    "convert",
]

#: The two conventions, see the module docstring.
CONVENTIONS = ("opencv", "undistort")
#: Names of the 6 distortion parameters in the order of every Jacobian.
PARAM_NAMES = ("k1", "k2", "k3", "k4", "t1", "t2")

_DEFAULT_TOL = 1e-14
_DEFAULT_MAX_ITER = 60
_CHUNK = 1 << 15


# ---------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------
def _as_xy(a: Any, name: str) -> np.ndarray:
    """Return ``a`` as a float64 ``(..., 2)`` array of finite numbers."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a numeric (..., 2) array ({exc})") from None
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise InputError(f"{name}: expected shape (..., 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(arr), axis=-1)))
        raise InputError(f"{name}: {bad} point(s) contain NaN or inf")
    return arr


def _check_on_fail(on_fail: str) -> None:
    if on_fail not in ("raise", "nan"):
        raise InputError(f"on_fail: expected 'raise' or 'nan', got {on_fail!r}")


def _finite_tuple(values: Any, name: str, lengths: tuple[int, ...]) -> tuple[float, ...]:
    try:
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a sequence of numbers, got {values!r}") from None
    if np.ndim(values) > 1:
        raise InputError(f"{name}: expected a flat sequence of numbers, got {values!r}")
    if arr.size not in lengths:
        if len(lengths) == 1:
            want = str(lengths[0])
        else:
            want = f"{min(lengths)} to {max(lengths)}"
        what = "radial coefficients" if name.endswith("k") else "coefficients"
        raise InputError(f"{name}: expected {want} {what}, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: coefficients must be finite, got {values!r}")
    return tuple(float(v) for v in arr)


# ---------------------------------------------------------------------------
# the polynomial (one kernel for both conventions)
# ---------------------------------------------------------------------------
def _kern(x: np.ndarray, y: np.ndarray, k4: Any, a: float, b: float, jac: bool):
    """OpenCV-form Brown polynomial on contiguous 1-D arrays (the hot loop).

    Returns ``(ox, oy)``, or with ``jac`` also the (symmetric) Jacobian
    entries ``(j00, j01, j11)`` of d(ox, oy) / d(x, y).
    """
    k1, k2, k3, k4_ = k4
    x2 = x * x
    y2 = y * y
    r2 = x2 + y2
    g = k4_ * r2
    g += k3
    g *= r2
    g += k2
    g *= r2
    g += k1
    g *= r2
    g += 1.0
    xy_ = x * y
    ox = x * g
    oy = y * g
    if a:
        ox += (2.0 * a) * xy_
        oy += a * (r2 + 2.0 * y2)
    if b:
        ox += b * (r2 + 2.0 * x2)
        oy += (2.0 * b) * xy_
    if not jac:
        return ox, oy
    dg = (4.0 * k4_) * r2
    dg += 3.0 * k3
    dg *= r2
    dg += 2.0 * k2
    dg *= r2
    dg += k1                                  # dg / d r2
    dg2 = 2.0 * dg
    j00 = g + dg2 * x2
    j11 = g + dg2 * y2
    j01 = dg2 * xy_
    if a:
        j00 += (2.0 * a) * y
        j11 += (6.0 * a) * y
        j01 += (2.0 * a) * x
    if b:
        j00 += (6.0 * b) * x
        j11 += (2.0 * b) * x
        j01 += (2.0 * b) * y
    return ox, oy, j00, j01, j11


def _poly(xy: np.ndarray, k4: Any, a: float, b: float, level: int = 0):
    """:func:`_kern` on ``(..., 2)`` arrays.

    Returns the value (..., 2); with ``level >= 1`` also d value / d xy
    (..., 2, 2); with ``level == 2`` also d value / d [k1, k2, k3, k4, a, b]
    (..., 2, 6).
    """
    if level == 0 and xy.size > 2 * _CHUNK:  # blocks that stay in cache
        flat = xy.reshape(-1, 2)
        out = np.empty(flat.shape)
        for lo in range(0, len(flat), _CHUNK):
            blk = flat[lo:lo + _CHUNK]
            ox, oy = _kern(np.ascontiguousarray(blk[:, 0]), np.ascontiguousarray(blk[:, 1]),
                           k4, a, b, False)
            out[lo:lo + _CHUNK, 0] = ox
            out[lo:lo + _CHUNK, 1] = oy
        return out.reshape(xy.shape)
    x = np.ascontiguousarray(xy[..., 0])
    y = np.ascontiguousarray(xy[..., 1])
    res = _kern(x, y, k4, a, b, level > 0)
    out = np.empty(xy.shape)
    out[..., 0] = res[0]
    out[..., 1] = res[1]
    if level == 0:
        return out
    _, _, j00, j01, j11 = res
    jx = np.empty(xy.shape + (2,))
    jx[..., 0, 0] = j00
    jx[..., 0, 1] = j01
    jx[..., 1, 0] = j01
    jx[..., 1, 1] = j11
    if level == 1:
        return out, jx
    r2 = x * x + y * y
    xy_ = x * y
    jp = np.empty(xy.shape + (6,), dtype=np.float64)
    p = r2
    for i in range(4):
        jp[..., 0, i] = x * p
        jp[..., 1, i] = y * p
        p = p * r2
    jp[..., 0, 4] = 2.0 * xy_
    jp[..., 1, 4] = r2 + 2.0 * y * y
    jp[..., 0, 5] = r2 + 2.0 * x * x
    jp[..., 1, 5] = 2.0 * xy_
    return out, jx, jp


def brown_polynomial(xy: Any, k: Any, p1: float = 0.0, p2: float = 0.0, level: int = 0):
    """The OpenCV-form Brown polynomial and its Jacobians: the one kernel of
    the camera layer (projection, undistortion and the report all use it).

    Parameters
    ----------
    xy : (..., 2) array_like
        Normalised ideal points (finite).
    k : sequence of float
        Radial coefficients k1..k4 (0 to 4 terms; missing terms are 0).
    p1, p2 : float
        OpenCV's tangential coefficients.
    level : {0, 1, 2}
        0: the value; 1: also d value / d xy; 2: also d value / d
        ``[k1, k2, k3, k4, p1, p2]``.

    Returns
    -------
    xy_obs : (..., 2) ndarray
    d_xy : (..., 2, 2) ndarray, only for ``level >= 1``
    d_params : (..., 2, 6) ndarray, only for ``level == 2``

    Examples
    --------
    >>> out, d_xy = brown_polynomial([[0.1, 0.0]], (-0.2,), level=1)
    >>> np.round(out, 6).tolist(), (np.round(d_xy[0], 6) + 0.0).tolist()
    ([[0.0998, 0.0]], [[0.994, 0.0], [0.0, 0.998]])
    """
    kk = np.zeros(4)
    kv = np.asarray(k, dtype=np.float64).ravel()
    kk[: kv.size] = kv[:4]
    return _poly(np.asarray(xy, dtype=np.float64), kk, float(p1), float(p2), level)


def _inv2(j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of (..., 2, 2) matrices."""
    det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
    inv = np.empty_like(j)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv[..., 0, 0] = j[..., 1, 1] / det
        inv[..., 0, 1] = -j[..., 0, 1] / det
        inv[..., 1, 0] = -j[..., 1, 0] / det
        inv[..., 1, 1] = j[..., 0, 0] / det
    return inv, det


# ---------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Distortion:
    """Brown–Conrady distortion on normalised coordinates.

    Parameters
    ----------
    k : tuple of float
        Radial coefficients k1..k4 (0 to 4 terms; missing terms are 0).
    t : tuple of float
        Tangential coefficients: H's ``(t1, t2)`` under ``"undistort"``,
        OpenCV's ``(p1, p2)`` under ``"opencv"`` (see the module docstring).
    convention : {"opencv", "undistort"}
        Which direction the polynomial maps.

    Notes
    -----
    ``distort``/``undistort`` accept ``(..., 2)`` arrays and keyword options
    ``on_fail`` (``"raise"`` or ``"nan"``), ``tol`` and ``max_iter`` for the
    iterated direction.
    """

    k: tuple[float, ...] = ()
    t: tuple[float, float] = (0.0, 0.0)
    convention: str = "opencv"

    def __post_init__(self) -> None:
        object.__setattr__(self, "k", _finite_tuple(self.k, "distortion k", (0, 1, 2, 3, 4)))
        object.__setattr__(self, "t", _finite_tuple(self.t, "distortion t", (2,)))
        if self.convention not in CONVENTIONS:
            raise InputError(
                f"distortion convention: expected one of {CONVENTIONS}, got {self.convention!r}"
            )

    # -- parameters -------------------------------------------------------
    @property
    def k4(self) -> np.ndarray:
        """Radial coefficients padded to 4 terms, shape (4,)."""
        k = np.zeros(4)
        k[: len(self.k)] = self.k
        return k

    @property
    def params(self) -> np.ndarray:
        """The 6-vector ``[k1, k2, k3, k4, t1, t2]`` (order of every Jacobian)."""
        return np.concatenate([self.k4, np.asarray(self.t, dtype=np.float64)])

    @classmethod
    def from_params(cls, params: Any, convention: str = "opencv", n_k: int = 4) -> "Distortion":
        """Build from ``[k1, k2, k3, k4, t1, t2]``, keeping the first ``n_k`` radial terms."""
        p = _finite_tuple(params, "distortion params", (6,))
        if not 0 <= n_k <= 4:
            raise InputError(f"n_k: expected 0..4, got {n_k}")
        return cls(k=p[:n_k], t=p[4:6], convention=convention)

    @property
    def is_identity(self) -> bool:
        """True when every coefficient is zero."""
        return not any(self.k) and not any(self.t)

    def _ab(self) -> tuple[float, float]:
        """Tangential coefficients in the kernel's (p1, p2) order."""
        t1, t2 = self.t
        return (t1, t2) if self.convention == "opencv" else (t2, t1)

    def _native(self, xy: np.ndarray, level: int = 0):
        """The polynomial in its native direction (``level`` as in ``_poly``);
        parameter Jacobian columns in PARAM_NAMES order."""
        a, b = self._ab()
        res = _poly(xy, self.k4, a, b, level)
        if level < 2 or self.convention == "opencv":
            return res
        out, jx, jp = res
        jp = jp[..., [0, 1, 2, 3, 5, 4]]  # kernel (a, b) = (t2, t1) -> (t1, t2)
        return out, jx, jp

    def polynomial(self, xy: Any) -> np.ndarray:
        """Evaluate the convention's own polynomial (forward for "opencv",
        observed -> ideal for "undistort") on ``(..., 2)`` points."""
        return self._native(_as_xy(xy, "xy"))

    # -- the iteration ------------------------------------------------------
    def _solve(self, target: np.ndarray, on_fail: str, tol: float, max_iter: int,
               what: str) -> np.ndarray:
        """Solve native(x) = target for x by vectorised damped Newton."""
        _check_on_fail(on_fail)
        shape = target.shape
        tg = target.reshape(-1, 2)
        n = len(tg)
        tx_all = np.ascontiguousarray(tg[:, 0])
        ty_all = np.ascontiguousarray(tg[:, 1])
        thr_all = tol * np.maximum(1.0, np.maximum(np.abs(tx_all), np.abs(ty_all)))
        x, y, err, det = self._newton_blocks(tx_all, ty_all, thr_all, max_iter)
        tx, ty, thr = tx_all, ty_all, thr_all
        # verification on every point: the polynomial reproduces the target,
        # the map is orientation preserving there, and the solution lies
        # inside the monotone part of the radial map (not behind a fold)
        with np.errstate(invalid="ignore"):
            ok = (err <= thr) & (det > 0)
            r2x = x * x + y * y
            r2_max = 4.0 * float(np.max(tx * tx + ty * ty, initial=0.0))
            if ok.any():
                r2_max = max(r2_max, float(r2x[ok].max()))
            fold = self.fold_r2(r2_max)
            ok &= r2x < fold
        if not ok.all():
            # Newton went past a fold: restart those points from the radial
            # solution inside the monotone region (bisection), then verify again
            bad = np.flatnonzero(~ok)
            x0, y0, reach = self._radial_start(tx[bad], ty[bad], fold)
            sub = bad[reach]
            if sub.size:
                xs, ys, es, ds = self._newton_blocks(tx[sub], ty[sub], thr[sub], max_iter,
                                                     x0[reach], y0[reach])
                with np.errstate(invalid="ignore"):
                    oks = (es <= thr[sub]) & (ds > 0) & (xs * xs + ys * ys < fold)
                good = sub[oks]
                x[good], y[good], err[good], det[good] = xs[oks], ys[oks], es[oks], ds[oks]
                ok[good] = True
        out = np.stack([x, y], axis=-1)
        if not ok.all():
            if on_fail == "raise":
                bad = np.flatnonzero(~ok)
                i = int(bad[0])
                raise ConvergenceError(
                    f"{what}: Newton inversion of the {self.convention!r} distortion did not "
                    f"converge for {bad.size} of {n} point(s) (first: index {i}, "
                    f"normalised ({tx[i]:.6g}, {ty[i]:.6g}), residual {err[i]:.3g}, "
                    f"det J {det[i]:.3g}); the distortion folds or is too strong there "
                    f"- use on_fail='nan' to get NaN rows instead"
                )
            out[~ok] = np.nan
        return out.reshape(shape)

    def _newton_blocks(self, tx, ty, thr, max_iter, x0=None, y0=None):
        """:meth:`_newton_block` over cache-sized blocks."""
        n = len(tx)
        x, y, err, det = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        for lo in range(0, n, _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            with np.errstate(over="ignore", invalid="ignore"):  # diverging points
                x[sl], y[sl], err[sl], det[sl] = self._newton_block(
                    tx[sl], ty[sl], thr[sl], max_iter,
                    None if x0 is None else x0[sl], None if y0 is None else y0[sl])
        return x, y, err, det

    def _radial_start(self, tx, ty, fold):
        """Radius solving ``r g(r^2) = |target|`` inside the monotone region, by bisection.

        Returns start points on the target's ray (at most 0.999 of the fold
        radius) and a mask of the finite ones.
        """
        k1, k2, k3, k4 = self.k4

        def f(r):
            q = r * r
            return r * (1.0 + q * (k1 + q * (k2 + q * (k3 + q * k4))))

        rho = np.hypot(tx, ty)
        with np.errstate(over="ignore", invalid="ignore"):
            if np.isfinite(fold):
                hi = np.full(rho.shape, np.sqrt(fold))
            else:
                hi = np.maximum(2.0 * rho, 1e-12)
                for _ in range(60):
                    short = ~(f(hi) >= rho)
                    if not short.any():
                        break
                    hi[short] *= 2.0
            # a target beyond the radial peak may still have a preimage inside
            # the fold (tangential terms): start those just inside the fold
            hi_f = hi.copy()
            lo = np.zeros(rho.shape)
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                below = f(mid) < rho
                lo = np.where(below, mid, lo)
                hi = np.where(below, hi, mid)
            r = np.minimum(0.5 * (lo + hi), (1.0 - 1e-3) * hi_f)
            scale = np.where(rho > 0, r / np.where(rho > 0, rho, 1.0), 1.0)
            reach = np.isfinite(scale)
        return tx * scale, ty * scale, reach

    def _newton_block(self, tx: np.ndarray, ty: np.ndarray, thr: np.ndarray, max_iter: int,
                      x0=None, y0=None):
        """Newton on one block; returns x, y, residual and det J at the end."""
        n = len(tx)
        kk = tuple(self.k4)
        a, b = self._ab()
        if x0 is not None:
            x = np.array(x0, dtype=np.float64)
            y = np.array(y0, dtype=np.float64)
        else:
            # start from the inverse of the radial factor (one fixed-point step)
            k1, k2, k3, k4 = kk
            r2 = tx * tx + ty * ty
            g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
            g = np.where(g > 0.5, g, 1.0)
            x = tx / g
            y = ty / g
        idx = np.arange(n)
        xa, ya, txa, tya, tha = x, y, tx, ty, thr
        ox, oy, j00, j01, j11 = _kern(xa, ya, kk, a, b, True)
        for _ in range(max_iter):
            rx = ox - txa
            ry = oy - tya
            e = np.maximum(np.abs(rx), np.abs(ry))
            done = e <= tha
            if done.any():
                x[idx[done]] = xa[done]
                y[idx[done]] = ya[done]
                keep = ~done
                idx, xa, ya, txa, tya, tha = idx[keep], xa[keep], ya[keep], txa[keep], tya[keep], tha[keep]
                rx, ry, j00, j01, j11, e = rx[keep], ry[keep], j00[keep], j01[keep], j11[keep], e[keep]
            if idx.size == 0:
                break
            det = j00 * j11 - j01 * j01
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (j11 * rx - j01 * ry) / det
                sy = (j00 * ry - j01 * rx) / det
            bad = ~(np.isfinite(sx) & np.isfinite(sy))
            if bad.any():  # singular Jacobian: fall back to a fixed-point step
                sx[bad] = rx[bad]
                sy[bad] = ry[bad]
            cx = xa - sx
            cy = ya - sy
            # the trial point's value and Jacobian: the next iteration's, where it is taken
            ox, oy, j00, j01, j11 = _kern(cx, cy, kk, a, b, True)
            with np.errstate(invalid="ignore"):
                worse = ~(np.maximum(np.abs(ox - txa), np.abs(oy - tya)) < e)
            if worse.any():  # backtracking: halve the steps that do not reduce the residual
                w0 = w = np.flatnonzero(worse)
                lam = 1.0
                for _ in range(30):
                    lam *= 0.5
                    wx = xa[w] - lam * sx[w]
                    wy = ya[w] - lam * sy[w]
                    bx, by = _kern(wx, wy, kk, a, b, False)
                    with np.errstate(invalid="ignore"):
                        better = np.maximum(np.abs(bx - txa[w]), np.abs(by - tya[w])) < e[w]
                    cx[w[better]] = wx[better]
                    cy[w[better]] = wy[better]
                    w = w[~better]
                    if w.size == 0:
                        break
                if w.size:
                    cx[w] = xa[w] - lam * sx[w]
                    cy[w] = ya[w] - lam * sy[w]
                ox[w0], oy[w0], j00[w0], j01[w0], j11[w0] = _kern(cx[w0], cy[w0], kk, a, b, True)
            xa, ya = cx, cy
        if idx.size:
            x[idx] = xa
            y[idx] = ya
        ox, oy, j00, j01, j11 = _kern(x, y, kk, a, b, True)
        with np.errstate(invalid="ignore"):
            err = np.maximum(np.abs(ox - tx), np.abs(oy - ty))
        return x, y, err, j00 * j11 - j01 * j01

    def fold_r2(self, r2_max: float) -> float:
        """Smallest squared radius in ``(0, r2_max]`` where the radial map
        ``r g(r^2)`` stops increasing (``inf`` if it increases throughout).

        That is the first zero of ``d(r g)/dr = 1 + 3 k1 r^2 + 5 k2 r^4 +
        7 k3 r^6 + 9 k4 r^8``, found on 2049 samples of ``[0, r2_max]`` and
        refined by bisection.  Iterated solutions beyond it lie behind a fold
        and are rejected.
        """
        k1, k2, k3, k4 = self.k4

        def h(q):
            return 1.0 + q * (3.0 * k1 + q * (5.0 * k2 + q * (7.0 * k3 + q * 9.0 * k4)))

        if not (k1 or k2 or k3 or k4) or not np.isfinite(r2_max) or r2_max <= 0:
            return float("inf")
        q = np.linspace(0.0, float(r2_max), 2049)
        with np.errstate(over="ignore", invalid="ignore"):
            neg = np.flatnonzero(~(h(q) > 0))
        if neg.size == 0:
            return float("inf")
        lo, hi = float(q[neg[0] - 1]), float(q[neg[0]])
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if h(mid) > 0:
                lo = mid
            else:
                hi = mid
        return hi

    # -- the two directions -------------------------------------------------
    def distort(self, xy_ideal: Any, *, on_fail: str = "raise", tol: float = _DEFAULT_TOL,
                max_iter: int = _DEFAULT_MAX_ITER) -> np.ndarray:
        """Normalised ideal -> normalised observed coordinates, shape (..., 2)."""
        xy = _as_xy(xy_ideal, "xy_ideal")
        if self.convention == "opencv":
            return self._native(xy)
        return self._solve(xy, on_fail, tol, max_iter, "distort")

    def undistort(self, xy_obs: Any, *, on_fail: str = "raise", tol: float = _DEFAULT_TOL,
                  max_iter: int = _DEFAULT_MAX_ITER) -> np.ndarray:
        """Normalised observed -> normalised ideal coordinates, shape (..., 2)."""
        xy = _as_xy(xy_obs, "xy_obs")
        if self.convention == "undistort":
            return self._native(xy)
        return self._solve(xy, on_fail, tol, max_iter, "undistort")

    def distort_jacobian(self, xy_ideal: Any, *, on_fail: str = "raise",
                         tol: float = _DEFAULT_TOL, max_iter: int = _DEFAULT_MAX_ITER):
        """Observed points and their derivatives.

        Returns
        -------
        xy_obs : (..., 2) ndarray
        d_xy : (..., 2, 2) ndarray
            d xy_obs / d xy_ideal.
        d_params : (..., 2, 6) ndarray
            d xy_obs / d [k1, k2, k3, k4, t1, t2].  For ``"undistort"`` by the
            implicit function theorem: ``-(dU/dx_obs)^-1 dU/dp``.
        """
        xy = _as_xy(xy_ideal, "xy_ideal")
        if self.convention == "opencv":
            return self._native(xy, 2)
        obs = self._solve(xy, on_fail, tol, max_iter, "distort")
        _, jx, jp = self._native(obs, 2)
        inv, _ = _inv2(jx)
        return obs, inv, -np.einsum("...ij,...jk->...ik", inv, jp)

    def undistort_jacobian(self, xy_obs: Any, *, on_fail: str = "raise",
                           tol: float = _DEFAULT_TOL, max_iter: int = _DEFAULT_MAX_ITER):
        """Ideal points, d ideal / d observed (..., 2, 2) and d ideal / d params (..., 2, 6)."""
        xy = _as_xy(xy_obs, "xy_obs")
        if self.convention == "undistort":
            return self._native(xy, 2)
        ideal = self._solve(xy, on_fail, tol, max_iter, "undistort")
        _, jx, jp = self._native(ideal, 2)
        inv, _ = _inv2(jx)
        return ideal, inv, -np.einsum("...ij,...jk->...ik", inv, jp)

    # -- conversions ----------------------------------------------------------
    @classmethod
    def from_pixel_coefficients(cls, k_px: Any, t_px: Any, c: float,
                                convention: str = "undistort") -> "Distortion":
        """From H's pixel-unit coefficients (r and offsets in px, H Eqs. 4–6).

        ``k_i = k_i_px * c**(2 i)`` and ``t_i = t_i_px * c``, exact when the
        pixel model's radius is measured in the same units as ``c`` (square
        pixels, ``c_x = c_y = c``, no skew); otherwise pass the mean
        principal distance and treat the result as an approximation.
        """
        c = _positive(c, "c")
        k_px = _finite_tuple(k_px, "k_px", (0, 1, 2, 3, 4))
        t_px = _finite_tuple(t_px, "t_px", (2,))
        k = tuple(v * c ** (2 * (i + 1)) for i, v in enumerate(k_px))
        return cls(k=k, t=tuple(v * c for v in t_px), convention=convention)

    def to_pixel_coefficients(self, c: float) -> tuple[tuple[float, ...], tuple[float, float]]:
        """Inverse of :meth:`from_pixel_coefficients`: ``(k_px, t_px)``."""
        c = _positive(c, "c")
        k_px = tuple(v / c ** (2 * (i + 1)) for i, v in enumerate(self.k))
        return k_px, (self.t[0] / c, self.t[1] / c)

    def to_opencv(self, *, K: Any = None, image_size: Any = None) -> tuple[float, ...]:
        """OpenCV coefficients ``(k1, k2, p1, p2, k3)``.

        Exact for the ``"opencv"`` convention with ``k4 == 0``; otherwise a
        least-squares fit over the image (``K`` and ``image_size`` required;
        use :func:`convert` to get the fit's residual).
        """
        d = self
        if not (self.convention == "opencv" and self.k4[3] == 0.0):
            if K is None or image_size is None:
                raise InputError(
                    "to_opencv: this distortion ("
                    f"convention {self.convention!r}, k4={self.k4[3]:g}) has no exact OpenCV "
                    "form; pass K and image_size to fit one (or use convert())"
                )
            d, _ = convert(self, "opencv", K=K, image_size=image_size)
        k1, k2, k3, _ = d.k4
        return (float(k1), float(k2), float(d.t[0]), float(d.t[1]), float(k3))

    @classmethod
    def from_opencv(cls, coeffs: Any) -> "Distortion":
        """From OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, ...]]])``.

        The rational (k4..k6), thin-prism and tilt terms must be zero.
        """
        c = _finite_tuple(coeffs, "opencv coefficients", (4, 5, 8, 12, 14))
        if any(c[5:]):
            raise InputError(
                "opencv coefficients: the rational/thin-prism/tilt terms (index 5 on) are "
                f"not supported and must be zero, got {c[5:]}"
            )
        k3 = c[4] if len(c) > 4 else 0.0
        return cls(k=(c[0], c[1], k3), t=(c[2], c[3]), convention="opencv")

    # -- serialisation ----------------------------------------------------------
    def to_dict(self) -> dict:
        """``{"convention", "k", "t"}`` with plain lists (JSON ready)."""
        return {"convention": self.convention, "k": list(self.k), "t": list(self.t)}

    @classmethod
    def from_dict(cls, d: Any, *, where: str = "distortion") -> "Distortion":
        """Inverse of :meth:`to_dict`; InputError names the missing or bad key."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping with convention, k, t; got {type(d).__name__}")
        for key in ("convention", "k", "t"):
            if key not in d:
                raise InputError(f"{where}.{key}: missing key")
        if d["convention"] not in CONVENTIONS:
            raise InputError(
                f"{where}.convention: expected one of {CONVENTIONS}, got {d['convention']!r}"
            )
        k = _finite_tuple(d["k"], f"{where}.k", (0, 1, 2, 3, 4))
        t = _finite_tuple(d["t"], f"{where}.t", (2,))
        return cls(k=k, t=t, convention=d["convention"])


def _positive(v: Any, name: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a positive number, got {v!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise InputError(f"{name}: expected a positive finite number, got {v!r}")
    return f


def _intrinsics(K: Any) -> tuple[float, float, float, float, float]:
    """(fx, fy, cx, cy, s) from a 3x3 K (validated)."""
    try:
        Km = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("K: expected a 3x3 numeric matrix") from None
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)):
        raise InputError(f"K: expected a finite 3x3 matrix, got shape {Km.shape}")
    if Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise InputError("K: principal distances K[0,0], K[1,1] must be positive")
    Km = Km / Km[2, 2]
    return Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2], Km[0, 1]


def convert(dist: Distortion, convention: str, image_size: Any = None, K: Any = None, *,
            n_k: int | None = None, grid: int = 41, residual: str = "max",
            ) -> tuple[Distortion, float]:
    """Express ``dist`` in ``convention``, exactly where possible.

    Parameters
    ----------
    dist : Distortion
    convention : {"opencv", "undistort"}
        Target convention.
    image_size : (width, height)
        The fit covers the image with a ``grid x grid`` lattice of observed
        pixels, corners included.
    K : (3, 3) array_like
        Camera matrix (principal distances, skew, principal point in px).
    n_k : int, optional
        Radial terms of the result: default 3 for ``"opencv"`` (so that
        :meth:`Distortion.to_opencv` is exact afterwards) and 4 for
        ``"undistort"``.
    grid : int
        Lattice points per image side (>= 5).
    residual : {"max", "rms"}
        How the pixel residual is summarised.

    Returns
    -------
    Distortion
        In the target convention.
    residual_px : float
        0.0 when the conversion is exact (same convention and no radial term
        dropped).  Otherwise the max (or RMS) over the lattice of the pixel
        distance between the fitted model's own polynomial and ``dist`` (for
        ``"opencv"``: observed pixel predicted from the ideal point; for
        ``"undistort"``: ideal pixel predicted from the observed point).  The
        fit is linear least squares in pixel units.  Lattice points where
        ``dist`` cannot be inverted are left out.
    """
    if not isinstance(dist, Distortion):
        raise InputError(f"dist: expected a Distortion, got {type(dist).__name__}")
    if K is None or image_size is None:
        raise InputError("convert: K and image_size are required (the fit covers the image)")
    if convention not in CONVENTIONS:
        raise InputError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    if residual not in ("max", "rms"):
        raise InputError(f"residual: expected 'max' or 'rms', got {residual!r}")
    if n_k is None:
        n_k = 3 if convention == "opencv" else 4
    if not 0 <= int(n_k) <= 4:
        raise InputError(f"n_k: expected 0..4, got {n_k}")
    n_k = int(n_k)
    fx, fy, cx, cy, s = _intrinsics(K)
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"image_size: expected (width, height), got {image_size!r}") from None
    if w <= 0 or h <= 0:
        raise InputError(f"image_size: expected positive (width, height), got {image_size!r}")
    if int(grid) < 5:
        raise InputError(f"grid: expected at least 5 points per side, got {grid}")

    dropped = any(dist.k4[n_k:])
    if dist.convention == convention and not dropped:
        return Distortion(k=dist.k4[:n_k], t=dist.t, convention=convention), 0.0

    # observed pixel lattice -> normalised observed -> ideal (through dist)
    uu, vv = np.meshgrid(np.linspace(0.0, w - 1.0, grid), np.linspace(0.0, h - 1.0, grid))
    yo = (vv.ravel() - cy) / fy
    xo = (uu.ravel() - cx - s * yo) / fx
    obs = np.stack([xo, yo], axis=-1)
    ideal = dist.undistort(obs, on_fail="nan")
    keep = np.all(np.isfinite(ideal), axis=-1)
    if keep.sum() < 10:
        raise ConvergenceError(
            f"convert: the distortion can be inverted at only {int(keep.sum())} of "
            f"{keep.size} lattice points of the image; it is too strong to convert"
        )
    obs, ideal = obs[keep], ideal[keep]
    if convention == "opencv":
        src, dst = ideal, obs
    else:
        src, dst = obs, ideal
    # target polynomial:  dst = src + J_p(src) @ params  (linear in params)
    a0, b0 = 0.0, 0.0
    _, _, jp = _poly(src, np.zeros(4), a0, b0, 2)
    if convention == "undistort":
        jp = jp[..., [0, 1, 2, 3, 5, 4]]
    cols = list(range(n_k)) + [4, 5]
    A = jp[..., cols]                               # (N, 2, m) normalised
    rhs = dst - src                                 # (N, 2)
    M = np.array([[fx, s], [0.0, fy]])              # normalised -> px (linear part)
    A_px = np.einsum("ij,njk->nik", M, A).reshape(-1, len(cols))
    b_px = (rhs @ M.T).reshape(-1)
    sol, *_ = np.linalg.lstsq(A_px, b_px, rcond=None)
    params = np.zeros(6)
    params[cols] = sol
    out = Distortion.from_params(params, convention=convention, n_k=n_k)
    pred = out._native(src)
    d_px = np.linalg.norm((pred - dst) @ M.T, axis=-1)
    res = float(d_px.max()) if residual == "max" else float(np.sqrt(np.mean(d_px ** 2)))
    return out, res
