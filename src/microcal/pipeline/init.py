"""Starting a dataset: a folder of images -> a commented ``dataset.json`` for
the user to edit, target paths resolved as a user types them, and the check
of a manifest that says what each command will do with each image.

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> build_manifest(d, "perspective")
Traceback (most recent call last):
...
microcal.errors.InputError: ...: no images (PNG, TIFF, BMP, JPEG) in this folder
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from microcal.errors import InputError, MicrocalError
from microcal.pipeline.dataset import open_dataset

__all__ = [
    "TARGET_FILE_NAMES",
    "KINDS",
    "scan_images",
    "find_target",
    "resolve_target",
    "resolve_target_option",
    "builtin_hint",
    "read_stage_csv",
    "build_manifest",
    "init_dataset",
    "validate_manifest",
    "check_dataset",
]

#: Target files a folder may hold, looked for in this order.
TARGET_FILE_NAMES = ("calibration_target.yaml", "calibration_target.yml", "target.yaml", "target.yml",
                     "target.json")
#: Dataset kinds and the role ``init`` gives every image unless told otherwise.
KINDS = {"perspective": "calibration", "telecentric": "other"}
_NOT_TARGETS = ("dataset.json", "truth.json", "camera.json", "system.json", "markers.json",
                "correspondences.json", "results.json")

_COMMENTS_PERSPECTIVE = [
    "Written by 'microcal init'; edit it, then run 'microcal init --check DIR'.",
    "kind: 'perspective' (a pinhole camera) or 'telecentric'.",
    "target: a built-in name ('microcal info' lists them) or a target file, relative to this folder.",
    "camera.image_size: [width, height] in px; camera.pixel_pitch_um: the sensor's pixel pitch (optional).",
    "images[].role: 'calibration' (the calibration target), 'evaluation' (an independent field to judge "
    "the result, see 'microcal evaluate'), 'zhang' (chessboard views for the Zhang baseline) or 'other' "
    "(left out).",
    "images[].target: overrides the dataset's target for one image (e.g. 'glass-field' for evaluation images).",
    "images[].stage_xy_mm: the x-y stage position of the image in mm (needed by --use-stage and sc2d).",
    "Keys starting with '_' are notes for people; microcal ignores them.",
]
_COMMENTS_TELECENTRIC = [
    "Written by 'microcal init'; edit it, then run 'microcal init --check DIR'.",
    "Every image needs a role: 'focus-sweep' (with 'focus_um' and 'aperture'), 'offset-sweep' "
    "(with 'focus_um'), 'intrinsics' (the one-ball object), 'two-ball' (with 'attitude' and 'ball'), "
    "'measure' (with 'move_set', 'position' and 'move_um') or 'other' (left out).",
    "images[].camera_id: 1 or 2; images[].focus_um: the focus stage position in um.",
    "balls: the ball objects (radius_um of each ball, the two-ball centre distance); see docs/telecentric.md.",
    "Keys starting with '_' are notes for people; microcal ignores them.",
]


def _header(path: Path) -> dict:
    """Size, bit depth and channels of one image (only the header for TIFF)."""
    import cv2

    info = None
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            with tifffile.TiffFile(str(path)) as tf:
                page = tf.pages[0]
                shape, dtype = page.shape, page.dtype
            info = (shape, np.dtype(dtype))
        except Exception:  # tifffile raises many kinds on a broken file
            info = None
    if info is None:
        buf = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
        if img is None:
            raise InputError(f"{path}: cannot decode the image (broken or not a {path.suffix[1:].upper()} file)")
        info = (img.shape, img.dtype)
    shape, dtype = info
    if dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: unsupported pixel type {dtype}; microcal reads 8- or 16-bit images")
    return {"width": int(shape[1]), "height": int(shape[0]), "bit_depth": int(np.dtype(dtype).itemsize * 8),
            "channels": int(shape[2]) if len(shape) == 3 else 1}


def scan_images(folder) -> list[dict]:
    """Every image of ``folder`` (sorted by name) with its size and bit depth.

    Returns
    -------
    list of dict
        ``{"path", "width", "height", "bit_depth", "channels"}``, ``path``
        relative to ``folder``.
    """
    from microcal.io import IMAGE_SUFFIXES

    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{root}: folder not found")
    files = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"{root}: no images (PNG, TIFF, BMP, JPEG) in this folder")
    return [{"path": p.name, **_header(p)} for p in files]


def builtin_hint() -> str:
    """``"a built-in name (a, b, ...) or a target file"``, every built-in listed."""
    from microcal.targets import BUILTIN

    return f"a built-in name ({', '.join(sorted(BUILTIN))}), 'chessboard:COLSxROWS:SQUARE_MM' or a target file"


def find_target(folder) -> str | None:
    """The name of the target file a folder holds, or None.

    The names of :data:`TARGET_FILE_NAMES` come first; otherwise the first
    other YAML / JSON file that reads as a target (a BoofCV
    ``calibration_target.yaml``, a generator with parameters, a marker list).
    """
    from microcal.targets import load_target

    root = Path(folder)
    for name in TARGET_FILE_NAMES:
        if (root / name).is_file():
            load_target(root / name)  # a broken target file is an error, not a silent miss
            return name
    for p in sorted(root.glob("*")):
        if p.suffix.lower() not in (".yaml", ".yml", ".json") or p.name in _NOT_TARGETS:
            continue
        try:
            load_target(p)
        except (MicrocalError, ValueError, KeyError, TypeError):
            continue
        return p.name
    return None


def resolve_target_option(spec, cwd=None):
    """A ``--target`` value as the user typed it: a file path is taken from
    the current directory (and made absolute), a built-in name stays a name.

    A relative path that does not exist in the current directory is
    returned unchanged, so a dataset's folder can still resolve it.
    """
    if spec is None or not isinstance(spec, (str, Path)):
        return spec
    from microcal.targets import BUILTIN

    s = str(spec)
    if s in BUILTIN or s.startswith("chessboard:"):
        return s
    p = Path(s)
    if not p.is_absolute():
        q = Path(cwd or os.getcwd()) / p
        if q.exists():
            return str(q.resolve())
    return s


def resolve_target(spec, folder, cwd=None) -> str:
    """The target as a manifest in ``folder`` should name it.

    Built-in names stay names; a file is looked for from the current
    directory first, then in ``folder``, and written relative to ``folder``.

    Raises
    ------
    InputError
        Neither a built-in name nor an existing file (the message lists
        every built-in target), or a file that does not read as a target.
    """
    from microcal.targets import BUILTIN, load_target

    s = str(spec)
    if s in BUILTIN or s.startswith("chessboard:"):
        load_target(s)
        return s
    root = Path(folder).resolve()
    p = Path(s)
    cands = [p] if p.is_absolute() else [Path(cwd or os.getcwd()) / p, root / p]
    for c in cands:
        if c.is_file():
            load_target(c)
            c = c.resolve()
            try:
                return Path(os.path.relpath(c, root)).as_posix()
            except ValueError:  # another drive (Windows): keep it absolute
                return str(c)
    raise InputError(f"--target {s!r}: no such built-in target or file; use {builtin_hint()}")


def read_stage_csv(path, names) -> dict:
    """Per-image stage positions from a CSV file.

    The header names a ``path`` column (the image file name) and either
    ``x_mm, y_mm`` (x-y stage, perspective) or ``focus_um`` (focus stage,
    telecentric), or both. Returns ``{name: {"stage_xy_mm": [x, y],
    "focus_um": f}}`` with the keys the file has.

    Raises
    ------
    InputError
        Missing file or column, a value that is not a number (file and line
        named), or a row naming an image the folder does not hold.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--stage-csv {path}: file not found")
    names = set(names)
    out = {}
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None:
            raise InputError(f"{path}: empty CSV file (expected a header: path,x_mm,y_mm or path,focus_um)")
        cols = {c.strip().lower(): c for c in reader.fieldnames}
        if "path" not in cols or not (("x_mm" in cols and "y_mm" in cols) or "focus_um" in cols):
            raise InputError(f"{path}: header {reader.fieldnames}: expected columns path,x_mm,y_mm "
                             "and/or path,focus_um")
        for n, row in enumerate(reader, start=2):
            name = (row[cols["path"]] or "").strip()
            if name not in names:
                raise InputError(f"{path}: line {n}: image {name!r} is not in the folder")
            rec = {}
            try:
                if "x_mm" in cols:
                    rec["stage_xy_mm"] = [float(row[cols["x_mm"]]), float(row[cols["y_mm"]])]
                if "focus_um" in cols:
                    rec["focus_um"] = float(row[cols["focus_um"]])
            except (TypeError, ValueError):
                raise InputError(f"{path}: line {n}: expected numbers in the stage columns") from None
            out[name] = rec
    return out


