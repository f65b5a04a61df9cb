"""The renderer against independent computations: intensity centroids,
analytic ellipse centres and areas, Gaussian edge widths, noise statistics,
OpenCV's chessboard corners."""

import math

import cv2
import numpy as np
import pytest

from microcal.camera.distortion import Distortion
from microcal.camera.pinhole import PinholeCamera
from microcal.geometry import rodrigues
from microcal.simulate.render import Shape, pixel_to_ideal, render_dots, outline_truth
from microcal.simulate.scenes import perspective_camera, render_target
from microcal.targets import chessboard, glass_field, stepped_field

DOWN = np.diag([1.0, -1.0, -1.0])


def _cam(size=160, dist=Distortion(), R=DOWN, c=2644.6, z=32.0):
    return PinholeCamera(fx=c, fy=c, cx=(size - 1) / 2 + 0.3, cy=(size - 1) / 2 - 0.2,
                         distortion=dist, R=R, C=np.array([0.0, 0.0, z]), image_size=(size, size))


def _centroid(img):
    v, u = np.mgrid[: img.shape[0], : img.shape[1]]
    s = img.sum()
    return np.array([(img * u).sum() / s, (img * v).sum() / s])


def test_intensity_centroid_of_a_frontal_dot_is_within_0_002_px():
    """Noiseless, unblurred, undistorted, frontal: the intensity centroid must
    match the projected centre (cam.project, independent of the renderer)."""
    cam = _cam()
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(12):
        X = np.array([[rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), 0.0]])
        img, tr = render_dots(cam, X, [Shape("circle", 0.8)], noise=False, blur=False,
                              shading=False, ground_dn=0.0, mark_dn=1.0, return_float=True)
        err = np.hypot(*(_centroid(img.astype(np.float64)) - cam.project(X)[0]))
        worst = max(worst, err)
    assert worst < 0.002, worst


def test_coverage_area_matches_the_analytic_ellipse_and_truth_is_its_centre():
    """A tilted circle without distortion projects to an exact ellipse: its
    conic (H^-T C H^-1) gives centre and area analytically."""
    R = rodrigues(np.radians([12.0, -8.0, 5.0])) @ DOWN
    X0 = np.array([0.05, -0.02, 0.0])
    cam = _cam(size=200, R=R, z=32.0)
    cam = cam.with_pose(R, X0 - 32.0 * R[2] + np.array([0.3, -0.2, 0.0]))
    r = 0.4
    img, tr = render_dots(cam, X0[None], [Shape("circle", 2 * r)], noise=False, blur=False,
                          shading=False, ground_dn=0.0, mark_dn=1.0, return_float=True)
    # homography plane (s, t, 1) -> pixels for the plane Z = 0 around X0
    K, Rm, t = cam.K, cam.R, cam.t_cam_world
    H = K @ np.column_stack([Rm[:, 0], Rm[:, 1], Rm @ X0 + t])
    Cc = np.diag([1.0, 1.0, -r * r])
    Hi = np.linalg.inv(H)
    Q = Hi.T @ Cc @ Hi
    A, B, D = Q[0, 0], Q[0, 1], Q[1, 1]
    ctr = np.linalg.solve([[A, B], [B, D]], [-Q[0, 2], -Q[1, 2]])
    M = Q[:2, :2]
    k = ctr @ M @ ctr - Q[2, 2]
    area = math.pi * k / math.sqrt(np.linalg.det(M))
    m = tr["markers"][0]
    assert np.hypot(m["u"] - ctr[0], m["v"] - ctr[1]) < 1e-4
    assert np.hypot(m["u_ell"] - ctr[0], m["v_ell"] - ctr[1]) < 1e-6
    assert img.sum() == pytest.approx(area, rel=2e-4)
    assert np.hypot(*(_centroid(img.astype(np.float64)) - ctr)) < 0.003
    # the projected circle centre is not the ellipse centre under a tilt
    assert np.hypot(m["u_proj"] - ctr[0], m["v_proj"] - ctr[1]) > 0.01


def test_pixel_to_ideal_inverts_the_cameras_projection():
    cam = perspective_camera("10mm-5.9")
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-12, 12, 500), rng.uniform(-12, 12, 500), rng.uniform(0, 1, 500)])
    uv = cam.project(X)
    xy = pixel_to_ideal(cam, uv)
    assert np.abs(xy - cam.project_normalised(X)).max() * cam.fx < 1e-8


