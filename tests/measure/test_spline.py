"""The deposit fit's image sampler: a cubic B-spline that reproduces ramps
(OpenCV's bicubic does not), with the spline of the central-difference
gradients beside it."""

import numpy as np
import pytest


def test_opencv_bicubic_misreads_a_ramp_and_the_spline_does_not():
    import cv2

    from microcal.measure.spline import gradient_stack, spline_coefficients, stack_points

    img = np.tile(np.arange(64, dtype=np.float64), (64, 1)) * 3.0    # 3 DN per cell along x
    u = 20.0 + np.linspace(0.0, 1.0, 41)
    v = np.full_like(u, 30.0)
    cv = cv2.remap(img.astype(np.float32), u[None].astype(np.float32), v[None].astype(np.float32),
                   cv2.INTER_CUBIC)[0] / 3.0 - u
    # the reason for the spline: up to ~0.05 cell off on a plain ramp
    assert np.abs(cv).max() > 0.04
    S = stack_points(gradient_stack(spline_coefficients(img)), u, v)
    np.testing.assert_allclose(S[:, 0] / 3.0, u, atol=1e-9)
    np.testing.assert_allclose(S[:, 1], 3.0, atol=1e-9)
    np.testing.assert_allclose(S[:, 2], 0.0, atol=1e-9)


def test_the_stack_is_the_spline_and_its_central_differences():
    from scipy import ndimage

    from microcal.measure.spline import gradient_stack, spline_coefficients, stack_points

    rng = np.random.default_rng(3)
    img = rng.normal(100, 20, (40, 50))
    S = stack_points(gradient_stack(spline_coefficients(img)), u := rng.uniform(3, 45, 500),
                     v := rng.uniform(3, 35, 500))
    # the image's own spline (scipy's prefilter and evaluation in one call)
    at = lambda du, dv: ndimage.map_coordinates(img, [v + dv, u + du], order=3, mode="mirror")  # noqa: E731
    np.testing.assert_allclose(S[:, 0], at(0, 0), atol=1e-9)
    np.testing.assert_allclose(S[:, 1], 0.5 * (at(1, 0) - at(-1, 0)), atol=1e-9)
    np.testing.assert_allclose(S[:, 2], 0.5 * (at(0, 1) - at(0, -1)), atol=1e-9)
    # an interpolant: the nodes are the image
    ii, jj = rng.integers(2, 35, 50), rng.integers(2, 45, 50)
    c = gradient_stack(spline_coefficients(img))
    np.testing.assert_allclose(stack_points(c, jj.astype(float), ii.astype(float))[:, 0], img[ii, jj], atol=1e-9)


def _channels_at(stack, u, v):
    """Each channel's B-spline at (u, v) by scipy's own evaluation (no
    prefilter: the stack holds coefficients), mirror beyond the border."""
    from scipy import ndimage

    return np.stack([ndimage.map_coordinates(ch, [v, u], order=3, prefilter=False, mode="mirror")
                     for ch in stack], axis=1)


def test_the_views_evaluated_together_equal_each_view_on_its_own():
    """SplineStacks samples every view in one product; each view's values
    are scipy's evaluation of that view alone: inside, within a cell of the
    border (mirrored taps) and farther out (the per-view fallback)."""
    from microcal.measure.spline import SplineStacks, gradient_stack, spline_coefficients

    rng = np.random.default_rng(7)
    for shape in ((37, 45), (41, 41)):   # (a square window takes both axes' taps at once)
        stacks = [gradient_stack(spline_coefficients(rng.normal(100, 20, shape))) for _ in range(3)]
        ss = SplineStacks(stacks)
        for lo, hi in ((2.0, 34.0), (-0.99, 36.99), (-20.0, 50.0)):
            u, v = rng.uniform(lo, hi, (2, 3, 400))
            S = ss.points(u, v)
            assert S.shape == (3, 400, 3)
            for k in range(3):
                np.testing.assert_allclose(S[k], _channels_at(stacks[k], u[k], v[k]), rtol=1e-12, atol=1e-10)


def test_the_direct_kernel_gives_what_the_sparse_matrix_gives(monkeypatch):
    """stack_points calls SciPy's COO kernel directly when it has one; the
    coo_array product it stands for (the fallback) gives the same values."""
    from microcal.measure import spline

    rng = np.random.default_rng(8)
    st = spline.gradient_stack(spline.spline_coefficients(rng.normal(100, 20, (30, 40))))
    u, v = rng.uniform(-0.5, 38.5, 300), rng.uniform(-0.5, 28.5, 300)
    direct = spline.stack_points(st, u, v)
    monkeypatch.setattr(spline, "_coo_kernel", lambda: None)
    via_matrix = spline.stack_points(st, u, v)
    np.testing.assert_allclose(direct, via_matrix, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(direct, _channels_at(st, u, v), rtol=1e-12, atol=1e-10)

    def other_signature(*args):
        raise TypeError("coo_matmat_dense() takes 8 arguments")

    # a SciPy whose private kernel takes other arguments: the sparse matrix
    monkeypatch.setattr(spline, "_coo_kernel", lambda: other_signature)
    np.testing.assert_allclose(spline.stack_points(st, u, v), via_matrix, rtol=1e-12, atol=1e-12)


def test_a_kernel_that_answers_wrongly_is_not_used(monkeypatch):
    """The private kernel is checked once against coo_array: one that takes
    the arguments but computes something else (another SciPy's meaning of
    them) is refused, and the sparse matrix is used."""
    import scipy.sparse._sparsetools as st_mod

    from microcal.measure import spline

    if not hasattr(st_mod, "coo_matmat_dense"):
        pytest.skip("this SciPy has no coo_matmat_dense")
    real = st_mod.coo_matmat_dense

    def negated_weights(nnz, n, rows, cols, w, flat, out):
        real(nnz, n, rows, cols, -w, flat, out)     # another meaning of the weights

    spline._coo_kernel.cache_clear()
    monkeypatch.setattr(st_mod, "coo_matmat_dense", negated_weights)
    try:
        assert spline._coo_kernel() is None
    finally:
        spline._coo_kernel.cache_clear()
    monkeypatch.undo()
    assert spline._coo_kernel() is real
