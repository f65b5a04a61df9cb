"""Tests of microcal.camera.pinhole: cv2 agreement, Jacobians, RQ round trip, rays, dicts, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microcal.camera import Distortion, PinholeCamera
from microcal.errors import DegenerateGeometryError, InputError
from microcal.geometry import rodrigues

PROP = settings(max_examples=100, deadline=None)
seeds = st.integers(0, 2**32 - 1)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_camera(rng, convention="opencv", skew=True, n_k=4) -> PinholeCamera:
    k = tuple(rng.uniform(-0.3, 0.3, 4) * [1, 1, 0.5, 0.3])[:n_k]
    t = tuple(rng.uniform(-1e-3, 1e-3, 2))
    return PinholeCamera(
        fx=rng.uniform(1500, 6000), fy=rng.uniform(1500, 6000),
        cx=rng.uniform(900, 1150), cy=rng.uniform(900, 1150),
        s=rng.uniform(-5, 5) if skew else 0.0,
        distortion=Distortion(k=k, t=t, convention=convention),
        R=random_rotation(rng), C=rng.uniform(-50, 50, 3),
        image_size=(2048, 2048),
    )


def points_in_view(cam: PinholeCamera, rng, n=40, max_r=0.3) -> np.ndarray:
    """World points in front of the camera whose ideal normalised radius is <= max_r."""
    xy = rng.uniform(-max_r, max_r, (n, 2)) / np.sqrt(2)
    z = rng.uniform(5, 100, n)
    xc = np.c_[xy * z[:, None], z]
    return xc @ cam.R + cam.C           # X = R^T x_cam + C


# ---------------------------------------------------------------------------
# projection against OpenCV and against the formula of docs/api.md
# ---------------------------------------------------------------------------
@PROP
@given(seed=seeds)
def test_opencv_projection_equals_cv2_project_points(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, "opencv", skew=False, n_k=3)   # cv2 ignores skew
    # give both sides the same rotation matrix: cv2 rebuilds R from rvec, and
    # its matrix -> vector -> matrix round trip alone costs up to ~1e-13 near pi
    rvec = rng.normal(size=3)
    cam = cam.with_pose(cv2.Rodrigues(rvec)[0], cam.C)
    X = points_in_view(cam, rng, max_r=0.45)
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cam.t_cam_world, cam.K,
                               np.array(cam.distortion.to_opencv()))
    assert np.abs(ref.reshape(-1, 2) - cam.project(X)).max() <= 1e-9


def test_projection_formula_with_skew():
    rng = np.random.default_rng(11)
    cam = random_camera(rng, "opencv")
    X = points_in_view(cam, rng)
    xc = (X - cam.C) @ cam.R.T
    xn = xc[:, :2] / xc[:, 2:]
    xd = cam.distortion.distort(xn)
    u = cam.fx * xd[:, 0] + cam.s * xd[:, 1] + cam.cx
    v = cam.fy * xd[:, 1] + cam.cy
    np.testing.assert_allclose(cam.project(X), np.c_[u, v], rtol=0, atol=1e-9)
    # P = K R [I | -C] projects the ideal points
    xh = np.c_[X, np.ones(len(X))] @ cam.P.T
    np.testing.assert_allclose(xh[:, :2] / xh[:, 2:], cam.normalised_to_pixel(xn), rtol=0, atol=1e-9)
    np.testing.assert_allclose(cam.t_cam_world, -cam.R @ cam.C)


def test_normal_case_camera_looking_down():
    """docs/conventions.md: R = diag(1, -1, -1) looks down; world +Y is image up."""
    cam = PinholeCamera(fx=2600, fy=2600, cx=1024, cy=1024,
                        R=np.diag([1.0, -1.0, -1.0]), C=[0.0, 0.0, 20.0])
    uv = cam.project([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(uv[0], [1024, 1024])
    np.testing.assert_allclose(uv[1], [1024 + 130, 1024])      # +X right
    np.testing.assert_allclose(uv[2], [1024, 1024 - 130])      # +Y up
    np.testing.assert_allclose(uv[3], [1024, 1024])            # on the axis
    moved = cam.moved(1.0, 0.0)
    np.testing.assert_array_equal(moved.C, [1.0, 0.0, 20.0])
    np.testing.assert_array_equal(moved.R, cam.R)
    np.testing.assert_allclose(moved.project([[1.0, 0.0, 0.0]]), [[1024, 1024]])
    again = cam.with_pose(np.eye(3), [0, 0, -5])
    assert again.fx == cam.fx and np.array_equal(again.C, [0, 0, -5])


# ---------------------------------------------------------------------------
# Jacobians against central finite differences
# ---------------------------------------------------------------------------
def central(f, p, h):
    cols = []
    for i in range(len(p)):
        e = np.zeros(len(p))
        e[i] = h[i] if np.ndim(h) else h
        cols.append((f(p + e) - f(p - e)) / (2 * e[i]))
    return np.stack(cols, axis=-1)


def rel_err(num, ana):
    return np.linalg.norm(num - ana) / np.linalg.norm(ana)


@pytest.mark.parametrize("convention", ["opencv", "undistort"])
@pytest.mark.parametrize("seed", range(6))
def test_project_jacobian_blocks_match_central_differences(convention, seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, convention)
    X = points_in_view(cam, rng)
    uv, J = cam.project_jacobian(X)
    np.testing.assert_allclose(uv, cam.project(X), rtol=0, atol=1e-9)
    assert J["intrinsics"].shape == (len(X), 2, 5)
    assert J["distortion"].shape == (len(X), 2, 6)
    assert J["pose"].shape == (len(X), 2, 6)
    assert J["points"].shape == (len(X), 2, 3)

    p = cam.intrinsics
    num = central(lambda q: cam.with_intrinsics(q).project(X), p, 1e-5 * np.maximum(np.abs(p), 1.0))
    assert rel_err(num, J["intrinsics"]) <= 1e-6

    def with_dist(q):
        return cam.with_distortion(Distortion.from_params(q, convention)).project(X)
    num = central(with_dist, cam.distortion.params, 1e-6)
    assert rel_err(num, J["distortion"]) <= 1e-6

    # pose: left rotation perturbation R' = rodrigues(w) R, and C itself
    num = central(lambda q: cam.with_pose_delta(q[:3], q[3:]).project(X), np.zeros(6), 1e-6)
    assert rel_err(num, J["pose"]) <= 1e-6
    # the same rotation block without with_pose_delta (independent of its SVD clean-up)
    num = central(lambda w: cam.with_pose(rodrigues(w) @ cam.R, cam.C).project(X), np.zeros(3), 1e-6)
    assert rel_err(num, J["pose"][:, :, :3]) <= 1e-6

    num = np.stack([central(lambda q: cam.project(q[None])[0], x, 1e-5) for x in X])
    assert rel_err(num, J["points"]) <= 1e-6
    # moving the centre is moving the points the other way
    np.testing.assert_allclose(J["pose"][:, :, 3:], -J["points"], rtol=0, atol=0)


def test_jacobian_nan_rows_for_points_behind():
    cam = random_camera(np.random.default_rng(3))
    X = points_in_view(cam, np.random.default_rng(4), n=5)
    X[2] = 2 * cam.C - X[2]             # mirrored through the centre: behind the camera
    uv, J = cam.project_jacobian(X, on_fail="nan")
    assert np.isnan(uv[2]).all() and all(np.isnan(b[2]).all() for b in J.values())
    assert np.isfinite(uv[[0, 1, 3, 4]]).all()
    assert all(np.isfinite(b[[0, 1, 3, 4]]).all() for b in J.values())
    assert np.isnan(cam.project(X, on_fail="nan")[2]).all()
    with pytest.raises(InputError, match="X: 1 of 5 point.*behind.*index 2"):
        cam.project(X)


# ---------------------------------------------------------------------------
# P decomposition
# ---------------------------------------------------------------------------
@PROP
@given(seed=seeds, sign=st.sampled_from([1.0, -1.0]), scale=st.floats(1e-3, 1e3))
def test_from_P_round_trip(seed, sign, scale):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng)
    back = PinholeCamera.from_P(sign * scale * cam.P, cam.image_size)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(back.R, cam.R, rtol=0, atol=1e-10)
    np.testing.assert_allclose(back.C, cam.C, rtol=0, atol=1e-8)
    assert np.linalg.det(back.R) == pytest.approx(1.0, abs=1e-12)
    assert back.fx > 0 and back.fy > 0
    assert back.distortion.is_identity


def test_from_P_rejects_singular_and_malformed():
    with pytest.raises(DegenerateGeometryError, match="P"):
        PinholeCamera.from_P(np.zeros((3, 4)), (100, 100))
    with pytest.raises(InputError, match="P"):
        PinholeCamera.from_P(np.zeros((3, 3)), (100, 100))
    with pytest.raises(InputError, match="P"):
        PinholeCamera.from_P(np.full((3, 4), np.nan), (100, 100))


# ---------------------------------------------------------------------------
# back-projection
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("convention", ["opencv", "undistort"])
def test_backprojected_rays_pass_through_the_points(convention):
    rng = np.random.default_rng(21)
    cam = random_camera(rng, convention)
    X = points_in_view(cam, rng, n=100)
    o, d = cam.backproject(cam.project(X))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=0, atol=1e-14)
    v = X - o
    dist = np.linalg.norm(v - (v * d).sum(1, keepdims=True) * d, axis=1)
    assert dist.max() <= 1e-9            # mm, points up to 100 mm away
    assert ((v * d).sum(1) > 0).all()    # rays point into the scene
    np.testing.assert_array_equal(o, np.tile(cam.C, (len(X), 1)))


def test_undistort_points_is_inverse_of_distort_points():
    cam = random_camera(np.random.default_rng(5), "undistort")
    uv = np.random.default_rng(6).uniform(0, 2047, (50, 2))
    np.testing.assert_allclose(cam.distort_points(cam.undistort_points(uv)), uv, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------
# dicts and bad input
# ---------------------------------------------------------------------------
def test_dict_round_trip():
    cam = random_camera(np.random.default_rng(8), "undistort", n_k=2)
    d = json.loads(json.dumps(cam.to_dict()))
    assert d["model"] == "pinhole" and d["version"] == 1
    assert set(d) == {"model", "version", "image_size", "K", "distortion", "R", "C"}
    assert d["distortion"]["convention"] == "undistort" and len(d["distortion"]["k"]) == 2
    back = PinholeCamera.from_dict(d)
    assert back == cam
    # a calibration model keeps its poses in a list
    d2 = {k: v for k, v in d.items() if k not in ("R", "C")}
    d2["poses"] = [{"path": "a.png", "R": np.eye(3).tolist(), "C": [1, 2, 3]}, {"R": d["R"], "C": d["C"]}]
    assert PinholeCamera.from_dict(d2, pose=1) == cam
    assert np.array_equal(PinholeCamera.from_dict(d2, pose=0).C, [1, 2, 3])
    assert np.array_equal(PinholeCamera.from_dict(d2).R, np.eye(3))


def _good() -> dict:
    return PinholeCamera(fx=2600, fy=2600, cx=1024, cy=1024).to_dict()


def _set(path, value):
    d = _good()
    node = d
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


@pytest.mark.parametrize(
    "d, key",
    [
        (_set(("model",), KeyError), "'model'"),
        (_set(("model",), "telecentric"), "model"),
        (_set(("version",), 2), "version"),
        (_set(("version",), KeyError), "'version'"),
        (_set(("image_size",), [0, 10]), "image_size"),
        (_set(("image_size",), "big"), "image_size"),
        (_set(("K",), KeyError), "'K'"),
        (_set(("K",), [[1, 0], [0, 1]]), "K"),
        (_set(("K",), [[2600, 0, 1], [5, 2600, 1], [0, 0, 1]]), "K"),
        (_set(("K",), [[-2600, 0, 1], [0, 2600, 1], [0, 0, 1]]), "K"),
        (_set(("distortion",), KeyError), "'distortion'"),
        (_set(("distortion", "t"), KeyError), r"distortion\.t"),
        (_set(("distortion", "k"), [1, 2, 3, 4, 5, 6]), r"distortion\.k"),
        (_set(("R",), [[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "R"),
        (_set(("R",), [[1, 0, 0], [0, 1, 0]]), "R"),
        (_set(("C",), [0, 0]), "C"),
        (_set(("C",), [0, None, 0]), "C"),
        ([1, 2, 3], "camera model"),
    ],
)
def test_from_dict_names_the_bad_key(d, key):
    with pytest.raises(InputError, match=key):
        PinholeCamera.from_dict(d)


def test_bad_arguments_name_the_argument():
    cam = PinholeCamera(fx=2600, fy=2600, cx=1024, cy=1024, C=[0, 0, -10])
    with pytest.raises(InputError, match="^X:"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(InputError, match="^X:.*NaN"):
        cam.project([[0.0, np.nan, 1.0]])
    with pytest.raises(InputError, match="^uv:"):
        cam.backproject(np.zeros((2, 3)))
    with pytest.raises(InputError, match="on_fail"):
        cam.project([[0, 0, 1]], on_fail="skip")
    with pytest.raises(InputError, match="^fx:"):
        PinholeCamera(fx=-1, fy=2600, cx=0, cy=0)
    with pytest.raises(InputError, match="^cy:"):
        PinholeCamera(fx=1, fy=2600, cx=0, cy=np.inf)
    with pytest.raises(InputError, match="^R:"):
        PinholeCamera(fx=1, fy=1, cx=0, cy=0, R=2 * np.eye(3))
    with pytest.raises(InputError, match="^C:"):
        PinholeCamera(fx=1, fy=1, cx=0, cy=0, C=[1, 2])
    with pytest.raises(InputError, match="^image_size:"):
        PinholeCamera(fx=1, fy=1, cx=0, cy=0, image_size=(10.5, 3))
    with pytest.raises(InputError, match="^distortion:"):
        PinholeCamera(fx=1, fy=1, cx=0, cy=0, distortion=(0.1,))
    with pytest.raises(InputError, match="^dx:"):
        cam.moved(float("nan"), 0)
    # frozen
    with pytest.raises(AttributeError):
        cam.fx = 3.0
    with pytest.raises(ValueError):
        cam.R[0, 0] = 2.0


def test_pickle_keeps_the_camera_frozen():
    import pickle

    cam = random_camera(np.random.default_rng(12), "undistort")
    back = pickle.loads(pickle.dumps(cam))
    assert back == cam and not back.R.flags.writeable and not back.C.flags.writeable


def test_module_docstring_examples_run():
    import doctest

    import microcal.camera.pinhole as mod

    res = doctest.testmod(mod)
    assert res.attempted >= 4 and res.failed == 0


def test_from_dict_pose_index_is_checked():
    d = _good()
    d["poses"] = [{"R": np.eye(3).tolist(), "C": [0, 0, 1]}]
    for bad in (1, -1, "0", 0.5):
        with pytest.raises(InputError, match="poses"):
            PinholeCamera.from_dict(d, pose=bad)
    d["poses"] = [{"R": [[1, 0, 0]], "C": [0, 0, 1]}]
    with pytest.raises(InputError, match=r"poses\[0\]\.R"):
        PinholeCamera.from_dict(d, pose=0)