def test_distortion_bias_of_ellipse_centres_is_present_under_the_10mm_lens():
    """Up to ~0.06 px (0.044 px RMS) between the
    projected circle centre and the centre of its projected outline."""
    cam = perspective_camera("10mm-5.9")
    f = stepped_field()
    sel = f.kind == "dot"
    tr = outline_truth(cam, f.xyz[sel], [Shape("circle", 0.8)] * int(sel.sum()))
    d = np.array([[m["u"] - m["u_proj"], m["v"] - m["v_proj"]] for m in tr if m["visible"]])
    n = np.hypot(*d.T)
    assert 0.04 < n.max() < 0.09, n.max()
    assert 0.03 < np.sqrt((n ** 2).mean()) < 0.06


def test_defocus_edge_width_matches_the_blur_model():
    """10-90 % width of a blurred straight-ish edge = 2.563 sigma (Gaussian
    PSF), sigma from the optics; pixel area-sampling adds 1/12 px^2."""
    from microcal.simulate.optics import get_preset

    p = get_preset("10mm-5.9")
    cam = _cam(size=240, c=p.principal_distance_px, z=p.object_distance_mm)
    widths = []
    for dz in (0.0, 0.5, 1.0):
        X = np.array([[0.0, 0.0, -dz]])  # focus plane at Z = 0
        img, tr = render_dots(cam, X, [Shape("circle", 1.6)], noise=False, shading=False,
                              ground_dn=0.0, mark_dn=1.0, focus_z_mm=0.0, optics=p,
                              return_float=True)
        row = img[int(round(tr["markers"][0]["v"]))].astype(np.float64)
        u0 = int(round(tr["markers"][0]["u"]))
        prof = row[u0:]  # falling edge to the right
        x = np.arange(prof.size, dtype=np.float64)
        from scipy.optimize import curve_fit
        from scipy.special import erfc

        def model(x, x0, s):
            return 0.5 * erfc((x - x0) / (math.sqrt(2) * s))

        (x0, s_fit), _ = curve_fit(model, x, prof, p0=(prof.size / 2, 2.0))
        sig = float(p.blur_sigma_px(dz))
        expect = math.sqrt(sig ** 2 + 1 / 12)  # + the pixel's area sampling
        widths.append(abs(s_fit))
        assert abs(s_fit) == pytest.approx(expect, rel=0.10), (dz, s_fit, expect)
    assert widths[0] < widths[1] < widths[2]


def test_noise_statistics_and_saturation():
    cam = _cam(size=200)
    X = np.array([[5.0, 5.0, 0.0]])  # out of view: a flat ground
    img, _ = render_dots(cam, X, [Shape("circle", 0.8)], ground_dn=100.0, mark_dn=200.0,
                         noise=True, texture=False, blur=False, shading=False, seed=1)
    sd = img.astype(np.float64).std()
    expect = math.sqrt(2.0 ** 2 + 100.0 / (10000.0 / 255.0) + 1 / 12)
    assert sd == pytest.approx(expect, rel=0.08)
    assert abs(img.mean() - 100.0) < 0.1
    X = np.array([[0.0, 0.0, 0.0]])
    img, _ = render_dots(cam, X, [Shape("circle", 0.8)], ground_dn=10.0, mark_dn=400.0,
                         noise=True, blur=False, shading=False, seed=1)
    assert img.max() == 255 and (img == 255).sum() > 1000


def test_same_seed_same_image_and_switches_change_it():
    cam = perspective_camera("10mm-5.9", image_size=(256, 256))
    f = stepped_field()
    a, ta = render_target(cam, f, seed=5, artefacts=True)
    b, tb = render_target(cam, f, seed=5, artefacts=True)
    c, _ = render_target(cam, f, seed=6, artefacts=True)
    assert np.array_equal(a, b) and ta == tb
    assert not np.array_equal(a, c)
    d, td = render_target(cam, f, seed=5, artefacts=False)
    assert td["artefacts"] == [] and not np.array_equal(a, d)


