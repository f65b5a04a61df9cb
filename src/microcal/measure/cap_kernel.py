"""The deposit fit's evaluation as one compiled loop over the cells: the
cap on its plane, every view's cubic B-spline sample and gradient there,
the photometric terms, the residuals against the mean of the views and,
with the soft-L1 weights, the cost and the normal equations, cell by cell.

Why compiled: :func:`microcal.measure.deposit_fit.fit_cap`'s numpy path
(the reference, still used where this one does not apply) makes some
forty passes over ``(views, cells)`` arrays an evaluation, each a small
array operation that holds the GIL, so the deposits fitted in parallel
threads took turns instead of running together.  Here one pass over the
cells does it all with every cell's numbers in registers, no temporary
arrays, and without the GIL (``nogil``): on the 2-core bench an
evaluation with its normal equations costs about a fifth of the numpy
path's and a second thread fits deposits nearly twice as fast.

The arithmetic is the numpy path's, term by term and in the same order
where it can be (the sixteen taps of a sample in the sparse product's
order, so the samples are the same to the last bit or two); the sums over
the cells are added in another order, so the normal equations agree to
~1e-13 relative, not to the bit.  The normal equations are summed from
the Jacobian's blocks as the numpy path does (its ``_CapJacobian``): the
seven surface columns are the surface Jacobian times each view's sample
derivative less the mean's, the photometric ones each view's
``(W, 1, W dX, W dY)`` through the mean, so a cell adds a few times
``P^2 / 2`` products for ``P`` parameters, not ``views x P^2``.

A sample whose taps fall more than one node outside the window (where a
single reflection is not scipy's mirror, the case the numpy path hands to
``map_coordinates``), or at a non-finite point, stops the pass and
reports it: the caller then evaluates that point by the numpy path.

The kernel is compiled on first use and kept in numba's cache beside this
file (``__pycache__``), else in numba's user-wide cache; where neither can
be written it is compiled in every process (:func:`kernel`), without a
warning.  Compiling costs a few seconds; loading it from the cache a
fraction of one.
"""

from __future__ import annotations

import math
import threading
import warnings

import numba
import numpy as np

__all__ = ["kernel", "evaluate", "MODE_SAMPLE", "MODE_FUSED", "MODE_NORMAL"]

#: ``mode`` of :func:`evaluate`: sample and store the residuals (and what
#: the normal equations need) only; that and the cost and the normal
#: equations in the same pass; the cost and the normal equations alone, from
#: what an earlier ``MODE_SAMPLE`` pass stored.
MODE_SAMPLE, MODE_FUSED, MODE_NORMAL = 0, 1, 2

#: Photometric parameters per view after the first (gain, offset, the
#: gain's x and y gradients), as ``deposit_fit._NS``.
_NS = 4


