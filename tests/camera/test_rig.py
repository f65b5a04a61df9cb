"""The camera model JSON: version 2 names the intrinsics as the ecosystem
does (fx, fy principal distances, cx, cy principal point) and the poses by
their frames (R_cam_world, C_world); a version-1 file written before the
change (tests/camera/data/camera_v1.json, by `microcal calibrate --method mc`
on the quick 10 mm set) still loads, with the same numbers."""

import json
from pathlib import Path

import numpy as np
import pytest

from microcal.camera.rig import CAMERA_JSON_VERSION, CalibrationResult, camera_json_from_v1
from microcal.errors import InputError
from microcal.measure.evaluate import _layout_of

V1 = Path(__file__).parent / "data" / "camera_v1.json"


@pytest.fixture(scope="module")
def v1():
    return json.loads(V1.read_text())


def test_a_version_1_file_loads_with_its_numbers(v1):
    assert v1["version"] == 1 and "hx" in v1["std"]
    cal = CalibrationResult.from_dict(v1)
    K = np.array(v1["K"])
    assert np.array_equal(cal.K, K)
    for j, p in enumerate(v1["poses"]):
        assert np.array_equal(cal.R[j], p["R"]) and np.array_equal(cal.C[j], p["C"])
    # H's names -> the ecosystem's: cx, cy (principal distance) -> fx, fy; hx, hy -> cx, cy
    for old, new in (("cx", "fx"), ("cy", "fy"), ("hx", "cx"), ("hy", "cy")):
        assert cal.std[new] == v1["std"][old]
    assert cal.intrinsics["fx"] == K[0, 0] and cal.intrinsics["cx"] == K[0, 2]
    # the covariance's names are renamed too, so the prediction can rebuild the layout
    lay, x, cov = _layout_of(cal)
    assert lay.free_names() == [{"cx": "fx", "cy": "fy", "hx": "cx", "hy": "cy"}.get(n, n)
                                for n in v1["covariance"]["names"]]
    assert np.array_equal(cov, v1["covariance"]["matrix"])
    assert x[lay.index("fx")] == K[0, 0] and x[lay.index("cy")] == K[1, 2]


def test_version_2_names_and_round_trip(v1):
    d = CalibrationResult.from_dict(v1).to_dict()
    assert d["version"] == CAMERA_JSON_VERSION == 2
    assert {"fx", "fy", "cx", "cy"} <= set(d["std"]) and "hx" not in d["std"]
    assert d["std"]["cx"] == v1["std"]["hx"]
    assert set(d["poses"][0]) >= {"path", "R_cam_world", "C_world"} and "R" not in d["poses"][0]
    again = CalibrationResult.from_dict(json.loads(json.dumps(d)))
    assert again.to_dict()["std"] == d["std"]
    assert np.array_equal(again.K, np.array(v1["K"]))
    assert camera_json_from_v1(v1)["covariance"]["names"] == d["covariance"]["names"]


def test_a_version_2_pose_reads_as_a_pinhole_camera(v1):
    from microcal.camera.pinhole import PinholeCamera

    d = CalibrationResult.from_dict(v1).to_dict()
    cam = PinholeCamera.from_dict(d, pose=1)
    assert np.allclose(cam.R, v1["poses"][1]["R"]) and np.allclose(cam.C, v1["poses"][1]["C"])
    # PinholeCamera keeps H's field names: cx is the principal distance there
    assert cam.fx == v1["K"][0][0] and cam.cx == v1["K"][0][2]


@pytest.mark.parametrize("bad, msg", [({"version": 3}, "version: expected 1 or 2, got 3"),
                                      ({"model": "fisheye"}, "expected model 'pinhole'")])
def test_unknown_versions_and_models_are_named(v1, bad, msg):
    with pytest.raises(InputError, match=msg):
        CalibrationResult.from_dict({**v1, **bad})