def test_artefacts_of_h_sec_2_4_are_drawn():
    cam = perspective_camera("10mm-5.9", image_size=(1024, 1024))
    f = stepped_field()
    img, tr = render_target(cam, f, seed=2, artefacts=True, artefact_density=3.0)
    kinds = {a["kind"] for a in tr["artefacts"]}
    assert {"dust", "scratch", "reflection", "sensor-dust"} <= kinds
    clean, _ = render_target(cam, f, seed=2, artefacts=False)
    diff = img.astype(int) - clean.astype(int)
    assert (diff > 30).sum() > 50  # bright specks and glints


def test_markers_cut_by_the_border_are_drawn_and_flagged():
    cam = _cam(size=120)
    # a dot whose centre projects onto the left border
    u_left = -cam.cx / cam.fx * 32.0
    X = np.array([[u_left, 0.0, 0.0]])
    img, tr = render_dots(cam, X, [Shape("circle", 0.8)], noise=False, blur=False,
                          shading=False, ground_dn=0.0, mark_dn=1.0, return_float=True)
    m = tr["markers"][0]
    assert not m["visible"] and abs(m["u_proj"]) < 1e-9
    assert img[:, 0].max() == pytest.approx(1.0) and img.sum() > 1000
    X = np.array([[0.0, 0.0, 0.0]])
    _, tr = render_dots(cam, X, [Shape("circle", 0.8)], noise=False)
    assert tr["markers"][0]["visible"]


def test_special_markers_and_polarity():
    cam = _cam(size=400, c=2644.6)
    shapes = [Shape("square", 1.6), Shape("triangle", 1.4, height=1.2), Shape("cross", 1.3, width=0.35)]
    for sh, area_mm2 in zip(shapes, [1.6 ** 2, 0.5 * 1.4 * 1.2, 2 * 1.3 * 0.35 - 0.35 ** 2]):
        img, tr = render_dots(cam, np.array([[0.0, 0.0, 0.0]]), [sh], noise=False, blur=False,
                              shading=False, ground_dn=0.0, mark_dn=1.0, return_float=True)
        px_area = area_mm2 * (2644.6 / 32.0) ** 2
        assert img.sum() == pytest.approx(px_area, rel=2e-3)
        m = tr["markers"][0]
        assert np.hypot(*(_centroid(img.astype(np.float64)) - [m["u"], m["v"]])) < 0.005
    g = glass_field(polarity="dark")
    img, tr = render_target(_cam(size=300), g, noise=False, blur=False, shading=False)
    vis = [m for m in tr["markers"] if m["visible"]]
    m = vis[0]
    assert img[int(round(m["v"])), int(round(m["u"]))] < img[0:5, 0:5].mean() - 100