def evaluate(q, f, soft, mode, stacks, Xs, Ys, dXs, dYs, ex, ey, ox, oy, cell, z_ref, cz, blur,
             r, Wv, e, JZ, A, g):
    """One evaluation of the cap-on-plane model over the cells (module
    docstring).

    ``q``: the parameters (cap ``x0, y0, a, h``, plane ``p0, p1, p2``, then
    gain, offset, gain x and y gradients of every view after the first);
    ``f``: the soft-L1 scale (``soft`` 0: plain least squares); ``stacks``:
    ``(views, H, W, 3)`` the views' :func:`microcal.measure.spline.gradient_stack`
    channel-interleaved; ``Xs, Ys, dXs, dYs``: the cells' world position and
    offset from the window's centre (mm); ``ex, ey``: ``(views, cells)``
    their offsets from the views' camera centres; ``ox, oy, cell``: the
    window's origin and cell (mm); ``z_ref``: the ortho plane, ``cz`` the
    cameras' mean height, ``blur`` the blur's sigma (mm).

    Writes the residuals ``r``, the samples ``Wv`` and the sample
    derivatives less their mean ``e`` (``(views, cells)``), the surface
    Jacobian ``JZ`` ``(cells, 7)``, and (modes ``MODE_FUSED``,
    ``MODE_NORMAL``) ``A = J^T W J`` and ``g = J^T W r`` (unscaled; ``W``
    the soft-L1 weights at ``f``).  Returns ``(ok, cost)``: ok False when a
    sample's taps fall more than one node outside the window or its point
    is not finite (then nothing written is to be used); the cost is 0 in
    ``MODE_SAMPLE``.
    """
    nv = stacks.shape[0]
    H = stacks.shape[1]
    Wd = stacks.shape[2]
    N = Xs.shape[0]
    P = 7 + _NS * (nv - 1)
    sample = mode != MODE_NORMAL
    accum = mode != MODE_SAMPLE
    cost = 0.0
    if sample and q.shape[0] != P:
        return False, 0.0
    if accum:
        for a in range(P):
            g[a] = 0.0
            for b in range(P):
                A[a, b] = 0.0
    x0 = y0 = ca = p0 = p1 = p2 = 0.0
    ch = 1.0
    if sample:
        x0 = q[0]
        y0 = q[1]
        ca = q[2]
        ch = q[3]
        p0 = q[4]
        p1 = q[5]
        p2 = q[6]
    R = (ca * ca + ch * ch) / (2 * ch)
    dRda = ca / ch
    dRdh = (ch * ch - ca * ca) / (2 * ch * ch)
    a2 = ca * ca
    blur_lo = 3.0 * blur
    gain = np.ones(nv)
    off = np.zeros(nv)
    wgt = np.empty(nv)
    B = np.empty((nv, _NS))
    jz = np.empty(7)
    wx = np.empty(4)
    wy = np.empty(4)
    ix = np.empty(4, np.int64)
    iy = np.empty(4, np.int64)
    Wg = np.empty(nv)
    Ds = np.empty(nv)
    inv_nv = 1.0 / nv
    for n in range(N):
        dXn = dXs[n]
        dYn = dYs[n]
        if sample:
            # the cap (deposit_fit._cap) and its plane
            dx = dXn - x0
            dy = dYn - y0
            r2 = dx * dx + dy * dy
            s = math.sqrt(max(R * R - r2, 1e-18))
            if r2 < a2:
                z = s - (R - ch)
                if blur > 0:
                    se = max(s, blur_lo)
                    z = z - 0.5 * blur * blur * (R * R + se * se) / (se * se * se)
                z = max(z, 0.0)
                dzdR = R / s - 1.0
                jz[0] = dx / s
                jz[1] = dy / s
                jz[2] = dzdR * dRda
                jz[3] = dzdR * dRdh + 1.0
            else:
                z = 0.0
                jz[0] = 0.0
                jz[1] = 0.0
                jz[2] = 0.0
                jz[3] = 0.0
            jz[4] = 1.0
            jz[5] = dXn
            jz[6] = dYn
            for c in range(7):
                JZ[n, c] = jz[c]
            Z = p0 + p1 * dXn + p2 * dYn + z
            k = (Z - z_ref) / (cz - Z)
            dk = (cz - z_ref) / ((cz - Z) * (cz - Z))
            # the photometric terms (view 0: gain 1, offset 0)
            for i in range(1, nv):
                b = 7 + _NS * (i - 1)
                gain[i] = q[b] + q[b + 2] * dXn + q[b + 3] * dYn
                off[i] = q[b + 1]
            mW = 0.0
            mD = 0.0
            for i in range(nv):
                # the point the surface above the cell projects to, in cells
                u = (Xs[n] + ex[i, n] * k - ox) / cell
                v = (Ys[n] + ey[i, n] * k - oy) / cell
                fu = math.floor(u)
                fv = math.floor(v)
                # (NaN fails these tests too)
                if not (fu - 1.0 >= -(Wd - 1) and fu + 2.0 <= 2 * (Wd - 1)
                        and fv - 1.0 >= -(H - 1) and fv + 2.0 <= 2 * (H - 1)):
                    return False, 0.0
                _weights(u - fu, wx)
                _weights(v - fv, wy)
                _taps(int(fu) - 1, Wd, ix)
                _taps(int(fv) - 1, H, iy)
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for ta in range(4):
                    row = iy[ta]
                    wa = wy[ta]
                    for tb in range(4):
                        w = wa * wx[tb]
                        col = ix[tb]
                        s0 += w * stacks[i, row, col, 0]
                        s1 += w * stacks[i, row, col, 1]
                        s2 += w * stacks[i, row, col, 2]
                D = (s1 * ex[i, n] + s2 * ey[i, n]) * dk / cell
                Wv[i, n] = s0
                if i == 0:
                    Wg[i] = s0 * 1.0
                else:
                    Wg[i] = s0 * gain[i] + off[i]
                Ds[i] = D * gain[i]
                mW += Wg[i]
                mD += Ds[i]
            mW = mW / nv
            mD = mD / nv
            for i in range(nv):
                r[i, n] = Wg[i] - mW
                e[i, n] = Ds[i] - mD
        if not accum:
            continue
        # the soft-L1 weights and cost of the cell's residuals
        for i in range(nv):
            ri = r[i, n]
            if soft:
                t = ri / f
                sq = math.sqrt(1.0 + t * t)
                wgt[i] = 1.0 / sq
                cost += 2 * f * f * (sq - 1.0)
            else:
                wgt[i] = 1.0
                cost += ri * ri
        # the normal equations from the Jacobian's blocks (deposit_fit._CapJacobian.normal)
        swee = 0.0
        swre = 0.0
        mwe = 0.0
        mwr = 0.0
        sw = 0.0
        for i in range(nv):
            wi = wgt[i]
            ei = e[i, n]
            swee += wi * ei * ei
            swre += wi * r[i, n] * ei
            mwe += wi * ei
            mwr += wi * r[i, n]
            sw += wi
        mwe *= inv_nv
        mwr *= inv_nv
        mw = sw * inv_nv * inv_nv
        if not sample:
            for c in range(7):
                jz[c] = JZ[n, c]
        for a in range(7):
            ja = jz[a]
            g[a] += ja * swre
            t = ja * swee
            for b in range(a, 7):
                A[a, b] += t * jz[b]
        for kv in range(1, nv):
            Wk = Wv[kv, n]
            B[kv, 0] = Wk
            B[kv, 1] = 1.0
            B[kv, 2] = Wk * dXn
            B[kv, 3] = Wk * dYn
        for kv in range(1, nv):
            bk = 7 + _NS * (kv - 1)
            ck = wgt[kv] * e[kv, n] - mwe
            dk_ = wgt[kv] * r[kv, n] - mwr
            for a in range(7):
                t = jz[a] * ck
                for b in range(_NS):
                    A[a, bk + b] += t * B[kv, b]
            for b in range(_NS):
                g[bk + b] += B[kv, b] * dk_
            for m in range(kv, nv):
                bm = 7 + _NS * (m - 1)
                om = mw - (wgt[kv] + wgt[m]) * inv_nv
                if m == kv:
                    om += wgt[kv]
                    for b in range(_NS):
                        t = B[kv, b] * om
                        for c in range(b, _NS):
                            A[bk + b, bm + c] += t * B[m, c]
                else:
                    for b in range(_NS):
                        t = B[kv, b] * om
                        for c in range(_NS):
                            A[bk + b, bm + c] += t * B[m, c]
    if accum:
        for a in range(P):
            for b in range(a + 1, P):
                A[b, a] = A[a, b]
    return True, cost


