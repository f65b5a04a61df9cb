"""Ball renderer against its analytic ellipse, ESW against the PSF, detection errors."""

import numpy as np
import pytest

from microcal.calibrate.telecentric import intrinsics_from_conic, two_ball_centre
from microcal.detect.ball import ball_centre, fit_conic
from microcal.detect.ball import edge_points, edge_spread_width, segment_balls
from microcal.errors import DetectionError
from microcal.simulate import telecentric as tsim

CAMS = tsim.default_cameras()
AP3 = tsim.APERTURES["3"]


def _roi_around(cam, X, r_um, margin=60):
    c = cam.project(X)
    rp = r_um * 0.29 + margin
    x0, y0 = int(c[0] - rp), int(c[1] - rp)
    return (x0, y0, int(2 * rp), int(2 * rp))


def test_rendered_outline_matches_analytic_ellipse():
    """Noiseless focused ball: sub-pixel outline points lie on the analytic ellipse."""
    cam = CAMS[1]
    X = np.array([30.0, -10.0, 0.0])
    r = 1000.0
    roi = _roi_around(cam, X, r)
    img = tsim.render_balls(cam, [(X, r)], 0.0, AP3, roi=roi, noise=False)
    img8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)  # 8-bit quantisation only
    pts = edge_points(img8, offset_px=roi[:2])
    q = (pts.uv - cam.project(X)) @ np.linalg.inv(cam.K).T
    d_um = np.linalg.norm(q, axis=1) - r
    # mean radial bias below 0.005 px, scatter from quantisation below 0.03 px
    assert abs(d_um.mean()) * cam.alpha < 0.005
    assert d_um.std() * cam.alpha < 0.03
    fit = fit_conic(pts.uv)
    assert np.allclose(fit.centre_px, cam.project(X), atol=2e-3)
    a, b, g = intrinsics_from_conic(fit.conic, r)
    assert abs(a / cam.alpha - 1) < 3e-5 and abs(b / cam.beta - 1) < 3e-5 and abs(g - cam.gamma) < 3e-6


def test_coverage_is_area_sampled():
    """Far from the edge the image is background/ball; across it the mean equals the area fraction."""
    cam = CAMS[1]
    X = np.zeros(3)
    r = 800.0
    roi = _roi_around(cam, X, r)
    img = tsim.render_balls(cam, [(X, r)], 0.0, AP3, roi=roi, noise=False)
    s = tsim.SENSOR
    full = 255.0
    # ball area from the image (sum of darkening) vs the ellipse area pi r^2 det(K)
    cx, cy = (s.width - 1) / 2, (s.height - 1) / 2
    u = np.arange(roi[0], roi[0] + roi[2]) - cx
    v = np.arange(roi[1], roi[1] + roi[3]) - cy
    bg = s.background * (1 - s.shading * (v[:, None] ** 2 + u[None, :] ** 2) / (cx * cx + cy * cy)) * full
    cover = (bg - img) / (bg - s.ball_level * full)
    area = np.pi * r * r * np.linalg.det(cam.K)
    assert cover.sum() == pytest.approx(area, rel=2e-4)


@pytest.mark.parametrize("defocus_um", [0.0, 150.0, 475.0, 800.0])
def test_esw_measures_psf(defocus_um):
    cam = CAMS[1]
    X = np.zeros(3)
    rng = np.random.default_rng(1)
    l = defocus_um / cam.focus_axis[2]
    roi = _roi_around(cam, X, 1000.0, margin=90)
    img = tsim.render_balls(cam, [(X, 1000.0)], -l, AP3, roi=roi, rng=rng)
    res = edge_spread_width(img)
    truth = 4 * AP3.sigma_px(defocus_um)
    assert res.esw_psf_px == pytest.approx(truth, abs=0.05 * truth + 0.1)
    # Q's raw formula is wider by the sampling (centred difference + pixel area), never narrower
    assert res.esw_px >= res.esw_psf_px
    assert len(res.sigmas_px) > 300  # 1 degree steps, all segments inside


