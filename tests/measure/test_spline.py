"""The deposit fit's image sampler: a cubic B-spline that reproduces ramps
(OpenCV's bicubic does not), with the spline of the central-difference
gradients beside it."""

import numpy as np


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
