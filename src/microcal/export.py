"""Camera models in other tools' formats: OpenCV FileStorage YAML, mrcal
``.cameramodel``, ROS CameraInfo YAML and microcal's own camera JSON, read
and written, and the conversion between them.

Every format here holds a pinhole camera with OpenCV's five-coefficient
lens (``k1, k2, p1, p2, k3``; mrcal's ``LENSMODEL_OPENCV5``, ROS's
``plumb_bob``). A microcal model of another form (the undistortion
convention of H Eqs. 4-6, or a fourth radial term) is fitted to that form
over the image, and the fit's residual (max over the image, px) is
returned and written beside the model. All formats count pixels as OpenCV
does: the centre of the top-left pixel is (0, 0) (docs/conventions.md).

Examples
--------
>>> import tempfile, pathlib
>>> cam = pinhole_from_opencv([[800, 0, 320], [0, 800, 240], [0, 0, 1]], [-0.2, 0.05, 0, 0, 0], (640, 480))
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_model(d / "cam.cameramodel", cam)
0.0
>>> float(read_model(d / "cam.cameramodel").K[0, 0])
800.0
>>> read_model(d / "missing.yml")
Traceback (most recent call last):
...
microcal.errors.InputError: .../missing.yml: camera model file not found
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from microcal.errors import InputError
from microcal.io import atomic_write

__all__ = [
    "FORMATS",
    "format_of",
    "pinhole_from_opencv",
    "opencv_form",
    "read_model",
    "write_model",
    "write_mrcal_cameramodel",
    "read_mrcal_cameramodel",
    "write_ros_camera_info",
    "read_ros_camera_info",
]

#: Format name -> what it is; ``format_of`` picks one from a file name.
FORMATS = {
    "microcal": "microcal camera model JSON (camera.json, from 'microcal calibrate')",
    "opencv": "OpenCV FileStorage YAML (camera_matrix, distortion_coefficients)",
    "mrcal": "mrcal .cameramodel (LENSMODEL_OPENCV5)",
    "ros": "ROS CameraInfo YAML (camera_calibration's format, plumb_bob)",
}


def format_of(path, fmt: str | None = None) -> str:
    """The format of a model file: ``fmt`` if given, else from the name
    (``.json`` microcal, ``.cameramodel`` mrcal, ``.yml``/``.yaml`` OpenCV,
    ``*ros*.yaml`` or a ROS file's keys: ROS)."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise InputError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
        return fmt
    p = Path(path)
    suf = p.suffix.lower()
    if suf == ".json":
        return "microcal"
    if suf == ".cameramodel":
        return "mrcal"
    if suf in (".yml", ".yaml"):
        if p.is_file():
            head = p.read_text(encoding="utf-8", errors="replace")[:400]
            if head.lstrip().startswith("%YAML") or "opencv-matrix" in head:
                return "opencv"
            if "distortion_model" in head or "camera_name" in head:
                return "ros"
        return "ros" if "ros" in p.name.lower() else "opencv"
    raise InputError(f"{p}: cannot tell the model format from the name; give it ({', '.join(FORMATS)})")


def pinhole_from_opencv(K, coeffs, image_size, R=None, C=None):
    """A :class:`~microcal.camera.pinhole.PinholeCamera` from OpenCV's K and
    distortion coefficients (pose: identity at the origin unless given)."""
    from microcal.camera.distortion import Distortion
    from microcal.camera.pinhole import PinholeCamera

    d = {"model": "pinhole", "version": 1, "image_size": [int(image_size[0]), int(image_size[1])],
         "K": np.asarray(K, float).tolist(),
         "distortion": Distortion.from_opencv(np.asarray(coeffs, float).ravel()).to_dict()}
    if R is not None:
        d["R"], d["C"] = np.asarray(R, float).tolist(), np.asarray(C, float).tolist()
    return PinholeCamera.from_dict(d)


def opencv_form(camera) -> tuple[np.ndarray, np.ndarray, float]:
    """``(K, (k1, k2, p1, p2, k3), residual_px)`` of a pinhole camera; the
    residual is 0.0 where the camera's lens has that form exactly."""
    from microcal.camera.distortion import convert

    K = np.asarray(camera.K, float)
    dist, residual = convert(camera.distortion, "opencv", K=K, image_size=camera.image_size)
    return K, np.asarray(dist.to_opencv(), float), float(residual)


def _rt_cam_ref(camera) -> list[float]:
    """mrcal's ``rt_cam_ref``: rotation vector and translation, ``x_cam = R X + t``."""
    import cv2

    R = np.asarray(camera.R, float)
    t = -R @ np.asarray(camera.C, float)
    r = cv2.Rodrigues(R)[0].ravel()
    return [float(v) for v in (*r, *t)]


def _num(v: float) -> str:
    return repr(float(v))


def write_mrcal_cameramodel(path, camera, *, overwrite: bool = True) -> float:
    """Write mrcal's ``.cameramodel`` (a Python-literal dict: ``lensmodel``,
    ``intrinsics`` = fx, fy, cx, cy, k1, k2, p1, p2, k3, ``extrinsics`` =
    ``rt_cam_ref`` of the camera's pose, ``imagersize``). Returns the
    conversion residual (px)."""
    K, c, res = opencv_form(camera)
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise InputError(f"{path}: mrcal's LENSMODEL_OPENCV5 has no skew; the camera's is {K[0, 1]:g} px")
    intr = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *c]
    w, h = camera.image_size
    text = (
        "# generated by microcal; OpenCV5 lens"
        + (f", fitted to microcal's model (max residual {res:.3g} px)" if res else "") + "\n"
        "{\n"
        "    'lensmodel':  'LENSMODEL_OPENCV5',\n"
        f"    'intrinsics': [ {', '.join(_num(v) for v in intr)} ],\n"
        f"    'extrinsics': [ {', '.join(_num(v) for v in _rt_cam_ref(camera))} ],\n"
        f"    'imagersize': [ {int(w)}, {int(h)} ],\n"
        "}\n"
    )
    with atomic_write(path, "w", overwrite=overwrite) as fh:
        fh.write(text)
    return res


