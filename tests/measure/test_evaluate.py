"""Reconstruction error of an independent planar field (H Sec. 2.6) on
synthetic data projected by OpenCV: exact cameras give zero error; the
figures follow their definitions; the prediction matches the measured
scatter; triangulation inverts the projection."""

import numpy as np
import pytest
import cv2

from microcal.calibrate.methods import CalibrationResult, calibrate
from microcal.measure.evaluate import evaluate_reconstruction, recon_statistics
from microcal.measure.triangulate import triangulate, undistort_normalised, distort_normalised
from microcal.targets import glass_field, stepped_field

K = np.array([[2644.6, 0.0, 1031.2], [0.0, 2644.6, 1017.9], [0.0, 0.0, 1.0]])
DIST = np.array([-0.3, 0.12, 0.00015, -0.0001, 0.0])
R_DOWN = np.diag([1.0, -1.0, -1.0])


def _views(target_xyz, ids, R, centres, rng, noise, stage, prefix):
    out = []
    for C, s in zip(centres, stage):
        uv, _ = cv2.projectPoints(target_xyz, cv2.Rodrigues(R)[0], -R @ C, K, DIST)
        uv = uv.reshape(-1, 2)
        ok = np.all((uv > 20) & (uv < 2028), 1)
        uv = uv[ok] + rng.normal(0, noise, (ok.sum(), 2))
        out.append({"path": f"{prefix}{len(out)}.png", "stage_xy_mm": list(s),
                    "points": [{"id": int(i), "u": u, "v": v, "X": x, "Y": y, "Z": z}
                               for i, (u, v), (x, y, z) in zip(ids[ok], uv, target_xyz[ok])]})
    return out


def scene(seed=0, noise=0.03, dev_um=5.0):
    rng = np.random.default_rng(seed)
    sf = stepped_field()
    X_true = sf.xyz + rng.normal(0, dev_um * 1e-3, sf.xyz.shape)
    R = cv2.Rodrigues(np.deg2rad([0.3, -0.15, 0.2]))[0] @ R_DOWN
    stage = [(sx, sy) for sx in (-3.0, 0.0, 3.0) for sy in (-3.0, 0.0, 3.0)]
    centres = [np.array([0.3 + sx, -0.2 + sy, 32.5]) for sx, sy in stage]
    cal = _views(X_true, sf.ids, R, centres, rng, noise, stage, "cal")
    for v in cal:  # the calibration knows only the nominal field
        nom = dict(zip(sf.ids.tolist(), sf.xyz.tolist()))
        for p in v["points"]:
            p["X"], p["Y"], p["Z"] = nom[p["id"]]
    gf = glass_field()
    # glass field placed 0.4 mm high, slightly rotated and shifted in the world
    Rg = cv2.Rodrigues(np.array([0.0, 0.0, 0.05]))[0]
    G = gf.xyz @ Rg.T + np.array([0.7, -0.4, 0.4])
    ev = _views(G, gf.ids, R, centres, rng, noise, stage, "eval")
    return cal, ev, gf, (R, centres)


@pytest.fixture(scope="module")
def sc():
    return scene()


def test_exact_cameras_give_zero_error(sc):
    _, ev, gf, (R, centres) = sc
    cal = CalibrationResult("truth", "opencv", (2048, 2048), K, (DIST[0], DIST[1], DIST[4]),
                            (DIST[2], DIST[3]), [R] * 9, centres, [f"c{i}" for i in range(9)],
                            {}, [0.0] * 9, stage_xy_mm=[tuple(v["stage_xy_mm"]) for v in ev])
    ev0 = scene(noise=0.0)[1]
    out = evaluate_reconstruction(cal, ev0, gf.ids, gf.xyz, predict=False)
    assert out["recon_error_um"]["rms"] < 1e-3
    assert out["repro_error_px"]["rms"] < 1e-6
    assert out["n_points"] > 200
    noisy = evaluate_reconstruction(cal, ev, gf.ids, gf.xyz, predict=True, sigma_px=0.03)
    # with perfect cameras the measured scatter is the predicted image-noise part
    pred = noisy["predicted_um"]["noise_rms_um"]
    meas = noisy["recon_error_um"]["rms"]
    assert 0.7 * pred < meas < 1.3 * pred, (meas, pred)


def test_mc_and_mcco_reconstruct_within_microns(sc):
    cal_v, ev, gf, _ = sc
    mc = calibrate(cal_v, "mc", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    co = calibrate(cal_v, "mcco", lens="k1-k2-t1-t2", image_size=(2048, 2048))
    e_mc = evaluate_reconstruction(mc, ev, gf.ids, gf.xyz)
    e_co = evaluate_reconstruction(co, ev, gf.ids, gf.xyz)
    assert e_co["recon_error_um"]["rms"] < e_mc["recon_error_um"]["rms"]
    assert e_co["recon_error_um"]["rms"] < 5.0
    assert "calibration_rms_um" in e_mc["predicted_um"]
    # the model JSON round trip keeps what evaluation needs
    back = CalibrationResult.from_dict(co.to_dict())
    e_back = evaluate_reconstruction(back, ev, gf.ids, gf.xyz)
    assert abs(e_back["recon_error_um"]["rms"] - e_co["recon_error_um"]["rms"]) < 1e-6
    assert abs(e_back["predicted_um"]["rms_um"] - e_co["predicted_um"]["rms_um"]) < 1e-3 * e_co["predicted_um"]["rms_um"]


def test_statistics_definitions():
    e = np.array([[3e-3, 4e-3, 0.0], [0.0, 0.0, 2e-3]])
    s = recon_statistics(e)
    assert s["mean"] == pytest.approx(3.5)
    assert s["rms"] == pytest.approx(np.sqrt((25 + 4) / 2))
    assert s["xy"] == pytest.approx(np.sqrt(25 / 2))
    assert s["z"] == pytest.approx(np.sqrt(2))
    assert s["rms"] ** 2 == pytest.approx(s["xy"] ** 2 + s["z"] ** 2)
    assert s["h_eq20_um2"] == pytest.approx(14.5)


def test_triangulation_and_undistortion_round_trip():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.4, 0.4, (50, 2))
    k, t = (-0.3, 0.12), (1e-4, -2e-4)
    np.testing.assert_allclose(undistort_normalised(distort_normalised(xy, k, t), k, t), xy, atol=1e-12)
    X = np.c_[rng.uniform(-5, 5, (30, 2)), rng.uniform(0, 1, 30)]
    Rs = np.stack([R_DOWN] * 3)
    Cs = np.array([[0, 0, 30.0], [3, 0, 30.0], [0, 3, 30.0]])
    img = np.repeat(np.arange(3), 30)
    pt = np.tile(np.arange(30), 3)
    xc = np.einsum("nij,nj->ni", Rs[img], X[pt] - Cs[img])
    Xr, nv = triangulate(Rs, Cs, img, pt, xc[:, :2] / xc[:, 2:], 30)
    np.testing.assert_allclose(Xr, X, atol=1e-9)
    assert np.all(nv == 3)
