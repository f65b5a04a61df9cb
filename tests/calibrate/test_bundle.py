"""Analytic Jacobian blocks against central differences, the packing layer
round trip and freezing, and the DLT decomposition."""

import numpy as np
import pytest
import cv2

from microcal.calibrate.bundle import Observations, project_state, solve_bundle
from microcal.calibrate.dlt import decompose_projection, dlt, homography
from microcal.calibrate.params import CameraState, ParamLayout
from microcal.errors import DegenerateGeometryError, InputError


def _state(rng, n_img=2):
    return CameraState(
        np.array([5800.0, 5790.0, 1020.0, 1030.0, 1.5]),
        np.array([-0.2, 0.1, 0.05, -0.02]), np.array([1e-3, -2e-3]),
        rng.normal(0, 0.05, (n_img, 3)) + np.array([np.pi, 0, 0]),
        np.array([[0, 0, 14.5], [1, 2, 14.5]])[:n_img] + 0.0,
    )


def _close(a, b, conic):
    if conic:
        # the second-order distortion term's pose/point dependence is left
        # out of the Jacobian: within 0.2 % of the block's scale
        assert np.abs(a - b).max() < 2e-3 * np.abs(b).max() + 1e-6
    else:
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("conic", [False, True])
def test_jacobian_matches_central_differences(conic):
    rng = np.random.default_rng(0)
    st = _state(rng)
    n = 7
    img = rng.integers(0, 2, n)
    X = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(0, 1, n)]
    rho = np.full(n, 0.4) if conic else None
    uv, J = project_state(st, img, X, rho, jac=True)
    eps = 1e-6

    def num(mod):
        a, b = st.copy(), st.copy()
        Xa, Xb = X.copy(), X.copy()
        mod(a, Xa, eps)
        mod(b, Xb, -eps)
        return (project_state(a, img, Xa, rho) - project_state(b, img, Xb, rho)) / (2 * eps)

    for i in range(5):
        def m(s, X_, e, i=i):
            s.intrinsics[i] += e
        np.testing.assert_allclose(J["intrinsics"][:, :, i], num(m), rtol=1e-6, atol=1e-6)
    for i in range(6):
        def m(s, X_, e, i=i):
            if i < 4:
                s.k[i] += e
            else:
                s.t[i - 4] += e
        np.testing.assert_allclose(J["distortion"][:, :, i], num(m), rtol=1e-5, atol=1e-4)
    for i in range(6):
        def m(s, X_, e, i=i):
            if i < 3:
                s.rvecs[:, i] += e
            else:
                s.C[:, i - 3] += e
        # (conic: the second-order distortion term's pose dependence is left out)
        _close(J["pose"][:, :, i], num(m), conic)
    for i in range(3):
        def m(s, X_, e, i=i):
            X_[:, i] += e
        _close(J["points"][:, :, i], num(m), conic)


def test_projection_matches_opencv():
    rng = np.random.default_rng(1)
    st = _state(rng, 1)
    st.k = st.k[:3]
    st.intrinsics[4] = 0.0  # OpenCV's projectPoints has no skew
    X = np.c_[rng.uniform(-2, 2, (20, 2)), rng.uniform(0, 1, 20)]
    uv = project_state(st, np.zeros(20, int), X)
    R = st.R(0)
    d = np.r_[st.k[:2], st.t, st.k[2]]
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], -R @ st.C[0], st.K, d)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-7)


def test_layout_pack_unpack_freeze():
    rng = np.random.default_rng(2)
    st = _state(rng)
    lay = ParamLayout(2, "k1-k4-t1-t2")
    x = lay.pack(st)
    back = lay.unpack(x)
    np.testing.assert_array_equal(back.intrinsics, st.intrinsics)
    np.testing.assert_array_equal(back.k, st.k)
    np.testing.assert_array_equal(back.C, st.C)
    assert lay.size == 5 + 6 + 12
    assert lay.names[lay.index("k3")] == "k3"
    assert x[lay.index("cy")] == st.intrinsics[3]
    f = lay.freeze("s", "distortion")
    assert f.free_mask().sum() == lay.size - 1 - 6
    assert "s" not in f.free_names() and "k1" not in f.free_names()
    with pytest.raises(InputError, match="frozen"):
        ParamLayout(2, "k1", frozen=("nope",))
    stg = ParamLayout(2, "k1", stage_xy_mm=[[0, 0], [1.0, 2.0]])
    s2 = stg.unpack(stg.pack(st))
    np.testing.assert_allclose(s2.C[1] - s2.C[0], [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(s2.rvecs[0], s2.rvecs[1])


def test_solver_status_on_iteration_limit():
    rng = np.random.default_rng(3)
    st = _state(rng, 1)
    st.k = st.k[:2]
    st.t = np.zeros(2)
    X = np.c_[rng.uniform(-2, 2, (40, 2)), rng.uniform(0, 1, 40)]
    uv = project_state(st, np.zeros(40, int), X)
    lay = ParamLayout(1, "k1-k2", frozen=("s",))
    st0 = st.copy()
    st0.k = np.zeros(2)
    st0.intrinsics[0] *= 1.05
    obs = Observations(np.zeros(40, int), np.arange(40), uv + rng.normal(0, 0.01, uv.shape), X)
    res = solve_bundle(lay, lay.pack(st0), obs, max_nfev=2)
    assert res.status == 0 and not res.success
    assert res.log and res.log[0]["cost"] > res.log[-1]["cost"]
    for solver in ("lm", "trf"):
        full = solve_bundle(lay, lay.pack(st0), obs, solver=solver)
        assert full.success
        assert abs(full.sigma0 - 0.01) < 0.004


def test_dlt_recovers_projection_and_decomposition():
    rng = np.random.default_rng(4)
    K = np.array([[2600.0, 0, 1000], [0, 2610, 1030], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0] @ np.diag([1.0, -1, -1])
    C = np.array([0.5, -0.3, 30.0])
    X = np.c_[rng.uniform(-10, 10, (60, 2)), rng.choice([0, 0.5, 1.0], 60)]
    x = (K @ R @ (X - C).T).T
    uv = x[:, :2] / x[:, 2:]
    Kd, Rd, Cd = decompose_projection(dlt(uv, X))
    np.testing.assert_allclose(Kd, K, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(Rd, R, atol=1e-9)
    np.testing.assert_allclose(Cd, C, atol=1e-8)
    H = homography(X[:, :2], uv[:, :2])
    assert H.shape == (3, 3)
    with pytest.raises(DegenerateGeometryError, match="planar"):
        dlt(uv, np.c_[X[:, :2], np.zeros(60)])
