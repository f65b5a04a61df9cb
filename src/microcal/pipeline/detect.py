"""The detection job: every image of a dataset (or a list of images) through
:func:`microcal.detect.detect_markers`, as the markers JSON of docs/detection.md,
with optional overlay PNGs."""

from __future__ import annotations

import time
from pathlib import Path

from microcal.detect import detect_markers
from microcal.detect.markers import CENTRE_NOTE
from microcal.detect.overlay import write_overlay
from microcal.errors import DetectionError, InputError
from microcal.io import load_dataset, read_image
from microcal.targets import ChessboardTarget, load_target

__all__ = ["detect_dataset", "DOT_TARGET_KINDS"]

#: the dot-target generators with their own detector paths; every other dot
#: target (two-level plates, explicit marker lists, ...) takes the
#: target-geometry path of :func:`microcal.detect.detect_markers`
DOT_TARGET_KINDS = ("stepped-field", "glass-field", "circle-grid")
_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg")


def _inputs(dataset_dir_or_images, target):
    """List of (path, target_spec, base) from a dataset folder, an image folder or image paths."""

    src = dataset_dir_or_images
    if isinstance(src, (str, Path)):
        p = Path(src)
        if p.is_dir() and (p / "dataset.json").is_file() or (p.is_file() and p.name == "dataset.json"):
            ds = load_dataset(p)
            if ds.kind != "perspective":
                raise InputError(f"{ds.root}: detect works on perspective datasets (dot fields), this one is {ds.kind!r}")
            return [(im.path, target or im.target or ds.target, ds.root) for im in ds.images], ds.root
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.suffix.lower() in _SUFFIXES)
            if not files:
                raise InputError(f"{p}: no dataset.json and no images (PNG, TIFF, BMP, JPEG) in this folder")
            if target is None:
                from microcal.pipeline.init import find_target

                target = find_target(p)  # the folder's own calibration_target.yaml, if any
            return [(q, target, p) for q in files], p
        if not p.exists():
            raise InputError(f"{p}: no such dataset folder or image")
        return [(p, target, p.parent)], p.parent
    items = [Path(x) for x in src]
    if not items:
        raise InputError("detect_dataset: no images given")
    return [(q, target, q.parent) for q in items], None


def _chessboard_entry(img, target, rel: str, t_read: float) -> dict:
    """Inner corners of a chessboard image as a markers entry (kind ``corner``)."""
    from microcal.calibrate.methods import detect_chessboard

    t0 = time.perf_counter()
    views = detect_chessboard([img], target.pattern_size, target.square_mm, paths=[rel])
    if not views:
        raise DetectionError(f"{rel}: no {target.cols}x{target.rows} inner-corner chessboard found "
                             "(cv2.findChessboardCorners): is the whole board in view and the target right?")
    v = views[0]
    ms = [{"u": float(u), "v": float(w), "kind": "corner", "id": int(i)} for i, (u, w) in zip(v.ids, v.uv)]
    return {"path": rel, "scale": 1.0, "method": "chessboard corners (cv2.findChessboardCorners + cornerSubPix)",
            "target": getattr(target, "name", "chessboard"), "markers": ms,
            "timings_s": {"read_s": t_read, "total_s": time.perf_counter() - t0}}


def _overlay_path(overlay_dir: Path, root, path: Path) -> Path:
    rel = str(path.relative_to(root)) if root is not None and path.is_relative_to(root) else str(path)
    return overlay_dir / (Path(rel).with_suffix("").as_posix().replace("/", "_") + ".png")


