"""The deposit fit's evaluation as one compiled loop over the cells: the
cap on its plane, every view's cubic B-spline sample and gradient there,
the photometric terms, the residuals against the mean of the views and,
with the soft-L1 weights, the cost and the normal equations, cell by cell.

Why compiled: :func:`microcal.measure.deposit_fit.fit_cap`'s numpy path
(the reference, still used where this one does not apply) makes some
forty passes over ``(views, cells)`` arrays an evaluation, each a small
array operation that holds the GIL, so the deposits fitted in parallel
threads took turns instead of running together.  Here one pass over the
cells does it all, each cell's numbers in registers, no temporary arrays,
and without the GIL (``nogil``: another thread's Python goes on while a
fit is in here).  An evaluation with its normal equations costs about a
quarter of the numpy path's for two views and half for four (a 11k-cell
window: 1.9 against 7-8.5 ms, 4.1 against 8-9 ms); a bench fit ~14 ms
against ~38 ms.  What is left of a fit outside the kernel (the window's
spline coefficients, the solver's few small solves, the covariance) still
holds the GIL.

The arithmetic is the numpy path's, term by term and in the same order
where it can be (the sixteen taps of a sample in the sparse product's
order: on the tests' windows the samples and residuals are the numpy
path's to the bit); the sums over the cells are added in another order,
so the cost and the normal equations agree to ~1e-14 relative, not to the
bit.  The normal equations are summed from
the Jacobian's blocks as the numpy path does (its ``_CapJacobian``): the
seven surface columns are the surface Jacobian times each view's sample
derivative less the mean's, the photometric ones each view's
``(W, 1, W dX, W dY)`` through the mean, so a cell adds about ``P^2 / 2``
products for ``P`` parameters (66 for two views, 190 for four), not
``views x P^2 / 2``.

A sample whose taps fall more than one node outside the window (where a
single reflection is not scipy's mirror, the case the numpy path hands to
``map_coordinates``), or at a non-finite point, stops the pass and
reports it: the caller then evaluates that point by the numpy path.

The kernel is compiled on first use and kept in numba's cache beside this
file (``__pycache__``), else in numba's user-wide cache; where neither can
be written it is compiled in every process (:func:`kernel`), without a
warning.  Compiling costs 4-9 s (the two functions, on the bench machine);
loading them from the cache ~0.4 s, and importing numba ~0.5 s, both once
per process and only when a deposit is fitted.
"""

from __future__ import annotations

import math
import threading
import warnings

import numba
import numpy as np

