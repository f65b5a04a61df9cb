"""Least-squares image matching of one deposit: a cap surface on a local
board plane fitted to the intensities of every image that sees it, which
pools the thousands of cells of a deposit into a handful of parameters
(volume, height, centre) instead of averaging per-cell heights.

The model
---------
In the board grid's frame (world mm, :mod:`microcal.measure.stereo`) the
surface is ``Z(x, y) = p0 + p1 dx + p2 dy + cap(dx - x0, dy - y0; a, h)``
with ``dx, dy`` the offsets from the deposit's nominal centre, ``cap`` a
spherical cap of base radius ``a`` and height ``h`` (zero outside its
base; jet-printed deposits are cap-like, H Sec. 1.1) and the ``p`` a
local board plane.  View ``i``, resampled onto the grid at the plane
``Z = z_ref`` (:func:`microcal.measure.stereo.ortho_image`), sees the
surface point above cell ``x`` at ``x + (x - C_i) k`` with
``k = (Z - z_ref) / (C_z - Z)`` (the stereo module's closed-form ray
intersection).  Each view's sample there, ``W_i(x)``, is read from the
cubic B-spline of its ortho image (:mod:`microcal.measure.spline`: OpenCV's
bicubic kernel misreads ramps by up to 0.05 cell, which the comparison of
views turned into ~1 % of volume); the Jacobian uses the spline of its
central-difference gradients (the exact derivative weights the aliased
finest texture and was worse, :mod:`microcal.measure.spline`).  The
residual of view ``i`` is ``W_i(x) g_i + o_i - T(x)``, ``T``
the mean over the views of ``W_j g_j + o_j`` (``g_0 = 1, o_0 = 0``): the
paste's texture is the nuisance, eliminated, so no view's noise is counted
twice as it is against a reference view (5 nl volumes 2.15 -> 1.96 % RMS on
two bench boards); a gain and offset per view take the sensor-fixed
shading (vignetting, bar lights) out of the comparison.  The parameters are
found by a damped Gauss-Newton (Levenberg-Marquardt) on the normal
equations with the analytic Jacobian and a soft-L1 loss (a satellite drop
or a neighbour inside the window is an outlier, not a pull).  Their
standard uncertainties come from the cluster-robust covariance of the
solution (:func:`_sandwich`).  Given the imaging blur (``blur_mm``), the
cap in the model is the cap as the blur shows it (:func:`_cap`), so the
fitted ``a, h`` are the deposit's own and not its blurred image's.

Each evaluation samples every view's spline at every cell, which is the
cost of the inspection, so the solver spends few of them: a later fit of a
deposit (another resampling plane, a held plane) starts from the earlier
solution, photometric parameters included (``fit_cap(..., warm=)``); a step
is not evaluated when the quadratic model gives it less than ``ftol``, and
a rejected step the model gave little for ends the solve (the
central-difference Jacobian is not the interpolant's derivative, so near
the solution its steps are rejected at the nm level: retrying them with
more damping cost 3-4 evaluations a fit and moved nothing that shows); the
normal equations are summed from the Jacobian's blocks
(:class:`_CapJacobian`).  On bench boards 1 and 2 this took ~11
evaluations a fit to ~6; the RMS volume errors moved by +0.01 percentage
points, height and centre by < 0.01 um.

An evaluation is one compiled pass over the cells
(:mod:`microcal.measure.cap_kernel`, numba): the cap, every view's sample
and gradient, the residuals against the mean, the soft-L1 weights, the cost
and the normal equations from the same blocks, cell by cell, without
temporary arrays and without holding the GIL, so the deposits fitted in
threads (:func:`microcal.pipeline.inspect.fit_caps`) are not made to take
turns.  On the 2-core bench (with another job loading it) a fit took
~14 ms against ~38 ms by numpy, the fit stage of a 2048 x 2048 pair
7.8 s against 13.6 s in one thread and 4.9 s against 10.0 s in two; an
evaluation with its normal equations costs a quarter to a third of
numpy's for two views, about half for four.  The numpy path
(:class:`_NumpyModel`: one sparse product for every view's points,
:class:`microcal.measure.spline.SplineStacks`, the photometric terms as
``(views, cells)`` arrays, the normal equations from
:class:`_CapJacobian`'s blocks) is kept as the reference the kernel is
tested against, for the points the kernel cannot sample (a tap more than
one node outside the window, a non-finite point) and where numba is
missing (``fit_cap(..., kernel=False)`` uses it alone); the two give the
same residuals, normal equations to ~1e-13 and the same solutions to
~1e-14 (every deposit of bench boards 0 and 1).  The covariance is
computed once a fit, by numpy, from the dense Jacobian
(:meth:`_CapJacobian.dense`) made from what the kernel stored.

The volume is the cap's, ``pi h (3 a^2 + h^2) / 6``, measured from the
local plane; the model error of a deposit that is not a cap is not
estimated here (docs/inspection.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from microcal.measure.spline import SPLINE_PAD, SplineStacks, gradient_stack, spline_coefficients
from microcal.measure.stereo import _orthos

__all__ = ["CapFit", "fit_cap", "fit_deposit", "MapOrthos", "map_orthos", "pooled_planes", "held_plane_uncertainty"]


@dataclass(frozen=True)
class CapFit:
    """The fitted deposit (grid frame, mm; volume in nl).

    ``rms_dn`` is the RMS intensity residual, ``cells`` the number of
    cells matched, ``success`` False when the solver did not converge or the
    fit left the window (then the dense measurement stands).  ``u_volume_nl``,
    ``u_h_mm`` and ``u_xy_mm`` are standard uncertainties of the volume, the
    height and the centre (radial) from the fit's cluster-robust covariance
    (:func:`_sandwich`); a held board plane's own uncertainty is added by the
    caller (:func:`held_plane_uncertainty`).
    """

    x_mm: float
    y_mm: float
    a_mm: float
    h_mm: float
    plane: tuple
    volume_nl: float
    rms_dn: float
    cells: int
    success: bool
    message: str
    u_volume_nl: float = float("nan")
    u_xy_mm: float = float("nan")
    u_h_mm: float = float("nan")
    #: The window's nominal centre (mm; ``plane`` and the gains are about it),
    #: the views' camera centres (x, y) in the fit's order and the
    #: photometric parameters of the views after the first: what a later fit
    #: of the same deposit starts from (``fit_cap(..., warm=)``).
    centre_mm: tuple = ()
    views: tuple = ()
    photometric: tuple = ()


def _cap(dx, dy, a, h, blur_mm: float = 0.0):
    """Cap height and its derivatives d/d(x0, y0, a, h) at offsets (dx, dy).

    ``blur_mm``: the standard deviation of the imaging's point spread (per
    axis, in the grid frame).  Views of a curved surface through a blur
    agree on the blur-weighted mean of its displacement, so the surface the
    matching sees is the cap smoothed by the PSF; to second order that is
    ``z + (sigma^2 / 2) lap z`` with ``lap z = -(R^2 + s^2) / s^3`` for the
    sphere (``s = sqrt(R^2 - r^2)``; -2 / R at the top).  The term is what
    is returned, so the fitted ``a, h`` are the cap's own: without it a
    5 nl deposit (R ~ 0.19 mm) seen through a 7 um blur reads ~0.3 um low
    everywhere, ~0.5 % of its volume.  Near the foot the expansion fails
    (the slope's kink, which the blur rounds upwards); those cells are left
    out of the final fit (:func:`fit_deposit`, ``edge_cells``).  The term is
    bounded (``s >= R - h`` on the cap) and its own derivatives are left out
    of the Jacobian (it is ~1 % of the height).
    """
    R = (a * a + h * h) / (2 * h)
    r2 = dx * dx + dy * dy
    inside = r2 < a * a
    s = np.sqrt(np.maximum(R * R - r2, 1e-18))
    z = np.where(inside, s - (R - h), 0.0)
    if blur_mm > 0:
        se = np.maximum(s, 3.0 * blur_mm)   # (a near-hemisphere's foot)
        z = z - np.where(inside, 0.5 * blur_mm * blur_mm * (R * R + se * se) / se ** 3, 0.0)
    dzdR = R / s - 1.0
    dRda = a / h
    dRdh = (h * h - a * a) / (2 * h * h)
    J = np.stack([np.where(inside, dx / s, 0.0), np.where(inside, dy / s, 0.0),
                  np.where(inside, dzdR * dRda, 0.0), np.where(inside, dzdR * dRdh + 1.0, 0.0)])
    return np.maximum(z, 0.0), J


_STATUS = {0: "iteration limit reached", 1: "converged (step below tolerance)",
           2: "converged (cost decrease below tolerance)"}


def _wgram(X, Y, s=None) -> np.ndarray:
    """``X^T diag(s) Y`` (``s`` default ones) summed over blocks of rows: a
    block's products stay below the size at which OpenBLAS splits them over
    threads (for these tall, narrow matrices that cost ~4 x the CPU time of
    one thread, the more so with the deposits already fitted in parallel;
    and on a busy machine waking its threads cost 0.5-2 s a product) and
    its temporaries stay in cache.  That size is ``m n k = 2^18`` (OpenBLAS
    0.3's threshold for its matrix product; a block of 2^19 is split for
    the covariance's 16 columns, four views)."""
    rows = int(np.clip(2 ** 18 // (X.shape[1] * Y.shape[1]), 256, 4096))
    out = np.zeros((X.shape[1], Y.shape[1]))
    for a in range(0, X.shape[0], rows):
        Yc = Y[a:a + rows] if s is None else Y[a:a + rows] * s[a:a + rows, None]
        out += X[a:a + rows].T @ Yc
    return out


class _CapJacobian:
    """The Jacobian of the residuals of all views (view-major rows; columns
    the cap and plane, then ``_NS`` photometric parameters per view after
    the first), kept as its blocks: view ``i``'s rows are the surface
    Jacobian ``JZ`` times ``e_i`` (its sample's derivative less the mean's)
    beside ``c_ik B_k`` for the views ``k >= 1``, ``B_k = (W_k, 1, W_k dX,
    W_k dY)`` and ``c_ik = [i = k] - 1 / nv`` (each view's gain and offset move
    every residual through the mean).  The solver's normal equations are
    summed from those blocks (:meth:`normal`, ~6 x fewer products than on the
    dense matrix for four views); the dense matrix is built once, for the
    covariance (:meth:`dense`)."""

    def __init__(self, JZ, e, W, dX, dY):
        self.JZ, self.e, self.dX, self.dY = JZ, np.asarray(e), dX, dY
        self.B = []
        for Wk in W:
            B = np.empty((_NS, Wk.size))
            B[0] = Wk
            B[1] = 1.0
            np.multiply(Wk, dX, out=B[2])
            np.multiply(Wk, dY, out=B[3])
            self.B.append(B.T)   # column-major (N, 4)

    def dense(self) -> np.ndarray:
        """The ``(nv N, 7 + _NS (nv - 1))`` matrix, column-major."""
        nv, N = self.e.shape
        jac = np.empty((7 + _NS * (nv - 1), nv * N)).T
        for i in range(nv):
            np.multiply(self.JZ, self.e[i][:, None], out=jac[i * N:(i + 1) * N, :7])
        for k in range(1, nv):
            c = np.full((nv, 1, 1), -1.0 / nv)
            c[k] += 1.0
            b = 7 + _NS * (k - 1)
            np.multiply(c, self.B[k - 1][None], out=jac[:, b:b + _NS].reshape(nv, N, _NS))
        return jac

    def normal(self, w, r) -> tuple[np.ndarray, np.ndarray]:
        """``J^T diag(w) J`` and ``J^T diag(w) r`` from the blocks."""
        nv, N = self.e.shape
        w, r = w.reshape(nv, N), r.reshape(nv, N)
        P = 7 + _NS * (nv - 1)
        A, g = np.empty((P, P)), np.empty(P)
        we, wr = w * self.e, w * r
        A[:7, :7] = _wgram(self.JZ, self.JZ, np.sum(we * self.e, 0))
        g[:7] = _wgram(self.JZ, np.sum(wr * self.e, 0)[:, None])[:, 0]
        mwe, mw, mwr = we.mean(0), w.sum(0) / nv ** 2, wr.mean(0)
        for k in range(1, nv):
            bk = slice(7 + _NS * (k - 1), 7 + _NS * k)
            Bk = self.B[k - 1]
            A[:7, bk] = _wgram(self.JZ, Bk, we[k] - mwe)
            A[bk, :7] = A[:7, bk].T
            g[bk] = _wgram(Bk, (wr[k] - mwr)[:, None])[:, 0]
            for m in range(k, nv):
                bm = slice(7 + _NS * (m - 1), 7 + _NS * m)
                om = mw - (w[k] + w[m]) / nv + (w[k] if m == k else 0.0)
                A[bk, bm] = _wgram(Bk, self.B[m - 1], om)
                A[bm, bk] = A[bk, bm].T
        return A, g


def _normal_equations(J, w, r, scale, fixed=None) -> tuple[np.ndarray, np.ndarray]:
    """``A = Js^T W Js`` and ``g = Js^T W r`` of the scaled Jacobian ``Js = J
    scale`` (the columns of ``fixed`` zero): from the blocks of a
    :class:`_CapJacobian`, else from the dense matrix by :func:`_wgram`."""
    if isinstance(J, _CapJacobian):
        A, g = J.normal(w, r)
    else:
        A, g = _wgram(J, J, w), _wgram(J, (w * r)[:, None])[:, 0]
    return _scaled(A, g, scale, fixed)


def _scaled(A, g, scale, fixed=None) -> tuple[np.ndarray, np.ndarray]:
    """The normal equations ``A, g`` of ``J`` (in place) as those of ``J
    scale`` with the columns of ``fixed`` zero."""
    A *= np.outer(scale, scale)
    g *= scale
    if fixed is not None:
        A[fixed, :] = 0.0
        A[:, fixed] = 0.0
        g[fixed] = 0.0
    return A, g


def _irls_weights(r, f: float, loss: str) -> np.ndarray:
    """The soft-L1 loss's weights of the residuals ``r`` at the scale ``f``
    (ones for plain least squares)."""
    return 1.0 / np.sqrt(1.0 + (r / f) ** 2) if loss == "soft_l1" else np.ones_like(r)


def _rho(r, f: float, loss: str) -> float:
    """The cost of the residuals ``r``: the soft-L1 loss at the scale ``f``,
    or the sum of squares."""
    return float(np.sum(2 * f * f * (np.sqrt(1.0 + (r / f) ** 2) - 1.0))) if loss == "soft_l1" \
        else float(np.sum(r * r))


class _Point:
    """The model at one parameter vector, as the solver keeps it: the
    residuals ``r`` (view-major) and either the :class:`_CapJacobian` ``J``
    (the numpy path) or the kernel's buffers ``buf`` holding what the normal
    equations and the dense Jacobian are made from; ``cost, A, g`` once
    computed at the soft-L1 scale ``f`` (``A, g`` unscaled)."""

    __slots__ = ("r", "J", "buf", "f", "cost", "A", "g")

    def __init__(self, r, J=None, buf=None):
        self.r, self.J, self.buf = r, J, buf
        self.f = self.cost = self.A = self.g = None


class _NumpyModel:
    """The solver's view of an ``evaluate(q) -> (r, J)`` (the numpy path:
    residuals and a :class:`_CapJacobian` or dense Jacobian)."""

    def __init__(self, evaluate, loss: str):
        self.evaluate, self.loss = evaluate, loss

    def point(self, q, f=None, keep=None) -> _Point:
        r, J = self.evaluate(q)
        return _Point(r, J=J)

    def cost(self, pt: _Point, f: float) -> float:
        return _rho(pt.r, f, self.loss)

    def normal(self, pt: _Point, f: float, scale, fixed=None):
        return _normal_equations(pt.J, _irls_weights(pt.r, f, self.loss), pt.r, scale, fixed)

    def jacobian(self, pt: _Point):
        return pt.J


def _kernel():
    """The compiled evaluation (:func:`microcal.measure.cap_kernel.kernel`),
    or None without numba."""
    try:
        from microcal.measure import cap_kernel
    except ImportError:
        return None
    return cap_kernel.kernel()


class _KernelModel:
    """The solver's view of the compiled evaluation
    (:mod:`microcal.measure.cap_kernel`): a point's residuals, cost and
    normal equations in one pass over the cells when the loss's scale is
    known, else the residuals first and the rest from what that pass
    stored.  Two sets of buffers, one for the point the solver holds and one
    for the step it tries; a point the kernel cannot evaluate (a sample
    beyond the single reflection of the border, a non-finite point) is
    evaluated by the numpy path (``evaluate``)."""

    def __init__(self, kern, evaluate, loss: str, stacks, Xs, Ys, dXs, dYs, ex, ey, org, cell, z_ref, cz,
                 blur_mm):
        from microcal.measure import cap_kernel

        self.kern, self.evaluate, self.loss = kern, evaluate, loss
        self.modes = cap_kernel.MODE_SAMPLE, cap_kernel.MODE_FUSED, cap_kernel.MODE_NORMAL
        f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
        self.args = (f64(stacks), f64(Xs), f64(Ys), f64(dXs), f64(dYs), f64(ex), f64(ey), float(org[0]),
                     float(org[1]), float(cell), float(z_ref), float(cz), float(blur_mm))
        self.dXs, self.dYs = self.args[3], self.args[4]
        nv, N = self.args[5].shape
        P = 7 + _NS * (nv - 1)
        self.soft = 1 if loss == "soft_l1" else 0
        self.q_none = np.zeros(0)   # (the normal equations alone read no parameters)
        self.bufs = [tuple(np.empty(s) for s in ((nv, N), (nv, N), (nv, N), (N, 7), (P, P), (P,)))
                     for _ in range(2)]

    def point(self, q, f=None, keep=None) -> _Point:
        buf = self.bufs[1] if keep is not None and keep.buf is self.bufs[0] else self.bufs[0]
        q = np.ascontiguousarray(q, np.float64)
        mode = self.modes[0] if f is None else self.modes[1]
        ok, cost = self.kern(q, 0.0 if f is None else float(f), self.soft, mode, *self.args, *buf)
        if not ok:
            r, J = self.evaluate(q)
            return _Point(r, J=J)
        pt = _Point(buf[0].reshape(-1), buf=buf)
        if f is not None:
            pt.f, pt.cost, pt.A, pt.g = f, cost, buf[4], buf[5]
        return pt

    def _at(self, pt: _Point, f: float):
        # the cost and normal equations of a sampled point at the scale f
        if pt.f != f:
            ok, pt.cost = self.kern(self.q_none, float(f), self.soft, self.modes[2], *self.args, *pt.buf)
            pt.f, pt.A, pt.g = f, pt.buf[4], pt.buf[5]

    def cost(self, pt: _Point, f: float) -> float:
        if pt.J is not None:
            return _rho(pt.r, f, self.loss)
        self._at(pt, f)
        return pt.cost

    def normal(self, pt: _Point, f: float, scale, fixed=None):
        if pt.J is not None:
            return _normal_equations(pt.J, _irls_weights(pt.r, f, self.loss), pt.r, scale, fixed)
        self._at(pt, f)
        return _scaled(pt.A.copy(), pt.g.copy(), scale, fixed)

    def jacobian(self, pt: _Point):
        if pt.J is not None:
            return pt.J
        r, W, e, JZ = pt.buf[:4]
        return _CapJacobian(JZ, e, W[1:], self.dXs, self.dYs)


def _levenberg_marquardt(model, q0, lo, hi, scale, max_it: int, loss: str, xtol: float = 1e-4,
                         ftol: float = 1e-6, fixed=None):
    """Damped Gauss-Newton on the normal equations (the model has a handful
    of parameters and thousands of residuals) with bounds by clipping and
    a soft-L1 loss by iteratively re-weighted least squares.

    ``model``: an ``evaluate(q) -> (residuals, Jacobian)``, or an object
    with ``point(q, f, keep)`` (the model at ``q``; given the loss's scale
    ``f`` it may compute the cost and the normal equations in the same pass;
    ``keep``: the point the solver holds on to), ``cost(point, f)`` and
    ``normal(point, f, scale, fixed)`` (:class:`_NumpyModel`,
    :class:`_KernelModel`).

    Returns ``(q, point, cost, iterations, status)``; status 0: iteration
    limit, 1: the scaled step fell below ``xtol``, 2: the relative cost
    decrease fell below ``ftol``.  A step is not evaluated (each evaluation
    samples every view) when it is already below ``xtol`` or the quadratic
    model predicts a decrease below ``ftol``: the solution stays where it
    is, which those tests would have accepted a step away from; nor is a
    step retried with more damping when the rejected one was predicted to
    gain less than ``10 ftol``.  ``ftol = 1e-6``: against 1e-7 the solutions
    of 40 bench deposits moved by 0.008 % RMS in volume (0.025 % at most),
    0.002 um in height and 0.009 um in centre, far inside their errors, for
    30 % fewer evaluations.
    """
    if callable(model):
        model = _NumpyModel(model, loss)
    q = np.clip(np.asarray(q0, float), lo, hi)
    pt = model.point(q)
    f = max(3.0, 1.4826 * float(np.median(np.abs(pt.r))))
    cost = model.cost(pt, f)
    lam = 1e-3
    for it in range(1, max_it + 1):
        A, g = model.normal(pt, f, scale, fixed)
        d = np.diag(A).copy()
        if fixed is not None:
            d[fixed] = 1.0
            A[fixed, fixed] = 1.0
        for tries in range(10):
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.maximum(d, 1e-12)), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            # converged without evaluating the step: it is below xtol, or the
            # re-weighted quadratic model's decrease of the cost (gradient
            # 2 g, Hessian 2 A) is below ftol, the test an evaluated step
            # would be held to
            if tries == 0 and np.max(np.abs(step)) < xtol:
                return q, pt, cost, it, 1
            pred = -(2.0 * (g @ step) + step @ A @ step)
            if pred < ftol * cost:
                return q, pt, cost, it, 2
            qn = np.clip(q + step * scale, lo, hi)
            ptn = model.point(qn, f, keep=pt)
            cn = model.cost(ptn, f)
            if cn < cost:
                break
            if pred < 10.0 * ftol * cost:
                # a step the model gives almost nothing for, and the cost
                # rose: the Jacobian (central-difference gradients, not the
                # interpolant's derivative) is at its noise floor here, and
                # more damping only shortens a step of some nm; on the bench
                # it cost 3-4 evaluations a fit
                return q, pt, cost, it, 2
            # near the solution lam is ~1e-5 and a few fold more damping
            # leaves the step as it was: the rejected ones there were taken
            # at lam ~0.2-5 (bench), so go there at once
            lam = max(4.0 * lam, 0.1)
        else:
            return q, pt, cost, it, 2
        dec = (cost - cn) / max(cost, 1e-30)
        small = np.max(np.abs((qn - q) / scale)) < xtol
        q, pt, cost = qn, ptn, cn
        lam = max(lam / 3.0, 1e-7)
        if small:
            return q, pt, cost, it, 1
        if dec < ftol:
            return q, pt, cost, it, 2
    return q, pt, cost, max_it, 0


def _warm_start(q0, warm: CapFit, views: tuple, xc: float, yc: float, fix_plane):
    """``q0`` with the solution of an earlier fit of the same deposit in it:
    its centre, cap and (unless held) plane (``fix_plane="slopes"``: its
    offset, the slopes of ``q0``), re-expressed about this
    window's centre ``(xc, yc)``, and its photometric parameters when it saw
    the same views in the same order (they are relative to the first)."""
    q = np.array(q0, float)
    if len(warm.centre_mm) != 2 or not np.all(np.isfinite([warm.x_mm, warm.y_mm, warm.a_mm, warm.h_mm])):
        return q
    sx, sy = xc - warm.centre_mm[0], yc - warm.centre_mm[1]
    q[0], q[1], q[2], q[3] = warm.x_mm - xc, warm.y_mm - yc, warm.a_mm, warm.h_mm
    if fix_plane is not True and np.all(np.isfinite(warm.plane)):
        p0, p1, p2 = warm.plane
        q[4:7] = (p0 + p1 * sx + p2 * sy, p1, p2)
        if fix_plane == "slopes":
            q[5:7] = q0[5:7]
    if warm.views == views and len(warm.photometric) == q.size - 7:
        ph = np.asarray(warm.photometric, float).reshape(-1, _NS).copy()
        ph[:, 0] += ph[:, 2] * sx + ph[:, 3] * sy   # the gain about the new centre
        if np.all(np.isfinite(ph)):
            q[7:] = ph.ravel()
    return q


def _models(coefs, cameras, cell_xy, z_ref: float, sel, loss: str, blur_mm: float, kernel: bool = True):
    """The cap-on-plane model (module docstring) of the cells ``sel`` (flat
    indices) of a window, as :func:`fit_cap` takes its arguments: the numpy
    path (:class:`_NumpyModel`, the reference) and, where it applies and
    ``kernel``, the compiled kernel's (:class:`_KernelModel`; else None)."""
    X, Y, xc, yc, org, cell = cell_xy
    dX, dY = X - xc, Y - yc
    cz = float(np.mean([c.C[2] for c in cameras]))
    nv = len(coefs)
    N = sel.size
    Xs, Ys = X.ravel()[sel], Y.ravel()[sel]
    dXs, dYs = dX.ravel()[sel], dY.ravel()[sel]
    # (nv, N): each view's cell-to-camera offsets
    ex = np.stack([Xs - c.C[0] for c in cameras])
    ey = np.stack([Ys - c.C[1] for c in cameras])

    def surface(p):
        c, Jc = _cap(dXs - p[0], dYs - p[1], p[2], p[3], blur_mm)
        Z = p[4] + p[5] * dXs + p[6] * dYs + c
        JZ = np.empty((7, N))   # column-major (N, 7), as the Jacobian below
        JZ[:4] = Jc
        JZ[4] = 1.0
        JZ[5] = dXs
        JZ[6] = dYs
        return Z, JZ.T

    kern = _kernel() if kernel else None
    shape = np.shape(coefs[0])
    if kern is not None and len(shape) == 2 and min(shape) >= 2 and nv * shape[0] * shape[1] < 2 ** 31 and \
            all(np.shape(c) == shape for c in coefs):
        stacks = np.empty((nv,) + shape + (3,))
        kern.gradient_stacks(np.ascontiguousarray(np.stack([np.asarray(c, np.float64) for c in coefs])), stacks)
        # (the numpy sampler only for the points the kernel cannot sample)
        samplers = []
    else:
        kern, stacks = None, None
        samplers = [SplineStacks([gradient_stack(c) for c in coefs])]

    def sample(Z):
        # the spline of every view's window at the point the surface above
        # each cell projects to (all views in one sparse product: SplineStacks)
        if not samplers:
            samplers.append(SplineStacks([gradient_stack(c) for c in coefs]))
        sampler = samplers[0]
        k = (Z - z_ref) / (cz - Z)
        S = sampler.points((Xs + ex * k - org[0]) / cell, (Ys + ey * k - org[1]) / cell)
        # d(sample)/dZ: the displacement (x - C) dk/dZ, in cells, times the
        # (central-difference) gradient
        dk = (cz - z_ref) / (cz - Z) ** 2
        return S[..., 0], (S[..., 1] * ex + S[..., 2] * ey) * dk / cell

    cache = {}

    def evaluate(q):
        key = q.tobytes()
        if key in cache:
            return cache[key]
        Z, JZ = surface(q[:7])
        W, D = sample(Z)
        # every view against the mean of all (the paste's texture is the
        # nuisance eliminated: no view's noise is counted twice); view 0's
        # gain is 1 and its offset 0
        ph = q[7:].reshape(nv - 1, _NS)
        gain = np.empty((nv, N))
        gain[0] = 1.0
        gain[1:] = ph[:, :1] + ph[:, 2:3] * dXs + ph[:, 3:4] * dYs
        Wg = W * gain
        Wg[1:] += ph[:, 1:2]
        Ds = D * gain
        res = np.subtract(Wg, Wg.mean(0)).ravel()
        out = (res, _CapJacobian(JZ, Ds - Ds.mean(0), W[1:], dXs, dYs))
        cache.clear()
        cache[key] = out
        return out

    kernel_model = None
    if kern is not None:
        kernel_model = _KernelModel(kern.evaluate, evaluate, loss, stacks, Xs, Ys, dXs, dYs, ex, ey, org, cell,
                                    z_ref, cz, blur_mm)
    return _NumpyModel(evaluate, loss), kernel_model



#: The largest board slope a fit's own plane may take (50 mrad, ten times a
#: PCB tilted in its clamp on the bench): on a 2 x 1 pair of 512 x 512
#: crops a 5 nl deposit's own plane took slopes of -0.2 / -0.13 and read
#: it 240 % (true 99 %), flagged excess; the bench's boards never come near.
MAX_SLOPE = 0.05


def fit_cap(coefs, cameras, cell_xy, z_ref: float, start, weight=None,
            max_nfev: int = 30, loss: str = "soft_l1", fix_plane: bool | str = False,
            warm: CapFit | None = None, uncertainty: bool = True, blur_mm: float = 0.0,
            kernel: bool = True, ftol: float = 1e-6) -> CapFit:
    """Fit the cap-on-plane model (module docstring) to one deposit's window.

    Parameters
    ----------
    coefs : sequence of (r, c) float64
        Each view's ortho image over the window (at ``Z = z_ref``) as cubic
        B-spline coefficients (:mod:`microcal.measure.spline`; computed on
        the window padded by ``SPLINE_PAD`` cells, then cropped).
    cameras : sequence of PinholeCamera
        The views' cameras (centre ``C`` used).
    cell_xy : ((r, c), (r, c), x_c, y_c, origin, cell_mm)
        World X, Y of the window's cells, the nominal centre, the window's
        origin (mm) and cell size.
    z_ref : float
        The ortho plane (mm).
    start : (7,) float
        ``x0, y0`` (offsets from the nominal centre, mm), ``a, h`` (mm),
        ``p0`` (mm), ``p1, p2``.
    weight : (r, c) bool, optional
        Cells to use (default all).
    fix_plane : bool or "slopes"
        Keep the board plane ``p0, p1, p2`` of ``start`` (e.g. a plane
        pooled over the neighbouring deposits, :func:`pooled_planes`);
        ``"slopes"``: keep its slopes ``p1, p2`` and fit its offset (a
        deposit with too few neighbours to pool over: its own window's
        board, mostly an untextured pad, hardly tells a slope, and a free
        one took up part of the cap).  The free slopes are bounded by
        :data:`MAX_SLOPE` either way.
    warm : CapFit, optional
        An earlier fit of the same deposit (another resampling plane, or the
        plane now held): the solver starts from its solution, photometric
        parameters included (:func:`_warm_start`), which takes fewer
        evaluations than the nominal start; the bounds stay those of ``start``.
    uncertainty : bool
        False: leave the ``u_*`` figures NaN (the covariance costs about a
        sixth of a fit, wasted on a fit that a later one replaces).
    blur_mm : float
        The blur's standard deviation on the board (mm; the optics' point
        spread and the pixel's area together): the cap is seen smoothed by
        it and the fit undoes that (:func:`_cap`).  0: no correction.
    kernel : bool
        Evaluate the model by the compiled kernel
        (:mod:`microcal.measure.cap_kernel`) where it applies; False: by the
        numpy path alone (the reference; the same solution to ~1e-10).
    ftol : float
        The solver's relative cost decrease at which it stops
        (:func:`_levenberg_marquardt`).

    Returns
    -------
    CapFit
    """
    X, Y, xc, yc, org, cell = cell_xy
    use = np.ones(X.shape, bool) if weight is None else weight
    nv = len(coefs)
    nsl = _NS * (nv - 1)
    # only the cells used, as flat arrays (the remap maps are blocks of them)
    sel = np.flatnonzero(use.ravel())
    N = sel.size
    if N < 7 + nsl + 20:
        # (a window at the map's edge, or wholly inside a neighbour's cells)
        return CapFit(float(xc + start[0]), float(yc + start[1]), float(start[2]), float(start[3]),
                      (float(start[4]), float(start[5]), float(start[6])), float("nan"), float("nan"), int(N),
                      False, f"too few cells to fit ({N})")
    numpy_model, kernel_model = _models(coefs, cameras, cell_xy, z_ref, sel, loss, blur_mm, kernel)
    model = numpy_model if kernel_model is None else kernel_model

    q0 = np.concatenate([np.asarray(start, float), np.tile([1.0, 0.0, 0.0, 0.0], nv - 1)])
    scale = np.concatenate([[1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3], np.tile([1e-2, 1.0, 1e-2, 1e-2], nv - 1)])
    lo = np.concatenate([[-np.inf, -np.inf, 0.2 * start[2], 1e-3, -np.inf, -MAX_SLOPE, -MAX_SLOPE],
                         np.tile([0.5, -np.inf, -np.inf, -np.inf], nv - 1)])
    hi = np.concatenate([[np.inf, np.inf, 3.0 * start[2], 2.0 * start[2], np.inf, MAX_SLOPE, MAX_SLOPE],
                         np.tile([2.0, np.inf, np.inf, np.inf], nv - 1)])
    views = tuple((float(c.C[0]), float(c.C[1])) for c in cameras)
    if warm is not None:
        q0 = _warm_start(q0, warm, views, xc, yc, fix_plane)
    q0 = np.clip(q0, lo + 1e-9, hi - 1e-9)
    fixed = (np.array([5, 6]) if fix_plane == "slopes" else np.array([4, 5, 6])) if fix_plane else None
    p, pt, cost, it, status = _levenberg_marquardt(model, q0, lo, hi, scale, max_nfev, loss, ftol=ftol, fixed=fixed)
    message = f"{_STATUS[status]} after {it} iterations"
    a, h = float(p[2]), float(p[3])
    vol = np.pi * h * (3 * a * a + h * h) / 6.0 * 1e3
    inside = np.hypot(p[0], p[1]) + a < 0.5 * min(X.shape) * cell
    ok = bool(inside and h < a)
    u_v = u_xy = u_h = float("nan")
    if uncertainty:
        u_v, u_xy, u_h = _uncertainties(p, pt.r, model.jacobian(pt).dense(), scale, fixed, loss, sel, X.shape, nv)
    return CapFit(float(xc + p[0]), float(yc + p[1]), a, h, (float(p[4]), float(p[5]), float(p[6])),
                  float(vol), float(np.sqrt(np.mean(pt.r ** 2))), int(use.sum()), ok, message,
                  u_volume_nl=u_v, u_xy_mm=u_xy, u_h_mm=u_h, centre_mm=(float(xc), float(yc)), views=views,
                  photometric=tuple(float(v) for v in p[7:]))


#: Photometric parameters per view after the first: gain, offset and the
#: gain's x and y gradients (per mm): the bar lights' and the vignetting's
#: fall-off differ between views across a window.
_NS = 4

#: Cells per side of the clusters of the robust covariance (the resampling
#: and interpolation correlate the residuals of neighbouring cells).
_BLOCK = 4


def _uncertainties(p, res, jac, scale, fixed, loss: str, sel, shape, nv: int) -> tuple[float, float, float]:
    """Standard uncertainties of the volume (nl), the centre (radial, mm)
    and the height (mm) of a solution ``p`` from its residuals and Jacobian
    (:func:`_sandwich`, clusters of ``_BLOCK`` cells in every view)."""
    free = np.ones(p.size, bool)
    if fixed is not None:
        free[fixed] = False
    f = max(3.0, 1.4826 * float(np.median(np.abs(res))))
    w = 1.0 / np.sqrt(1.0 + (res / f) ** 2) if loss == "soft_l1" else np.ones_like(res)
    rc = np.divmod(sel, shape[1])
    block = np.tile((rc[0] // _BLOCK) * (shape[1] // _BLOCK + 1) + rc[1] // _BLOCK, nv)
    sf = scale[free]
    cov = np.full((p.size, p.size), np.nan)
    cov[np.ix_(free, free)] = _sandwich(jac[:, free] * sf, res, w, block) * np.outer(sf, sf)
    # volume pi h (3 a^2 + h^2) / 6 from its own plane: d/da, d/dh
    a, h = float(p[2]), float(p[3])
    gv = np.zeros(p.size)
    gv[2] = np.pi * h * a * 1e3
    gv[3] = np.pi * (a * a + h * h) / 2.0 * 1e3
    cf = cov[np.ix_(free, free)]
    u_v = float(np.sqrt(max(gv[free] @ cf @ gv[free], 0.0)))
    return u_v, float(np.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))), float(np.sqrt(max(cov[3, 3], 0.0)))


def _sandwich(J, r, w, block) -> np.ndarray:
    """Cluster-robust ("sandwich") covariance of a weighted least-squares
    solution: ``B^-1 M B^-1`` with ``B = J^T W J`` and ``M`` the sum over
    clusters of ``g g^T``, ``g = J_c^T W_c r_c`` (one cluster: the residuals of
    a block of cells in every view, which share the mean template and the
    interpolation), times ``G / (G - P)`` for ``G`` clusters and ``P``
    parameters.  Unlike ``s^2 B^-1`` it holds when neighbouring residuals are
    correlated or their spread differs across the window.  NaN when there
    are no more clusters than parameters."""
    P = J.shape[1]
    # (by blocks of rows, as the solver's: one product of the whole tall
    # matrix is split over OpenBLAS's threads, which on a busy 2-core machine
    # cost 0.5-2 s a fit instead of some ms)
    B = _wgram(J, J, w)
    ids, inv = np.unique(block, return_inverse=True)
    G = ids.size
    if G <= P + 1:
        return np.full((P, P), np.nan)
    wr = w * r
    g = np.stack([np.bincount(inv, weights=J[:, k] * wr, minlength=G) for k in range(P)], axis=1)
    try:
        Bi = np.linalg.inv(B)
    except np.linalg.LinAlgError:
        return np.full((P, P), np.nan)
    return Bi @ (g.T @ g) @ Bi * (G / (G - P))


def held_plane_uncertainty(fit: CapFit, u_plane_mm: float) -> tuple[float, float]:
    """A fit's volume (nl) and height (mm) uncertainties with a held board
    plane's own standard uncertainty ``u_plane_mm`` added: the base area
    times the plane's offset, and the offset itself."""
    return (float(np.hypot(fit.u_volume_nl, np.pi * fit.a_mm ** 2 * u_plane_mm * 1e3)),
            float(np.hypot(fit.u_h_mm, u_plane_mm)))


def fit_deposit(images, cameras, centre_mm, a_mm: float, h_mm: float, z_board_mm: float, *,
                cell_mm: float = 0.01, window_mm: float | None = None, others_mm=None,
                edge_cells: float = 2.5, rounds: int = 1, band_at_start: bool = False, plane=None,
                slopes=None, ortho=None, highpass_mm: float = 0.0, **solver) -> CapFit:
    """Fit one deposit seen by ``images`` (through ``cameras``).

    Parameters
    ----------
    images : sequence of (H, W) arrays
    cameras : sequence of PinholeCamera
    centre_mm : (2,) float
        Start of the deposit's centre (world x, y, mm).
    a_mm, h_mm : float
        Start of its base radius and height (mm), e.g. from the dense map.
    z_board_mm : float
        Start of the board plane's Z (mm); the ortho windows are made there.
    window_mm : float, optional
        Half width of the window (default ``1.35 a + 0.12`` mm: the pad edge
        around the deposit and some board are in it).
    others_mm : (M, 2) float, optional
        Centres of the neighbouring deposits: cells nearer to one of them than
        to this deposit are left out.
    edge_cells : float
        After a first fit, the cells within this distance of the fitted base
        circle are left out and the fit repeated ``rounds`` times: there the
        blur mixes paste and board, whose displacements differ, and pulls the
        base inwards.  ``band_at_start``: leave out the band around the
        start circle from the first fit on (a start from an earlier fit).
    plane : (3,) float, optional
        ``(z, dz/dx, dz/dy)`` of the board plane at ``centre_mm``, held fixed
        (default: fitted with the deposit).
    slopes : (2,) float, optional
        ``(dz/dx, dz/dy)`` of the board held, its offset fitted from
        ``z_board_mm`` (``fit_cap(fix_plane="slopes")``; not with ``plane``).
    ortho : tuple, optional
        ``(views, grid, z_ref)`` of the whole height map
        (:func:`map_orthos`): the window is cut from the views
        (:class:`microcal.measure.stereo.View`: same cells, no resampling
        per deposit) instead of resampled from ``images``.
    highpass_mm : float
        Fit on the views high-passed at this Gaussian sigma (:func:`_flatten`,
        over the cells every view of the fit sees; 0: as resampled).
    """
    from microcal.measure.stereo import BoardGrid, ortho_image

    hw = float(window_mm) if window_mm is not None else 1.35 * a_mm + 0.12
    n = int(np.ceil(hw / cell_mm))
    c = np.asarray(centre_mm, float)
    z_ref = float(z_board_mm)
    if ortho is not None:
        # a window cut from the whole map's ortho images
        V, g, z_ref = ortho
        cell_mm = g.cell_mm
        j = int(round((c[0] - g.origin_mm[0]) / cell_mm))
        i = int(round((c[1] - g.origin_mm[1]) / cell_mm))
        if i - n < 0 or j - n < 0 or i + n + 1 > g.shape[0] or j + n + 1 > g.shape[1]:
            return CapFit(float(c[0]), float(c[1]), float(a_mm), float(h_mm), (z_ref, 0.0, 0.0), float("nan"),
                          float("nan"), 0, False, "the window leaves the height map")
        sl = (slice(i - n, i + n + 1), slice(j - n, j + n + 1))
        grid = BoardGrid((float(g.origin_mm[0] + (j - n) * cell_mm), float(g.origin_mm[1] + (i - n) * cell_mm)),
                         cell_mm, (2 * n + 1, 2 * n + 1))
        X, Y = grid.xy()
        # the views that see the whole window (a board larger than one view)
        disc = np.hypot(X - c[0], Y - c[1]) <= hw
        views = [v for v, vw in enumerate(V) if np.all(vw.cut(sl)[1][disc])]
        if len(views) < 2:
            return CapFit(float(c[0]), float(c[1]), float(a_mm), float(h_mm), (z_ref, 0.0, 0.0), float("nan"),
                          float("nan"), 0, False, f"{len(views)} view(s) see the whole window")
        # the spline of each window from the window padded (as far as the map goes)
        P = SPLINE_PAD + (int(np.ceil(3.0 * highpass_mm / cell_mm)) if highpass_mm > 0 else 0)
        i0, j0 = max(0, i - n - P), max(0, j - n - P)
        pad = (slice(i0, min(g.shape[0], i + n + 1 + P)), slice(j0, min(g.shape[1], j + n + 1 + P)))
        crop = (slice(i - n - i0, i + n + 1 - i0), slice(j - n - j0, j + n + 1 - j0))
        cuts = [V[v].cut(pad) for v in views]
        if highpass_mm > 0:
            common = np.logical_and.reduce([m for _, m in cuts])
            cuts = [(_flatten(o, common, highpass_mm / cell_mm), m) for o, m in cuts]
        coefs = [spline_coefficients(o)[crop] for o, _ in cuts]
        cameras = [cameras[v] for v in views]
        keep = np.logical_and.reduce([V[v].cut(sl)[1] for v in views])
    else:
        grid = BoardGrid((float(c[0] - n * cell_mm), float(c[1] - n * cell_mm)), cell_mm, (2 * n + 1, 2 * n + 1))
        X, Y = grid.xy()
        P = SPLINE_PAD + (int(np.ceil(3.0 * highpass_mm / cell_mm)) if highpass_mm > 0 else 0)
        big = BoardGrid((grid.origin_mm[0] - P * cell_mm, grid.origin_mm[1] - P * cell_mm), cell_mm,
                        (2 * (n + P) + 1, 2 * (n + P) + 1))
        crop = (slice(P, P + 2 * n + 1), slice(P, P + 2 * n + 1))
        cuts = [ortho_image(im, cam, big, z_ref) for im, cam in zip(images, cameras)]
        common = np.logical_and.reduce([m for _, m in cuts])
        if highpass_mm > 0:
            cuts = [(_flatten(o, common, highpass_mm / cell_mm), m) for o, m in cuts]
        coefs = [spline_coefficients(o)[crop] for o, _ in cuts]
        keep = common[crop].copy()
    d0 = np.hypot(X - c[0], Y - c[1])
    keep &= d0 <= hw
    if others_mm is not None and len(others_mm):
        for q in np.asarray(others_mm, float).reshape(-1, 2):
            # a neighbour farther than the window's width (and a cell) is
            # farther from every kept cell than this deposit is: nothing to test
            if np.hypot(q[0] - c[0], q[1] - c[1]) <= 2.0 * hw + cell_mm:
                keep &= d0 <= np.hypot(X - q[0], Y - q[1])
    # a margin for the warp (the largest displacement is ~2 cells per 100 um)
    keep[:4] = keep[-4:] = False
    keep[:, :4] = keep[:, -4:] = False
    pl = [z_board_mm, *((0.0, 0.0) if slopes is None else (float(v) for v in slopes))] if plane is None \
        else [float(v) for v in plane]
    start = [0.0, 0.0, a_mm, h_mm, *pl]
    if plane is not None or slopes is not None:
        solver["fix_plane"] = True if plane is not None else "slopes"
    geo = (X, Y, float(c[0]), float(c[1]), grid.origin_mm, cell_mm)
    if band_at_start and edge_cells > 0:
        keep &= np.abs(d0 - a_mm) >= edge_cells * cell_mm
    f = fit_cap(coefs, cameras, geo, z_ref, start, keep, **solver)
    for _ in range(rounds):
        if edge_cells <= 0 or not f.success:
            break
        band = np.abs(np.hypot(X - f.x_mm, Y - f.y_mm) - f.a_mm) < edge_cells * cell_mm
        start = [f.x_mm - c[0], f.y_mm - c[1], f.a_mm, f.h_mm, *f.plane]  # plane at the window centre
        f = fit_cap(coefs, cameras, geo, z_ref, start, keep & ~band, **solver)
    return f


class MapOrthos(NamedTuple):
    """The ``ortho`` argument of :func:`fit_deposit` for a whole map."""

    views: list      # microcal.measure.stereo.View, one per image
    grid: object     # BoardGrid
    z_ref: float     # the plane the views are resampled at (mm)


def map_orthos(images, cameras, grid, z_ref: float) -> MapOrthos:
    """The ``ortho`` argument of :func:`fit_deposit` for a whole map: every
    view resampled onto its part of ``grid`` at ``Z = z_ref`` once, with
    its mask (:func:`microcal.measure.stereo.view_ortho`)."""
    return MapOrthos(_orthos(images, cameras, grid, z_ref), grid, float(z_ref))


#: Shiny paste (``microcal inspect --glare-highpass-um``, off by default;
#: 120 um recommended): the programmed diameter (mm) from which a deposit
#: is fitted on high-passed views (:func:`_flatten`).
SHADING_MIN_DIAMETER_MM = 0.6


def _flatten(image, mask, sigma_cells: float) -> np.ndarray:
    """``image`` less its Gaussian low-pass of ``sigma_cells`` over the
    cells of ``mask`` (normalised there), plus a constant 100 DN.

    Shiny paste (a specular lobe of the ring light on each cap) shows each
    view a glow where the cap's normal bisects light and view: a broad
    patch on a large, flat cap that moves with the viewpoint, which no
    per-view gain and offset models and the fit reads as parallax (the
    bench's boards with a 20 DN lobe read 50 nl deposits 1.4 % low, two of
    seven 150 % defects escaping; 40 DN: 3.4 % low).  On a large deposit
    the glow spans some 0.3 x the cap's radius of curvature (1 mm at 50 nl),
    so a 0.12 mm high-pass takes most of it out and keeps the paste's 15-40
    um grains and the deposit's edge; on a small one (curvature radius
    0.19 mm at 5 nl) the glow is as fine as the grains and the high-pass
    only takes information away, so only deposits of
    :data:`SHADING_MIN_DIAMETER_MM` or more are fitted so
    (``pipeline.inspect.fit_caps``, when asked: on matte paste it costs
    0.29 -> 0.35 % at 50 nl over the bench's twelve boards, and on the
    2-image crop board of the scaling section, a 2.3 mm baseline, 3.3 % ->
    6.6 % RMS with three deposits `uncertain`).  ``mask``: the cells every view of
    the fit sees, the same for all of them (each view's own, where one
    view's edge runs through the window, made the views' low-passes
    differ there)."""
    import cv2

    m = np.asarray(mask, np.float32)
    im = np.asarray(image, np.float32)
    low = cv2.GaussianBlur(im * m, (0, 0), float(sigma_cells)) / np.maximum(
        cv2.GaussianBlur(m, (0, 0), float(sigma_cells)), 1e-3)
    return (im - low + np.float32(100.0)).astype(np.float32)


def _curvature(c, z, degree: int = 2):
    """The part of order two and up ``q(x, y)`` (about the points' mean)
    of a polynomial surface of ``degree`` fitted to the board heights ``z``
    at ``c`` ((N, 2) mm; least squares, two rounds of 3-sigma rejection),
    and its gradient: ``(q, grad q)`` as functions of ``(M, 2)`` points and
    one point (coordinates scaled by their spread).  Degree 2 (``q = d x^2
    + e x y + f y^2``): zero with fewer than twelve points (twice its
    terms) or a spread too small to tell a curvature (both axes under
    2 mm).  A higher degree: None with fewer than twice its terms or a
    spread under 2 mm along either axis (no surface to choose).

    The local planes (Gaussian weights of sigma 1.5 mm) see a curved board
    through their neighbours: a plane fitted to a dome's neighbours lies
    below its top by the curvature times their mean squared distance (on
    the bench's board bowed 40 um over its 12.4 mm half diagonal, 1.2 um:
    +1.9 % on the 5 nl deposits, +1.2 % on the 50 nl ones).  A PCB's bow
    is smooth over the field of view, one quadratic over the whole area;
    a warp whose curvature changes over it (an S-shape, a bump) is a higher
    degree's (:func:`pooled_planes` chooses)."""
    from microcal.geometry import robust_lstsq

    m = c.mean(axis=0) if len(c) else np.zeros(2)
    pw = [(i - j, j) for i in range(degree + 1) for j in range(i + 1)]
    spread = np.ptp(c, axis=0) if len(c) else np.zeros(2)
    # no surface to tell: a quadratic is no curvature (zero), a higher
    # degree no choice (None)
    none = (lambda p: np.zeros(len(p)), lambda p: np.zeros(2)) if degree == 2 else None
    if len(c) < 2 * len(pw) or (np.all(spread < 2.0) if degree == 2 else np.any(spread < 2.0)):
        return none
    # coordinates scaled by their spread (an axis of a quadratic without one, as it is)
    sc = np.where(spread >= 2.0, 0.5 * spread, 1.0)

    def terms(p, grad=False):
        u, v = ((np.asarray(p, float).reshape(-1, 2) - m) / sc).T
        if not grad:
            return np.stack([u ** a * v ** b for a, b in pw], 1)
        return (np.stack([a * u ** max(a - 1, 0) * v ** b for a, b in pw], 1) / sc[0],
                np.stack([b * u ** a * v ** max(b - 1, 0) for a, b in pw], 1) / sc[1])

    k, keep, _ = robust_lstsq(terms(c), z, min_points=2 * len(pw))
    if keep.sum() < 2 * len(pw):
        return none
    k = np.where([a + b >= 2 for a, b in pw], k, 0.0)
    return (lambda p: terms(p) @ k), (lambda p: np.array([g[0] @ k for g in terms(p, grad=True)]))


def _local_surfaces(c, z, nbs, sigma_mm: float, order: int, min_points: int, loo: bool):
    """Local surfaces of ``order`` (1: planes, 2: quadratics) fitted to the
    heights ``z`` of each centre's neighbours ``nbs`` (index arrays), all
    centres at once: weighted least squares (Gaussian weights of
    ``sigma_mm``) with three rounds of 3-sigma rejection, as
    :func:`microcal.geometry.robust_lstsq` does each one (the same
    minimum-norm solution, the same early stop under ``min_points`` kept).
    -> ``(N, 3)`` ``(z, dz/dx, dz/dy)`` at each centre, the standard
    uncertainty of ``z`` (the fit's covariance with its kept neighbours'
    spread), and with ``loo`` each centre's own height's leave-one-out
    error against its neighbours' surface (NaN where it is not among them
    or not kept); NaN where too few neighbours."""
    n = len(c)
    npar = 3 if order == 1 else 6
    out, u, err = np.full((n, 3), np.nan), np.full(n, np.nan), np.full(n, np.nan)
    rows = np.array([k for k in range(n) if nbs[k].size >= (min_points if order == 1 else max(min_points, npar + 1))],
                    int)
    if rows.size == 0:
        return out, u, err
    kmax = max(nbs[k].size for k in rows)
    nb = np.zeros((rows.size, kmax), int)
    real = np.zeros((rows.size, kmax), bool)
    for r, k in enumerate(rows):
        nb[r, :nbs[k].size] = nbs[k]
        real[r, :nbs[k].size] = True
    d = c[nb] - c[rows][:, None, :]
    w = np.where(real, np.exp(-0.5 * np.sum(d * d, 2) / sigma_mm ** 2), 0.0)
    A = np.concatenate([np.ones(d.shape[:2] + (1,)), d], 2)
    if order == 2:
        A = np.concatenate([A, d * d, d[..., :1] * d[..., 1:]], 2)
    zz = np.where(real, z[nb], 0.0)
    keep = real.copy()
    coef = np.zeros((rows.size, npar))
    zmed = np.array([np.median(z[nbs[k]]) for k in rows])
    coef[:, 0] = zmed
    s = np.full(rows.size, np.inf)
    live = np.ones(rows.size, bool)
    for _ in range(3):
        live &= keep.sum(1) >= min_points
        if not live.any():
            break
        sw = np.sqrt(np.where(keep, w, 0.0))[live]
        Aw, zw = A[live] * sw[..., None], zz[live] * sw
        sol = np.einsum("rpk,rk->rp", np.linalg.pinv(Aw), zw)
        coef[live] = sol
        r = zz[live] - np.einsum("rkp,rp->rk", A[live], sol)
        s[live] = 1.4826 * np.nanmedian(np.where(keep[live], np.abs(r), np.nan), axis=1) + 1e-7
        keep[live] = real[live] & (np.abs(r) < 3.0 * s[live][:, None])
    out[rows] = coef[:, :3]
    res = zz - np.einsum("rkp,rp->rk", A, coef)
    k = real & (np.abs(res) < 3.0 * s[:, None])
    ok = k.sum(1) > npar
    Ak = A * k[..., None]
    Aw = Ak * w[..., None]
    N = np.einsum("rkp,rkq->rpq", Ak, Aw)
    good = ok & (np.linalg.cond(N) < 1e12)
    if not good.any():
        return out, u, err
    M = np.linalg.inv(N[good])
    B = np.einsum("rkp,rkq->rpq", Aw[good], Aw[good])
    s2 = np.sum(np.where(k, res, 0.0) ** 2, 1)[good] / (k.sum(1)[good] - npar)
    u[rows[good]] = np.sqrt(np.maximum((M @ B @ M)[:, 0, 0] * s2, 0.0))
    if loo:
        own = (nb == rows[:, None]) & real
        has = own.any(1) & good
        i = np.argmax(own, 1)
        g = np.flatnonzero(good)
        Mi = np.zeros((rows.size, npar, npar))
        Mi[g] = M
        Ai = A[np.arange(rows.size), i]
        h = np.where(k[np.arange(rows.size), i], w[np.arange(rows.size), i] *
                     np.einsum("rp,rpq,rq->r", Ai, Mi, Ai), 0.0)
        e = (z[rows] - np.einsum("rp,rp->r", Ai, coef)) / np.maximum(1.0 - h, 1e-3)
        err[rows[has]] = e[has]
    return out, u, err


def pooled_planes(centres_mm, z_mm, sigma_mm: float = 1.5, radius_mm: float = 4.0, min_points: int = 4,
                  with_uncertainty: bool = False, models=((2, 1), (3, 1), (4, 1), (2, 2, 0.8)),
                  margin: float = 0.8):
    """The board plane at every deposit, pooled over its neighbours' fits.

    Each deposit's own fit sees little board texture (the pad edge and a
    weakly textured mask) and its plane offset goes straight into the volume
    (1 um over the base is ~1.7 % of a 5 nl deposit).  The board is smooth
    on the scale of the deposit pitch, so a plane fitted by weighted least
    squares (Gaussian weights of ``sigma_mm``, neighbours within
    ``radius_mm``, two rounds of 3-sigma rejection) to the board heights
    ``z_mm`` that the neighbouring fits found at their centres is a better
    estimate of the board under each deposit.  A warped board's
    curvature is taken out first (:func:`_curvature`).

    The board's shape is chosen among ``models``, each ``(degree, order[,
    narrow])``: a global polynomial of ``degree`` taken out
    (:func:`_curvature`), then local surfaces of ``order`` (1: planes, 2:
    quadratics) with Gaussian weights of ``narrow * sigma_mm``.  The
    first (one quadratic, local planes) stands unless another predicts
    each deposit's height from its neighbours better (leave-one-out, the
    median squared error: its root under ``margin`` times the first's);
    then the simplest within 5 % of the best.  Why: a warp no quadratic describes biases the local planes
    by its changing curvature (the bench's boards 0-2, 303 good deposits,
    5 / 50 nl RMS: an S-warp with the area's edges 40 um off its middle
    read 2.19 / 1.55 % with the first alone, 1.46 / 0.32 % now; a 20 um
    sinusoid of 10 mm wavelength 5.98 / 5.97 %, now 1.62 / 0.93 %).  A
    board one quadratic describes keeps the first, its planes as before
    (the flat, tilted and bowed boards 0-2 read the same to the printed
    digit; noise-only heights with wrong fits among them kept it in 54 of
    54 trials).  The choice costs the other models' fits
    (:func:`_local_surfaces`, every deposit at once): ~0.06 s more on a
    board of 121 deposits.

    Parameters
    ----------
    centres_mm : (N, 2) float
    z_mm : (N,) float
        Board height under each deposit's centre (NaN: no fit).

    Returns
    -------
    (N, 3) float
        ``(z, dz/dx, dz/dy)`` at each centre; NaN rows where fewer than
        ``min_points`` neighbours have a fit.
    (N,) float
        With ``with_uncertainty``: the standard uncertainty of each ``z``
        (mm; the weighted fit's covariance with the spread of the kept
        neighbours' heights about it).
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centres_mm, float).reshape(-1, 2)
    z0 = np.asarray(z_mm, float).reshape(-1)
    ok = np.isfinite(z0)
    if ok.sum() < min_points:
        return (np.full((len(c), 3), np.nan), np.full(len(c), np.nan)) if with_uncertainty else \
            np.full((len(c), 3), np.nan)
    idx = np.flatnonzero(ok)
    tree = cKDTree(c[idx])
    nbs = [idx[tree.query_ball_point(c[n], radius_mm)] for n in range(len(c))]

    def pool(degree: int, order: int, narrow: float = 1.0):
        # a warped board's curvature (or higher-order shape), fitted over
        # all the deposits, taken out before the local surfaces and added
        # back after (``_curvature``); -> (planes, u, leave-one-out errors)
        qd = _curvature(c[idx], z0[idx], degree)
        if qd is None:
            return None
        q, dq = qd
        out, u, loo = _local_surfaces(c, z0 - q(c), nbs, sigma_mm * narrow, order, min_points, len(models) > 1)
        fit = np.isfinite(out[:, 0])
        out[fit] += np.c_[q(c[fit]), np.array([dq(p) for p in c[fit]]).reshape(-1, 2)]
        return out, u, loo

    fits = {models[0]: pool(*models[0])}
    if len(models) > 1:
        fits.update((mo, pool(*mo)) for mo in models[1:])
        fits = {mo: f for mo, f in fits.items() if f is not None}
        both = np.all([np.isfinite(f[2]) for f in fits.values()], axis=0)
        if both.sum() >= 2 * min_points:
            score = {mo: float(np.median(f[2][both] ** 2)) for mo, f in fits.items()}
            best = min(score.values())
            pick = next(mo for mo in fits if score[mo] <= 1.05 ** 2 * best)
            if score[pick] < margin ** 2 * score[models[0]]:
                fits[models[0]] = fits[pick]
    out, u, _ = fits[models[0]]
    return (out, u) if with_uncertainty else out
