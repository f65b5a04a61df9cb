"""The calibration's share of a deposit's uncertainty, against what
normal-case stereo does analytically: with the stage baseline fixed, a
principal distance f (1 + e) reads every depth, so every height, (1 + e)
times, and leaves the lateral positions at the board; a common shift of the
cameras moves nothing relative to the board, and every point by the shift
against the programmed positions."""

import numpy as np
import pytest

from microcal.camera.distortion import Distortion
from microcal.camera.pinhole import PinholeCamera
from microcal.inspect import DepositResult, Thresholds, add_calibration_uncertainty
from microcal.measure.cal_uncertainty import calibration_uncertainty, camera_block

F, Z = 2645.0, 32.0


def cams(offsets=((0, 0), (4.65, 0), (0, 4.65), (4.65, 4.65))):
    R = np.diag([1.0, -1.0, -1.0])       # looking down at the board (world z up)
    c0 = PinholeCamera(fx=F, fy=F, cx=1023.5, cy=1023.5, s=0.0, distortion=Distortion(k=(0.0, 0.0)),
                       R=R, C=np.array([0.0, 0.0, Z]), image_size=(2048, 2048))
    return [c0.with_pose(R, c0.C + np.array([dx, dy, 0.0])) for dx, dy in offsets]


XY = np.array([[2.3, 2.3], [3.0, 1.2], [1.0, 3.5]])
A = np.array([0.165, 0.5, 0.28])
H = np.array([0.108, 0.127, 0.115])


def block(names, std):
    return list(names), np.diag(np.square(std))


def test_principal_distance_scales_heights():
    e = 2e-3
    # f and the camera height along the normal case's weak mode (their ratio held)
    v = np.array([F * e, F * e, Z * e])
    S = np.outer(v, v)
    u_v, u_h = calibration_uncertainty(cams(), (["fx", "fy", "pose0.C2"], S), XY, A, H, 0.0)
    np.testing.assert_allclose(u_h, H * e, rtol=0.02)
    want = e * (3 * A ** 2 + 3 * H ** 2) / (3 * A ** 2 + H ** 2)   # dV/V with a fixed, h (1 + e)
    np.testing.assert_allclose(u_v, want, rtol=0.03)


def test_a_common_shift_moves_nothing():
    u_v, u_h = calibration_uncertainty(cams(), block(["pose0.C0", "pose0.C1", "pose0.C2"], [0.02, 0.02, 0.07]),
                                       XY, A, H, 0.0)
    assert np.all(u_v < 1e-6) and np.all(u_h < 1e-6)


def test_one_view_is_no_measurement():
    u_v, u_h = calibration_uncertainty(cams(((0, 0),)), block(["fx"], [5.0]), XY, A, H, 0.0)
    assert np.all(np.isnan(u_v)) and np.all(np.isnan(u_h))
    # two views, but one deposit outside the second: that one alone is NaN
    xy = np.r_[XY, [[-30.0, 0.0]]]
    u_v, _ = calibration_uncertainty(cams(((0, 0), (4.65, 0))), block(["fx"], [5.0]), xy,
                                     np.r_[A, 0.2], np.r_[H, 0.1], 0.0)
    assert np.all(np.isfinite(u_v[:3])) and np.isnan(u_v[3])


def test_block_takes_the_inspections_parameters_only():
    names = ["fx", "fy", "cx", "cy", "k1", "pose0.r0", "pose0.C2", "pose1.C2", "point0.X"]
    M = np.diag(np.arange(1.0, 10.0))
    got = camera_block({"names": names, "matrix": M.tolist()})
    assert got[0] == names[:7] and np.allclose(np.diag(got[1]), np.arange(1.0, 8.0))
    assert camera_block(None) is None and camera_block({"names": ["pose3.C0"], "matrix": [[1.0]]}) is None