__all__ = ["kernel", "evaluate", "gradient_stacks", "MODE_SAMPLE", "MODE_FUSED", "MODE_NORMAL"]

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
    nv, H, Wd = stacks.shape[0], stacks.shape[1], stacks.shape[2]
    N = Xs.shape[0]
    P = 7 + _NS * (nv - 1)
    sample = mode != MODE_NORMAL
    accum = mode != MODE_SAMPLE
    cost = 0.0
    if sample and q.shape[0] != P:
        return False, 0.0
    flat = stacks.reshape(-1)
    rs = 3 * Wd
    # the cap's and plane's parameters, the photometric ones per view (view
    # 0: gain 1, offset 0); the normal-equations pass alone reads none
    x0 = y0 = ca = p0 = p1 = p2 = 0.0
    ch = 1.0
    ph = np.zeros((nv, _NS))
    ph[0, 0] = 1.0
    if sample:
        x0, y0, ca, ch, p0, p1, p2 = q[0], q[1], q[2], q[3], q[4], q[5], q[6]
        for i in range(1, nv):
            for c in range(_NS):
                ph[i, c] = q[7 + _NS * (i - 1) + c]
    cp = (ca, ch, (ca * ca + ch * ch) / (2 * ch), ca / ch, (ch * ch - ca * ca) / (2 * ch * ch), blur)
    # the cell's samples, residuals, their derivatives and weights of every view
    cW = np.empty(nv)
    cWg = np.empty(nv)
    cDs = np.empty(nv)
    cr = np.empty(nv)
    ce = np.empty(nv)
    cw = np.empty(nv)
    Ap = np.zeros((P, P))
    gp = np.zeros(P)
    for n in range(N):
        dXn = dXs[n]
        dYn = dYs[n]
        if sample:
            # the cap on its plane
            z, j0, j1, j2, j3 = _cap_cell(dXn - x0, dYn - y0, cp)
            JZ[n, 0] = j0
            JZ[n, 1] = j1
            JZ[n, 2] = j2
            JZ[n, 3] = j3
            JZ[n, 4] = 1.0
            JZ[n, 5] = dXn
            JZ[n, 6] = dYn
            Z = p0 + p1 * dXn + p2 * dYn + z
            k = (Z - z_ref) / (cz - Z)
            dk = (cz - z_ref) / ((cz - Z) * (cz - Z))
            mW = 0.0
            mD = 0.0
            for i in range(nv):
                exn = ex[i, n]
                eyn = ey[i, n]
                # the point the surface above the cell projects to, in cells
                u = (Xs[n] + exn * k - ox) / cell
                v = (Ys[n] + eyn * k - oy) / cell
                fu = math.floor(u)
                fv = math.floor(v)
                # (NaN fails these tests too)
                if not (fu - 1.0 >= -(Wd - 1) and fu + 2.0 <= 2 * (Wd - 1)
                        and fv - 1.0 >= -(H - 1) and fv + 2.0 <= 2 * (H - 1)):
                    return False, 0.0
                wx0, wx1, wx2, wx3 = _weights(u - fu)
                wy0, wy1, wy2, wy3 = _weights(v - fv)
                c0, c1, c2, c3 = _taps(int(fu) - 1, Wd)
                r0, r1, r2, r3 = _taps(int(fv) - 1, H)
                base = i * rs * H
                c0, c1, c2, c3 = 3 * c0, 3 * c1, 3 * c2, 3 * c3
                # the sixteen taps in the sparse product's order (spline.SplineStacks)
                s0, s1, s2 = _row(flat, base + r0 * rs, c0, c1, c2, c3, wy0, wx0, wx1, wx2, wx3, 0.0, 0.0, 0.0)
                s0, s1, s2 = _row(flat, base + r1 * rs, c0, c1, c2, c3, wy1, wx0, wx1, wx2, wx3, s0, s1, s2)
                s0, s1, s2 = _row(flat, base + r2 * rs, c0, c1, c2, c3, wy2, wx0, wx1, wx2, wx3, s0, s1, s2)
                s0, s1, s2 = _row(flat, base + r3 * rs, c0, c1, c2, c3, wy3, wx0, wx1, wx2, wx3, s0, s1, s2)
                D = (s1 * exn + s2 * eyn) * dk / cell
                cW[i] = s0
                if i == 0:
                    cWg[i] = s0 * 1.0
                    cDs[i] = D * 1.0
                else:
                    gi = ph[i, 0] + ph[i, 2] * dXn + ph[i, 3] * dYn
                    cWg[i] = s0 * gi + ph[i, 1]
                    cDs[i] = D * gi
                mW += cWg[i]
                mD += cDs[i]
            mW = mW / nv
            mD = mD / nv
            for i in range(nv):
                cr[i] = cWg[i] - mW
                ce[i] = cDs[i] - mD
                r[i, n] = cr[i]
                e[i, n] = ce[i]
                Wv[i, n] = cW[i]
        else:
            for i in range(nv):
                cr[i] = r[i, n]
                ce[i] = e[i, n]
                cW[i] = Wv[i, n]
        if accum:
            cost += _cell_weights(nv, cr, cw, f, soft)
            _accumulate_cell(n, nv, cr, ce, cW, cw, JZ, dXn, dYn, Ap, gp)
    if accum:
        for a in range(P):
            g[a] = gp[a]
            for b in range(a, P):
                A[a, b] = Ap[a, b]
                A[b, a] = Ap[a, b]
    return True, cost




@numba.njit(inline="always", error_model="numpy")
def _cap_cell(dx, dy, cp):
    """The cap's height and its derivatives d/d(x0, y0, a, h) at the offset
    ``(dx, dy)`` from its centre, as ``deposit_fit._cap`` (blur term
    included); ``cp``: ``a, h``, the sphere's radius ``R`` and its
    derivatives in ``a`` and ``h``, the blur."""
    ca, ch, R, dRda, dRdh, blur = cp
    r2 = dx * dx + dy * dy
    s = math.sqrt(max(R * R - r2, 1e-18))
    if not r2 < ca * ca:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    z = s - (R - ch)
    if blur > 0:
        se = max(s, 3.0 * blur)
        z = z - 0.5 * blur * blur * (R * R + se * se) / (se * se * se)
    dzdR = R / s - 1.0
    return max(z, 0.0), dx / s, dy / s, dzdR * dRda, dzdR * dRdh + 1.0


