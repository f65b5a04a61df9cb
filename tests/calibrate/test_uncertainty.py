"""The reported standard deviations mean what they say.

Ten seeded synthetic normal-case calibrations (points projected by OpenCV,
an independent implementation; 5 um field deviations, 0.03 px image noise):
every intrinsic of mc, mcco and mcco-joint lies within three of its reported
standard deviations of the truth, and the spread of (estimate - truth) / std
over the seeds is close to 1 (too small would mean the std is inflated, too
large that it understates the uncertainty)."""

import numpy as np
import pytest

from microcal.calibrate.methods import calibrate

from .test_methods import TRUE_K, make_views

TRUTH = {"fx": TRUE_K[0, 0], "fy": TRUE_K[1, 1], "cx": TRUE_K[0, 2], "cy": TRUE_K[1, 2]}
SEEDS = range(10)


@pytest.fixture(scope="module")
def seeded_views():
    return [make_views(seed=s, noise_px=0.03, dev_um=5.0)[0] for s in SEEDS]


_CACHE: dict = {}


def _z(views_list, method, **kw):
    key = (method, tuple(sorted(kw.items())))
    if key in _CACHE:
        return _CACHE[key]
    z, err = [], []
    for views in views_list:
        r = calibrate(views, method, lens="k1-k2-t1-t2", image_size=(2048, 2048), **kw)
        z.append([(r.intrinsics[n] - v) / r.std[n] for n, v in TRUTH.items()])
        err.append([r.intrinsics[n] - v for n, v in TRUTH.items()])
    _CACHE[key] = (np.array(z), np.array(err))
    return _CACHE[key]


@pytest.mark.parametrize("method", ["mc", "mcco", "mcco-joint"])
def test_intrinsics_within_three_sd_and_std_calibrated(seeded_views, method):
    z, _ = _z(seeded_views, method)
    assert np.all(np.abs(z) <= 3.0), (method, np.round(z, 2))
    rms = np.sqrt((z**2).mean(axis=0))
    # measured: mc 1.17 1.17 1.18 0.89; mcco 1.16 1.16 0.87 0.73; joint 1.18 1.18 0.66 1.27
    assert np.all((rms > 0.5) & (rms < 1.6)), (method, np.round(rms, 2))


def test_independent_residual_covariance_understates_field_errors(seeded_views):
    """Without the field tolerance the covariance takes the residuals as
    independent; the field deviations are shared by all images, so the
    errors are ~3 std: the reason mc counts them (field_sd_um)."""
    z, _ = _z(seeded_views, "mc", field_sd_um=0.0)
    assert np.sqrt((z[:, :2] ** 2).mean()) > 2.0


def test_joint_adjustment_beats_the_loop_on_the_principal_distance(seeded_views):
    """mcco-joint (ML with the field prior) against H's loop: the loop keeps
    MC's principal-distance error (flat mode of the normal case); the joint
    adjustment does not."""
    _, e_co = _z(seeded_views, "mcco")
    _, e_j = _z(seeded_views, "mcco-joint")
    rms_co = np.sqrt((e_co[:, 0] ** 2).mean())
    rms_j = np.sqrt((e_j[:, 0] ** 2).mean())
    assert rms_j < 0.6 * rms_co, (rms_j, rms_co)  # measured 2.67 vs 7.64 px