def build_manifest(folder, kind: str = "perspective", *, target=None, role: str | None = None,
                   stage_csv=None, cwd=None) -> dict:
    """The manifest ``microcal init`` writes for a folder of images.

    Parameters
    ----------
    folder : path
        The folder of images.
    kind : {"perspective", "telecentric"}
    target : str, optional
        A built-in name or a target file (from the current directory or
        ``folder``); default the folder's own target file, if any.
    role : str, optional
        Every image's role (default ``calibration`` for perspective,
        ``other`` for telecentric: the user sets each).
    stage_csv : path, optional
        Stage positions, see :func:`read_stage_csv`.
    """
    from microcal.schemas import ROLES_PERSPECTIVE as _ROLES_PERSPECTIVE, ROLES_TELECENTRIC as _ROLES_TELECENTRIC

    if kind not in KINDS:
        raise InputError(f"--kind: expected one of {', '.join(KINDS)}, got {kind!r}")
    roles = _ROLES_PERSPECTIVE if kind == "perspective" else _ROLES_TELECENTRIC
    role = role or KINDS[kind]
    if role not in roles:
        raise InputError(f"--role: expected one of {', '.join(roles)} for a {kind} dataset, got {role!r}")
    root = Path(folder)
    images = scan_images(root)
    sizes = sorted({(im["width"], im["height"]) for im in images})
    depths = sorted({im["bit_depth"] for im in images})
    stage = read_stage_csv(stage_csv, [im["path"] for im in images]) if stage_csv is not None else {}
    tgt = resolve_target(target, root, cwd) if target is not None else find_target(root)
    comments = list(_COMMENTS_PERSPECTIVE if kind == "perspective" else _COMMENTS_TELECENTRIC)
    if role == "inspection":
        # board images need no target; the program, origin and fiducials
        # come from the manifest's "board" object or from `microcal inspect`
        comments.insert(1, "Board images (role inspection): no target needed. Name the print program, the "
                           "board origin and the fiducials here as \"board\": {\"program\": \"deposits.csv\", "
                           "\"origin_stage_xy_mm\": [x, y], \"fiducials\": \"fiducials.csv\"} or give them to "
                           "microcal inspect (--program, --board-origin, --fiducials).")
    elif tgt is None:
        comments.insert(1, f"NO TARGET FOUND: set 'target' to {builtin_hint()}.")
    if len(sizes) > 1:
        comments.insert(1, f"THE IMAGES DIFFER IN SIZE ({', '.join(f'{w}x{h}' for w, h in sizes)}): "
                           "one camera, one size; split the folder.")
    man: dict = {"_comments": comments, "kind": kind}
    if kind == "perspective":
        man["target"] = tgt
    elif tgt is not None:
        man["target"] = tgt
    man["camera"] = {"image_size": list(sizes[0]), "bit_depth": depths[-1]}
    man["images"] = []
    for im in images:
        rec = {"path": im["path"], "role": role}
        rec.update(stage.get(im["path"], {}))
        if kind == "telecentric":
            rec.setdefault("camera_id", 1)
        man["images"].append(rec)
    if kind == "telecentric":
        man.setdefault("_comments", []).append(
            "balls: fill in every null (radii and distance in um); see docs/telecentric.md, 'A full manifest'")
        man["balls"] = {
            "one_ball": {"model": "one-ball", "version": 1, "radius_um": None},
            "two_ball": {"model": "two-ball", "version": 1, "r1_um": None, "r2_um": None, "L_b_um": None},
            "measure_ball": {"model": "one-ball", "version": 1, "radius_um": None},
        }
    return man


