"""Images, JSON, datasets and the OpenCV YAML export."""

import json

import cv2
import numpy as np
import pytest

from microcal import io
from microcal.errors import InputError


@pytest.mark.parametrize(
    "suffix, dtype",
    [(".png", np.uint8), (".png", np.uint16), (".tif", np.uint8), (".tif", np.uint16), (".bmp", np.uint8), (".jpg", np.uint8)],
)
def test_read_grey_8_16_bit(tmp_path, suffix, dtype, rng):
    img = (rng.uniform(0, np.iinfo(dtype).max, size=(31, 47))).astype(dtype)
    p = tmp_path / f"a{suffix}"
    io.write_image(p, img)
    back = io.read_image(p)
    assert back.dtype == dtype and back.shape == (31, 47)
    if suffix != ".jpg":
        assert np.array_equal(back, img)


def test_colour_becomes_grey(tmp_path):
    bgr = np.zeros((10, 12, 3), np.uint8)
    bgr[..., 2] = 200  # red
    p = tmp_path / "c.png"
    cv2.imwrite(str(p), bgr)
    g = io.read_image(p)
    assert g.shape == (10, 12) and abs(int(g[0, 0]) - round(0.299 * 200)) <= 1


def test_real_jpeg_colour(real_data):
    g = io.read_image(real_data / "boofcv-circle-regular" / "image00000.jpg")
    assert g.shape == (480, 640) and g.dtype == np.uint8


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda p: None, "not found"),
        (lambda p: p.write_bytes(b""), "empty"),
        (lambda p: p.write_bytes(b"not an image at all"), "cannot decode"),
    ],
)
def test_bad_images(tmp_path, make, msg):
    p = tmp_path / "x.png"
    make(p)
    with pytest.raises(InputError, match=msg):
        io.read_image(p)


def test_unsupported_format(tmp_path):
    p = tmp_path / "x.gif"
    p.write_bytes(b"GIF89a")
    with pytest.raises(InputError, match="unsupported image format"):
        io.read_image(p)


def test_json_atomic_and_strict(tmp_path):
    p = tmp_path / "o.json"
    io.write_json(p, {"a": np.arange(3), "b": np.float64("nan"), "c": (1, 2)})
    assert json.loads(p.read_text()) == {"a": [0, 1, 2], "b": None, "c": [1, 2]}
    assert [q.name for q in tmp_path.iterdir()] == ["o.json"]  # no temporary left
    with pytest.raises(InputError, match="exists already"):
        io.write_json(p, {}, overwrite=False)
    assert json.loads(p.read_text())["a"] == [0, 1, 2]  # untouched
    bad = tmp_path / "bad.json"
    bad.write_text("{ nope")
    with pytest.raises(InputError, match="line 1"):
        io.read_json(bad)


def test_failed_write_leaves_original(tmp_path):
    p = tmp_path / "keep.json"
    p.write_text('{"old": true}')
    with pytest.raises(TypeError):
        with io.atomic_write(p) as fh:
            fh.write("partial")
            raise TypeError("boom")
    assert p.read_text() == '{"old": true}'
    assert len(list(tmp_path.iterdir())) == 1


def _manifest(tmp_path, **over):
    img = tmp_path / "cal_00.png"
    io.write_image(img, np.zeros((8, 8), np.uint8))
    m = {"kind": "perspective", "target": "stepped-field", "camera": {"pixel_pitch_um": 5.5, "image_size": [8, 8]},
         "images": [{"path": "cal_00.png", "role": "calibration", "stage_xy_mm": [1.0, 2.0]}]}
    m.update(over)
    io.write_dataset(tmp_path, m)
    return m


def test_dataset_round_trip(tmp_path):
    _manifest(tmp_path)
    ds = io.load_dataset(tmp_path)
    assert ds.kind == "perspective" and ds.image_size == (8, 8)
    (im,) = ds.by_role("calibration")
    assert im.stage_xy_mm == (1.0, 2.0) and im.path.is_file()
    # the image's target: tests/pipeline/test_dataset.py (targets resolve in the pipeline)


@pytest.mark.parametrize(
    "over, msg",
    [
        ({"kind": "fisheye"}, "kind"),
        ({"images": []}, "images"),
        ({"images": [{"role": "calibration"}]}, "path"),
        ({"images": [{"path": "nope.png"}]}, "not found"),
        ({"images": [{"path": "cal_00.png", "role": "selfie"}]}, "role"),
        ({"images": [{"path": "cal_00.png", "stage_xy_mm": [1]}]}, "stage_xy_mm"),
    ],
)
def test_bad_manifest_names_key(tmp_path, over, msg):
    _manifest(tmp_path, **over)
    with pytest.raises(InputError, match=msg):
        io.load_dataset(tmp_path)


def test_missing_manifest(tmp_path):
    with pytest.raises(InputError, match="no dataset.json"):
        io.load_dataset(tmp_path)


@pytest.mark.parametrize("convention", ["opencv", "undistort"])
def test_opencv_yaml_export_read_by_filestorage(tmp_path, convention):
    from microcal.camera import Distortion, PinholeCamera

    cam = PinholeCamera(fx=2600.0, fy=2601.0, cx=1020.0, cy=1030.0,
                        distortion=Distortion(k=(-0.05, 0.01), t=(1e-4, -2e-4), convention=convention),
                        image_size=(2048, 2048))
    p = tmp_path / "cam.yml"
    io.write_opencv_yaml(p, cam)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    d = fs.getNode("distortion_coefficients").mat().ravel()
    w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
    res = fs.getNode("conversion_residual_px").real()
    fs.release()
    assert np.allclose(K, cam.K) and (w, h) == (2048, 2048) and len(d) >= 5
    # the exported coefficients reproduce our projection through OpenCV itself
    X = np.array([[x, y, 20.0] for x in np.linspace(-3, 3, 5) for y in np.linspace(-3, 3, 5)])
    ours = cam.project(X)
    theirs = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, d)[0].reshape(-1, 2)
    assert np.abs(ours - theirs).max() <= max(1e-9, 2 * res + 1e-9)
    if convention == "opencv":
        assert res == 0.0
    assert io.read_opencv_yaml(p)["camera_matrix"].shape == (3, 3)


def test_outputs_get_the_ordinary_file_mode(tmp_path):
    import os
    import stat

    p = tmp_path / "r.json"
    io.write_json(p, {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
