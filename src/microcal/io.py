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

from microcal.errors import InputError, LimitError, OutputError

__all__ = [
    "IMAGE_SUFFIXES",
    "atomic_write",
    "begin_run",
    "remove_created",
    "read_image",
    "image_size",
    "read_text",
    "check_outputs",
    "atomic_folder",
    "validate_manifest",
    "dataset_inputs",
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


def _is_dir(p: Path) -> bool:
    try:
        return Path(p).is_dir()
    except OSError:  # a name longer than the file system allows
        return False


def _exists(p: Path) -> bool:
    try:
        return Path(p).exists()
    except OSError:
        return False


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Files and folders this process created (not replaced) since :func:`begin_run`.
_CREATED: list[Path] = []


def begin_run() -> None:
    """Start recording the outputs a command creates (the CLI, at each run)."""
    _CREATED.clear()


def remove_created() -> list[Path]:
    """Remove the files and folders created since :func:`begin_run` (a run
    interrupted after writing some of its outputs leaves none); returns them."""
    import shutil

    gone = []
    while _CREATED:
        p = _CREATED.pop()
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            gone.append(p)
        except FileNotFoundError:
            pass
        except OSError:  # pragma: no cover - best effort
            pass
    return gone


def output_folder(path) -> Path:
    """``path`` made a folder (with its missing parents) for a command's
    outputs; the outermost folder this made is recorded as created, so a
    run interrupted after it leaves no empty folder behind
    (:func:`remove_created`)."""
    path = Path(path)
    top = None
    for p in (path, *path.parents):
        if os.path.lexists(p):
            break
        top = p
    path.mkdir(parents=True, exist_ok=True)
    if top is not None:
        _CREATED.append(top)
    return path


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
        existed = os.path.lexists(path)
        os.replace(tmp, path)
        if not existed:
            _CREATED.append(path)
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


def _input_file(path, what: str, limit: str) -> Path:
    """A path the user gave as an input file: it exists, is a regular file and
    is not larger than the limit ``limit``; InputError otherwise."""
    import stat as _stat

    from microcal import limits

    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except OSError as exc:  # name too long, permission, loops of symlinks
        raise InputError(f"{_short_path(path)}: cannot open the {what} ({exc.strerror or exc.__class__.__name__})") from None
    if _stat.S_ISDIR(st.st_mode):
        raise InputError(f"{path}: is a folder, not a {what}")
    if not _stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: not a regular file (a FIFO, socket or device); give a {what}")
    if st.st_size == 0:
        raise InputError(f"{path}: {what} is empty")
    limits.check(limit, st.st_size, what=f"{path}: file size in bytes")
    return path


def _short_path(path) -> str:
    s = str(path)
    return s if len(s) <= 120 else s[:60] + "..." + s[-40:]


def _depth(obj, max_depth: int) -> int:
    """Nesting depth of parsed JSON, without recursion; stops past ``max_depth``."""
    stack = [(obj, 1)]
    deepest = 0
    while stack:
        o, d = stack.pop()
        if isinstance(o, (dict, list)):
            deepest = max(deepest, d)
            if deepest > max_depth:
                return deepest
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return deepest


def parse_json_text(text: str, where) -> object:
    """Parse JSON text with the limits of :mod:`microcal.limits` (depth, digits);
    InputError names ``where`` and the position of a fault."""
    from microcal import limits

    max_depth = int(limits.get("max_json_depth"))
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise LimitError(f"{where}: JSON nested deeper than the limit max_json_depth = {max_depth}") from None
    except ValueError as exc:  # integers of more than 4300 digits
        raise InputError(f"{where}: not usable JSON ({str(exc).splitlines()[0]})") from None
    if _depth(data, max_depth) > max_depth:
        raise LimitError(f"{where}: JSON nested deeper than the limit max_json_depth = {max_depth} "
                         "(raise it with --limit max_json_depth=N)")
    return data


def read_text(path, what: str = "file") -> str:
    """Text of a user's file, with the size limit ``max_json_bytes``."""
    path = _input_file(path, what, "max_json_bytes")
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror or exc.__class__.__name__})") from None


