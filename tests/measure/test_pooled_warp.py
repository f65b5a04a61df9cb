"""The pooled board planes on boards warped in ways no quadratic describes
(an S-shape, a sinusoid), their heights from the simulator's own surface
(:func:`microcal.simulate.board.board_surface`), and the flat and bowed
boards' planes unchanged by the choice of surface."""

import numpy as np
import pytest

from microcal.measure import deposit_fit
from microcal.simulate.board import board_surface


def _layout(seed):
    """The bench's deposits: a 1.5 mm grid over its 17.6 mm area, jittered."""
    rng = np.random.default_rng(seed)
    g = np.arange(-8.25, 8.26, 1.5)
    c = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.uniform(-0.1, 0.1, (len(g) ** 2, 2))
    return c, rng


def _board(c, **warp):
    sf = {"tilt_mrad": [2.0, -1.0], "bow_um": 0.0, "centre_mm": [0.0, 0.0], "radius_mm": 12.4, **warp}
    return 0.45 + board_surface({"surface": sf})(c[:, 0], c[:, 1])[0]


def _rms(a):
    return float(np.sqrt(np.nanmean(np.square(a))))


def test_curvature_of_a_higher_degree_takes_out_a_cubic():
    # an S-warp is a cubic: what the degree-3 surface leaves is a plane
    c, _ = _layout(1)
    z = _board(c, s_um=40.0, half_width_mm=8.8)
    q, dq = deposit_fit._curvature(c, z, 3)
    left = z - q(c)
    A = np.c_[np.ones(len(c)), c]
    assert np.max(np.abs(left - A @ np.linalg.lstsq(A, left, rcond=None)[0])) < 1e-9
    # the gradient: the cubic's (3 s x^2 / hx^3) but for a constant
    g = np.array([dq(p) for p in c])
    want = 3 * 0.040 * c[:, 0] ** 2 / 8.8 ** 3
    assert np.ptp(g[:, 0] - want) < 1e-9 and np.ptp(g[:, 1]) < 1e-9
    # the one quadratic cannot: it leaves the cubic's part beyond x
    q2, _ = deposit_fit._curvature(c, z)
    left2 = z - q2(c)
    assert np.max(np.abs(left2 - A @ np.linalg.lstsq(A, left2, rcond=None)[0])) > 0.004


@pytest.mark.parametrize("warp, first, now", [
    # (the RMS errors of the planes over the inner deposits, mm: with the
    # one quadratic and local planes alone ~1.0 um and ~3.7 um measured)
    ({"s_um": 40.0, "half_width_mm": 8.8}, 0.0008, 0.00035),
    ({"wave_um": 20.0, "wave_mm": 10.0}, 0.003, 0.0009),
])
def test_pooled_planes_follow_a_warp_no_quadratic_describes(warp, first, now):
    c, rng = _layout(2)
    true = _board(c, **warp)
    inner = np.all(np.abs(c) < 7.5, axis=1)
    errs, errs_first = [], []
    for _ in range(3):
        z = true + 0.0005 * rng.standard_normal(len(c))
        errs.append(deposit_fit.pooled_planes(c, z)[inner, 0] - true[inner])
        errs_first.append(deposit_fit.pooled_planes(c, z, models=((2, 1),))[inner, 0] - true[inner])
    assert _rms(errs_first) > first          # one quadratic: biased by the warp's curvature
    assert _rms(errs) < now


@pytest.mark.parametrize("warp", [{}, {"bow_um": 40.0}])
def test_flat_and_bowed_boards_keep_the_local_planes(warp):
    # a board one quadratic describes: the planes are the one quadratic's
    # and local planes', to the bit, with the scatter and a few fits gone wrong
    c, rng = _layout(3)
    true = _board(c, **warp)
    for _ in range(4):
        z = true + 0.0005 * rng.standard_normal(len(c))
        z[rng.choice(len(c), 3, replace=False)] += 0.01
        z[rng.choice(len(c), 2, replace=False)] = np.nan
        out, u = deposit_fit.pooled_planes(c, z, with_uncertainty=True)
        ref, uref = deposit_fit.pooled_planes(c, z, with_uncertainty=True, models=((2, 1),))
        assert np.array_equal(out, ref, equal_nan=True) and np.array_equal(u, uref, equal_nan=True)
