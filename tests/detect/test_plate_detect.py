"""Detection on real-image habits, any dot target: 16-bit images with a dark
low-contrast ground, 40 px dots, markers cut by the border, drilled holes
(dark rings) among the dots. Truth from the simulator."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from microcal.detect import detect_markers
from microcal.errors import InputError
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


def test_holes_in_an_explicit_list_are_dark_rings_never_dots(tmp_path):
    import json

    from microcal.pipeline.correspond import correspond_markers
    from microcal.targets import load_target

    t = two_level_plate()
    d = t.to_dict()
    d["layout"] = {"triangle": list(t.layout["triangle"])}  # a hand-written list: no generator
    for m in d["markers"]:
        m.pop("lattice")
    # drilled holes written as list entries, in two gaps of the front level, of two sizes
    d["markers"] += [{"kind": "hole", "xyz_mm": [22.5, 15.0, 0.0], "diameter_mm": 5.0},
                     {"kind": "hole", "id": 77, "xyz_mm": [-7.5, -15.0, 0.0], "diameter_mm": 4.0}]
    (tmp_path / "plate.json").write_text(json.dumps(d))
    tg = load_target(tmp_path / "plate.json")
    assert "hole" not in set(tg.kind.tolist()) and len(tg) == len(t)
    assert tg.layout["holes_diameter_mm"] == [5.0, 4.0]
    cam = scene_camera(0.0, 500.0, 6400.0)
    img, tr = render_scene_image(cam, tg, plane_mm=0.0, seed=4, artefacts=False)
    huv = np.array(tr["holes_uv"])
    # the simulator drew them: a dark ring (below the ground) around a bright bore
    for (u, v), dm in zip(huv, (5.0, 4.0)):
        r_px = 0.5 * dm * 6400.0 / 500.0
        yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
        rr = np.hypot(xx - u, yy - v)
        ring, bore = img[(rr > 0.7 * r_px) & (rr < 0.9 * r_px)], img[rr < 0.4 * r_px]
        ground = img[(rr > 1.6 * r_px) & (rr < 2.0 * r_px)]
        assert np.median(ring) < np.median(ground) < np.median(bore)
    ms = detect_markers(img, tg)
    assert np.min(np.linalg.norm(ms.uv[:, None] - huv[None], axis=2)) > 20
    assert ms.extra["n_dark_ring"] == 2
    corr, _ = correspond_markers(ms, tg, cam.image_size)
    tid = {m["id"]: m for m in tr["markers"]}
    assert max(np.hypot(u - tid[i]["u"], v - tid[i]["v"]) for i, (u, v) in zip(corr.ids, corr.uv)) < 0.5
    # a hole without its diameter is a one-line error naming the entry
    d["markers"][-1].pop("diameter_mm")
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"markers\[\d+\] \(a hole\)\.diameter_mm"):
        load_target(tmp_path / "bad.json")