def init_dataset(folder, kind: str = "perspective", *, target=None, role=None, stage_csv=None,
                 cwd=None, overwrite: bool = False) -> tuple[Path, dict]:
    """Write the manifest of :func:`build_manifest` as ``folder/dataset.json``.

    Never writes over an existing ``dataset.json`` unless ``overwrite``.
    """
    from microcal.io import write_json

    path = Path(folder) / "dataset.json"
    if path.exists() and not overwrite:
        raise InputError(f"{path}: exists already; check it with 'microcal init --check {folder}', or "
                         "replace it with --overwrite (nothing was overwritten)")
    man = build_manifest(folder, kind, target=target, role=role, stage_csv=stage_csv, cwd=cwd)
    write_json(path, man, overwrite=overwrite)
    return path, man


def validate_manifest(folder):
    """Read and validate a dataset manifest; the one place ``init --check``
    validates through (returns :class:`microcal.io.Dataset`): the manifest's
    schema (:func:`microcal.io.validate_manifest`); each image's header is
    checked by :func:`check_dataset` itself, so every image's problem is
    listed, not only the first."""
    from microcal.io import load_dataset

    return load_dataset(folder, check_images=False)


_USES_PERSPECTIVE = {
    "calibration": "detect, correspond; calibrate (dlt, sc: each image on its own; mc, mcco, mcco-joint: all; "
                   "zhang: resection)",
    "evaluation": "detect, correspond; evaluate (reconstruction error); calibrate --method sc2d",
    "zhang": "calibrate --method zhang (chessboard corners)",
    "inspection": "inspect (board images with stage_xy_mm)",
    "other": "nothing (left out)",
}
_USES_CHESSBOARD = ("detect (chessboard corners); calibrate (zhang: cv2.calibrateCamera; mc, sc, dlt: "
                    "our solver on the corners)")
