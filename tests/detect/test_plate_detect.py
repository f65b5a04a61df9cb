"""Detection on real-image habits, any dot target: 16-bit images with a dark
low-contrast ground, 40 px dots, markers cut by the border, drilled holes
(dark rings) among the dots. Truth from the simulator."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from microcal.detect import detect_markers
from microcal.simulate.scenes import render_scene_image, scene_camera
from microcal.targets import two_level_plate


@pytest.mark.parametrize("tilt_deg", [0.0, 35.0])
def test_holes_borders_16bit(tilt_deg):
    tg = two_level_plate(holes=[(3, 2), (-1, -2)])
    cam = scene_camera(tilt_deg, 500.0, 6400.0)
    img, tr = render_scene_image(cam, tg, plane_mm=2.0, seed=11, artefacts=False)
    assert img.dtype == np.uint16 and np.median(img) < 0.05 * 65535  # dark, low-contrast ground
    ms = detect_markers(img, tg)
    tuv = np.array([[m["u"], m["v"]] for m in tr["markers"]])
    d, j = cKDTree(tuv).query(ms.uv)
    # nothing but true markers, each whole in the image (a cut one is not reported), of the right kind
    assert np.all(d < 0.5)
    assert all(tr["markers"][k]["visible"] for k in j)
    assert [tr["markers"][k]["kind"] for k in j] == ms.kind.tolist()
    # no marker at a hole, the holes were seen as dark rings
    hd = np.min(np.linalg.norm(ms.uv[:, None] - np.array(tr["holes_uv"])[None], axis=2), axis=1)
    assert hd.min() > 20 and ms.extra["n_dark_ring"] == 2
    # dots of 40 px and more
    assert np.median(ms.axes_px[ms.kind == "dot", 0]) > 38
    # the cut markers exist in this view (the test means something) and none is reported
    w, h = cam.image_size
    cut = [m for m in tr["markers"] if not m["visible"] and -10 < m["u"] < w + 10 and -10 < m["v"] < h + 10]
    assert cut
    assert {"square", "triangle"} <= set(ms.kind.tolist())
    assert set(ms.rule[ms.kind != "dot"]) == {"target geometry"}
