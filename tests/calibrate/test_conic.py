"""The conic marker model against sampled, distorted circle outlines, and
against the simulator's rule of thumb (0.04 px RMS bias under the 10 mm lens)."""

import numpy as np

from microcal.calibrate.conic import centre_bias_px, ellipse_centre_px, sampled_outline_centre_px
from microcal.calibrate.methods import calibrate
from microcal.calibrate.params import CameraState
from scipy.spatial.transform import Rotation


def _cam(tilt_deg=0.3, k=(-0.12, 0.02)):
    R = Rotation.from_rotvec(np.deg2rad([tilt_deg, -tilt_deg / 2, 0.1])).as_matrix() @ np.diag([1.0, -1, -1])
    return CameraState(np.array([2644.6, 2644.6, 1033.5, 1017.5, 0.0]), np.array(k), np.zeros(2),
                       Rotation.from_matrix(R).as_rotvec()[None], np.array([[0.0, 0.0, 32.5]]))


def test_conic_centre_matches_sampled_outline():
    st = _cam()
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-11, 11, (25, 2)), rng.choice([0.0, 0.5, 1.0], 25)]
    rho = np.full(25, 0.4)
    pred = ellipse_centre_px(st, np.zeros(25, int), X, rho)
    ref = sampled_outline_centre_px(st, 0, X, rho)
    bias = centre_bias_px(st, np.zeros(25, int), X, rho)
    # the bias is real (several hundredths of a pixel at the image edge) ...
    assert np.abs(bias).max() > 0.02
    # ... and the linearised conic model predicts it to 1e-3 px
    assert np.abs(pred - ref).max() < 1e-3


def test_conic_fit_removes_bias():
    # observations = true outline centres; the point model leaves the bias
    # in the residuals, the conic model fits them exactly
    rng = np.random.default_rng(1)
    from microcal.targets import stepped_field

    t = stepped_field()
    views = []
    for sx in (-3.0, 0.0, 3.0):
        for sy in (-3.0, 0.0, 3.0):
            st = _cam()
            st.C = st.C + np.array([[sx, sy, 0.0]])
            uv = ellipse_centre_px(st, np.zeros(len(t.ids), int), t.xyz, t.diameter / 2)
            ok = np.all((uv > 10) & (uv < 2038), 1) & (t.kind == "dot")
            views.append({"path": f"v{len(views)}", "points": [
                {"id": int(i), "u": u, "v": v, "X": x, "Y": y, "Z": z, "diameter_mm": 0.8, "kind": "dot"}
                for i, (u, v), (x, y, z) in zip(t.ids[ok], uv[ok], t.xyz[ok])]})
    plain = calibrate(views, "mc", lens="k1-k2", image_size=(2048, 2048))
    con = calibrate(views, "mc", lens="k1-k2", image_size=(2048, 2048), conic=True)
    assert con.repro_error_px["rms"] < 1e-5
    assert plain.repro_error_px["rms"] > 100 * con.repro_error_px["rms"]
    np.testing.assert_allclose(con.K[0, 0], 2644.6, atol=1e-3)