def _noisy(cam, balls, roi, seed=0):
    return tsim.render_balls(cam, balls, 0.0, AP3, roi=roi, rng=np.random.default_rng(seed))


def test_ball_cut_by_border_is_an_error():
    cam = CAMS[1]
    X = np.zeros(3)
    x0, y0, w, h = _roi_around(cam, X, 1000.0)
    img = _noisy(cam, [(X, 1000.0)], (x0 + 200, y0, w, h))
    with pytest.raises(DetectionError, match=r"cut_ball\.png: ball cut by the image border"):
        ball_centre(img, name="cut_ball.png")


def test_two_balls_where_one_expected():
    cam = CAMS[1]
    A, B = np.array([-900.0, 0, 0]), np.array([900.0, 0, 0])
    roi = (int(cam.u0 - 450), int(cam.v0 - 200), 900, 400)
    img = _noisy(cam, [(A, 400.0), (B, 400.0)], roi)
    with pytest.raises(DetectionError, match=r"pair\.png: 2 balls where one was expected"):
        ball_centre(img, name="pair.png")
    # touching balls: one region, not convex
    A, B = np.array([-500.0, 0, 0]), np.array([500.0, 0, 0])
    img = _noisy(cam, [(A, 500.0), (B, 500.0)], (int(cam.u0 - 400), int(cam.v0 - 250), 800, 500))
    with pytest.raises(DetectionError, match=r"touch\.png: two touching balls"):
        ball_centre(img, name="touch.png")


def test_no_ball():
    rng = np.random.default_rng(0)
    img = np.clip(200 + 3 * rng.standard_normal((300, 300)), 0, 255).astype(np.uint8)
    with pytest.raises(DetectionError, match=r"empty\.png: no ball"):
        segment_balls(img, name="empty.png")
    with pytest.raises(DetectionError, match=r"empty\.png: no ball"):
        edge_spread_width(img, name="empty.png")


def test_two_ball_centre_picks_the_ball_in_focus():
    cam = CAMS[1]
    d = np.array([0.5, 0.3, 0.6])
    d /= np.linalg.norm(d)
    r1, r2 = 1000.0, 750.0
    A = -0.5 * (r1 + r2) * d
    B = A + (r1 + r2) * d
    rng = np.random.default_rng(5)
    ca, cb = cam.project(A), cam.project(B)
    lo = np.minimum(ca, cb) - 1000 * 0.29 - 60
    hi = np.maximum(ca, cb) + 1000 * 0.29 + 60
    roi = (int(lo[0]), int(lo[1]), int(hi[0] - lo[0]), int(hi[1] - lo[1]))
    for X, r, ro in ((A, r1, r2), (B, r2, r1)):
        l = cam.focus_for(X)
        img = tsim.render_balls(cam, [(A, r1), (B, r2)], l, AP3, roi=roi, rng=rng)
        c, info = two_ball_centre(img, cam.K, r, ro, roi_px=roi[:2])
        assert np.allclose(c, cam.project(X, l), atol=0.01), (c, cam.project(X, l))
        assert info["radius_um"] == pytest.approx(r, rel=1e-3)


def test_same_seed_same_image():
    cam = CAMS[2]
    roi = _roi_around(cam, np.zeros(3), 600.0)
    a = tsim.render_balls(cam, [(np.zeros(3), 600.0)], 10.0, AP3, roi=roi, rng=np.random.default_rng(42))
    b = tsim.render_balls(cam, [(np.zeros(3), 600.0)], 10.0, AP3, roi=roi, rng=np.random.default_rng(42))
    c = tsim.render_balls(cam, [(np.zeros(3), 600.0)], 10.0, AP3, roi=roi, rng=np.random.default_rng(43))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_aperture_presets_give_q_dofs():
    assert [round(tsim.true_dof_um(k)) for k in ("1", "2", "3")] == [450, 550, 950]
    s = tsim.SENSOR
    assert (s.width, s.height, s.pixel_pitch_um) == (2456, 2058, 3.45)
