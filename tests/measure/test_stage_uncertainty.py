"""The stage's share of a deposit centre's uncertainty, against a Monte
Carlo of what it describes: stage errors drawn, the part of them a stage
registration can find taken out (the views' differences, less their mean
and the board plane's pattern, computed here from its definition), and a
board point triangulated with the cameras so corrected from where the true
cameras see it.  The spread of that point's error over the draws is what
:func:`stage_uncertainty` must state."""

import numpy as np
import pytest

from microcal.camera.triangulate import triangulate
from microcal.measure.stage_uncertainty import stage_consistency, stage_repeatability, stage_uncertainty
from microcal.measure.stereo import Registration
from microcal.targets.board import fit_placement
from tests.measure.test_cal_uncertainty import cams

GRID = ((-3.1, -3.1), (3.1, -3.1), (-3.1, 3.1), (3.1, 3.1))
SIGMA = 1e-3                     # the stage's repeatability per axis (mm)


def _findable(e, centres):
    """What an ideal registration finds of the stage errors e (n, 2): their
    differences, relative to their mean, less the pattern k (C_i - mean C)."""
    s = e - e.mean(axis=0)
    dc = centres - centres.mean(axis=0)
    return s - np.sum(dc * s) / np.sum(dc * dc) * dc


def _seen_by(true_cams, believed, X):
    """X (N, 3) triangulated with the believed cameras from its ideal
    normalised image coordinates in the true ones."""
    obs, img, pt = [], [], []
    for k, c in enumerate(true_cams):
        q = (np.asarray(c.R) @ (X - np.asarray(c.C)).T).T
        obs.append(q[:, :2] / q[:, 2:])
        img.append(np.full(len(X), k))
        pt.append(np.arange(len(X)))
    Rs = np.array([np.asarray(c.R) for c in believed])
    Cs = np.array([np.asarray(c.C) for c in believed])
    return triangulate(Rs, Cs, np.concatenate(img), np.concatenate(pt), np.concatenate(obs), len(X))[0]


def _registration(true_cams, e, noise_cov=None):
    given = [c.with_pose(c.R, np.asarray(c.C) + np.r_[d, 0.0]) for c, d in zip(true_cams, e)]
    centres = np.array([np.asarray(c.C[:2]) for c in given])
    s = _findable(e, centres)
    fixed = [c.with_pose(c.R, np.asarray(c.C) - np.r_[d, 0.0]) for c, d in zip(given, s)]
    n = len(e)
    return Registration(fixed, s, np.zeros((2 * n, 2 * n)) if noise_cov is None else noise_cov, centres)


XY = np.array([[0.0, 0.0], [2.0, -1.0], [-2.9, 2.9], [8.0, 7.5]])


def test_the_stated_share_is_the_spread_of_the_centres():
    true_cams = cams(GRID)
    X = np.c_[XY, np.zeros(len(XY))]
    rng = np.random.default_rng(7)
    err, u = [], None
    for _ in range(400):
        e = SIGMA * rng.standard_normal((4, 2))
        reg = _registration(true_cams, e)
        err.append(_seen_by(true_cams, reg.cameras, X)[:, :2] - XY)
        if u is None:
            u = stage_uncertainty(reg, XY, 0.0, SIGMA)
    rms = np.sqrt(np.mean(np.sum(np.square(err), axis=2), axis=0))
    # the centre sees the stage errors' mean alone (sigma sqrt(2 / 4) radial),
    # the corners the board's scale too
    assert rms[0] == pytest.approx(SIGMA * np.sqrt(0.5), rel=0.1)
    assert rms[3] > 1.8 * rms[0]
    np.testing.assert_allclose(u, rms, rtol=0.1)


def test_fiducials_measured_in_the_registered_frame_take_the_mean():
    true_cams = cams(GRID)
    F = np.array([[-3.5, -3.5], [3.5, -3.2], [-3.3, 3.4]])
    X = np.c_[XY, np.zeros(len(XY))]
    FX = np.c_[F, np.zeros(len(F))]
    sf = 0.7e-3                         # the fiducials' own noise per axis (mm)
    rng = np.random.default_rng(8)
    err, u = [], None
    for _ in range(400):
        e = SIGMA * rng.standard_normal((4, 2))
        reg = _registration(true_cams, e)
        got = _seen_by(true_cams, reg.cameras, np.r_[X, FX])[:, :2]
        fid = got[len(X):] + sf * rng.standard_normal(F.shape)
        # the board placed on the fiducials (its frame: the stage's, unrotated)
        origin, deg, _, _ = fit_placement(F, fid)
        t = np.radians(deg)
        R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        err.append(R.T @ (got[:len(X)] - origin).T - XY.T)
        if u is None:
            u = stage_uncertainty(reg, XY, 0.0, SIGMA, fiducials=(F, sf))
    rms = np.sqrt(np.mean(np.sum(np.square(err), axis=1), axis=0))
    np.testing.assert_allclose(u, rms, rtol=0.12)
    # less than without fiducials at the board's middle (the mean cancels)
    assert u[0] < stage_uncertainty(_registration(true_cams, np.zeros((4, 2))), XY, 0.0, SIGMA)[0]


def test_without_a_registration_every_view_keeps_its_error():
    true_cams = cams(GRID)
    n = 4
    reg = Registration(true_cams, np.full((n, 2), np.nan), np.full((2 * n, 2 * n), np.nan),
                       np.array([c.C[:2] for c in true_cams]))
    # the middle is seen by all four: the mean of four independent errors
    u = stage_uncertainty(reg, XY[:1], 0.0, SIGMA)
    assert u[0] == pytest.approx(SIGMA * np.sqrt(2.0 / 4.0))


def test_the_registration_measures_the_stage_and_judges_a_stated_one():
    true_cams = cams(GRID)
    rng = np.random.default_rng(9)
    est, ps = [], []
    for _ in range(2000):
        reg = _registration(true_cams, SIGMA * rng.standard_normal((4, 2)))
        s, dof = stage_repeatability(reg)
        est.append(s * s)
        ps.append(stage_consistency(reg, SIGMA))
    assert dof == 5                      # 8 shifts less the mean (2) and the plane's pattern (1)
    assert np.mean(est) == pytest.approx(SIGMA ** 2, rel=0.05)
    # a true statement: p uniform; a stage stated three times too good: rejected
    assert np.mean(np.array(ps) < 0.05) == pytest.approx(0.05, abs=0.015)
    bad = [stage_consistency(_registration(true_cams, 3 * SIGMA * rng.standard_normal((4, 2))), SIGMA)
           for _ in range(200)]
    assert np.mean(np.array(bad) < 1e-3) > 0.8
    # the image noise's share is not taken for the stage's
    noise = np.eye(8) * (0.3e-3) ** 2
    reg = _registration(true_cams, np.zeros((4, 2)), noise)
    assert stage_repeatability(reg)[0] == 0.0


def test_a_perfect_stage_stated_is_judged_against_the_noise():
    # 0 um stated: shifts of 1 um are far beyond the registration's own noise
    true_cams = cams(GRID)
    noise = np.eye(8) * (0.01e-3) ** 2
    reg = _registration(true_cams, SIGMA * np.random.default_rng(3).standard_normal((4, 2)), noise)
    assert stage_consistency(reg, 0.0) < 1e-6
