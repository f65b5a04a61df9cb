"""Cubic B-spline interpolation of images at scattered points, with the
derivatives of the same interpolant.

Why not ``cv2.remap(..., INTER_CUBIC)``: OpenCV's bicubic kernel is Keys'
cubic convolution with ``a = -0.75``, which reproduces constants but not
linear ramps: on a ramp it reads up to 0.048 pixel off, periodic in the
sub-pixel phase (``tests/measure/test_spline.py``).  Image matching that
compares views sampled at different phases turns that into a position
error; in the deposit fit it was most of the volume error of large
deposits.  The interpolating cubic B-spline (coefficients by
:func:`scipy.ndimage.spline_filter`, evaluation by
:func:`scipy.ndimage.map_coordinates`) reproduces cubics exactly.

The deposit fit's gradients are the spline of the central-difference
gradients (:func:`gradient_stack`), not the spline's exact derivative,
whose response keeps rising towards the Nyquist frequency: it weights the
aliased, finest texture most, where the views disagree, and on the bench
it made the volume error of large deposits 4 x larger (0.34 % -> 1.48 %
RMS for 50 nl on one board).

The three channels are evaluated together (:func:`stack_points`): the
sixteen B-spline weights of each point are computed once, as a sparse
(points x cells) matrix, and applied to the channel-interleaved stack in one
product; three ``map_coordinates`` passes computed them three times and
were the largest cost of the deposit fit (same values to ~1e-15).  The
product is SciPy's compiled COO kernel called directly (:func:`_product`;
building and checking a ``coo_array`` per call cost about half as much
again as the product), and :class:`SplineStacks` evaluates every view of a
window in one product; both give the same sums in the same order.  The
product itself is most of what is left of the sampling's cost here.

The deposit fit samples its windows by its own compiled loop
(:mod:`microcal.measure.cap_kernel`: the same weights and mirrored taps,
the sixteen taps of a point added in this product's order, so the same
values), which holds no GIL; this module's evaluation is the reference it
is tested against and what it falls back to.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["spline_coefficients", "gradient_stack", "stack_points", "SplineStacks", "SPLINE_PAD"]

#: Cells to pad a window by before its coefficients are computed: the
#: prefilter's response decays as 0.268 per cell, so 8 cells leave < 3e-5 of
#: a border's effect inside.
SPLINE_PAD = 8


def spline_coefficients(image: np.ndarray) -> np.ndarray:
    """The cubic B-spline coefficients of a 2-D image (float64, mirror
    border)."""
    from scipy import ndimage

    return ndimage.spline_filter(np.asarray(image, np.float64), order=3, mode="mirror")


def gradient_stack(coef: np.ndarray) -> np.ndarray:
    """``(3, H, W)`` coefficients of the image and of its central-difference
    x and y gradients (the spline is linear and shift-invariant, so the
    coefficients of a difference of shifted images are that difference of
    the coefficients; the border column or row is replicated).  The array is
    a view of a channel-interleaved ``(H, W, 3)`` block, the layout
    :func:`stack_points` reads all three channels of a cell from at once."""
    c = np.asarray(coef, np.float64)
    p = np.pad(c, 1, mode="edge")
    out = np.empty(c.shape + (3,))
    out[..., 0] = c
    np.subtract(p[1:-1, 2:], p[1:-1, :-2], out=out[..., 1])
    np.subtract(p[2:, 1:-1], p[:-2, 1:-1], out=out[..., 2])
    out[..., 1:] *= 0.5
    return np.moveaxis(out, -1, 0)


def _weights(t) -> np.ndarray:
    """The four cubic B-spline weights at the fractional offsets ``t`` (any
    shape): ``(4, *t.shape)``, the taps at ``floor - 1 ... floor + 2``."""
    s = 1.0 - t
    t2 = t * t
    w = np.empty((4,) + t.shape)
    np.multiply(s * s, s * (1.0 / 6.0), out=w[0])
    np.multiply(t2, t * (1.0 / 6.0), out=w[3])
    w[1] = 2.0 / 3.0 - t2 + 0.5 * t2 * t
    w[2] = 1.0 - w[0] - w[1] - w[3]
    return w


def _taps(x, n: int):
    """The four cubic B-spline taps along one axis of ``n`` nodes at the
    points ``x`` (any shape): ``(4, *x.shape)`` node indices (int32, mirrored at the border as
    scipy's ``mode="mirror"``) and weights; None when a point lies more than
    one node outside, where a single reflection is not the mirror."""
    f = np.floor(x)
    w = _weights(x - f)
    j = f.astype(np.int32) - 1 + np.arange(4, dtype=np.int32).reshape((4,) + (1,) * f.ndim)
    if x.size and (j[0].min() < 0 or j[3].max() > n - 1):
        if j[0].min() < -(n - 1) or j[3].max() > 2 * (n - 1):
            return None
        j = np.abs(j)
        j = np.where(j > n - 1, 2 * (n - 1) - j, j)
    return j, w


@functools.lru_cache(maxsize=8)
def _rows(n: int) -> np.ndarray:
    """Row index of each of the 16 taps of ``n`` points, tap-major (read only)."""
    r = np.tile(np.arange(n, dtype=np.int32), 16)
    r.flags.writeable = False
    return r


def stack_points(stack: np.ndarray, u, v) -> np.ndarray:
    """The spline of every channel of a :func:`gradient_stack` at the points
    ``(u, v)`` (column, row; float cells): ``(N, 3)``, value and x, y
    gradients (the B-spline evaluation of the coefficients, mirror beyond
    the border; the weights once for all channels, module docstring)."""
    from scipy import ndimage, sparse

    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    C, H, W = stack.shape
    tx, ty = _taps(u, W), _taps(v, H)
    if tx is None or ty is None or min(H, W) < 2 or H * W >= 2 ** 31:
        return np.stack([ndimage.map_coordinates(ch, [v, u], order=3, prefilter=False, mode="mirror")
                         for ch in stack], axis=1)
    (jx, wx), (jy, wy) = tx, ty
    N = u.size
    jy *= W
    cols = np.add(jy[:, None, :], jx[None, :, :]).reshape(-1)
    w = np.multiply(wy[:, None, :], wx[None, :, :]).reshape(-1)
    flat = np.moveaxis(stack, 0, -1).reshape(H * W, C)   # a view for a gradient_stack
    return _product(w, cols, flat, N)



@functools.lru_cache(maxsize=1)
def _coo_kernel():
    """SciPy's compiled COO x dense product (``coo_matmat_dense``, what
    ``coo_array @ ndarray`` calls after building and checking the matrix),
    or None where this SciPy has no such kernel or where it does not give,
    on a small product checked once, what ``coo_array`` gives (the kernel
    is private: another SciPy may take other arguments)."""
    from scipy import sparse

    try:
        from scipy.sparse._sparsetools import coo_matmat_dense
    except ImportError:
        return None
    rows = np.array([0, 0, 1, 2, 2, 2], np.int32)
    cols = np.array([1, 3, 0, 3, 2, 1], np.int32)
    w = np.array([0.5, -1.25, 2.0, 0.75, 3.0, -0.5])
    flat = np.arange(12.0).reshape(4, 3) ** 1.5
    out = np.zeros((3, 3))
    try:
        coo_matmat_dense(w.size, 3, rows, cols, w, flat.reshape(-1), out)
    except (TypeError, ValueError):
        return None
    want = np.asarray(sparse.coo_array((w, (rows, cols)), shape=(3, 4)) @ flat)
    return coo_matmat_dense if np.allclose(out, want, rtol=1e-14, atol=0) else None


def _product(w, cols, flat, n: int) -> np.ndarray:
    """``M @ flat`` for the sparse ``(n, len(flat))`` matrix of the entries
    ``w`` at ``(_rows(n), cols)`` (16 a row, tap-major): the compiled kernel
    called directly when there is one, which skips the matrix's
    construction and checks (on the bench about half the product's own
    time), else through ``scipy.sparse`` (also when the private kernel
    refuses the call: another SciPy's signature); the same sums in the same
    order either way."""
    from scipy import sparse

    kernel = _coo_kernel()
    # (the kernel does not check its indices, as coo_array does: an index
    # outside the matrix would write outside memory, not raise)
    if kernel is not None and cols.dtype == np.int32 and flat.flags.c_contiguous and \
            (cols.size == 0 or (cols.min() >= 0 and cols.max() < flat.shape[0])):
        out = np.zeros((n, flat.shape[1]))
        try:
            kernel(w.size, flat.shape[1], _rows(n), cols, w, flat.reshape(-1), out)
            return out
        except (TypeError, ValueError):
            pass
    M = sparse.coo_array((w, (_rows(n), cols)), shape=(n, flat.shape[0]))
    return np.asarray(M @ flat)


class SplineStacks:
    """Several :func:`gradient_stack` of one shape (the views of a deposit's
    window), evaluated together by :meth:`points`: one sparse product for
    every view's points (the stacks' cells stacked into one array, a view's
    weights pointing into its own block), not one per view; its rows hold
    the sixteen weights of a point in :func:`stack_points`'s order, so the
    values are the same."""

    def __init__(self, stacks):
        self.stacks = [np.asarray(s, np.float64) for s in stacks]
        C, H, W = self.shape = self.stacks[0].shape
        self.flat = None
        if min(H, W) >= 2 and len(self.stacks) * H * W < 2 ** 31 and \
                all(s.shape == self.shape for s in self.stacks):
            self.flat = np.stack([np.moveaxis(s, 0, -1) for s in self.stacks]).reshape(-1, C)

    def points(self, u, v) -> np.ndarray:
        """Every stack's spline at its own points: ``u, v`` ``(n_stacks, N)``
        (column, row; float cells) -> ``(n_stacks, N, 3)`` (value and x, y
        gradients, as :func:`stack_points` gives for each stack)."""
        nv = len(self.stacks)
        C, H, W = self.shape
        u = np.asarray(u, np.float64).reshape(nv, -1)
        v = np.asarray(v, np.float64).reshape(nv, -1)
        if H == W:
            # (a square window: both axes' taps in one pass)
            t = _taps(np.stack([u, v]), W)
            tx, ty = (None, None) if t is None else ((t[0][:, 0], t[1][:, 0]), (t[0][:, 1], t[1][:, 1]))
        else:
            tx, ty = _taps(u, W), _taps(v, H)
        if self.flat is None or tx is None or ty is None:
            return np.stack([stack_points(s, ui, vi) for s, ui, vi in zip(self.stacks, u, v)])
        (jx, wx), (jy, wy) = tx, ty
        N = u.shape[1]
        jy *= W
        jy += (np.arange(nv, dtype=np.int32) * (H * W))[:, None]
        # tap-major entries, as stack_points: (4, 4, nv N)
        cols = np.add(jy.reshape(4, 1, -1), jx.reshape(1, 4, -1)).reshape(-1)
        w = np.multiply(wy.reshape(4, 1, -1), wx.reshape(1, 4, -1)).reshape(-1)
        return _product(w, cols, self.flat, nv * N).reshape(nv, N, C)
