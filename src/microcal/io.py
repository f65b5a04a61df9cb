"""Files in and out: images, JSON, OpenCV FileStorage YAML, dataset manifests.

Every write is atomic (a temporary file in the target folder, then a
rename), so an interrupted run never leaves a half-written file, and
nothing is written over a file unless the caller asks for it.

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_json(d / "a.json", {"x": 1})
>>> read_json(d / "a.json")
{'x': 1}
>>> read_image(d / "missing.png")
Traceback (most recent call last):
...
microcal.errors.InputError: .../missing.png: image file not found
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "IMAGE_SUFFIXES",
    "atomic_write",
    "read_image",
    "write_image",
    "read_json",
    "write_json",
    "to_jsonable",
    "write_opencv_yaml",
    "read_opencv_yaml",
    "ImageRecord",
    "Dataset",
    "load_dataset",
    "write_dataset",
    "list_images",
]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path, mode: str = "w", *, overwrite: bool = True):
    """Open a temporary file beside ``path``; rename it over ``path`` on success.

    Parameters
    ----------
    overwrite : bool
        When False and ``path`` exists, raise InputError instead of writing.
    """
    path = Path(path)
    if not overwrite and path.exists():
        raise InputError(f"{path}: exists already; choose another output path (nothing was overwritten)")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.exists():
        folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        # mkstemp makes the file private (0600); give it the mode a plain open() would
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def to_jsonable(obj, *, nan_to_none: bool = True):
    """Numpy arrays and scalars, tuples, Paths and objects with ``to_dict``
    to plain Python/JSON types.

    With ``nan_to_none`` (the default) non-finite floats become ``None`` so
    the output is strict JSON; without, they stay floats (for in-memory
    round trips).
    """
    if hasattr(obj, "to_dict") and callable(obj.to_dict):
        return to_jsonable(obj.to_dict(), nan_to_none=nan_to_none)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, nan_to_none=nan_to_none) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, nan_to_none=nan_to_none) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist(), nan_to_none=nan_to_none)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if (math.isfinite(f) or not nan_to_none) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path, obj, *, overwrite: bool = True, indent: int | None = 1) -> None:
    """Write ``obj`` as JSON, atomically (numpy values converted)."""
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False)
    with atomic_write(path, "w", overwrite=overwrite) as fh:
        fh.write(text + "\n")


def read_json(path) -> object:
    """Read a JSON file; InputError names the file and the position of a fault."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: JSON file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        raise InputError(f"{path}: file is empty")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None


def read_image(path) -> np.ndarray:
    """Read an 8- or 16-bit grey image (colour is converted to grey).

    Returns
    -------
    image : (H, W) ndarray of uint8 or uint16

    Raises
    ------
    InputError
        Missing, empty, unreadable or unsupported file, or an unsupported
        pixel type (float, 32-bit).
    """
    import cv2

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: image file not found")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not an image")
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(f"{path}: unsupported image format {path.suffix or '(none)'}; use PNG, TIFF, BMP or JPEG")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: image file is empty")
    img = None
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            img = tifffile.imread(str(path))
        except Exception:
            img = None
    if img is None:
        buf = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot decode the image (broken or not a {path.suffix[1:].upper()} file)")
    img = np.asarray(img)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] in (3, 4):
            if img.dtype not in (np.uint8, np.uint16):
                raise InputError(f"{path}: unsupported pixel type {img.dtype}; use 8- or 16-bit images")
            # OpenCV decodes to BGR(A); tifffile gives RGB(A)
            code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            if path.suffix.lower() in (".tif", ".tiff"):
                code = cv2.COLOR_RGBA2GRAY if img.shape[2] == 4 else cv2.COLOR_RGB2GRAY
            img = cv2.cvtColor(img, code)
        else:
            raise InputError(f"{path}: unsupported image with {img.shape[2]} channels")
    if img.ndim != 2:
        raise InputError(f"{path}: expected a 2-D grey image, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: unsupported pixel type {img.dtype}; use 8- or 16-bit images")
    if img.size == 0:
        raise InputError(f"{path}: image has no pixels")
    return np.ascontiguousarray(img)


def write_image(path, image, *, overwrite: bool = True) -> None:
    """Write a uint8/uint16 grey (or BGR) image atomically; format from suffix."""
    import cv2

    path = Path(path)
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: write_image expects uint8 or uint16 pixels, got {img.dtype}")
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{path}: unsupported image format {suffix or '(none)'}")
    params = [cv2.IMWRITE_PNG_COMPRESSION, 3] if suffix == ".png" else []
    ok, buf = cv2.imencode(suffix if suffix != ".tif" else ".tiff", img, params)
    if not ok:
        raise InputError(f"{path}: could not encode the image as {suffix}")
    with atomic_write(path, "wb", overwrite=overwrite) as fh:
        fh.write(buf.tobytes())


