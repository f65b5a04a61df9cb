"""One contract over every camera model of the camera layer (COLMAP's
models_test habit): the solvers' projection for each lens model of the
registry, the pinhole camera in both distortion conventions, and the
telecentric camera.  Each model must (a) round-trip through its JSON, (b)
have Jacobians equal to central differences of its projection, (c) invert
its projection (undistort / back-project), and (d) equal cv2.projectPoints
where OpenCV has the model."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microcal.camera.distortion import Distortion
from microcal.camera.params import LENS_MODELS, CameraState, ParamLayout, lens_spec
from microcal.camera.pinhole import PinholeCamera
from microcal.camera.projection import project_state
from microcal.camera.rig import CalibrationResult
from microcal.camera.telecentric import TelecentricCamera
from microcal.camera.triangulate import normalise_pixels, undistort_normalised

#: OpenCV's distortion vector (k1, k2, p1, p2, k3) of each lens model it has
_OPENCV = {"none", "k1", "k1-k2", "k1-k3", "opencv", "k1-k2-t1-t2"}


def _state(lens, rng, n_img=2):
    n_k, tang = lens_spec(lens)
    k = np.array([-0.12, 0.03, -0.004, 0.0005][:n_k])
    t = np.array([3e-4, -2e-4]) if tang else np.zeros(2)
    rv = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0])).as_rotvec()
    rvecs = np.array([rv + rng.normal(0, 0.02, 3) for _ in range(n_img)])
    C = np.c_[rng.uniform(-2, 2, (n_img, 2)), np.full(n_img, 15.0)]
    return CameraState(np.array([2600.0, 2601.0, 1023.0, 1030.0, 0.0]), k, t, rvecs, C)


def _points(rng, n=9):
    return np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(0, 1, n)]


@pytest.mark.parametrize("lens", sorted(LENS_MODELS))
def test_solver_projection_contract(lens):
    rng = np.random.default_rng(len(lens))
    st = _state(lens, rng)
    X = _points(rng)
    img = rng.integers(0, 2, len(X))
    uv, J = project_state(st, img, X, jac=True)
    # (a) the registry's layout packs and unpacks the state exactly
    lay = ParamLayout(2, lens)
    st2 = lay.unpack(lay.pack(st))
    assert np.array_equal(project_state(st2, img, X), uv)
    # (b) Jacobians against central differences, over the free parameters
    x0 = lay.pack(st)
    for name in lay.free_names():
        i = lay.index(name)
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        d = (project_state(lay.unpack(xp), img, X) - project_state(lay.unpack(xm), img, X)) / (2 * h)
        col = _column(J, lay, name, img)
        np.testing.assert_allclose(col, d, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(d).max()),
                                   err_msg=f"{lens}: {name}")
    # (c) undistortion inverts the projection's distortion
    R = Rotation.from_rotvec(st.rvecs).as_matrix()
    xc = np.einsum("nij,nj->ni", R[img], X - st.C[img])
    xy = undistort_normalised(normalise_pixels(uv, st.K), st.k, st.t)
    np.testing.assert_allclose(xy, xc[:, :2] / xc[:, 2:], atol=1e-12)
    # (d) cv2.projectPoints where OpenCV has the model
    if lens in _OPENCV:
        k = np.zeros(3)
        k[: st.k.size] = st.k
        dist = np.array([k[0], k[1], st.t[0], st.t[1], k[2]])
        for j in range(2):
            m = img == j
            tvec = -R[j] @ st.C[j]
            ref, _ = cv2.projectPoints(X[m], st.rvecs[j], tvec, st.K, dist)
            np.testing.assert_allclose(uv[m], ref.reshape(-1, 2), atol=1e-9)


def _column(J, lay, name, img):
    """The Jacobian column of one named parameter, from the projection's blocks."""
    if name in ("fx", "fy", "cx", "cy", "s"):
        return J["intrinsics"][:, :, ("fx", "fy", "cx", "cy", "s").index(name)]
    if name[0] in "kt" and name[1:].isdigit():
        slot = int(name[1:]) - 1 if name[0] == "k" else 4 + int(name[1:]) - 1
        return J["distortion"][:, :, slot]
    j, p = name[4:].split(".")  # "pose{j}.r0" / "pose{j}.C1"
    col = J["pose"][:, :, (0 if p[0] == "r" else 3) + int(p[1])]
    return np.where((img == int(j))[:, None], col, 0.0)