def read_json(path, schema: str | None = None) -> object:
    """Read a JSON file; InputError names the file and the position of a fault.

    Parameters
    ----------
    schema : str, optional
        A name of :data:`microcal.schemas.SCHEMAS`: the data are validated
        against it (the error names the key path); the parsed data are
        returned either way.
    """
    text = read_text(path, "JSON file")
    path = Path(path)
    if not text.strip():
        raise InputError(f"{path}: file is empty")
    data = parse_json_text(text, path)
    if schema is not None:
        from microcal.schemas import validate

        validate(schema, data, where=str(path))
    return data


def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of an image from its header, without decoding it,
    checked against the limits ``max_image_pixels`` and ``max_image_side``.

    Raises
    ------
    InputError
        The header cannot be read (LimitError: it claims more pixels than
        the limits allow).
    """
    from microcal import limits

    path = Path(path)
    size = None
    try:
        from PIL import Image

        Image.MAX_IMAGE_PIXELS = None  # microcal's own limits apply, below
        with Image.open(path) as im:  # reads the header only
            size = (int(im.size[0]), int(im.size[1]))
    except Exception:
        size = None
    if size is None and path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            with tifffile.TiffFile(str(path)) as tf:
                shape = tf.pages[0].shape
                size = (int(shape[1]), int(shape[0]))
        except Exception:
            size = None
    if size is None:
        raise InputError(f"{path}: cannot decode the image: unreadable header (broken or not a {path.suffix[1:].upper()} file)")
    w, h = size
    if w <= 0 or h <= 0:
        raise InputError(f"{path}: the image header claims {w} x {h} pixels")
    limits.check("max_image_side", max(w, h), what=f"{path}: image side in px ({w} x {h})")
    limits.check("max_image_pixels", w * h, what=f"{path}: image pixels ({w} x {h})")
    return w, h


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
    if _is_dir(path):
        raise InputError(f"{path}: is a folder, not an image")
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        if not _exists(path):
            raise InputError(f"{path}: image file not found")
        raise InputError(f"{path}: unsupported image format {path.suffix or '(none)'}; use PNG, TIFF, BMP or JPEG")
    path = _input_file(path, "image file", "max_image_bytes")
    image_size(path)  # header checked against the limits before anything is decoded
    img = None
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            img = tifffile.imread(str(path))
        except Exception:
            img = None
    if img is None:
        try:
            buf = np.fromfile(str(path), dtype=np.uint8)
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        except (cv2.error, OSError, ValueError, MemoryError) as exc:
            raise InputError(f"{path}: cannot decode the image ({exc.__class__.__name__})") from None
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
            try:
                img = cv2.cvtColor(img, code)
            except cv2.error:
                raise InputError(f"{path}: cannot convert the {img.shape[2]}-channel image to grey") from None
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

    from microcal.camera.distortion import convert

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
        existed = os.path.lexists(path)
        os.replace(tmp, path)
        if not existed:
            _CREATED.append(path)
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


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except (ValueError, OSError, RuntimeError):
        return False


def validate_manifest(path, *, allow_outside: bool = False, check_images: bool = True):
    """Check a dataset manifest against its schema and against the folder.

    Parameters
    ----------
    path : path
        ``dataset.json`` or the dataset folder.
    allow_outside : bool
        Accept image paths outside the dataset folder (absolute paths,
        ``..``, symlinks pointing out) even when the manifest does not say
        ``"allow_outside": true``.
    check_images : bool
        Also read every image's header: it must exist, be within the
        limits, and match the manifest's ``camera.image_size`` (a
        telecentric sensor window at ``roi_px`` must lie inside it).

    Returns
    -------
    manifest : microcal.schemas.Manifest
        The validated manifest (``.images[i].path`` as written).

    Raises
    ------
    InputError
        Naming ``dataset.json``, the key path and what was expected.
    """
    from microcal import limits
    from microcal.schemas import validate

    root = Path(path)
    if root.name == "dataset.json" and not root.is_dir():
        root = root.parent
    try:
        is_dir = root.is_dir()
    except OSError as exc:
        raise InputError(f"{_short_path(root)}: cannot open the dataset folder ({exc.strerror})") from None
    if not is_dir:
        raise InputError(f"{root}: dataset folder not found")
    mpath = root / "dataset.json"
    if not mpath.exists():
        raise InputError(f"{root}: no dataset.json in this folder (start one with 'microcal init {root}'; README, 'The dataset manifest')")
    data = read_json(mpath)
    if isinstance(data, dict) and isinstance(data.get("images"), list):
        limits.check("max_images", len(data["images"]), what=f"{mpath}: images")
    man = validate("manifest", data, where=str(mpath))
    outside_ok = allow_outside or man.allow_outside
    size = man.camera.image_size if man.camera is not None else None
    for n, im in enumerate(man.images):
        key = f"{mpath}: images[{n}].path"
        rel = Path(im.path)
        if any(len(part.encode("utf-8", "replace")) > 255 for part in rel.parts):
            raise InputError(f"{key}: a name in {_short_path(im.path)!r} is longer than 255 bytes")
        p = root / rel
        if not outside_ok and (rel.is_absolute() or not _inside(p, root)):
            raise InputError(f"{key}: {im.path!r} lies outside the dataset folder {root}; "
                             "set \"allow_outside\": true in the manifest to read it")
        try:
            ok = p.is_file()
        except OSError:
            ok = False
        if not ok:
            raise InputError(f"{key}: image file {im.path!r} not found in {root}")
        if not check_images:
            continue
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(f"{key}: unsupported image format {p.suffix or '(none)'}; use PNG, TIFF, BMP or JPEG")
        _input_file(p, "image file", "max_image_bytes")
        w, h = image_size(p)
        if size is not None:
            u0, v0 = im.roi_px if im.roi_px is not None else (0, 0)
            if im.roi_px is None and man.kind == "perspective" and (w, h) != tuple(size):
                raise InputError(f"{mpath}: camera.image_size: {list(size)} contradicts {im.path!r}, "
                                 f"which is {w} x {h} px")
            if u0 + w > size[0] or v0 + h > size[1]:
                raise InputError(f"{mpath}: images[{n}]: the {w} x {h} px image at roi_px [{u0}, {v0}] "
                                 f"does not fit in camera.image_size {list(size)}")
    return man


def load_dataset(folder, *, allow_outside: bool = False, check_images: bool = True) -> Dataset:
    """Read ``dataset.json`` in ``folder``, validated by :func:`validate_manifest`.

    Raises
    ------
    InputError
        Missing folder or manifest, a malformed key (named), an image the
        manifest lists that is not on disk or lies outside the folder.
    """
    root = Path(folder)
    if root.name == "dataset.json" and not _is_dir(root):
        root = root.parent
    man = validate_manifest(root, allow_outside=allow_outside, check_images=check_images)
    m = read_json(root / "dataset.json")
    known = ("path", "role", "target", "stage_xy_mm")
    records = []
    for n, im in enumerate(man.images):
        raw = m["images"][n]
        role = im.role or ("calibration" if man.kind == "perspective" else None)
        st = None if im.stage_xy_mm is None else (float(im.stage_xy_mm[0]), float(im.stage_xy_mm[1]))
        extra = {k: v for k, v in raw.items() if k not in known}
        records.append(ImageRecord(path=root / im.path, name=im.path, role=role, target=raw.get("target"),
                                   stage_xy_mm=st, extra=extra))
    camera = m.get("camera") or {}
    return Dataset(root=root, kind=man.kind, target=m.get("target"), camera=camera, images=records, manifest=m)




def dataset_inputs(folder) -> list[Path]:
    """The files a dataset folder hands a command: its manifest, truth.json
    and every image it lists (for :func:`check_outputs`)."""
    root = Path(folder)
    if root.name == "dataset.json" and not _is_dir(root):
        root = root.parent
    out = [root / "dataset.json", root / "truth.json"]
    try:
        mp = root / "dataset.json"
        if not mp.is_file() or mp.stat().st_size > (64 << 20):  # never open a FIFO or a huge file here
            return out
        m = json.loads(mp.read_text(encoding="utf-8", errors="replace"))
        out += [root / str(im["path"]) for im in m.get("images", []) if isinstance(im, dict) and "path" in im]
    except (OSError, ValueError, AttributeError, TypeError, RecursionError):
        pass
    return out


def check_outputs(outputs, *, inputs=(), overwrite: bool = False, option: str = "--out") -> list[Path]:
    """The one check every command runs on its output paths before it works.

    Refuses (OutputError, exit 2) an output that is one of the command's
    inputs (a folder input stands for its dataset's files, see
    :func:`dataset_inputs`), a name longer than the OS allows, an existing
    path that is not a regular file (folder, FIFO, device), and an existing
    file unless ``overwrite``.

    Parameters
    ----------
    outputs : path or list of paths
        Files the command will write (``None`` entries are skipped).
    inputs : list of paths
        Files and dataset folders the command reads.
    overwrite : bool
        The command's ``--overwrite``.
    option : str
        The option that named the outputs, for the message.
    """
    import stat as _stat

    if outputs is None or isinstance(outputs, (str, os.PathLike)):
        outputs = [outputs]
    ins: list[Path] = []
    for p in inputs or ():
        if p is None:
            continue
        p = Path(p)
        ins += dataset_inputs(p) if _is_dir(p) else [p]
    # the inputs by file identity (existing) and by absolute path (all)
    ids: dict[tuple[int, int], Path] = {}
    names: dict[str, Path] = {}
    for p in ins:
        names[os.path.abspath(p)] = p
        try:
            st_in = os.stat(p)
            ids[(st_in.st_dev, st_in.st_ino)] = p
        except OSError:
            pass
    checked = []
    for out in outputs:
        if out is None:
            continue
        out = Path(out)
        if any(len(part.encode("utf-8", "replace")) > 255 for part in out.parts) or len(str(out)) > 4000:
            raise OutputError(f"{option} {_short_path(out)}: a file name is longer than the file system allows (255 bytes)")
        try:
            st = os.stat(out)
        except FileNotFoundError:
            st = None
        except OSError as exc:
            raise OutputError(f"{option} {_short_path(out)}: cannot use this path ({exc.strerror})") from None
        hit = ids.get((st.st_dev, st.st_ino)) if st is not None else None
        hit = hit or names.get(os.path.abspath(out))
        if hit is None:
            try:
                hit = names.get(os.path.realpath(out))
            except (OSError, ValueError):
                hit = None
        if hit is not None:
            raise OutputError(f"{option} {out}: is one of this command's inputs ({hit}); choose another output path")
        if st is not None:
            if not _stat.S_ISREG(st.st_mode):
                kind = "a folder" if _stat.S_ISDIR(st.st_mode) else "not a regular file (FIFO, socket or device)"
                raise OutputError(f"{option} {out}: exists and is {kind}; only regular files are written")
            if not overwrite:
                raise OutputError(f"{option} {out}: exists already; pass --overwrite to replace it (nothing was written)")
        parent = out.parent if str(out.parent) else Path(".")
        if _exists(parent) and not _is_dir(parent):
            raise OutputError(f"{option} {out}: {parent} is not a folder")
        checked.append(out)
    return checked


@contextlib.contextmanager
def atomic_folder(path, *, overwrite: bool = False, option: str = "--out"):
    """Build a folder under a temporary sibling name; rename it into place on success.

    An existing non-empty folder is refused unless ``overwrite`` (then it is
    replaced whole, only after the new one is complete).  On any error or
    interruption the temporary folder is removed, so ``path`` appears whole
    or not at all.

    Yields
    ------
    tmp : Path
        The folder to write into.
    """
    import shutil

    path = Path(path)
    if len(path.name.encode("utf-8", "replace")) > 200:
        raise OutputError(f"{option} {_short_path(path)}: folder name is longer than 200 bytes")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{option} {path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise OutputError(f"{option} {path}: folder exists and is not empty; pass --overwrite to replace it "
                          "(nothing was written)")
    parent = path.parent if str(path.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            existed = os.path.lexists(path)  # an empty folder
            os.replace(tmp, path)
            if not existed:
                _CREATED.append(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
        if _is_dir(p):
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES))
        elif _exists(p):
            out.append(p)
        else:
            raise InputError(f"{p}: no such file or folder")
    if not out:
        raise InputError(f"no images found in {', '.join(map(str, paths))}")
    return out
