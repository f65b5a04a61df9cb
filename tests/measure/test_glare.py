"""The glare score (microcal.measure.glare): a view-dependent glow on a
deposit scores high and a view-independent one does not (synthetic views),
and the first-pass fits of a simulated board with a specular lobe score
above the threshold where the same board matte scores below it."""

from types import SimpleNamespace

import numpy as np
import pytest

from microcal.measure import glare
from microcal.measure.deposit_fit import CapFit, MapOrthos
from microcal.measure.stereo import BoardGrid, View


def _synthetic(glows, offsets=(0.0, 0.0, 0.0), photometric=None, ramp=0.0):
    """Three views of a flat, textured board (no parallax: a cap of 1 nm)
    with sensor noise, view ``i`` plus ``glows[i]`` times a Gaussian glow of
    sigma 80 um off the deposit's centre and plus ``offsets[i]`` DN, view 1
    times ``1 + ramp x`` (x in mm); the fit that holds them, with the
    photometric parameters given."""
    from scipy import ndimage

    rng = np.random.default_rng(3)
    n = 121
    g = BoardGrid((-0.6, -0.6), 0.01, (n, n))
    X, Y = g.xy()
    texture = 100.0 + 8.0 * ndimage.gaussian_filter(rng.standard_normal((n, n)), 1.5) / 0.19
    glow = np.exp(-0.5 * ((X - 0.1) ** 2 + (Y + 0.05) ** 2) / 0.08 ** 2)
    views = []
    for k in range(3):
        im = texture * (1.0 + ramp * X if k == 1 else 1.0) + offsets[k] + glows[k] * glow + \
            1.5 * rng.standard_normal((n, n))
        views.append(View(im.astype(np.float32), np.ones((n, n), bool), (slice(0, n), slice(0, n))))
    cams = [SimpleNamespace(C=np.array([x, y, 32.0])) for x, y in ((-3.0, -3.0), (3.0, -3.0), (0.0, 3.0))]
    ph = (1.0, 0.0, 0.0, 0.0) * 2 if photometric is None else photometric
    fit = CapFit(0.0, 0.0, 0.4, 1e-6, (0.0, 0.0, 0.0), 0.0, 1.0, 1000, True, "synthetic",
                 centre_mm=(0.0, 0.0), views=tuple((float(c.C[0]), float(c.C[1])) for c in cams),
                 photometric=tuple(ph))
    return fit, MapOrthos(views, g, 0.0), cams


def test_a_glow_in_one_view_scores_high_and_the_same_glow_in_every_view_does_not():
    base = glare.glare_score(*_synthetic((0.0, 0.0, 0.0)))
    one = glare.glare_score(*_synthetic((10.0, 0.0, 0.0)))
    every = glare.glare_score(*_synthetic((10.0, 10.0, 10.0)))
    # noise alone, uncorrelated: 1 in the score's units
    assert 0.7 < base.score < 1.4
    assert base.views == 3 and base.cells > 1000
    # 1.5 DN per view less the mean of three: 1.5 sqrt(2/3)
    assert base.noise_dn == pytest.approx(1.5 * np.sqrt(2.0 / 3.0), rel=0.05)
    # a 10 DN glow in one view: the views disagree smoothly by 2/3 and 1/3 of
    # it, less its mean over the footprint (measured 9.9, 0.76 DN)
    assert one.score > 2 * glare.GLARE_THRESHOLD
    assert one.low_dn > 0.5
    # the glow every view sees (matte shading) is the paste's, not glare:
    # the residuals against the mean of the views do not hold it at all (to
    # the float32 views' rounding)
    assert every.score == pytest.approx(base.score, rel=1e-4)


def test_the_fits_gain_gradients_are_applied_and_a_views_constant_is_not_glare():
    base = glare.glare_score(*_synthetic((0.0, 0.0, 0.0)))
    # view 1's gain rising by 10 % per mm across the window (a bar light's
    # fall-off): smooth and view-dependent, it reads as glare unless the
    # fit's gain gradient for that view undoes it
    raw = glare.glare_score(*_synthetic((0.0, 0.0, 0.0), ramp=0.1))
    assert raw.score > 2 * glare.GLARE_THRESHOLD
    undone = glare.glare_score(*_synthetic((0.0, 0.0, 0.0), ramp=0.1, photometric=(1.0, 0.0, -0.1, 0.0,
                                                                                    1.0, 0.0, 0.0, 0.0)))
    assert undone.score == pytest.approx(base.score, rel=0.05)
    # one view brighter by 6 DN over the whole footprint: the paste's
    # brightness against the board's differing in one view, not glare
    off = glare.glare_score(*_synthetic((0.0, 0.0, 0.0), offsets=(0.0, 6.0, 0.0)))
    assert off.score == pytest.approx(base.score, rel=1e-4)


