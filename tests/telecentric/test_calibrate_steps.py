"""Each calibration step against an independent truth: DOF fit, autofocus, offset matrix, two-ball vector, rotation, Jacobians, measurement."""

import warnings

import numpy as np
import pytest

from microcal.calibrate.telecentric import (
    TwoBallWarning,
    active_motion_jacobian,
    autofocus,
    dof_from_sweep,
    image_jacobians,
    offset_matrix,
    rotation_between_cameras,
    two_ball_vector,
)
from microcal.errors import CalibrationError, DegenerateGeometryError
from microcal.geometry import euler_to_matrix
from microcal.measure.telecentric import angle_deg, measure_vector, vector_errors
from microcal.simulate import telecentric as tsim


@pytest.mark.parametrize("ap", ["1", "2", "3"])
def test_dof_fit_on_model_curve(ap):
    a = tsim.APERTURES[ap]
    l0 = 37.3
    l = np.arange(-1000, 1001, 50.0) + 12.0
    e = 4 * a.sigma_px(l - l0)
    r = dof_from_sweep(l, e, 11.6)
    assert r.dof_fit_um == pytest.approx(a.true_dof_um(), abs=0.5)
    assert r.best_focus_um == pytest.approx(l0, abs=0.1)
    assert abs(r.dof_um - a.true_dof_um()) <= 50.0  # Q's count of positions, one step


def test_autofocus_with_simulated_stage():
    cam = tsim.default_cameras()[1]
    X = np.array([0.0, 0.0, 230.0])
    c = cam.project(X)
    roi = (int(c[0] - 180), int(c[1] - 180), 360, 360)
    grab = tsim.make_move_and_grab(cam, [(X, 400.0)], tsim.APERTURES["1"], seed=3, roi=roi)
    res = autofocus(grab, start_um=0.0, range_um=1200.0, coarse_step_um=200.0, fine_step_um=12.5)
    assert res.best_focus_um == pytest.approx(cam.focus_for(X), abs=5.0)
    assert res.n_images < 30  # coarse-to-fine, not a fine scan of 1200 um
    assert grab.calls == res.n_images


def test_offset_matrix_recovers_slope_and_rms():
    rng = np.random.default_rng(0)
    l = np.arange(-400, 401, 50.0)
    d = np.array([0.000860294, -0.00359510])
    U = np.outer(l, d) + [1200.0, 1000.0] + 0.02 * rng.standard_normal((len(l), 2))
    r = offset_matrix(l, U)
    assert np.allclose(r.offset, d, atol=3 * 0.02 / np.sqrt(np.sum((l - l.mean()) ** 2)))
    assert np.allclose(r.rms_px, 0.02, rtol=0.5)
    with pytest.raises(DegenerateGeometryError):
        offset_matrix([5.0, 5.0], [[0, 0], [1, 1]])


def test_two_ball_vector_sign_offset_and_warning():
    cam = tsim.default_cameras()[1]
    A = np.array([100.0, -200.0, -900.0])
    B = np.array([-1500.0, 1200.0, 1500.0])
    L = np.linalg.norm(B - A)
    lA, lB = cam.focus_for(A), cam.focus_for(B)
    pA, pB = cam.project(A, lA), cam.project(B, lB)
    v, msg = two_ball_vector(pA, pB, lA, lB, cam.K, cam.offset, L, dof_um=950.0)
    assert np.allclose(v, B - A, atol=1e-6) and msg is None
    v2, _ = two_ball_vector(pB, pA, lB, lA, cam.K, cam.offset, L)
    assert np.allclose(v2, A - B, atol=1e-6)
    # without the offset correction the vector is wrong by offset * (lB - lA) in the image
    v3, _ = two_ball_vector(pA, pB, lA, lB, cam.K, np.zeros(2), L)
    assert np.linalg.norm(v3[:2] - (B - A)[:2]) > 1.0
    # shallow vector: warning that the sign is unsure
    B2 = A + np.array([2000.0, 1000.0, 300.0])
    with pytest.warns(TwoBallWarning, match="below the DOF"):
        two_ball_vector(pA, cam.project(B2, cam.focus_for(B2)), lA, cam.focus_for(B2), cam.K, cam.offset, np.linalg.norm(B2 - A), dof_um=950.0)
    with pytest.raises(CalibrationError, match="exceeds L_b"):
        two_ball_vector(pA, pB, lA, lB, cam.K, cam.offset, 0.5 * L)


def test_q_residual_is_blind_to_length_mismatch():
    """Q Eq. 22 vanishes off the true rotation when |dP| != L_b: why the vector residual is the default."""
    R = euler_to_matrix(np.radians([91.0107, -0.167998, -90.6705]))
    L = 3950.0
    a = L * np.eye(3)
    b = 1.001 * a @ R.T
    res = rotation_between_cameras(a, b, L)
    assert np.allclose(res.R, R, atol=1e-9)  # vector residual: exact