@pytest.mark.parametrize("convention", ["opencv", "undistort"])
def test_pinhole_camera_contract(convention):
    rng = np.random.default_rng(5)
    cam = PinholeCamera(fx=2600.0, fy=2601.0, cx=1023.0, cy=1030.0, s=0.3,
                        distortion=Distortion(k=(-0.12, 0.03), t=(3e-4, -2e-4), convention=convention),
                        R=np.diag([1.0, -1.0, -1.0]), C=[0.3, -0.2, 15.0])
    X = _points(rng)
    assert PinholeCamera.from_dict(cam.to_dict()) == cam  # (a)
    uv, J = cam.project_jacobian(X)  # (b)
    h = 1e-6
    for a in range(3):
        Xp, Xm = X.copy(), X.copy()
        Xp[:, a] += h
        Xm[:, a] -= h
        np.testing.assert_allclose(J["points"][:, :, a], (cam.project(Xp) - cam.project(Xm)) / (2 * h),
                                   rtol=1e-6, atol=1e-4)
    o, d = cam.backproject(uv)  # (c) the rays pass through the points
    s = (X - o) @ d.T
    off = X - (o + np.diag(s)[:, None] * d)
    assert np.abs(off).max() < 1e-9
    if convention == "opencv":  # (d); projectPoints ignores the skew
        cam0 = PinholeCamera.from_dict({**cam.to_dict(), "K": [[2600.0, 0, 1023.0], [0, 2601.0, 1030.0],
                                                              [0, 0, 1]]})
        rvec = cv2.Rodrigues(np.asarray(cam0.R))[0]
        ref, _ = cv2.projectPoints(X, rvec, -cam0.R @ cam0.C, cam0.K,
                                   np.array([-0.12, 0.03, 3e-4, -2e-4, 0.0]))
        np.testing.assert_allclose(cam0.project(X), ref.reshape(-1, 2), atol=1e-9)


def test_telecentric_camera_contract():
    rng = np.random.default_rng(7)
    R = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
    cam = TelecentricCamera(0.2865, 0.2873, 0.0006, 12.0, -7.0, R, np.array([0.002, -0.001]))
    X = rng.uniform(-500, 500, (9, 3))
    again = TelecentricCamera.from_dict(cam.to_dict())  # (a)
    assert np.array_equal(again.project(X, 30.0), cam.project(X, 30.0))
    uv = cam.project(X, 30.0)
    # (b) the image Jacobian is the projection's derivative (Q Eq. 4) and the
    # offset its derivative by the focus position (Q Eq. 5)
    h = 1.0
    for a in range(3):
        Xp, Xm = X.copy(), X.copy()
        Xp[:, a] += h
        Xm[:, a] -= h
        np.testing.assert_allclose((cam.project(Xp, 30.0) - cam.project(Xm, 30.0)) / (2 * h),
                                   np.broadcast_to(cam.J[:, a], uv.shape), atol=1e-12)
    np.testing.assert_allclose((cam.project(X, 31.0) - cam.project(X, 29.0)) / 2.0,
                               np.broadcast_to(cam.offset, uv.shape), atol=1e-12)
    # (c) the orthographic projection inverts given the depth along the optical axis
    xy = np.linalg.solve(cam.K, (uv - [cam.u0, cam.v0] - 30.0 * cam.offset).T).T
    back = np.c_[xy, X @ R[2]] @ R
    np.testing.assert_allclose(back, X, atol=1e-9)
    # (d) OpenCV has no telecentric model