_USES_TELECENTRIC = {
    "focus-sweep": "telecentric dof, autofocus (edge spread width vs focus_um)",
    "offset-sweep": "telecentric offset (image offset matrix)",
    "intrinsics": "telecentric intrinsics (ball ellipse, Q Eq. 16)",
    "two-ball": "telecentric rotation, jacobians",
    "measure": "telecentric measure (3D relative vectors)",
    "other": "nothing (left out)",
}
_NEEDS_TELECENTRIC = {
    "focus-sweep": ("camera_id", "focus_um", "aperture"),
    "offset-sweep": ("camera_id", "focus_um"),
    "intrinsics": ("camera_id", "focus_um"),
    "two-ball": ("camera_id", "focus_um", "attitude", "ball"),
    "measure": ("camera_id", "focus_um", "move_set", "position", "move_um"),
}


def _target_word(job, rec) -> tuple[str, str | None]:
    """The target's name for one image and a problem (or None)."""
    spec = rec.target or job.dataset.target
    if spec is None:
        return "-", f"no target: set the dataset's 'target' to {builtin_hint()}"
    try:
        t = job.target_of(rec)
    except MicrocalError as exc:
        return str(spec), str(exc)
    if hasattr(t, "cols") and hasattr(t, "rows"):
        return f"{spec} ({t.cols}x{t.rows} chessboard corners)", None
    return f"{spec} ({len(t)} markers)", None


def _board_problems(ds) -> list:
    """What is wrong with a board dataset's ``board`` object: files it names
    that are not there (its keys' kinds are the manifest schema's,
    ``microcal.schemas.BoardBlock``)."""
    board = ds.manifest.get("board") or {}
    out = []
    for k in ("program", "fiducials"):
        if board.get(k) and not (ds.root / board[k]).is_file():
            out.append(f"board.{k}: {ds.root / board[k]} not found")
    return out


