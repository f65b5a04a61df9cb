"""A tilted and bowed board: every pad is imaged where the camera model
projects its centre on the surface ``board_surface`` describes, not on the
flat board (the projection is the camera model's own; the surface is the
documented formula written out here again)."""

import numpy as np
import pytest

from microcal.simulate.board import make_board, render_board
from microcal.simulate.optics import get_preset
from microcal.simulate.scenes import perspective_camera


def _pad_shifts(img, ref, uv, r_px):
    """Each pad's image shift from ``ref`` to ``img`` (x, y px): sub-pixel
    phase correlation of the patch around it (scikit-image)."""
    from skimage.registration import phase_cross_correlation

    h = int(1.3 * r_px)
    out = []
    for u, v in uv:
        i, j = int(round(v)), int(round(u))
        a, b = ref[i - h:i + h, j - h:j + h], img[i - h:i + h, j - h:j + h]
        (dy, dx), *_ = phase_cross_correlation(a, b, upsample_factor=200, normalization=None)
        out.append((-dx, -dy))
    return np.array(out)


def _boards(**surface):
    """The preset, a 640 x 640 camera, the region's half side, and one board
    of 20 nl pads (all deposits missing) flat and with ``surface``."""
    p = get_preset("10mm-5.9")
    cam = perspective_camera(p, image_size=(640, 640))
    half = 0.5 * 640 * p.mm_per_px - 0.6
    region = (-half, -half, half, half)
    kw = dict(seed=3, volumes_nl=(20.0,), defect_rate=1.0, defects=("missing",), mm_per_px=p.mm_per_px)
    return p, cam, half, make_board(region, **kw), make_board(region, **surface, **kw)


def _pads_follow(img, img0, bent, cam, p, Z):
    """Each pad's image moves from the flat board's ``img0`` to ``img`` as
    the camera projects its centre at the heights ``Z`` (by phase
    correlation, within 0.05 px; the moves over 0.5 px somewhere): the
    projections on the surface and on the flat board, and which pads are
    inside the image."""
    pads = bent.pads[:, :2]
    on_surface = cam.project(np.c_[pads, Z])
    on_flat = cam.project(np.c_[pads, np.zeros(len(pads))])
    inside = np.all((on_surface > 40) & (on_surface < 600), axis=1)
    assert inside.sum() >= 9
    r_px = 0.5e-3 * 1.25 * float(bent.program.diameter_um[0]) / p.mm_per_px
    got = _pad_shifts(img.astype(float), img0.astype(float), on_surface[inside], r_px)
    want = (on_surface - on_flat)[inside]
    assert np.max(np.hypot(*want.T)) > 0.5                     # the surface matters here
    assert np.max(np.hypot(*(got - want).T)) < 0.05
    return want, on_flat, inside


@pytest.mark.parametrize("tilt, bow", [((40.0, -25.0), 0.0), ((0.0, 0.0), 150.0)])
def test_pads_imaged_on_the_surface(tilt, bow):
    p, cam, half, flat, bent = _boards(tilt_mrad=tilt, bow_um=bow)
    sf = bent.params["surface"]
    assert sf["tilt_mrad"] == list(tilt) and sf["bow_um"] == bow
    img = render_board(bent, cam, optics=p, noise=False, shading=False, supersample=3)
    img0 = render_board(flat, cam, optics=p, noise=False, shading=False, supersample=3)
    pads = bent.pads[:, :2]
    # the surface, written out from its documented formula
    xc, yc = sf["centre_mm"]
    dX, dY = pads[:, 0] - xc, pads[:, 1] - yc
    Z = 1e-3 * (tilt[0] * dX + tilt[1] * dY) - 1e-3 * bow * (dX ** 2 + dY ** 2) / sf["radius_mm"] ** 2
    _pads_follow(img, img0, bent, cam, p, Z)
    # the flat scene is unchanged by the new code path (no surface key)
    assert "surface" not in flat.params


