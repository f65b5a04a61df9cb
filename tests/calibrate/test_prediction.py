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
from microcal.targets import glass_field

from .test_methods import TRUE_DIST, TRUE_K, make_views


def _views(seed, grid=(-1.55, 1.55), noise_px=0.03):
    """test_methods.make_views on a 2 x 2 grid, plus a glass plane at the
    focus height seen by the same cameras."""
    cal, poses, _, _ = make_views(seed=seed, noise_px=noise_px, grid=grid)
    rng = np.random.default_rng(1000 + seed)
    g = glass_field()
    G = g.xyz.copy()
    G[:, :2] -= G[:, :2].mean(0)
    G[:, 2] = 0.5
    ev = []
    for (R, C), v in zip(poses, cal):
        uv = cv2.projectPoints(G, cv2.Rodrigues(R)[0], -R @ C, TRUE_K, TRUE_DIST)[0].reshape(-1, 2)
        ok = np.all((uv > 20) & (uv < 2028), axis=1)
        uv = uv[ok] + rng.normal(0, noise_px, (ok.sum(), 2))
        ev.append({"path": f"ev{len(ev)}", "stage_xy_mm": v["stage_xy_mm"], "points": [
            {"id": int(i), "u": float(a), "v": float(b), "X": float(x), "Y": float(y), "Z": float(z)}
            for i, (a, b), (x, y, z) in zip(g.ids[ok], uv, G[ok])]})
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
    # measured (pytest -s): mc 5.83 / 5.20 um, mcco 5.16 / 3.90, joint 3.81 / 3.66
    print(f"{method}: predicted {np.mean(pred):.2f} um, measured {np.mean(meas):.2f} um (4 seeds)")
    assert 0.67 < ratio < 1.5, (method, np.round(meas, 2), np.round(pred, 2))