def test_the_rig_value_projects_as_its_pinhole_cameras():
    rng = np.random.default_rng(9)
    st = _state("k1-k2-t1-t2", rng)
    cal = CalibrationResult("mc", "k1-k2-t1-t2", (2048, 2048), st.K, tuple(st.k), tuple(st.t),
                            [st.R(j) for j in range(2)], [st.C[j] for j in range(2)], ["a", "b"],
                            {"mean": 0.0, "rms": 0.0}, [0.0, 0.0])
    X = _points(rng)
    for j in range(2):
        uv = project_state(cal.state(), np.full(len(X), j), X)
        np.testing.assert_allclose(cal.camera(j).project(X), uv, atol=1e-9)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cal.K = np.eye(3)  # built once, frozen


@pytest.mark.parametrize("convention", ["opencv", "undistort"])
def test_the_distortion_kernel_and_its_jacobians(convention):
    """The one kernel (brown_polynomial, behind Distortion): its Jacobians by
    xy and by the coefficients against central differences, in both
    directions of both conventions, and the round trip."""
    rng = np.random.default_rng(11)
    d = Distortion(k=(-0.12, 0.03, -0.004, 0.0005), t=(3e-4, -2e-4), convention=convention)
    xy = rng.uniform(-0.35, 0.35, (20, 2))
    for fwd, jac, inv in ((d.distort, d.distort_jacobian, d.undistort),
                          (d.undistort, d.undistort_jacobian, d.distort)):
        out, j_xy, j_p = jac(xy)
        np.testing.assert_allclose(out, fwd(xy), atol=1e-15)
        np.testing.assert_allclose(inv(out), xy, atol=1e-13)
        h = 1e-6
        for a in range(2):
            e = np.zeros(2)
            e[a] = h
            np.testing.assert_allclose(j_xy[:, :, a], (fwd(xy + e) - fwd(xy - e)) / (2 * h), atol=1e-8)
        for i in range(6):
            pp, pm = d.params.copy(), d.params.copy()
            pp[i] += h
            pm[i] -= h
            dp = Distortion.from_params(pp, convention)
            dm = Distortion.from_params(pm, convention)
            f = (lambda m: m.distort) if fwd == d.distort else (lambda m: m.undistort)
            np.testing.assert_allclose(j_p[:, :, i], (f(dp)(xy) - f(dm)(xy)) / (2 * h), atol=1e-8)


def test_every_user_of_the_distortion_sees_the_same_numbers():
    """Projection (solver and pinhole), the solver's undistortion and the
    report's distortion grid all give what Distortion gives."""
    from microcal.camera.triangulate import distort_normalised, pixels_from_normalised
    from microcal.report.html import distortion_grid

    rng = np.random.default_rng(13)
    st = _state("k1-k4-t1-t2", rng, n_img=1)
    dist = Distortion(k=tuple(st.k), t=tuple(st.t), convention="opencv")
    X = _points(rng, 30)
    img = np.zeros(len(X), int)
    R = st.R(0)
    xc = (X - st.C[0]) @ R.T
    xn = xc[:, :2] / xc[:, 2:]
    uv = pixels_from_normalised(dist.distort(xn), st.K)
    np.testing.assert_allclose(project_state(st, img, X), uv, atol=1e-9)
    cam = PinholeCamera(*st.intrinsics, distortion=dist, R=R, C=st.C[0])
    np.testing.assert_allclose(cam.project(X), uv, atol=1e-9)
    np.testing.assert_allclose(distort_normalised(xn, st.k, st.t), dist.distort(xn), atol=1e-15)
    np.testing.assert_allclose(undistort_normalised(normalise_pixels(uv, st.K), st.k, st.t), xn, atol=1e-12)
    grid, disp, _ = distortion_grid({"K": st.K.tolist(), "image_size": [2048, 2048],
                                     "distortion": dist.to_dict()}, n=7)
    np.testing.assert_allclose(grid + disp, cam.distort_points(grid), atol=1e-9)