@numba.njit(inline="always", error_model="numpy")
def _cell_weights(nv, cr, cw, f, soft):
    """The soft-L1 weights of a cell's residuals ``cr`` into ``cw`` (ones for
    plain least squares); returns their cost."""
    cost = 0.0
    for i in range(nv):
        if soft:
            t = cr[i] / f
            sq = math.sqrt(1.0 + t * t)
            cw[i] = 1.0 / sq
            cost += 2 * f * f * (sq - 1.0)
        else:
            cw[i] = 1.0
            cost += cr[i] * cr[i]
    return cost


@numba.njit(inline="always", error_model="numpy")
def _accumulate_cell(n, nv, cr, ce, cW, cw, JZ, dXn, dYn, A, g):
    """Cell ``n``'s terms of the normal equations (upper triangle of ``A``)
    from the Jacobian's blocks, as ``deposit_fit._CapJacobian.normal``: the
    surface block ``sum_i w_i e_i^2 jz jz^T``, the surface-photometric ones
    ``jz (w_k e_k - mean(w e)) B_k^T`` and the photometric ones
    ``B_k B_m^T (sum(w) / nv^2 - (w_k + w_m) / nv + [k = m] w_k)``, with
    ``B_k = (W_k, 1, W_k dX, W_k dY)``."""
    swee = 0.0
    swre = 0.0
    mwe = 0.0
    mwr = 0.0
    sw = 0.0
    for i in range(nv):
        wi = cw[i]
        swee += wi * ce[i] * ce[i]
        swre += wi * cr[i] * ce[i]
        mwe += wi * ce[i]
        mwr += wi * cr[i]
        sw += wi
    mwe /= nv
    mwr /= nv
    mw = sw / nv / nv
    for a in range(7):
        ja = JZ[n, a]
        g[a] += ja * swre
        t = ja * swee
        for b in range(a, 7):
            A[a, b] += t * JZ[n, b]
    for k in range(1, nv):
        bk = 7 + _NS * (k - 1)
        b0 = cW[k]
        b2 = b0 * dXn
        b3 = b0 * dYn
        ck = cw[k] * ce[k] - mwe
        for a in range(7):
            t = JZ[n, a] * ck
            A[a, bk] += t * b0
            A[a, bk + 1] += t
            A[a, bk + 2] += t * b2
            A[a, bk + 3] += t * b3
        dr = cw[k] * cr[k] - mwr
        g[bk] += b0 * dr
        g[bk + 1] += dr
        g[bk + 2] += b2 * dr
        g[bk + 3] += b3 * dr
        for m in range(k, nv):
            bm = 7 + _NS * (m - 1)
            om = mw - (cw[k] + cw[m]) / nv
            if m == k:
                om += cw[k]
            m0 = cW[m]
            m2 = m0 * dXn
            m3 = m0 * dYn
            for row, bv in ((0, b0), (1, 1.0), (2, b2), (3, b3)):
                t = bv * om
                # (the diagonal block's upper triangle only)
                if m != k or row <= 0:
                    A[bk + row, bm] += t * m0
                if m != k or row <= 1:
                    A[bk + row, bm + 1] += t
                if m != k or row <= 2:
                    A[bk + row, bm + 2] += t * m2
                A[bk + row, bm + 3] += t * m3


@numba.njit(inline="always", error_model="numpy")
def _weights(t):
    """The four cubic B-spline weights at the fractional offset ``t``, as
    :func:`microcal.measure.spline._weights` computes them."""
    s = 1.0 - t
    t2 = t * t
    w0 = (s * s) * (s * (1.0 / 6.0))
    w3 = t2 * (t * (1.0 / 6.0))
    w1 = 2.0 / 3.0 - t2 + 0.5 * t2 * t
    w2 = 1.0 - w0 - w1 - w3
    return w0, w1, w2, w3