def test_the_share_is_combined_and_the_deposit_judged_again():
    r = DepositResult(id=1, x_mm=0.0, y_mm=0.0, volume_nominal_nl=10.0, diameter_nominal_um=500.0,
                      volume_nl=14.8, volume_pct=148.0, volume_u_pct=0.5, height_max_um=115.0, height_u_um=0.4,
                      method="cap-fit", flags=[])
    th = Thresholds(guard=3.0)
    add_calibration_uncertainty(r, 0.0, 0.0, th)
    assert r.flags == [] and r.volume_u_pct == pytest.approx(0.5)         # 148 + 1.5 < 150
    add_calibration_uncertainty(r, 0.003, 0.3, th)
    assert r.volume_u_cal_pct == pytest.approx(0.444) and r.volume_u_pct == pytest.approx(np.hypot(0.5, 0.444))
    assert r.height_u_um == pytest.approx(np.hypot(0.4, 0.3)) and r.flags == ["excess"]   # 148 + 2.0 > 150


def test_a_common_shift_moves_every_centre_by_itself():
    # the rig moved by (dx, dy) reads every point (dx, dy) away: the radial
    # u of the centre is the shift's, for any principal direction of it
    S = np.array([[4e-4, 1e-4], [1e-4, 1e-4]])
    u_v, u_h, u_c = calibration_uncertainty(cams(), (["pose0.C0", "pose0.C1"], S), XY, A, H, 0.0,
                                            with_centre=True)
    np.testing.assert_allclose(u_c, np.sqrt(np.trace(S)), rtol=1e-6)
    assert np.all(u_v < 1e-6) and np.all(u_h < 1e-6)
    # one view: no centre either
    _, _, u_c = calibration_uncertainty(cams(((0, 0),)), block(["fx"], [5.0]), XY, A, H, 0.0, with_centre=True)
    assert np.all(np.isnan(u_c))


def test_the_centre_share_is_combined():
    r = DepositResult(id=1, x_mm=0.0, y_mm=0.0, volume_nominal_nl=10.0, diameter_nominal_um=500.0,
                      volume_nl=10.0, volume_pct=100.0, volume_u_pct=0.5, height_max_um=115.0, height_u_um=0.4,
                      offset_u_um=1.2, method="cap-fit", flags=[])
    add_calibration_uncertainty(r, 0.001, 0.1, Thresholds(), u_centre_um=1.6)
    assert r.offset_u_cal_um == pytest.approx(1.6) and r.offset_u_um == pytest.approx(2.0)
    # a dense-map figure keeps its (NaN) uncertainties
    d = DepositResult(id=2, x_mm=0.0, y_mm=0.0, volume_nominal_nl=10.0, diameter_nominal_um=500.0)
    add_calibration_uncertainty(d, 0.001, 0.1, Thresholds(), u_centre_um=1.6)
    assert np.isnan(d.offset_u_um) and np.isnan(d.offset_u_cal_um)


def test_a_common_shift_moves_nothing_against_the_fiducials():
    # the board placed on fiducials that the same cameras measure: the rig's
    # shift moves them with the deposits, and the placement takes it
    S = np.array([[4e-4, 1e-4], [1e-4, 1e-4]])
    F = np.array([[0.5, 0.5, 0.03], [4.0, 0.6, 0.03], [0.7, 4.1, 0.03]])
    _, _, u_c = calibration_uncertainty(cams(), (["pose0.C0", "pose0.C1"], S), XY, A, H, 0.0, with_centre=True,
                                        fiducials_mm=F)
    assert np.all(u_c < 1e-3 * np.sqrt(np.trace(S)))
    # a fiducial one view sees cannot be triangulated again: left out, the
    # placement's change from the others
    far = np.r_[F, [[-12.0, -12.0, 0.03]]]
    _, _, u_far = calibration_uncertainty(cams(), (["pose0.C0", "pose0.C1"], S), XY, A, H, 0.0, with_centre=True,
                                          fiducials_mm=far)
    np.testing.assert_allclose(u_far, u_c, atol=1e-9)