def write_opencv_yaml(path, camera, *, overwrite: bool = True) -> None:
    """Export a pinhole model as OpenCV FileStorage YAML.

    Keys: ``camera_matrix``, ``distortion_coefficients`` (k1, k2, p1, p2, k3
    in OpenCV's forward convention; converted by least squares where our
    model has another form, the residual in px stored as
    ``conversion_residual_px``), ``image_width``, ``image_height``.
    """
    import cv2

    from .camera.distortion import convert

    path = Path(path)
    dist, residual = convert(camera.distortion, "opencv", K=camera.K, image_size=camera.image_size)
    coeffs = np.asarray(dist.to_opencv(), dtype=np.float64).reshape(-1, 1)
    if overwrite is False and path.exists():
        raise InputError(f"{path}: exists already; nothing was overwritten")
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".yml", dir=folder)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(camera.image_size[0]))
        fs.write("image_height", int(camera.image_size[1]))
        fs.write("camera_matrix", np.asarray(camera.K, dtype=np.float64))
        fs.write("distortion_coefficients", coeffs)
        fs.write("conversion_residual_px", float(residual))
        fs.release()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def read_opencv_yaml(path) -> dict:
    """Read an OpenCV FileStorage calibration file (keys as written by OpenCV's
    samples: ``camera_matrix``, ``distortion_coefficients``, ``image_width``,
    ``image_height``, and optionally ``avg_reprojection_error`` / ``rms``)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: OpenCV YAML file not found")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise InputError(f"{path}: OpenCV cannot read this file as FileStorage YAML")
    out = {}
    try:
        for key in ("camera_matrix", "distortion_coefficients"):
            node = fs.getNode(key)
            if node.empty():
                raise InputError(f"{path}: missing key '{key}'")
            out[key] = node.mat()
        for key in ("image_width", "image_height", "avg_reprojection_error", "rms", "nframes", "flags"):
            node = fs.getNode(key)
            if not node.empty():
                out[key] = node.real()
    finally:
        fs.release()
    return out


# --------------------------------------------------------------------------
# datasets


@dataclass
class ImageRecord:
    """One image of a dataset manifest (README, "The dataset manifest").

    ``path`` is absolute; ``name`` is the path as written in the manifest.
    """

    path: Path
    name: str
    role: str
    target: str | None = None
    stage_xy_mm: tuple[float, float] | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Dataset:
    """A folder of images with its ``dataset.json``."""

    root: Path
    kind: str
    target: str | None
    camera: dict
    images: list[ImageRecord]
    manifest: dict

    def by_role(self, role: str) -> list[ImageRecord]:
        """Images with the given role, in manifest order."""
        return [im for im in self.images if im.role == role]

    @property
    def image_size(self) -> tuple[int, int] | None:
        s = self.camera.get("image_size")
        return (int(s[0]), int(s[1])) if s else None

    @property
    def truth_path(self) -> Path:
        return self.root / "truth.json"


_ROLES_PERSPECTIVE = ("calibration", "evaluation", "zhang", "other")
_ROLES_TELECENTRIC = ("focus-sweep", "offset-sweep", "intrinsics", "two-ball", "measure", "plate", "other")


def load_dataset(folder) -> Dataset:
    """Read ``dataset.json`` in ``folder`` and check it (README, "The dataset manifest").

    Raises
    ------
    InputError
        Missing folder or manifest, a malformed key (named), or an image the
        manifest lists that is not on disk.
    """
    root = Path(folder)
    if root.is_file() and root.name == "dataset.json":
        root = root.parent
    if not root.is_dir():
        raise InputError(f"{root}: dataset folder not found")
    mpath = root / "dataset.json"
    if not mpath.is_file():
        raise InputError(f"{root}: no dataset.json in this folder (start one with 'microcal init {root}'; README, 'The dataset manifest')")
    m = read_json(mpath)
    if not isinstance(m, dict):
        raise InputError(f"{mpath}: expected a JSON object at the top level")
    kind = m.get("kind")
    if kind not in ("perspective", "telecentric"):
        raise InputError(f"{mpath}: key 'kind' must be 'perspective' or 'telecentric', got {kind!r}")
    imgs = m.get("images")
    if not isinstance(imgs, list) or not imgs:
        raise InputError(f"{mpath}: key 'images' must be a non-empty list")
    camera = m.get("camera", {}) or {}
    if not isinstance(camera, dict):
        raise InputError(f"{mpath}: key 'camera' must be an object")
    roles = _ROLES_PERSPECTIVE if kind == "perspective" else _ROLES_TELECENTRIC
    records = []
    for n, im in enumerate(imgs):
        key = f"{mpath}: images[{n}]"
        if not isinstance(im, dict) or "path" not in im:
            raise InputError(f"{key}: missing key 'path'")
        role = im.get("role", "calibration" if kind == "perspective" else None)
        if role not in roles:
            raise InputError(f"{key}.role: expected one of {roles}, got {role!r}")
        p = root / str(im["path"])
        if not p.is_file():
            raise InputError(f"{key}: image file {im['path']!r} not found in {root}")
        st = im.get("stage_xy_mm")
        if st is not None:
            if not (isinstance(st, (list, tuple)) and len(st) == 2 and all(isinstance(v, (int, float)) for v in st)):
                raise InputError(f"{key}.stage_xy_mm: expected two numbers [x, y] in mm, got {st!r}")
            st = (float(st[0]), float(st[1]))
        extra = {k: v for k, v in im.items() if k not in ("path", "role", "target", "stage_xy_mm")}
        records.append(ImageRecord(path=p, name=str(im["path"]), role=role, target=im.get("target"), stage_xy_mm=st, extra=extra))
    return Dataset(root=root, kind=kind, target=m.get("target"), camera=camera, images=records, manifest=m)


def write_dataset(folder, manifest: dict) -> Path:
    """Write ``dataset.json`` into ``folder`` atomically; returns its path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "dataset.json"
    write_json(path, manifest)
    return path


def list_images(paths) -> list[Path]:
    """Expand files and folders into a sorted list of image files."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES))
        elif p.exists():
            out.append(p)
        else:
            raise InputError(f"{p}: no such file or folder")
    if not out:
        raise InputError(f"no images found in {', '.join(map(str, paths))}")
    return out