def read_mrcal_cameramodel(path):
    """A pinhole camera from an mrcal ``.cameramodel`` with
    ``LENSMODEL_OPENCV4`` / ``OPENCV5`` / ``PINHOLE`` (others: InputError)."""
    import cv2

    path = Path(path)
    try:  # a Python literal; its comments are ignored by the parser
        d = ast.literal_eval(path.read_text(encoding="utf-8", errors="replace"))
    except (SyntaxError, ValueError) as exc:
        raise InputError(f"{path}: not an mrcal .cameramodel ({exc.__class__.__name__})") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: expected a dict at the top level")
    for key in ("lensmodel", "intrinsics", "imagersize"):
        if key not in d:
            raise InputError(f"{path}: missing key {key!r}")
    lm, intr = d["lensmodel"], [float(v) for v in d["intrinsics"]]
    n = {"LENSMODEL_PINHOLE": 4, "LENSMODEL_OPENCV4": 8, "LENSMODEL_OPENCV5": 9}.get(lm)
    if n is None:
        raise InputError(f"{path}: lensmodel {lm!r} is not supported (LENSMODEL_PINHOLE, OPENCV4, OPENCV5)")
    if len(intr) != n:
        raise InputError(f"{path}: key 'intrinsics': {lm} has {n} values, got {len(intr)}")
    K = [[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]]
    coeffs = (intr[4:] + [0.0] * 5)[:5]
    rt = np.asarray(d.get("extrinsics", [0.0] * 6), float)
    R = cv2.Rodrigues(rt[:3].reshape(3, 1))[0]
    C = -R.T @ rt[3:]
    return pinhole_from_opencv(K, coeffs, d["imagersize"], R, C)


def _ros_matrix(rows: int, cols: int, data) -> str:
    vals = ", ".join(_num(v) for v in np.asarray(data, float).ravel())
    return f"\n  rows: {rows}\n  cols: {cols}\n  data: [{vals}]"


