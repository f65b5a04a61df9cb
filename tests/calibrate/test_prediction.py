"""The predicted reconstruction error (calibration covariance propagated
through the triangulation, plus the evaluation images' noise) against the
measured one: seeded synthetic calibrations projected by OpenCV (an
independent implementation) on a 2 x 2 stage grid, a glass plane at the
focus height projected the same way, the evaluation of the glass plane
with its exact coordinates."""

import cv2
import numpy as np
import pytest

from microcal.calibrate.methods import calibrate
from microcal.measure.evaluate import evaluate_reconstruction
from microcal.targets import glass_field, stepped_field

from .test_methods import R_DOWN, TRUE_DIST, TRUE_K


def _views(seed, grid=(-1.55, 1.55), noise_px=0.03, dev_um=5.0, z_cam=32.5):
    rng = np.random.default_rng(seed)
    t = stepped_field()
    X_true = t.xyz + rng.normal(0, dev_um * 1e-3, t.xyz.shape)
    g = glass_field()
    G = g.xyz.copy()
    G[:, :2] -= G[:, :2].mean(0)
    G[:, 2] = 0.5
    R = cv2.Rodrigues(np.deg2rad(np.array([0.3, -0.15, 0.2])))[0] @ R_DOWN
    cal, ev = [], []
    for sx in grid:
        for sy in grid:
            C = np.array([0.3 + sx, -0.2 + sy, z_cam])
            rvec, tvec = cv2.Rodrigues(R)[0], -R @ C
            for X, Xn, ids, out in ((X_true, t.xyz, t.ids, cal), (G, G, g.ids, ev)):
                uv = cv2.projectPoints(X, rvec, tvec, TRUE_K, TRUE_DIST)[0].reshape(-1, 2)
                ok = np.all((uv > 20) & (uv < 2028), axis=1)
                uv = uv[ok] + rng.normal(0, noise_px, (ok.sum(), 2))
                out.append({"path": f"v{len(out)}", "stage_xy_mm": [sx, sy], "points": [
                    {"id": int(i), "u": float(u), "v": float(v), "X": float(x), "Y": float(y), "Z": float(z)}
                    for i, (u, v), (x, y, z) in zip(ids[ok], uv, Xn[ok])]})
    return cal, ev, g.ids, G


@pytest.mark.parametrize("method", ["mc", "mcco", "mcco-joint"])
def test_predicted_reconstruction_error_matches_the_measured(method):
    meas, pred = [], []
    for seed in range(4):
        cal, ev, gid, G = _views(seed)
        r = calibrate(cal, method, lens="k1-k2-t1-t2", image_size=(2048, 2048))
        e = evaluate_reconstruction(r, ev, gid, G)
        meas.append(e["recon_error_um"]["rms"])
        pred.append(e["predicted_um"]["rms_um"])
    ratio = np.mean(pred) / np.mean(meas)
    # measured over 8 seeds: mc 5.8 / 4.9 um, mcco 5.2 / 4.1, joint 3.9 / 3.8
    assert 0.67 < ratio < 1.5, (method, np.round(meas, 2), np.round(pred, 2))