@numba.njit(inline="always", error_model="numpy")
def _taps(j0, n):
    """The four taps from ``j0`` along an axis of ``n`` nodes, mirrored once
    at the border (scipy's ``mode="mirror"``; the caller has checked that
    one reflection reaches)."""
    if j0 >= 0 and j0 + 3 <= n - 1:
        return j0, j0 + 1, j0 + 2, j0 + 3
    return _mirror(j0, n), _mirror(j0 + 1, n), _mirror(j0 + 2, n), _mirror(j0 + 3, n)


@numba.njit(inline="always", error_model="numpy")
def _mirror(j, n):
    if j < 0:
        j = -j
    if j > n - 1:
        j = 2 * (n - 1) - j
    return j


@numba.njit(inline="always", error_model="numpy")
def _row(flat, rb, c0, c1, c2, c3, wa, wx0, wx1, wx2, wx3, s0, s1, s2):
    """One row's four taps added to the running sums of the three channels
    (the weights ``wa wx_b``, in the order of the sparse product)."""
    w = wa * wx0
    s0 += w * flat[rb + c0]
    s1 += w * flat[rb + c0 + 1]
    s2 += w * flat[rb + c0 + 2]
    w = wa * wx1
    s0 += w * flat[rb + c1]
    s1 += w * flat[rb + c1 + 1]
    s2 += w * flat[rb + c1 + 2]
    w = wa * wx2
    s0 += w * flat[rb + c2]
    s1 += w * flat[rb + c2 + 1]
    s2 += w * flat[rb + c2 + 2]
    w = wa * wx3
    s0 += w * flat[rb + c3]
    s1 += w * flat[rb + c3 + 1]
    s2 += w * flat[rb + c3 + 2]
    return s0, s1, s2


def gradient_stacks(coefs, out):
    """Every view's :func:`microcal.measure.spline.gradient_stack`,
    channel-interleaved: ``coefs`` ``(views, H, W)`` B-spline coefficients
    -> ``out`` ``(views, H, W, 3)``, the coefficients and their central
    differences along x and y (the border column or row replicated), as
    that function computes them."""
    nv, H, W = coefs.shape
    for i in range(nv):
        for y in range(H):
            ym = max(y - 1, 0)
            yp = min(y + 1, H - 1)
            for x in range(W):
                xm = max(x - 1, 0)
                xp = min(x + 1, W - 1)
                out[i, y, x, 0] = coefs[i, y, x]
                out[i, y, x, 1] = (coefs[i, y, xp] - coefs[i, y, xm]) * 0.5
                out[i, y, x, 2] = (coefs[i, yp, x] - coefs[i, ym, x]) * 0.5


_SIGNATURE = ("Tuple((boolean, float64))(float64[::1], float64, int64, int64, float64[:, :, :, ::1], "
              "float64[::1], float64[::1], float64[::1], float64[::1], float64[:, ::1], float64[:, ::1], "
              "float64, float64, float64, float64, float64, float64, "
              "float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1])")

_STACKS_SIGNATURE = "void(float64[:, :, ::1], float64[:, :, :, ::1])"

_lock = threading.Lock()
_compiled: list = []


def kernel():
    """The compiled :func:`evaluate` and :func:`gradient_stacks` (both
    ``nogil``) as a namespace, or None where numba cannot compile them (the
    numpy path is used then).  Compiled once per process, from numba's
    on-disk cache where one can be written and read (module docstring);
    numba's warnings about its cache are not passed on."""
    if _compiled:
        return _compiled[0]
    with _lock:
        if not _compiled:
            _compiled.append(_compile())
    return _compiled[0]


def _compile():
    from types import SimpleNamespace

    if numba.config.DISABLE_JIT:
        # (NUMBA_DISABLE_JIT: the kernel would run as Python, far slower than numpy)
        return None

    def build(cache):
        opts = dict(nogil=True, cache=cache, error_model="numpy")
        return SimpleNamespace(evaluate=numba.njit(_SIGNATURE, **opts)(evaluate),
                               gradient_stacks=numba.njit(_STACKS_SIGNATURE, **opts)(gradient_stacks))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return build(True)
        except Exception:   # noqa: BLE001
            # no cache folder that can be written, or a cache that cannot be
            # read or saved (RuntimeError, OSError, a stale pickle): compile
            # without the cache
            pass
        try:
            return build(False)
        except Exception:   # noqa: BLE001 (a numba that cannot compile this: the numpy path)
            return None
