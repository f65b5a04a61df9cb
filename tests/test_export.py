"""Camera models other tools read: every format round-trips the same
projection, a model of another lens form is fitted with its residual
reported, `microcal convert` says what it did, and mrcal itself reads our
.cameramodel and projects the same points (where mrcal is installed)."""

import json
import shutil
import subprocess
import textwrap

import numpy as np
import pytest

from microcal.camera.distortion import Distortion
from microcal.cli import main
from microcal.export import (format_of, opencv_form, pinhole_from_opencv, read_model, write_model)
from microcal.errors import InputError


def _camera():
    import cv2

    R = cv2.Rodrigues(np.array([[0.1], [-0.2], [0.05]]))[0]
    return pinhole_from_opencv([[693.25, 0, 322.38], [0, 692.56, 248.39], [0, 0, 1]],
                               [-0.2715, 0.1346, 1.2e-3, -8e-4, -0.02], (640, 480), R, [10.0, 8.0, -40.0])


def _points(cam, n=50, seed=0):
    """World points in front of the camera that land inside the image."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 20], [620, 460], (n, 2))
    o, d = cam.backproject(uv)
    return o + d * rng.uniform(20, 60, (n, 1))


@pytest.mark.parametrize("name", ["cam.json", "cam.yml", "cam.cameramodel", "cam_ros.yaml"])
def test_every_format_round_trips_the_projection(tmp_path, name):
    cam = _camera()
    assert write_model(tmp_path / name, cam) == 0.0
    back = read_model(tmp_path / name)
    X = _points(cam)
    if name in ("cam.yml", "cam_ros.yaml"):  # no pose in these formats: compare in the camera frame
        X = (np.asarray(cam.R) @ (X - cam.C).T).T
        cam = pinhole_from_opencv(cam.K, opencv_form(cam)[1], cam.image_size)
    assert np.abs(back.project(X) - cam.project(X)).max() < 1e-9


def test_ros_file_is_what_camera_calibration_writes(tmp_path):
    import yaml

    write_model(tmp_path / "ost_ros.yaml", _camera())
    d = yaml.safe_load((tmp_path / "ost_ros.yaml").read_text())
    assert d["distortion_model"] == "plumb_bob" and d["image_width"] == 640
    assert d["camera_matrix"]["rows"] == 3 and len(d["camera_matrix"]["data"]) == 9
    assert d["projection_matrix"]["cols"] == 4 and d["rectification_matrix"]["data"][4] == 1.0
    assert d["distortion_coefficients"]["data"][2] == pytest.approx(1.2e-3)


def test_other_lens_form_is_fitted_with_its_residual(tmp_path, capsys):
    cam = _camera()
    und = cam.with_distortion(Distortion(k=(0.25, -0.05), t=(0.0, 0.0), convention="undistort"))
    (tmp_path / "u.json").write_text(json.dumps(und.to_dict()))
    assert main(["convert", str(tmp_path / "u.json"), str(tmp_path / "u.cameramodel")]) == 0
    err = capsys.readouterr().err
    assert "lens fitted to the OpenCV form: max residual" in err
    K, c, res = opencv_form(und)
    assert 0 < res < 0.5
    # the written model projects as the fit says: within the residual of ours
    back = read_model(tmp_path / "u.cameramodel")
    X = _points(und)
    assert np.abs(back.project(X) - und.project(X)).max() <= res + 1e-9
    assert f"max residual {res:.3g} px" in (tmp_path / "u.cameramodel").read_text()


def test_convert_refuses_overwrite_and_bad_input(tmp_path, capsys):
    write_model(tmp_path / "a.json", _camera())
    (tmp_path / "b.yml").write_text("keep")
    assert main(["convert", str(tmp_path / "a.json"), str(tmp_path / "b.yml")]) == 2
    assert (tmp_path / "b.yml").read_text() == "keep" and "exists already" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "a.json"), str(tmp_path / "b.txt")]) == 2
    assert "cannot tell the model format" in capsys.readouterr().err
    (tmp_path / "t.json").write_text(json.dumps({"model": "telecentric", "version": 1}))
    assert main(["convert", str(tmp_path / "t.json"), str(tmp_path / "t.yml")]) == 2
    assert "expected a pinhole camera model" in capsys.readouterr().err
    (tmp_path / "bad.cameramodel").write_text("{'lensmodel': 'LENSMODEL_CAHVOR', 'intrinsics': [1], 'imagersize': [1, 1]}")
    with pytest.raises(InputError, match="LENSMODEL_CAHVOR.*not supported"):
        read_model(tmp_path / "bad.cameramodel")
    assert format_of(tmp_path / "a.json") == "microcal"


_MRCAL_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import mrcal
    m = mrcal.cameramodel(sys.argv[1])
    X = np.array(json.load(open(sys.argv[2])))
    p = mrcal.project(mrcal.transform_point_rt(m.extrinsics_rt_fromref(), X), *m.intrinsics())
    print(json.dumps(p.tolist()))
""")


def _mrcal_python():
    try:
        import mrcal  # noqa: F401
        import sys

        return sys.executable
    except ImportError:
        pass
    sysp = shutil.which("python3", path="/usr/bin")
    if sysp and subprocess.run([sysp, "-c", "import mrcal"], capture_output=True).returncode == 0:
        return sysp  # Debian's python3-mrcal
    return None


def test_mrcal_reads_our_cameramodel_and_projects_the_same(tmp_path):
    py = _mrcal_python()
    if py is None:
        pytest.skip("mrcal is not installed (pip install mrcal, or Debian's python3-mrcal)")
    cam = _camera()
    write_model(tmp_path / "cam.cameramodel", cam)
    X = _points(cam)
    (tmp_path / "X.json").write_text(json.dumps(X.tolist()))
    (tmp_path / "p.py").write_text(_MRCAL_SCRIPT)
    r = subprocess.run([py, str(tmp_path / "p.py"), str(tmp_path / "cam.cameramodel"), str(tmp_path / "X.json")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    uv = np.array(json.loads(r.stdout))
    err = np.abs(uv - cam.project(X)).max()
    print(f"mrcal vs microcal projection: max {err:.2e} px over {len(X)} points")
    assert err < 1e-6
