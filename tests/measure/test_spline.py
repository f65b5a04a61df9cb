"""The deposit fit's image sampler: a cubic B-spline that reproduces ramps
(OpenCV's bicubic does not) with derivatives of the same interpolant."""

import numpy as np


def test_opencv_bicubic_misreads_a_ramp_and_the_spline_does_not():
    import cv2

    from microcal.measure.spline import spline_coefficients, spline_points

    img = np.tile(np.arange(64, dtype=np.float64), (64, 1)) * 3.0    # 3 DN per cell along x
    u = 20.0 + np.linspace(0.0, 1.0, 41)
    v = np.full_like(u, 30.0)
    cv = cv2.remap(img.astype(np.float32), u[None].astype(np.float32), v[None].astype(np.float32),
                   cv2.INTER_CUBIC)[0] / 3.0 - u
    # the reason for the spline: up to ~0.05 cell off on a plain ramp
    assert np.abs(cv).max() > 0.04
    val, du, dv = spline_points(spline_coefficients(img), u, v)
    np.testing.assert_allclose(val / 3.0, u, atol=1e-9)
    np.testing.assert_allclose(du, 3.0, atol=1e-9)
    np.testing.assert_allclose(dv, 0.0, atol=1e-9)


def test_spline_matches_scipy_and_its_derivatives_are_the_interpolants():
    from scipy import ndimage

    from microcal.measure.spline import spline_coefficients, spline_points

    rng = np.random.default_rng(3)
    img = rng.normal(100, 20, (40, 50))
    c = spline_coefficients(img)
    u = rng.uniform(2, 46, 500)
    v = rng.uniform(2, 36, 500)
    val, du, dv = spline_points(c, u, v)
    np.testing.assert_allclose(val, ndimage.map_coordinates(img, [v, u], order=3, mode="mirror"), atol=1e-9)
    e = 1e-5
    np.testing.assert_allclose(du, (spline_points(c, u + e, v)[0] - spline_points(c, u - e, v)[0]) / (2 * e),
                               atol=1e-5)
    np.testing.assert_allclose(dv, (spline_points(c, u, v + e)[0] - spline_points(c, u, v - e)[0]) / (2 * e),
                               atol=1e-5)
    # an interpolant: the nodes are the image
    ii, jj = rng.integers(2, 35, 50), rng.integers(2, 45, 50)
    np.testing.assert_allclose(spline_points(c, jj.astype(float), ii.astype(float))[0], img[ii, jj], atol=1e-9)