def test_a_fit_that_failed_or_saw_other_views_is_not_scored():
    fit, ortho, cams = _synthetic((0.0, 0.0, 0.0))
    from dataclasses import replace

    assert np.isnan(glare.glare_score(replace(fit, success=False), ortho, cams).score)
    assert np.isnan(glare.glare_score(replace(fit, views=((9.0, 9.0),) + fit.views[1:]), ortho, cams).score)
    # a window that leaves the map
    assert np.isnan(glare.glare_score(replace(fit, x_mm=0.55), ortho, cams).score)


def test_the_board_verdict_is_the_median_over_enough_deposits():
    t = glare.GLARE_THRESHOLD
    # one deposit lifted (a satellite, a neighbour's edge) does not make a board shiny
    assert glare.board_glare([0.5 * t, 0.5 * t, 0.6 * t, 5 * t, float("nan")]) == (False, 0.55 * t, 4)
    shiny, med, n = glare.board_glare([glare.GlareScore(2 * t, 1.0, 1.0, 100, 2)] * 3 + [0.1 * t])
    assert shiny and med == pytest.approx(2 * t) and n == 4
    # too few deposits for a verdict
    shiny, med, n = glare.board_glare([5 * t, 5 * t])
    assert not shiny and np.isnan(med) and n == 2


@pytest.fixture(scope="module")
def shiny_board(tmp_path_factory):
    """The measurement tests' small board (conftest ``small_board``) again
    with a 20 DN specular lobe on the paste: the weakest of the bench's."""
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import read_image, read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("glare")
    simulate_board(d, grid=(2, 1), image_size=(640, 640), step_mm=3.9, seed=5, volumes_nl=(5.0, 50.0),
                   defect_rate=0.0, specular=20.0)
    tr = read_json(d / "truth.json")
    cams = [PinholeCamera.from_dict(im["camera"]) for im in tr["images"]]
    imgs = [read_image(d / im["path"]) for im in tr["images"]]
    return tr, cams, imgs


def _first_pass_scores(board) -> dict:
    """Each deposit's score after a first-pass-like fit (its own board
    plane, on the views resampled onto the truth map's grid at the board,
    started 10 um and 10 % off), by programmed volume."""
    from microcal.measure.deposit_fit import fit_deposit, map_orthos
    from microcal.simulate.board import render_blur_mm
    from microcal.targets.board import cap_height_mm

    tr, cams, imgs = board
    hm = tr["height_map"]
    grid = BoardGrid(tuple(hm["origin_mm"]), hm["cell_mm"], tuple(hm["shape"]))
    ortho = map_orthos(imgs, cams, grid, 0.0)
    blur = render_blur_mm(tr)
    cs = np.array([t["centroid_mm"] for t in tr["deposits"]])
    out = {}
    for t in tr["deposits"]:
        c = np.array(t["centroid_mm"])
        a0 = 0.5e-3 * t["diameter_um"]
        h0 = float(cap_height_mm(t["volume_nl"] * 1e-3, 2 * a0))
        f = fit_deposit(imgs, cams, c + [0.01, -0.01], 1.1 * a0, 0.9 * h0, 0.0,
                        others_mm=cs[np.hypot(*(cs - c).T) > 1e-9], rounds=0, ortho=ortho, blur_mm=blur,
                        uncertainty=False)
        nominal = 5.0 if t["diameter_um"] < 500 else 50.0
        out.setdefault(nominal, []).append(glare.glare_score(f, ortho, cams, blur_mm=blur).score)
    return out


def test_a_shiny_board_is_told_from_the_same_board_matte(small_board, shiny_board):
    matte, shiny = _first_pass_scores(small_board), _first_pass_scores(shiny_board)
    # measured: 50 nl matte 1.52-1.66, 20 DN 7.57-7.87 (5 nl: medians 1.55
    # and 2.14)
    assert len(matte[50.0]) >= 3 and np.all(np.isfinite(matte[50.0] + shiny[50.0]))
    assert max(matte[50.0]) < 0.6 * glare.GLARE_THRESHOLD
    assert min(shiny[50.0]) > 1.6 * glare.GLARE_THRESHOLD
    assert not glare.board_glare(matte[50.0])[0]
    assert glare.board_glare(shiny[50.0])[0]
    # the small deposits' scores rise with the lobe too, if less
    assert np.median(shiny[5.0]) > 1.2 * np.median(matte[5.0])
