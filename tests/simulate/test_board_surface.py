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


@pytest.mark.parametrize("tilt, bow", [((40.0, -25.0), 0.0), ((0.0, 0.0), 150.0)])
def test_pads_imaged_on_the_surface(tilt, bow):
    p = get_preset("10mm-5.9")
    cam = perspective_camera(p, image_size=(640, 640))
    half = 0.5 * 640 * p.mm_per_px - 0.6
    region = (-half, -half, half, half)
    kw = dict(seed=3, volumes_nl=(20.0,), defect_rate=1.0, defects=("missing",), mm_per_px=p.mm_per_px)
    flat = make_board(region, **kw)
    bent = make_board(region, tilt_mrad=tilt, bow_um=bow, **kw)
    sf = bent.params["surface"]
    assert sf["tilt_mrad"] == list(tilt) and sf["bow_um"] == bow
    img = render_board(bent, cam, optics=p, noise=False, shading=False, supersample=3)
    img0 = render_board(flat, cam, optics=p, noise=False, shading=False, supersample=3)
    pads = bent.pads[:, :2]
    # the surface, written out from its documented formula
    xc, yc = sf["centre_mm"]
    dX, dY = pads[:, 0] - xc, pads[:, 1] - yc
    Z = 1e-3 * (tilt[0] * dX + tilt[1] * dY) - 1e-3 * bow * (dX ** 2 + dY ** 2) / sf["radius_mm"] ** 2
    on_surface = cam.project(np.c_[pads, Z])
    on_flat = cam.project(np.c_[pads, np.zeros(len(pads))])
    inside = np.all((on_surface > 40) & (on_surface < 600), axis=1)
    assert inside.sum() >= 9
    r_px = 0.5e-3 * 1.25 * float(bent.program.diameter_um[0]) / p.mm_per_px
    # each pad's image moves from the flat board's as the projections do
    # (by phase correlation)
    got = _pad_shifts(img.astype(float), img0.astype(float), on_surface[inside], r_px)
    want = (on_surface - on_flat)[inside]
    assert np.max(np.hypot(*want.T)) > 0.5                     # the surface matters here
    assert np.max(np.hypot(*(got - want).T)) < 0.05
    # the flat scene is unchanged by the new code path (no surface key)
    assert "surface" not in flat.params
