"""Rotations and alignments against independent constructions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microcal import geometry as g
from microcal.errors import DegenerateGeometryError, InputError

angles = st.tuples(*[st.floats(-1.5, 1.5, allow_nan=False)] * 3)


def test_rodrigues_matches_opencv(rng):
    cv2 = pytest.importorskip("cv2")
    for _ in range(50):
        r = rng.normal(size=3) * rng.uniform(0, 3)
        assert np.allclose(g.rodrigues(r), cv2.Rodrigues(r)[0], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.tuples(*[st.floats(-2, 2, allow_nan=False)] * 3))
def test_rodrigues_round_trip(v):
    r = np.array(v)
    if np.linalg.norm(r) > 3.1:
        r *= 3.1 / np.linalg.norm(r)
    R = g.rodrigues(r)
    assert g.is_rotation(R)
    assert np.allclose(g.rodrigues_inverse(R), r, atol=1e-9)


def test_rodrigues_tiny_and_near_pi():
    r = np.array([1e-12, -2e-12, 3e-12])
    assert np.allclose(g.rodrigues_inverse(g.rodrigues(r)), r, rtol=1e-6, atol=0)
    r = np.array([0.0, np.pi - 1e-7, 0.0])
    assert np.allclose(np.abs(g.rodrigues_inverse(g.rodrigues(r))), np.abs(r), atol=1e-6)


@pytest.mark.parametrize("conv", ["xyz", "zyx", "yxz", "xzy", "yzx", "zxy"])
@settings(max_examples=60, deadline=None)
@given(a=angles)
def test_euler_round_trip(conv, a):
    R = g.euler_to_matrix(a, conv)
    assert np.allclose(g.matrix_to_euler(R, conv), a, atol=1e-9)


def test_euler_xyz_is_q_omega_phi_kappa():
    # Q: R(omega, phi, kappa) = Rz(kappa) Ry(phi) Rx(omega), built here by hand
    w, p, k = 0.1, -0.2, 0.3
    Rx = np.array([[1, 0, 0], [0, np.cos(w), -np.sin(w)], [0, np.sin(w), np.cos(w)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(k), -np.sin(k), 0], [np.sin(k), np.cos(k), 0], [0, 0, 1]])
    assert np.allclose(g.euler_to_matrix([w, p, k], "xyz"), Rz @ Ry @ Rx)


def test_bad_convention():
    with pytest.raises(InputError, match="convention"):
        g.euler_to_matrix([0, 0, 0], "xxz")


def test_kabsch_umeyama_recover_truth(rng):
    A = rng.normal(size=(20, 3))
    R = g.rodrigues(rng.normal(size=3))
    t = rng.normal(size=3)
    s, R2, t2 = g.umeyama(A, 1.7 * A @ R.T + t)
    assert s == pytest.approx(1.7, rel=1e-12) and np.allclose(R2, R) and np.allclose(t2, t)
    R3, t3 = g.kabsch(A, A @ R.T + t)
    assert np.allclose(R3, R) and np.allclose(t3, t)
    R4 = g.rotation_between(A, A @ R.T)
    assert np.allclose(R4, R)


def test_alignment_degenerate():
    line = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        g.kabsch(line, line)
    with pytest.raises(DegenerateGeometryError):
        g.rotation_between(line, line)


def test_as_points_messages():
    with pytest.raises(InputError, match=r"X: expected an array of shape \(N, 3\)"):
        g.as_points(np.zeros((4, 2)), 3, "X")
    with pytest.raises(InputError, match="NaN"):
        g.as_points([[np.nan, 0, 0]], 3, "X")
    assert g.as_points([1, 2, 3], 3, "X").shape == (1, 3)


def test_homogeneous():
    x = np.array([[2.0, 4.0]])
    assert np.allclose(g.from_homogeneous(g.to_homogeneous(x) * 3), x)
