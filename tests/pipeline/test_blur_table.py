"""The blur by depth: measured by ``calibrate`` on a simulated plate against
the blur the simulator actually rendered, and read back at any depth."""

import math

import cv2
import numpy as np
import pytest

from microcal.errors import InputError
from microcal.pipeline.blur import blur_at_depth, check_blur_table


def _rendered_sigma_px(sigma: float, supersample: int) -> float:
    """The blur of the simulator's plate images as rendered: the marker's
    area coverage on ``supersample``^2 sub-pixels (a box of variance
    (n^2 - 1) / 12 n^2) through cv2.GaussianBlur's sampled kernel, whose
    variance is below sigma^2 for sigma < 0.8 px (0.215 for 0.5)."""
    k = cv2.getGaussianKernel(2 * math.ceil(4 * sigma) + 1, sigma)[:, 0]
    x = np.arange(len(k)) - len(k) // 2
    return math.sqrt(float((k * x * x).sum()) + (supersample ** 2 - 1) / (12 * supersample ** 2))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    from microcal.io import read_json
    from microcal.pipeline.perspective import calibrate_dataset
    from microcal.simulate.scenes import simulate_perspective

    d = tmp_path_factory.mktemp("blur") / "plate"
    simulate_perspective(d, "10mm-5.9", seed=5, quick=True)
    return calibrate_dataset(d, "mcco", "k1-k2"), read_json(d / "truth.json")


def test_calibration_measures_the_rendered_blur(calibrated):
    cam, truth = calibrated
    tab = cam["blur"]
    check_blur_table(tab, "camera")
    ss = 8                     # microcal.simulate.render's coverage sub-sampling
    floor = truth["optics"]["blur_floor_px"]
    levels, fz = {}, {}
    for im in truth["images"]:
        if im["role"] != "calibration":
            continue
        for m in im["markers"]:
            if m["kind"] != "dot" or not m.get("visible", True):
                continue
            fz[m["id"]] = m["blur_px"]
    ids = np.array(truth["field_true"]["ids"])
    z = np.array(truth["field_true"]["xyz"])[:, 2]
    zmap = dict(zip(ids.tolist(), z.tolist()))
    for i, b in fz.items():
        lv = round(zmap[i] * 2) / 2
        levels.setdefault(lv, []).append(_rendered_sigma_px(math.hypot(b / 4, floor), ss) ** 2)
    want = [math.sqrt(np.mean(levels[k])) for k in sorted(levels, reverse=True)]   # far level first
    # the plate's levels, nearest the camera (highest z) first
    assert len(tab["depth_mm"]) == len(want) == 3
    got = np.array(tab["sigma_px"])
    assert np.all(np.abs(got / np.array(want) - 1) < 0.02), (got, want)
    assert np.all(np.array(tab["n_dots"]) >= 20)


def test_three_levels_follow_the_defocus_valley():
    """sigma^2 = s0 + c (D - Df)^2 through three levels is that curve everywhere between them."""
    s0, c, Df = 0.3, 2.4, 32.02
    D = np.array([31.5, 32.0, 32.5])
    tab = {"depth_mm": D.tolist(), "sigma_px": np.sqrt(s0 + c * (D - Df) ** 2).tolist(),
           "u_sigma_px": [0.002, 0.001, 0.002]}
    for x in np.linspace(31.5, 32.5, 11):
        s, warn = blur_at_depth(tab, x)
        assert s == pytest.approx(math.sqrt(s0 + c * (x - Df) ** 2), rel=1e-9) and warn is None
    s, warn = blur_at_depth(tab, 33.2)
    assert "beyond the calibration plate's levels" in warn


def test_two_levels_interpolate_and_one_level_is_constant():
    s, _ = blur_at_depth({"depth_mm": [31.0, 32.0], "sigma_px": [1.0, 0.6]}, 31.25)
    assert s == pytest.approx(math.sqrt(0.75 * 1.0 + 0.25 * 0.36))
    s, warn = blur_at_depth({"depth_mm": [32.0], "sigma_px": [0.55]}, 32.05)
    assert s == 0.55 and warn is None
    assert blur_at_depth({"depth_mm": [32.0], "sigma_px": [0.55]}, 32.5)[1] is not None


@pytest.mark.parametrize("bad", [{"depth_mm": [32.0, 31.0], "sigma_px": [0.5, 0.6]},
                                 {"depth_mm": [32.0], "sigma_px": [-0.5]},
                                 {"depth_mm": [32.0, 33.0], "sigma_px": [0.5]},
                                 {"sigma_px": [0.5]}])
def test_bad_tables_are_named(bad):
    with pytest.raises(InputError, match=r"^cam.json: blur: expected"):
        blur_at_depth(bad, 32.0, where="cam.json")


def test_the_best_focus_is_the_valleys_bottom_from_one_fit():
    # sigma^2 = s0 + c (D - Df)^2 sampled at four levels: the least blur is
    # sqrt(s0) at Df, wherever Df falls between the levels; beyond them, the
    # nearest level
    from microcal.pipeline.blur import BlurCurve

    d = np.array([24.6, 24.8, 25.0, 25.2])
    for df, want_at in ((24.93, 24.93), (24.71, 24.71), (25.5, 25.2), (24.0, 24.6)):
        s = np.sqrt(0.81 + 9.0 * (d - df) ** 2)
        table = {"depth_mm": d.tolist(), "sigma_px": s.tolist(), "u_sigma_px": [0.01] * 4}
        at, best = BlurCurve(table).best()
        assert at == pytest.approx(want_at, abs=1e-9)
        assert best == pytest.approx(math.sqrt(0.81 + 9.0 * (want_at - df) ** 2), rel=1e-9)
        # and the curve at a depth is blur_at_depth's
        for x in (24.5, 24.77, 25.3):
            assert BlurCurve(table).at(x) == blur_at_depth(table, x)
    # two levels: no valley to fit; the sharper level is the best
    table = {"depth_mm": [24.8, 25.0], "sigma_px": [1.4, 1.1], "u_sigma_px": [0.01, 0.01]}
    assert BlurCurve(table).best() == (25.0, pytest.approx(1.1))
