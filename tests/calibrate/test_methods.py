"""Seeded synthetic normal-case calibrations (points projected by OpenCV,
an independent implementation) must recover the true camera."""

import numpy as np
import pytest
import cv2

from microcal.calibrate.methods import calibrate, as_correspondences
from microcal.errors import DegenerateGeometryError, InputError
from microcal.targets import stepped_field

TRUE_K = np.array([[2644.6, 0.0, 1031.2], [0.0, 2644.6, 1017.9], [0.0, 0.0, 1.0]])
TRUE_DIST = np.array([-0.3, 0.12, 0.00015, -0.0001, 0.0])  # k1 k2 p1 p2 k3 (opencv)
R_DOWN = np.diag([1.0, -1.0, -1.0])


def make_views(seed=0, noise_px=0.03, dev_um=5.0, tilt_deg=0.3, step_mm=3.0, z_cam=32.5,
               dist=TRUE_DIST, K=TRUE_K, field=None, grid=None):
    """Stepped field with manufacturing deviations seen from a stage grid
    (``grid``: the x and y offsets, default a 3x3 grid of ``step_mm``)."""
    rng = np.random.default_rng(seed)
    t = stepped_field() if field is None else field
    X_nom = t.xyz
    X_true = X_nom + rng.normal(0, dev_um * 1e-3, X_nom.shape)
    tilt = cv2.Rodrigues(np.deg2rad(np.array([tilt_deg, -0.5 * tilt_deg, 0.2])))[0]
    R = tilt @ R_DOWN
    views, poses = [], []
    offsets = (-step_mm, 0.0, step_mm) if grid is None else tuple(grid)
    for sx in offsets:
        for sy in offsets:
            C = np.array([0.3 + sx, -0.2 + sy, z_cam])
            rvec = cv2.Rodrigues(R)[0]
            tvec = -R @ C
            uv, _ = cv2.projectPoints(X_true, rvec, tvec, K, dist)
            uv = uv.reshape(-1, 2)
            depth = (R @ (X_true - C).T)[2]
            ok = (uv[:, 0] > 20) & (uv[:, 0] < 2028) & (uv[:, 1] > 20) & (uv[:, 1] < 2028) & (depth > 0)
            uv = uv[ok] + rng.normal(0, noise_px, (ok.sum(), 2))
            pts = [{"id": int(i), "u": float(u), "v": float(v), "X": float(x), "Y": float(y),
                    "Z": float(z), "kind": str(kd), "diameter_mm": float(d)}
                   for i, (u, v), (x, y, z), kd, d in zip(t.ids[ok], uv, X_nom[ok], t.kind[ok],
                                                          t.diameter[ok])]
            views.append({"path": f"cal_{len(views):02d}.png", "points": pts,
                          "stage_xy_mm": [sx, sy]})
            poses.append((R, C))
    return views, poses, X_true, t


@pytest.fixture(scope="module")
def synth():
    return make_views()