@numba.njit(inline="always", error_model="numpy")
def _weights(t, w):
    """The four cubic B-spline weights at the fractional offset ``t`` into
    ``w``, as :func:`microcal.measure.spline._weights` computes them."""
    s = 1.0 - t
    t2 = t * t
    w[0] = (s * s) * (s * (1.0 / 6.0))
    w[3] = t2 * (t * (1.0 / 6.0))
    w[1] = 2.0 / 3.0 - t2 + 0.5 * t2 * t
    w[2] = 1.0 - w[0] - w[1] - w[3]


@numba.njit(inline="always", error_model="numpy")
def _taps(j0, n, out):
    """The four taps from ``j0`` along an axis of ``n`` nodes into ``out``,
    mirrored once at the border (scipy's ``mode="mirror"``; the caller has
    checked that one reflection reaches)."""
    for t in range(4):
        j = j0 + t
        if j < 0:
            j = -j
        if j > n - 1:
            j = 2 * (n - 1) - j
        out[t] = j


_SIGNATURE = ("Tuple((boolean, float64))(float64[::1], float64, int64, int64, float64[:, :, :, ::1], "
              "float64[::1], float64[::1], float64[::1], float64[::1], float64[:, ::1], float64[:, ::1], "
              "float64, float64, float64, float64, float64, float64, "
              "float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1])")

_lock = threading.Lock()
_compiled: list = []


def kernel():
    """The compiled :func:`evaluate` (``nogil``), or None where numba cannot
    compile it (the numpy path is used then).  Compiled once per process,
    from numba's on-disk cache where one can be written and read (module
    docstring); numba's warnings about its cache are not passed on."""
    if _compiled:
        return _compiled[0]
    with _lock:
        if not _compiled:
            _compiled.append(_compile())
    return _compiled[0]


def _compile():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for cache in (True, False):
            try:
                return numba.njit(_SIGNATURE, nogil=True, cache=cache, error_model="numpy")(evaluate)
            except (RuntimeError, OSError):
                # no cache directory that can be written (or one that broke
                # while saving): compile without the cache
                continue
            except Exception:   # noqa: BLE001 (a numba that cannot compile this: the numpy path)
                return None
    return None