def test_the_surface_is_the_documented_formula_with_its_gradient():
    # tilt, bow, S-warp, sinusoid and height together: the heights written
    # out from the formula, the gradient against central differences
    from microcal.simulate.board import board_surface

    sf = {"tilt_mrad": [2.0, -1.5], "bow_um": 30.0, "centre_mm": [1.0, -2.0], "radius_mm": 12.0,
          "s_um": 40.0, "half_width_mm": 8.5, "wave_um": 20.0, "wave_mm": 10.0, "z_mm": 0.3}
    zb = board_surface({"surface": sf})
    rng = np.random.default_rng(4)
    X, Y = rng.uniform(-9, 9, (2, 200))
    dX, dY = X - 1.0, Y + 2.0
    want = (2e-3 * dX - 1.5e-3 * dY - 0.030 * (dX ** 2 + dY ** 2) / 144.0 + 0.040 * (dX / 8.5) ** 3
            + 0.020 * np.cos(2 * np.pi * (dX + dY) / np.sqrt(2) / 10.0) + 0.3)
    z, gx, gy = zb(X, Y)
    np.testing.assert_allclose(z, want, rtol=0, atol=1e-12)
    e = 1e-5
    np.testing.assert_allclose(gx, (zb(X + e, Y)[0] - zb(X - e, Y)[0]) / (2 * e), rtol=0, atol=1e-8)
    np.testing.assert_allclose(gy, (zb(X, Y + e)[0] - zb(X, Y - e)[0]) / (2 * e), rtol=0, atol=1e-8)


@pytest.mark.parametrize("warp", [{"z_mm": 0.4}, {"s_um": 60.0, "z_mm": 0.3},
                                  {"wave_um": 40.0, "wave_mm": 8.0, "z_mm": -0.3}])
def test_pads_imaged_on_a_warp_no_quadratic_describes(warp):
    # the board raised (lowered), with an S-warp or a sinusoid along the
    # diagonal on it: each pad is imaged where the camera projects it on the
    # documented surface (slopes of 0.1 or more bias the patches' phase
    # correlation itself by 0.06 px and more: these stay under 0.06)
    p, cam, half, flat, bent = _boards(**warp)
    sf = bent.params["surface"]
    assert {k: sf[k] for k in warp} == warp and sf["tilt_mrad"] == [0.0, 0.0] and sf["bow_um"] == 0.0
    assert ("half_width_mm" in sf) == ("s_um" in warp) and ("wave_mm" in sf) == ("wave_um" in warp)
    # no blur: the raised board's defocus is not what is tested here
    img = render_board(bent, cam, optics=p, noise=False, shading=False, blur=False, supersample=3)
    img0 = render_board(flat, cam, optics=p, noise=False, shading=False, blur=False, supersample=3)
    pads = bent.pads[:, :2]
    xc, yc = sf["centre_mm"]
    dX, dY = pads[:, 0] - xc, pads[:, 1] - yc
    Z = (1e-3 * warp.get("s_um", 0.0) * (dX / half) ** 3
         + 1e-3 * warp.get("wave_um", 0.0) * np.cos(2 * np.pi * (dX + dY) / np.sqrt(2) / warp.get("wave_mm", 1.0))
         + warp.get("z_mm", 0.0))
    want, on_flat, inside = _pads_follow(img, img0, bent, cam, p, Z)
    # the warp's own share is seen, not only the height's
    level = cam.project(np.c_[pads, np.full(len(pads), warp["z_mm"])])[inside] - on_flat[inside]
    if len(warp) > 1:
        assert np.max(np.hypot(*(want - level).T)) > 0.1


def test_a_raised_board_is_defocused_and_recorded(tmp_path):
    # truth.json records the height and the warps; the blur it states is the
    # optics' at the raised board's defocus (the camera focused where it was)
    import json

    from microcal.simulate.board import render_blur_mm, simulate_board
    from microcal.simulate.optics import gaussian_sigma_px
    from microcal.simulate.render import _defocus_px, _focus_depth

    d = simulate_board(tmp_path / "b", quick=True, image_size=(256, 256), supersample=1, z_mm=-0.6,
                       s_um=30.0, wave_um=10.0, wave_mm=12.0).parent
    tr = json.loads((d / "truth.json").read_text())
    b = tr["board"]
    assert b["z_mm"] == -0.6
    assert {k: b["surface"][k] for k in ("s_um", "wave_um", "wave_mm", "z_mm")} == \
        {"s_um": 30.0, "wave_um": 10.0, "wave_mm": 12.0, "z_mm": -0.6}
    p = get_preset(tr["preset"])
    cam = perspective_camera(p, focus_z_mm=b["focus_z_mm"], image_size=(256, 256))
    zf = _focus_depth(cam, b["focus_z_mm"])
    # the board 0.65 mm below the focus plane, not 0.05 mm
    s_px = float(gaussian_sigma_px(_defocus_px(cam, p, np.array([zf + 0.65]), zf)[0], p.blur_floor_px))
    assert render_blur_mm(tr) == pytest.approx(np.sqrt(s_px ** 2 + 1 / 12) * zf / cam.fx, rel=1e-9)
    flat = dict(tr, board=dict(b, z_mm=0.0))
    assert render_blur_mm(tr) > 1.5 * render_blur_mm(flat)
