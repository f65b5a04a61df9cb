"""Sub-pixel centres: ellipse fit, centroid, Cramer-Rao bound; accuracy on
rendered discs against their known centres and against OpenCV's blob
detector on the same images."""

import numpy as np
import pytest
import cv2

from microcal.detect.centres import (
    conic_to_ellipse, crb_disc_centre_numeric_px, crb_disc_centre_px, fit_ellipse, refine_markers,
)
from microcal.detect.preprocess import otsu_mask, shading_correction
from microcal.detect.regions import region_properties


def _ellipse_points(c, a, b, t_deg, n=50, rng=None, noise=0.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    th = np.radians(t_deg)
    x = a * np.cos(t)
    y = b * np.sin(t)
    p = np.stack([c[0] + x * np.cos(th) - y * np.sin(th), c[1] + x * np.sin(th) + y * np.cos(th)], 1)
    if noise:
        p = p + rng.normal(0, noise, p.shape)
    return p


def test_fit_ellipse_recovers_exact_conic():
    p = _ellipse_points((101.3, -7.25), 12.0, 5.0, 30.0)
    c, major, minor, ang = conic_to_ellipse(fit_ellipse(p))
    assert np.allclose(c, (101.3, -7.25), atol=1e-9)
    assert major == pytest.approx(24.0, abs=1e-9) and minor == pytest.approx(10.0, abs=1e-9)
    assert ang == pytest.approx(30.0, abs=1e-7)


def test_fit_ellipse_noisy_and_degenerate():
    rng = np.random.default_rng(0)
    p = _ellipse_points((10, 20), 8.0, 6.0, -50.0, n=200, rng=rng, noise=0.05)
    c, major, minor, ang = conic_to_ellipse(fit_ellipse(p))
    assert np.linalg.norm(c - (10, 20)) < 0.02
    assert fit_ellipse(p[:5]) is None                       # too few points
    line = np.stack([np.arange(10.0), 2 * np.arange(10.0)], 1)
    assert fit_ellipse(line) is None or conic_to_ellipse(fit_ellipse(line)) is None


def test_crb_closed_form_matches_pixel_sum():
    for r, s in ((4.0, 0.8), (10.0, 1.0), (30.0, 2.0)):
        a = crb_disc_centre_px(r, s, 180.0, 2.0)
        b = crb_disc_centre_numeric_px(r, s, 180.0, 2.0)
        assert a == pytest.approx(b, rel=0.05), (r, s, a, b)


def render_discs(shape, centres, radius, blur, bg=20.0, fg=200.0, noise=2.0, seed=0, os=8):
    """Independent renderer: exact area coverage by 8x8 supersampling, Gaussian blur, white noise."""
    H, W = shape
    img = np.zeros((H, W))
    t = (np.arange(os) + 0.5) / os - 0.5
    for u, v in centres:
        a0, a1 = int(np.floor(u - radius - 2)), int(np.ceil(u + radius + 2))
        b0, b1 = int(np.floor(v - radius - 2)), int(np.ceil(v + radius + 2))
        jj = (np.arange(a0, a1 + 1)[:, None] + t[None, :]).ravel()
        ii = (np.arange(b0, b1 + 1)[:, None] + t[None, :]).ravel()
        X, Y = np.meshgrid(jj, ii)
        ins = ((X - u) ** 2 + (Y - v) ** 2 <= radius**2).astype(float)
        img[b0:b1 + 1, a0:a1 + 1] += ins.reshape(b1 - b0 + 1, os, a1 - a0 + 1, os).mean(axis=(1, 3))
    img = cv2.GaussianBlur(img, (0, 0), blur)
    rng = np.random.default_rng(seed)
    return bg + (fg - bg) * img + rng.normal(0, noise, img.shape)


@pytest.mark.parametrize("radius", [4.0, 8.0, 16.0])
def test_centre_accuracy_noise_2dn_vs_crb_ideal_discs(radius):
    """Ideal discs (independent renderer): both estimators <= 0.02 px, within
    a small factor of the CRB; OpenCV's blob detector printed beside (the
    <= 1/2 comparison is made on the simulator's images, test_markers.py)."""
    rng = np.random.default_rng(int(radius))
    pitch = int(4 * radius + 12)
    c = np.array([(pitch + pitch * i + rng.uniform(0, 1), pitch + pitch * j + rng.uniform(0, 1))
                  for i in range(8) for j in range(8)])
    img = render_discs((pitch * 10, pitch * 10), c, radius, 1.0, seed=1)
    flat, _ = shading_correction(img.astype(np.float32), 2 * radius + 4)
    mask, _ = otsu_mask(flat)
    reg = region_properties(mask, flat, min_area_px=10)
    res = refine_markers(img.astype(np.float32), reg.bbox, reg.centroid, blur_px=1.0)
    from scipy.spatial import cKDTree
    d, i = cKDTree(c).query(res.uv_ellipse)
    assert len(reg) == 64 and np.all(d < 0.5)
    e_ell = float(np.sqrt(np.mean((res.uv_ellipse - c[i]) ** 2)))   # per axis
    e_cen = float(np.sqrt(np.mean((res.uv_centroid - c[i]) ** 2)))
    crb = crb_disc_centre_px(radius, 1.0, 180.0, 2.0)
    # OpenCV's blob detector on the same 8-bit image
    u8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    p = cv2.SimpleBlobDetector_Params()
    p.blobColor = 255
    p.minArea = 10
    p.maxArea = 1e6
    kp = cv2.SimpleBlobDetector_create(p).detect(u8)
    kb = np.array([k.pt for k in kp])
    db, ib = cKDTree(c).query(kb)
    kb, ib = kb[db < 1.0], ib[db < 1.0]
    e_blob = float(np.sqrt(np.mean((kb - c[ib]) ** 2)))
    print(f"r={radius}: ellipse {e_ell:.4f} px, centroid {e_cen:.4f} px, CRB {crb:.4f} px, blob {e_blob:.4f} px")
    assert e_ell <= 0.02 and e_cen <= 0.02
    assert e_ell >= 0.9 * crb          # sanity: no estimator beats the bound
    assert e_ell <= 3.0 * crb
