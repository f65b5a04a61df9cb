"""Telecentric camera model, Q Eq. 16 intrinsics from conics, conic fits (analytic truths)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microcal.calibrate.telecentric import intrinsics_from_conic
from microcal.detect.ball import conic_centre, fit_conic
from microcal.camera.telecentric import TelecentricCamera
from microcal.errors import CalibrationError, InputError
from microcal.geometry import euler_to_matrix


def _conic_of_ball(cam, centre_um, r_um):
    """Analytic conic of a ball's outline: |K^-1 (p - c)| = r."""
    c = cam.project(np.asarray(centre_um, float))
    Ki = np.linalg.inv(cam.K)
    Q = Ki.T @ Ki  # (p - c)^T Q (p - c) = r^2
    A, B, C = Q[0, 0], 2 * Q[0, 1], Q[1, 1]
    D = -2 * (Q[0, 0] * c[0] + Q[0, 1] * c[1])
    E = -2 * (Q[0, 1] * c[0] + Q[1, 1] * c[1])
    F = c @ Q @ c - r_um**2
    return np.array([A, B, C, D, E, F]) / A, c


def test_project_offset_and_jacobian():
    R = euler_to_matrix(np.radians([91.0, -0.17, -90.7]))
    cam = TelecentricCamera(0.2865, 0.2873, 0.00058, 1200.0, 1000.0, R, [0.00086, -0.0036])
    X = np.array([[100.0, -50.0, 30.0], [0.0, 0.0, 0.0]])
    p0 = cam.project(X)
    p1 = cam.project(X, focus_um=250.0)
    assert np.allclose(p1 - p0, 250.0 * cam.offset)
    # Q Eq. 4: image vector = J dP, independent of depth (telecentric)
    dP = X[0] - X[1]
    assert np.allclose(p0[0] - p0[1], cam.J @ dP, atol=1e-12)
    assert np.allclose(cam.project(X + 1000.0 * R[2]), p0)  # along the optical axis: no image motion
    # the focus axis is consistent with the offset: moving the camera by l tau shifts a point by offset * l
    tau = cam.focus_axis
    assert np.allclose(-cam.K @ tau[:2], cam.offset)
    assert abs(np.linalg.norm(tau) - 1) < 1e-12


def test_to_from_dict_round_trip():
    cam = TelecentricCamera(0.28, 0.29, 1e-4, 10.0, 20.0, euler_to_matrix([0.1, 0.2, 0.3]), [1e-3, -2e-3])
    d = cam.to_dict()
    assert d["model"] == "telecentric" and d["version"] == 1
    for k in ("alpha", "beta", "gamma", "u0", "v0", "R", "offset"):
        assert k in d
    cam2 = TelecentricCamera.from_dict(d)
    assert np.allclose(cam2.R, cam.R) and np.allclose(cam2.offset, cam.offset) and cam2.gamma == cam.gamma
    with pytest.raises(InputError, match="model"):
        TelecentricCamera.from_dict({"model": "pinhole"})


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(0.1, 2.0),
    ratio=st.floats(0.9, 1.1),
    g=st.floats(-0.01, 0.01),
    r=st.floats(100.0, 5000.0),
    cx=st.floats(-500, 500),
    cy=st.floats(-500, 500),
)
def test_intrinsics_from_analytic_conic(a, ratio, g, r, cx, cy):
    cam = TelecentricCamera(a, a * ratio, g * a, 1000.0, 900.0)
    conic, _ = _conic_of_ball(cam, [cx, cy, 0.0], r)
    al, be, ga = intrinsics_from_conic(conic, r)
    assert al == pytest.approx(cam.alpha, rel=1e-9)
    assert be == pytest.approx(cam.beta, rel=1e-9)
    assert ga == pytest.approx(cam.gamma, abs=1e-9 * a)


def test_q_paper_conic_reproduces_q_intrinsics():
    # Q Sec. IV.D, camera 1: the printed conic and alpha1 = 0.286505 -> ball radius; beta and gamma follow
    conic = [1.0, -0.004061, 0.994663, -2599.151075, -1955.627501, 1827875.874307]
    a1, b1, g1 = intrinsics_from_conic(conic, 1.0)
    r = a1 / 0.286505  # the radius the paper's alpha implies
    a, b, g = intrinsics_from_conic(conic, r)
    assert a == pytest.approx(0.286505, rel=1e-9)
    assert b == pytest.approx(0.287274, rel=2e-5)
    assert g == pytest.approx(0.000583377, rel=2e-3)


@pytest.mark.parametrize("conic", [[1, 3, 1, 0, 0, -1], [1, 2, 1, 0, 0, -1], [1, 0, -1, 0, 0, -1]])
def test_not_an_ellipse_raises(conic):
    with pytest.raises(CalibrationError, match="not an ellipse"):
        intrinsics_from_conic(conic, 1.0, name="img_07.png")
    with pytest.raises(CalibrationError, match="img_07.png"):
        intrinsics_from_conic(conic, 1.0, name="img_07.png")


def test_imaginary_ellipse_raises():
    with pytest.raises(CalibrationError, match="imaginary"):
        intrinsics_from_conic([1, 0, 1, 0, 0, 5], 1.0)


@pytest.mark.parametrize("method", ["normalised", "fitzgibbon", "sampson"])
def test_fit_conic_recovers_ellipse(method):
    rng = np.random.default_rng(3)
    cam = TelecentricCamera(0.2865, 0.2873, 0.00058, 1227.5, 1028.5)
    conic, c = _conic_of_ball(cam, [40.0, -20.0, 0.0], 3175.0)
    t = rng.uniform(0, 2 * np.pi, 3000)
    q = 3175.0 * np.stack([np.cos(t), np.sin(t)], axis=1)
    uv = q @ cam.K.T + c + 0.05 * rng.standard_normal((3000, 2))
    fit = fit_conic(uv, method)
    assert np.allclose(conic_centre(fit.conic), c, atol=3e-3)
    a, b, g = intrinsics_from_conic(fit.conic, 3175.0)
    assert abs(a / cam.alpha - 1) < 2e-5 and abs(b / cam.beta - 1) < 2e-5 and abs(g - cam.gamma) < 2e-6
    assert fit.rms_px == pytest.approx(0.05, rel=0.15)