def test_mc_recovers_intrinsics(synth):
    views, poses, _, _ = synth
    res = calibrate(views, "mc", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    K = res.K
    # 5 um field deviations at 32 mm distance: a few px of principal distance
    assert abs(K[0, 0] - TRUE_K[0, 0]) < 10.0
    assert abs(K[0, 2] - TRUE_K[0, 2]) < 5.0
    assert abs(K[1, 2] - TRUE_K[1, 2]) < 5.0
    assert abs(res.k[0] - TRUE_DIST[0]) < 0.01
    # 5 um lateral field deviations are 0.41 px per axis at 12.1 um/px
    assert 0.3 < res.repro_error_px["rms"] < 0.75
    for (R, C), Re, Ce in zip(poses, res.R, res.C):
        assert np.linalg.norm(Ce - C) < 0.1
    assert res.std["fx"] > 0


def test_mc_exact_data_recovers_truth_tightly():
    views, poses, _, t = make_views(seed=1, noise_px=0.0, dev_um=0.0)
    res = calibrate(views, "mc", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    assert res.repro_error_px["rms"] < 1e-6
    np.testing.assert_allclose(res.K, TRUE_K, atol=1e-4)
    np.testing.assert_allclose(res.k, TRUE_DIST[:2], atol=1e-7)
    np.testing.assert_allclose(res.t, TRUE_DIST[2:4], atol=1e-8)
    for (R, C), Re, Ce in zip(poses, res.R, res.C):
        np.testing.assert_allclose(Ce, C, atol=1e-6)
        np.testing.assert_allclose(Re, R, atol=1e-8)


def test_mc_within_three_sigma_without_field_errors():
    views, _, _, _ = make_views(seed=2, noise_px=0.05, dev_um=0.0)
    res = calibrate(views, "mc", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    truth = {"fx": TRUE_K[0, 0], "fy": TRUE_K[1, 1], "cx": TRUE_K[0, 2], "cy": TRUE_K[1, 2]}
    for name, val in truth.items():
        est = res.intrinsics[name]
        assert abs(est - val) < 3 * res.std[name], (name, est, val, res.std[name])
    assert abs(res.bundle.sigma0 - 0.05) < 0.005


def test_mcco_reduces_field_error(synth):
    views, poses, X_true, t = synth
    mc = calibrate(views, "mc", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    co = calibrate(views, "mcco", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    assert co.repro_error_px["rms"] < mc.repro_error_px["rms"]
    assert len(co.history) >= 2
    # corrected field closer to the true (deviated) one than the nominal field
    idx = np.searchsorted(t.ids, co.field_ids)
    err_nom = np.linalg.norm(t.xyz[idx] - X_true[idx], axis=1)
    # align corrected to truth (rigid) before comparing
    from microcal.geometry import kabsch
    R, tt = kabsch(co.field_xyz, X_true[idx])
    err_co = np.linalg.norm(co.field_xyz @ R.T + tt - X_true[idx], axis=1)
    assert np.sqrt(np.mean(err_co**2)) < 0.7 * np.sqrt(np.mean(err_nom**2))


def test_mcco_joint_and_stage(synth):
    views, poses, X_true, t = synth
    j = calibrate(views, "mcco-joint", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    assert j.repro_error_px["rms"] < 0.06
    assert abs(j.K[0, 0] - TRUE_K[0, 0]) < 10
    s = calibrate(views, "mc", lens="k1-k2-t1-t2", image_size=(2048, 2048), use_stage=True)
    # all cameras share one rotation and differ by the stage moves
    np.testing.assert_allclose(s.R[0], s.R[-1], atol=1e-12)
    np.testing.assert_allclose(s.C[-1] - s.C[0], [6.0, 6.0, 0.0], atol=1e-12)
    assert abs(s.K[0, 0] - TRUE_K[0, 0]) < 10


def test_sc_and_dlt(synth):
    views, poses, _, _ = synth
    d = calibrate(views, "dlt", lens="none", image_size=(2048, 2048))
    assert abs(d.K[0, 0] - TRUE_K[0, 0]) / TRUE_K[0, 0] < 0.2
    sc = calibrate(views, "sc", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    assert sc.repro_error_px["rms"] < 0.75
    assert len(sc.R) == len(views)


def test_lens_models_and_errors(synth):
    views, _, _, _ = synth
    r1 = calibrate(views, "mc", lens="k1", image_size=(2048, 2048))
    r2 = calibrate(views, "mc", lens="k1-k2", image_size=(2048, 2048))
    assert r2.repro_error_px["rms"] < r1.repro_error_px["rms"]
    with pytest.raises(InputError, match="lens"):
        calibrate(views, "mc", lens="k9")
    with pytest.raises(InputError, match="method"):
        calibrate(views, "nope")
    flat = [{"path": "flat.png", "points": [dict(p, Z=0.0) for p in views[0]["points"]]}]
    with pytest.raises(DegenerateGeometryError, match="planar"):
        calibrate(flat, "dlt", image_size=(2048, 2048))
    few = [{"path": "few.png", "points": views[0]["points"][:5]}]
    with pytest.raises(DegenerateGeometryError, match="too few"):
        calibrate(few, "dlt", image_size=(2048, 2048))
    line = [{"path": "line.png", "points": [dict(p, X=0.0, Z=0.0) for p in views[0]["points"][:20]]}]
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        calibrate(line, "dlt", image_size=(2048, 2048))
    with pytest.raises(InputError, match="image_size: expected \\(width, height\\)"):
        calibrate(views, "mc", lens="k1")  # no silent default size


def test_mcco_datum_removes_similarity_and_relief_scale():
    from microcal.calibrate.methods import _datum

    rng = np.random.default_rng(7)
    X0 = np.c_[rng.uniform(-10, 10, (100, 2)), rng.choice([0.0, 0.5, 1.0], 100)]
    Xs = X0.copy()
    Xs[:, 2] = 0.5 + (Xs[:, 2] - 0.5) * 1.002  # relief stretched
    R = cv2.Rodrigues(np.array([0.001, -0.002, 0.01]))[0]
    X = 1.0003 * Xs @ R.T + np.array([0.01, -0.02, 0.003])
    np.testing.assert_allclose(_datum(X, X0, "nominal"), X0, atol=1e-6)
    assert np.abs(_datum(X, X0, "similarity") - X0).max() > 1e-4
    np.testing.assert_array_equal(_datum(X, X0, "none"), X)
    with pytest.raises(InputError, match="mcco_datum"):
        _datum(X, X0, "bad")


def test_sc_carries_its_first_images_covariance(synth):
    """SC's camera (image 0's intrinsics and pose, what a normal-case
    measurement uses) carries that image's own calibration covariance."""
    views, _, _, _ = synth
    sc = calibrate(views, "sc", lens="k1-k2", image_size=(2048, 2048))
    own = calibrate(views[:1], "sc", lens="k1-k2", image_size=(2048, 2048), image=0).to_dict()["covariance"]
    cov = sc.to_dict()["covariance"]
    assert cov["names"] == own["names"] and cov["names"][:2] == ["fx", "fy"]
    np.testing.assert_allclose(cov["matrix"], own["matrix"], rtol=1e-9)
    assert np.sqrt(cov["matrix"][0][0]) == pytest.approx(sc.std["fx"], rel=1e-6)
