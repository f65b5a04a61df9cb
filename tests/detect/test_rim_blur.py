"""The blur read off dot rims (Q's edge spread applied to calibration dots),
against discs rendered here independently: the disc's area coverage on a
16 x 16 sub-pixel grid, blurred at that resolution by a Gaussian of known
sigma and averaged back to pixels, so the truth is ``sqrt(sigma^2 + 1/12)``
(the point spread and the pixel's area)."""

import cv2
import numpy as np
import pytest

from microcal.detect.rim_blur import dot_rim_blur
from microcal.errors import InputError


def discs(sigma_psf, centres, R=31.0, N=300, ss=16, dark=True, noise=0.0, seed=0):
    M = N * ss
    y, x = (np.mgrid[0:M, 0:M] + 0.5) / ss
    img = np.zeros((M, M), np.float32)
    for c in centres:
        img[(x - c[0] - 0.5) ** 2 + (y - c[1] - 0.5) ** 2 < R * R] = 1.0
    img = cv2.GaussianBlur(img, (0, 0), sigma_psf * ss)
    img = img.reshape(N, ss, N, ss).mean(axis=(1, 3))
    img = 200 - 150 * img if dark else 40 + 150 * img
    if noise:
        img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    return img


CENTRES = np.array([[80.3, 79.6], [210.7, 90.2], [140.1, 215.4]])


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.2])
@pytest.mark.parametrize("dark", [True, False])
def test_blur_of_sharp_discs(sigma, dark):
    rb = dot_rim_blur(discs(sigma, CENTRES, dark=dark, noise=1.0), CENTRES, 31.0)
    truth = np.sqrt(sigma ** 2 + 1 / 12)
    assert np.all(np.abs(rb.sigma_px / truth - 1) < 0.025), (rb.sigma_px, truth)
    assert np.all(rb.u_sigma_px < 0.02 * truth) and np.all(rb.segments >= 60)


def test_radius_need_not_be_exact():
    """The rim is found along each segment: a radius 2 px off changes nothing that shows."""
    img = discs(0.6, CENTRES)
    a = dot_rim_blur(img, CENTRES, 31.0).sigma_px
    b = dot_rim_blur(img, CENTRES, 33.0).sigma_px
    assert np.all(np.abs(b / a - 1) < 0.01)


def test_dots_off_the_image_are_nan_not_guessed():
    """A dot outside the image has no blur (NaN); one cut by the border is
    read from the segments inside, as accurately as a whole one."""
    uv = np.r_[CENTRES, [[-100.0, 150.0], [10.0, 150.0]]]
    rb = dot_rim_blur(discs(0.6, uv), uv, 31.0)
    truth = np.sqrt(0.36 + 1 / 12)
    assert np.isnan(rb.sigma_px[3]) and rb.segments[3] == 0
    assert rb.segments[4] < rb.segments[0]
    assert np.all(np.abs(rb.sigma_px[[0, 1, 2, 4]] / truth - 1) < 0.025)


def test_a_dot_that_is_not_there_has_no_blur():
    """Where the centre given has no dot (a wrong match, a hole in the
    plate) the segments see no edge: NaN, not a number read off noise."""
    uv = np.r_[CENTRES, [[220.0, 220.0]]]
    rb = dot_rim_blur(discs(0.6, CENTRES, noise=1.0), uv, 31.0)
    assert np.all(np.isfinite(rb.sigma_px[:3])) and np.isnan(rb.sigma_px[3])


def test_not_an_image():
    with pytest.raises(InputError, match="plate.png: expected a 2-D grey image"):
        dot_rim_blur(np.zeros((4, 4, 3, 2)), CENTRES, 31.0, name="plate.png")
