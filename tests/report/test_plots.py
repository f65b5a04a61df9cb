"""Figures of microcal.report.plots: valid PNGs, shapes checked, and the distortion grid against OpenCV."""

from __future__ import annotations

import io

import cv2
import imageio.v3 as iio
import numpy as np
import pytest

from microcal.errors import InputError
from microcal.report import plots
from microcal.report.html import camera_parameters, distortion_grid, residual_sets


def _png_shape(png: bytes):
    assert png.startswith(plots.PNG_MAGIC)
    img = iio.imread(io.BytesIO(png))
    return img.shape


RNG = np.random.default_rng(7)
UV = RNG.uniform(0, 1000, (30, 2))


@pytest.mark.parametrize("make", [
    lambda: plots.camera_table(["c_x", "k1"], [4000.0, -0.1], [1.0, None], ["px", ""]),
    lambda: plots.residual_quiver(UV, RNG.normal(0, 0.3, (30, 2)), (1024, 1024)),
    lambda: plots.distortion_field(*distortion_grid({"K": [[900, 0, 500], [0, 900, 500], [0, 0, 1]],
                                                     "distortion": {"convention": "opencv", "k": [-0.2], "t": [0, 0]},
                                                     "image_size": [1000, 1000]}, n=9)),
    lambda: plots.angle_error_iterations({"a": [4.5, 1.0, 0.3, 0.2], "b": [3.0, 0.5]}),
    lambda: plots.detected_vs_corrected(UV, UV * 1.01, (1024, 1024)),
    lambda: plots.method_bars(["sc", "mcco"], [0.1, 0.4], [200.0, 2.3]),
    lambda: plots.errors_by_spacer([{"lens_mm": 10, "spacer_mm": s, "method": m, "recon_um": s * (2 if m == "sc" else 1)}
                                    for s in (4.4, 5.9) for m in ("sc", "mcco")]),
    lambda: plots.errors_by_lens_model([{"lens_model": lm, "spacer_mm": 5.9, "repro_px": 1.0, "recon_um": 3.0}
                                        for lm in ("k1", "k1-k2")]),
    lambda: plots.esw_curve(np.arange(-500, 501, 50), np.abs(np.arange(-500, 501, 50)) / 30 + 5, 11.6, (-180, 180)),
    lambda: plots.offset_vs_stage(np.arange(0, 801, 100), np.outer(np.arange(0, 801, 100), [0.001, -0.003]),
                                  [0.001, -0.003]),
    lambda: plots.measured_vs_true([[1, 2, 3], [-4, 5, 0]], [[1.1, 2, 3], [-4, 5.2, 0.1]], [[1, 2.1, 3], [-4, 5, 0]]),
])
def test_every_figure_is_a_png_of_a_readable_size(make):
    h, w = _png_shape(make())[:2]
    assert 250 <= w <= 2000 and 150 <= h <= 2000


def test_shapes_are_checked_with_input_errors():
    with pytest.raises(InputError, match="uv_px"):
        plots.residual_quiver(np.zeros((3, 3)), np.zeros((3, 2)))
    with pytest.raises(InputError, match="differ"):
        plots.residual_quiver(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(InputError, match="positions"):
        plots.esw_curve([1, 2, 3], [1, 2], 11.6)
    with pytest.raises(InputError, match="same length"):
        plots.method_bars(["sc"], [1.0, 2.0], [1.0])
    with pytest.raises(InputError, match="names"):
        plots.camera_table(["a", "b"], [1.0])


def test_distortion_grid_agrees_with_cv2_projectpoints():
    K = np.array([[4100.0, 0.5, 1030.0], [0, 4090.0, 1015.0], [0, 0, 1]])
    cam = {"K": K.tolist(), "image_size": [2048, 2048],
           "distortion": {"convention": "opencv", "k": [-0.21, 0.07], "t": [1e-4, -2e-4]}}
    uv, d, size = distortion_grid(cam, n=11)
    assert size == (2048, 2048) and uv.shape == (121, 2)
    # independent: normalised ideal points through OpenCV's own distortion model
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    obj = np.stack([x, y, np.ones_like(x)], axis=1)
    # cv2 has no skew: project with skew 0 and add the skew term by hand
    K0 = K.copy()
    K0[0, 1] = 0.0
    dist = np.array([-0.21, 0.07, 1e-4, -2e-4, 0.0])
    img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K0, dist)
    img = img.reshape(-1, 2)
    xd = (img[:, 0] - K0[0, 2]) / K0[0, 0]
    yd = (img[:, 1] - K0[1, 2]) / K0[1, 1]
    ref = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)
    np.testing.assert_allclose(uv + d, ref, atol=1e-6)
    assert np.abs(d).max() > 10  # a real, visible barrel field at the corners


def test_camera_parameters_reads_values_and_standard_deviations():
    cam = {"K": [[4000.0, 1.5, 1000.0], [0, 3990.0, 1010.0], [0, 0, 1]],
           "distortion": {"convention": "opencv", "k": [-0.2, 0.05], "t": [0.0, 0.0]},
           "std": {"cx": 2.0, "hy": 0.7, "k2": 0.001}}
    rows = {n: (v, s) for n, v, s, _ in camera_parameters(cam)}
    assert rows["c_x"] == (4000.0, 2.0)
    assert rows["c_y"] == (3990.0, None)
    assert rows["h_y"] == (1010.0, 0.7)
    assert rows["s"][0] == 1.5
    assert rows["k2"] == (0.05, 0.001)
    assert "t1" not in rows  # zero tangential terms of a model without them are not listed


def test_residual_sets_accepts_observed_minus_projected():
    cam = {"residuals": [{"path": "/x/cal_00.png", "uv": [[1, 2], [3, 4]], "projected": [[1.5, 2], [3, 3]]}]}
    (label, uv, d), = residual_sets(cam)
    assert label == "cal_00.png"
    np.testing.assert_allclose(d, [[-0.5, 0], [0, 1]])