def test_rotation_recovers_q_rotation_with_noise():
    rng = np.random.default_rng(2)
    R = euler_to_matrix(np.radians([91.0107, -0.167998, -90.6705]))
    L = 3950.0
    d = rng.standard_normal((8, 3))
    a = L * d / np.linalg.norm(d, axis=1, keepdims=True)
    b = a @ R.T + 0.5 * rng.standard_normal(a.shape)
    # the two-ball construction (Q Eq. 19) makes every vector exactly L_b long
    b = L * b / np.linalg.norm(b, axis=1, keepdims=True)
    res = rotation_between_cameras(a, b, L)
    dR = res.R @ R.T
    err = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    assert err < 4 * res.angle_std_deg + 1e-6  # the stated uncertainty covers the error
    assert err < 0.02
    assert np.allclose(res.euler_deg, [91.0107, -0.167998, -90.6705], atol=0.03)
    assert res.E < 1e-7
    e_q = np.degrees(np.arccos(np.clip((np.trace(res.R_q @ R.T) - 1) / 2, -1, 1)))
    assert e_q < 0.05  # Q's LM from the Kabsch start
    with pytest.raises(DegenerateGeometryError):
        rotation_between_cameras(a[:2], b[:2], L)
    with pytest.raises(DegenerateGeometryError, match="coplanar"):
        flat = a.copy()
        flat[:, 2] = 0
        rotation_between_cameras(flat, flat, L)


def test_jacobians_and_measurement_exact():
    cams = tsim.default_cameras()
    J1, J2 = image_jacobians(cams[1].K, cams[2].K, cams[2].R)
    assert np.allclose(J1, cams[1].J) and np.allclose(J2, cams[2].J)
    P = np.array([[0, 0, 0], [-387, -1013, -1125.0], [-480, -2222, -1032.0]])
    l = np.array([[0.0, 0.0], [cams[1].focus_for(P[1]), cams[2].focus_for(P[1])], [cams[1].focus_for(P[2]), cams[2].focus_for(P[2])]])
    for i in (1, 2):
        dps = [cams[c].project(P[i], l[i, c - 1]) - cams[c].project(P[i - 1], l[i - 1, c - 1]) for c in (1, 2)]
        v = measure_vector([J1, J2], dps, [cams[1].offset, cams[2].offset], l[i] - l[i - 1])
        assert np.allclose(v, P[i] - P[i - 1], atol=1e-9)
    el, ep = vector_errors(P[1:] * 1.001, P[1:])
    assert np.allclose(el, 0.001 * np.linalg.norm(P[1:], axis=1)) and np.isnan(ep[0]) and abs(ep[1]) < 1e-9
    assert angle_deg([1, 0, 0], [0, 1, 0]) == pytest.approx(90.0)


def test_active_motion_jacobian_exact_and_degenerate():
    cam = tsim.default_cameras()[2]
    R_wm = euler_to_matrix(np.radians([0.8, -0.5, 1.2]))
    M = 700.0 * np.array([[0, 0, 0]] + [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    P = cam.project(M @ R_wm.T)
    J, rms = active_motion_jacobian(M, P)
    assert np.allclose(J, cam.J @ R_wm, atol=1e-12) and rms < 1e-9
    with pytest.raises(DegenerateGeometryError):
        Mf = M.copy()
        Mf[:, 2] = 0
        active_motion_jacobian(Mf, P)


def test_system_round_trip_and_bad_input():
    from microcal.calibrate.telecentric import TelecentricSystem
    from microcal.errors import InputError

    cams = tsim.default_cameras()
    J1, J2 = image_jacobians(cams[1].K, cams[2].K, cams[2].R)
    s = TelecentricSystem(cams, cams[2].R, {"J1": J1, "J2": J2}, {"a": 1}, {"J1": J1 * 1.01, "J2": J2})
    d = s.to_dict()
    assert d["model"] == "telecentric-system" and d["cameras"]["2"]["model"] == "telecentric"
    s2 = TelecentricSystem.from_dict(d)
    assert np.allclose(s2.R_c2_c1, cams[2].R) and np.allclose(s2.J_stack("active")[0], J1 * 1.01)
    assert np.allclose(s2.cameras[1].offset, cams[1].offset)
    with pytest.raises(InputError, match="telecentric-system"):
        TelecentricSystem.from_dict({"model": "pinhole"})
    with pytest.raises(InputError):
        dof_from_sweep([0, 1], [1, 2, 3])
    with pytest.raises(DegenerateGeometryError, match="rank"):
        measure_vector([J1], [np.zeros(2)])