def test_chessboard_corners_found_by_opencv_match_truth():
    cam = perspective_camera("10mm-5.9", image_size=(640, 640))
    board = chessboard(7, 7, 0.8)
    Rb = rodrigues(np.radians([0.8, -0.5, 4.0]))
    half = np.array([3 * 0.8, -3 * 0.8, 0.0])
    tb = np.array([0.0, 0.0, 0.5]) - Rb @ half
    img, tr = render_target(cam, board, R_world_target=Rb, t_world_target=tb, seed=1,
                            focus_z_mm=0.5)
    ok, corners = cv2.findChessboardCorners(img, (7, 7))
    assert ok
    corners = cv2.cornerSubPix(img, corners, (7, 7), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
    found = corners.reshape(-1, 2)
    truth = np.array([[m["u"], m["v"]] for m in tr["markers"]])
    # the detector's numbering of a square board is ambiguous: match by distance
    d = np.linalg.norm(truth[:, None, :] - found[None, :, :], axis=-1)
    assert len(set(d.argmin(axis=1))) == len(truth)
    err = d.min(axis=1).max()
    assert err < 0.15, err


@pytest.mark.parametrize("psf", ["gaussian", "pillbox"])
def test_defocus_conserves_flux_and_keeps_the_centroid(psf):
    cam = _cam(size=200)
    X = np.array([[0.02, -0.01, -0.8]])  # 0.8 mm below the focus plane
    sharp, tr = render_dots(cam, X, [Shape("circle", 0.8)], noise=False, blur=False, shading=False,
                            ground_dn=0.0, mark_dn=1.0, focus_z_mm=0.0, return_float=True)
    soft, _ = render_dots(cam, X, [Shape("circle", 0.8)], noise=False, blur=True, psf=psf,
                          shading=False, ground_dn=0.0, mark_dn=1.0, focus_z_mm=0.0,
                          return_float=True)
    assert tr["markers"][0]["blur_px"] > 3.0
    assert soft.sum() == pytest.approx(sharp.sum(), rel=1e-4)
    assert np.hypot(*(_centroid(soft.astype(np.float64)) - _centroid(sharp.astype(np.float64)))) < 2e-3
    assert soft.max() <= 1.0 + 1e-5 and np.abs(soft - sharp).max() > 0.2


def test_a_tilted_target_plane_is_rendered_in_its_own_plane():
    """A glass field posed with a 6 deg tilt: intensity centroids of the
    smallest dots agree with the truth computed on the tilted plane."""
    g = glass_field()
    Rw = rodrigues(np.radians([6.0, 0.0, 0.0]))
    gc = g.xyz.mean(axis=0)
    tw = -Rw @ gc
    cam = _cam(size=400, c=2644.6)
    img, tr = render_target(cam, g, R_world_target=Rw, t_world_target=tw, noise=False,
                            blur=False, shading=False, ground_dn=0.0, mark_dn=1.0,
                            return_float=True)
    img = img.astype(np.float64)
    n = 0
    for m in tr["markers"]:
        k = int(np.flatnonzero(g.ids == m["id"])[0])
        if not m["visible"] or g.classes[k] != 0:
            continue
        u, v = int(round(m["u"])), int(round(m["v"]))
        r = 18
        if u < r or v < r or u >= 400 - r or v >= 400 - r:
            continue
        patch = img[v - r: v + r + 1, u - r: u + r + 1]
        c = _centroid(patch) + [u - r, v - r]
        assert np.hypot(c[0] - m["u"], c[1] - m["v"]) < 0.003
        up = cam.project((Rw @ g.xyz[k] + tw)[None])[0]
        assert np.hypot(m["u_proj"] - up[0], m["v_proj"] - up[1]) < 1e-9
        n += 1
    assert n >= 20


def test_a_bowed_board_with_displaced_lines_moves_the_corners_as_its_truth_says():
    """The truth corners of an imperfect board are projections of the true
    (displaced, bowed) corners; OpenCV finds them there, not at the nominal."""
    cam = perspective_camera("10mm-5.9", image_size=(640, 640))
    board = chessboard(7, 7, 0.8)
    tb = np.array([-2.4, 2.4, 0.5])
    rng = np.random.default_rng(0)
    dev = (0.004 * rng.standard_normal(9), 0.004 * rng.standard_normal(9))
    img, tr = render_target(cam, board, t_world_target=tb, seed=1, noise=False, focus_z_mm=0.5,
                            line_dev_mm=dev, bow_mm=0.05)
    truth = np.array([[m["u"], m["v"]] for m in tr["markers"]])
    c, r = np.meshgrid(np.arange(7) * 0.8 + dev[0][1:-1], -(np.arange(7) * 0.8 + dev[1][1:-1]))
    from microcal.simulate.render import board_height_mm

    st = np.stack([c.ravel(), r.ravel()], axis=1)
    X = np.column_stack([st + tb[:2], tb[2] + board_height_mm(st, 7, 7, 0.8, 0.05)])
    assert np.abs(cam.project(X) - truth).max() < 1e-9
    ok, corners = cv2.findChessboardCorners(img, (7, 7))
    assert ok
    corners = cv2.cornerSubPix(img, corners, (7, 7), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
    found = corners.reshape(-1, 2)
    nominal = cam.project(np.column_stack([board.xyz[:, :2] + tb[:2], np.full(49, tb[2])]))
    d_t = np.linalg.norm(truth[:, None] - found[None], axis=-1).min(axis=1)
    d_n = np.linalg.norm(nominal[:, None] - found[None], axis=-1).min(axis=1)
    assert d_t.max() < 0.15 and np.sqrt((d_t ** 2).mean()) < 0.5 * np.sqrt((d_n ** 2).mean())


def test_the_cached_inverse_map_equals_the_direct_one():
    from microcal.simulate import render

    cam = perspective_camera("10mm-5.9", image_size=(300, 200))
    render._IDEAL_CACHE.clear()
    direct = render._ideal_corners(cam, (20, 60, 100, 180))
    render.warm_ideal_cache(cam)
    cached = render._ideal_corners(cam, (20, 60, 100, 180))
    render._IDEAL_CACHE.clear()
    assert cached.shape == direct.shape == (41, 81, 2)
    assert np.abs(cached - direct).max() < 1e-15