def check_dataset(folder) -> dict:
    """Validate a manifest and say what each command will do with each image.

    Returns
    -------
    dict
        ``{"dataset", "kind", "images": [{"path", "role", "target", "size",
        "used_by", "problems"}], "problems": [...], "notes": [...], "ok"}``;
        ``ok`` is False when any image or the manifest has a problem.

    Raises
    ------
    InputError
        A manifest that does not load (missing, malformed key, missing image).
    """
    ds = validate_manifest(folder)
    job = open_dataset(ds)
    size = ds.image_size
    rows, problems, notes = [], [], []
    uses = _USES_PERSPECTIVE if ds.kind == "perspective" else _USES_TELECENTRIC
    targets = {}
    for rec in ds.images:
        probs = []
        try:
            h = _header(rec.path)
            wh = (h["width"], h["height"])
        except MicrocalError as exc:
            probs.append(str(exc))
            wh = None
        if size and wh and tuple(size) != wh:
            probs.append(f"image is {wh[0]}x{wh[1]} px, camera.image_size says {size[0]}x{size[1]}")
        if ds.kind == "perspective" or rec.target or ds.target:
            key = rec.target or ds.target
            if key not in targets:
                targets[key] = _target_word(job, rec)
            tword, tprob = targets[key]
            if tprob and rec.role not in ("other", "inspection"):
                probs.append(tprob)
        else:
            tword = "-"
        if rec.role == "inspection" and rec.stage_xy_mm is None:
            probs.append("role 'inspection' needs stage_xy_mm (the stage position of the image)")
        if ds.kind == "telecentric":
            missing = [k for k in _NEEDS_TELECENTRIC.get(rec.role, ()) if k not in rec.extra]
            if missing:
                probs.append(f"role {rec.role!r} needs key(s) {', '.join(missing)}")
        used = uses[rec.role]
        if ds.kind == "perspective" and rec.role == "calibration" and "chessboard corners" in tword:
            used = _USES_CHESSBOARD
        rows.append({"path": rec.name, "role": rec.role, "target": tword,
                     "size": None if wh is None else f"{wh[0]}x{wh[1]}", "used_by": used,
                     "problems": probs})
        problems.extend(f"{rec.name}: {p}" for p in probs)
    if ds.kind == "perspective":
        by = {r: len(ds.by_role(r)) for r in ("calibration", "evaluation", "zhang", "inspection")}
        if by["calibration"] == 0 and by["zhang"] == 0 and by["inspection"] == 0:
            problems.append("no image has role 'calibration' or 'zhang': 'microcal calibrate' has nothing to use")
        elif by["calibration"] == 0 and by["zhang"] == 0:
            notes.append("board images only: 'microcal inspect' with a camera calibrated on another dataset")
        if by["inspection"]:
            problems.extend(_board_problems(ds))
        if by["evaluation"] == 0 and by["inspection"] == 0:
            notes.append("no image has role 'evaluation': 'microcal evaluate' and --method sc2d cannot run")
        if by["calibration"] == 1:
            notes.append("one calibration image: mc, mcco and mcco-joint need several views (they warn)")
        nost = [r.name for r in ds.by_role("calibration") if r.stage_xy_mm is None]
        if nost and by["calibration"]:
            notes.append(f"{len(nost)} of {by['calibration']} calibration images have no stage_xy_mm: "
                         "--use-stage cannot be used")
        if not size:
            notes.append("camera.image_size is not set: it is read from the first image")
    else:
        balls = ds.manifest.get("balls")
        if not isinstance(balls, dict):
            problems.append("no 'balls' block (ball radii): every telecentric command needs it")
        else:
            unset = [f"balls.{b}.{k}" for b, v in balls.items() if isinstance(v, dict)
                     for k, x in v.items() if x is None]
            if unset:
                problems.append(f"not filled in: {', '.join(unset)}")
    return {"dataset": str(ds.root), "kind": ds.kind, "images": rows, "problems": problems,
            "notes": notes, "ok": not problems}