def write_ros_camera_info(path, camera, *, name: str = "microcal", overwrite: bool = True) -> float:
    """Write ROS CameraInfo YAML (camera_calibration's ``ost.yaml`` layout,
    ``distortion_model: plumb_bob``, monocular: identity rectification).
    Returns the conversion residual (px)."""
    K, c, res = opencv_form(camera)
    P = np.c_[K, np.zeros(3)]
    w, h = camera.image_size
    text = (
        "# generated by microcal"
        + (f"; plumb_bob fitted to microcal's model (max residual {res:.3g} px)" if res else "") + "\n"
        f"image_width: {int(w)}\nimage_height: {int(h)}\ncamera_name: {name}\n"
        f"camera_matrix:{_ros_matrix(3, 3, K)}\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients:{_ros_matrix(1, 5, c)}\n"
        f"rectification_matrix:{_ros_matrix(3, 3, np.eye(3))}\n"
        f"projection_matrix:{_ros_matrix(3, 4, P)}\n"
    )
    with atomic_write(path, "w", overwrite=overwrite) as fh:
        fh.write(text)
    return res


def read_ros_camera_info(path):
    """A pinhole camera from ROS CameraInfo YAML (``plumb_bob``)."""
    import yaml

    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text(encoding="utf-8", errors="replace"))
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: expected a mapping at the top level")
    try:
        K = np.asarray(d["camera_matrix"]["data"], float).reshape(3, 3)
        c = np.asarray(d["distortion_coefficients"]["data"], float).ravel()
        size = (int(d["image_width"]), int(d["image_height"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: ROS CameraInfo lacks or mangles key {exc}") from None
    model = d.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise InputError(f"{path}: distortion_model {model!r} is not supported (plumb_bob)")
    return pinhole_from_opencv(K, (list(c) + [0.0] * 5)[:max(5, len(c))], size)


def _read_microcal(path, pose: int = 0):
    from microcal.calibrate.methods import CalibrationResult
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import read_json

    d = read_json(path)
    if not isinstance(d, dict) or d.get("model") != "pinhole":
        got = d.get("model") if isinstance(d, dict) else type(d).__name__
        raise InputError(f"{path}: key 'model': expected a pinhole camera model, got {got!r} "
                         "(telecentric systems are exported as their own JSON, docs/telecentric.md)")
    if "poses" in d:
        # a calibration's camera.json: its schema, as every command reads it
        from microcal.schemas import validate

        validate("camera", d, where=str(path))
        return CalibrationResult.from_dict(d).camera(pose)
    return PinholeCamera.from_dict(d)


def read_model(path, fmt: str | None = None):
    """A pinhole camera from a model file of any format of :data:`FORMATS`."""
    from microcal.io import read_opencv_yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: camera model file not found")
    fmt = format_of(path, fmt)
    if fmt == "microcal":
        return _read_microcal(path)
    if fmt == "mrcal":
        return read_mrcal_cameramodel(path)
    if fmt == "ros":
        return read_ros_camera_info(path)
    d = read_opencv_yaml(path)
    size = (int(d.get("image_width", 0)), int(d.get("image_height", 0)))
    if min(size) <= 0:
        raise InputError(f"{path}: keys 'image_width' and 'image_height' are needed")
    return pinhole_from_opencv(d["camera_matrix"], d["distortion_coefficients"], size)


def write_model(path, camera, fmt: str | None = None, *, overwrite: bool = True) -> float:
    """Write a pinhole camera in ``fmt`` (default from the name); returns the
    conversion residual in px (0.0 when exact)."""
    from microcal.io import write_json, write_opencv_yaml

    fmt = format_of(path, fmt)
    if fmt == "mrcal":
        return write_mrcal_cameramodel(path, camera, overwrite=overwrite)
    if fmt == "ros":
        return write_ros_camera_info(path, camera, overwrite=overwrite)
    if fmt == "opencv":
        write_opencv_yaml(path, camera, overwrite=overwrite)
        return opencv_form(camera)[2]
    d = camera.to_dict()
    write_json(path, d, overwrite=overwrite)
    return 0.0