def detect_dataset(dataset_dir_or_images, target=None, overlay_dir=None, progress=None, strict: bool = False,
                   *, overwrite: bool = True, outputs_not=(), **options) -> dict:
    """Detect the markers of every image; return the markers JSON object.

    Parameters
    ----------
    dataset_dir_or_images : path or list of paths
        A dataset folder (with ``dataset.json``), a folder of images, one
        image, or a list of image paths.
    target : str or DotTarget, optional
        Overrides the manifest's targets (required for plain images).
    overlay_dir : path, optional
        Write ``<image stem>.png`` overlays there.
    progress : callable(i, n, path), optional
        Called before each image.
    strict : bool
        Raise on the first image that fails instead of recording its error.
    overwrite : bool
        Replace existing overlay files (an overlay never replaces an input
        image, whatever this says).
    outputs_not : list of paths
        Other outputs of the caller that an overlay must not replace.
    **options
        Passed to :func:`microcal.detect.detect_markers`.

    Returns
    -------
    dict
        ``{"images": [{"path", "scale", "method", "centre", "markers": [{"u", "v", "kind",
        "area_px", "axes_px", "angle_deg", "rule", ...}], "timings_s", ...}], "centre", "n_images",
        "n_failed"}``; an image that failed has ``"error"`` and no markers; images
        of a chessboard target carry its inner corners (kind ``corner``, with
        ``id``); every dot target a target file can describe is detected; an
        image whose target is neither is listed with ``"skipped"`` and the reason.

    Raises
    ------
    DetectionError
        If no image could be detected (the first image's reason).
    InputError
        Bad paths, manifest, or no target for plain images; a bad target
        file; no image with a dot target at all.
    """

    items, root = _inputs(dataset_dir_or_images, target)
    if overlay_dir is not None:
        from microcal.io import check_outputs, dataset_inputs

        overlay_dir = Path(overlay_dir)
        ins = [p for p, _, _ in items] + (dataset_inputs(root) if root is not None else [])
        ins += [Path(p) for p in outputs_not if p is not None]
        check_outputs([_overlay_path(overlay_dir, root, p) for p, _, _ in items], inputs=ins,
                      overwrite=overwrite, option="--overlay")
        overlay_dir.mkdir(parents=True, exist_ok=True)
    out_images = []
    first_error = None
    cache = {}
    n_ok = 0
    for k, (path, spec, base) in enumerate(items):
        if progress is not None:
            progress(k, len(items), str(path))
        rel = str(path.relative_to(root)) if root is not None and path.is_relative_to(root) else str(path)
        if spec is None:
            from microcal.pipeline.init import builtin_hint

            raise InputError(f"{path}: no target given (use --target with {builtin_hint()})")
        key = spec if isinstance(spec, str) else id(spec)
        if key not in cache:
            cache[key] = load_target(spec, base=base) if isinstance(spec, str) else spec
        tg = cache[key]
        t0 = time.perf_counter()
        if not isinstance(tg, ChessboardTarget) and not hasattr(tg, "kind"):
            out_images.append({"path": rel, "skipped": f"target {getattr(tg, 'name', spec)!r} is neither a dot "
                                                       "field nor a chessboard"})
            continue
        img = read_image(path)
        t_read = time.perf_counter() - t0
        try:
            if isinstance(tg, ChessboardTarget):
                d = _chessboard_entry(img, tg, rel, t_read)
            else:
                ms = detect_markers(img, tg, path=rel, **options)
        except DetectionError as exc:
            if strict:
                raise
            first_error = first_error or exc
            out_images.append({"path": rel, "error": str(exc), "markers": []})
            continue
        if not isinstance(tg, ChessboardTarget):
            ms.timings_s["read_s"] = t_read
            d = ms.to_dict()
            d["target"] = getattr(tg, "name", str(spec))
            if overlay_dir is not None:
                op = _overlay_path(overlay_dir, root, path)
                write_overlay(op, img, ms)
                d["overlay"] = str(op)
        out_images.append(d)
        n_ok += 1
    n_failed = sum(1 for d in out_images if "error" in d)
    if n_ok == 0 and first_error is not None:
        raise first_error
    if n_ok == 0:
        raise InputError(f"{root if root is not None else items[0][0]}: no image has a dot target to detect "
                         f"({out_images[0]['skipped'] if out_images else 'no images'})")
    return {
        "images": out_images, "centre": CENTRE_NOTE.get(options.get("method", "ellipse")),
        "n_images": len(out_images), "n_failed": n_failed,
    }
