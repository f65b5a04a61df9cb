"""The correspondence job: a dataset's images -> markers -> pre-correction -> 2D-3D correspondences JSON.

Wires :mod:`microcal.detect` and :mod:`microcal.correspond`; no camera model
is used anywhere (H Sec. 2.5.1-2.5.2).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from microcal.correspond import (
    NOTE,
    PreCorrection,
    assign,
    grow_lattice,
    lattice_lines,
    lattice_right_angle_triples,
    precorrect,
    precorrect_lines,
)
from microcal.detect import markers as _dm
from microcal.errors import CorrespondenceError, DegenerateGeometryError, DetectionError, MicrocalError
from microcal.io import read_image
from microcal.pipeline import cache
from microcal.pipeline.dataset import open_dataset

__all__ = ["precorrect_markers", "correspond_markers", "correspond_images", "correspond_dataset",
           "correspondences_json"]


def _identity(uv, image_size, why):
    w, h = image_size if image_size is not None else (uv.max(axis=0) + 1)
    pc = PreCorrection(k=(), centre_px=np.array([(w - 1) / 2.0, (h - 1) / 2.0]), scale_px=0.5 * float(np.hypot(w, h)),
                       angle_error_deg=[], uv_corrected=np.asarray(uv, float).copy(), criterion="none")
    pc.note = f"no pre-correction ({why}); " + NOTE
    return pc


def _gen(target):
    return (getattr(target, "layout", None) or {}).get("generator", getattr(target, "name", ""))


def precorrect_markers(markers, target, image_size=None, n_k: int = 4) -> PreCorrection:
    """Pre-correct one image's markers with the criterion that suits ``target``.

    Stepped field: H Eq. 15 over right angles whose two legs each join dots
    of one height level (two lattice steps along the field's diagonals:
    5 mm along X within a line and 5 mm across to line j +- 4), so the
    steps in Z do not disturb the angles. Glass field: H Eq. 15 over
    nearest-neighbour right angles (H Eq. 13). Circle grids: line
    straightness (lines stay straight under perspective, angles do not).
    Any other dot target: :func:`_precorrect_any` (levels from the target).
    Returns an identity pre-correction (``criterion="none"``) when the
    markers do not give enough pairs.
    """
    uv = np.asarray(markers.uv if not isinstance(markers, dict) else markers["uv"], dtype=np.float64)
    kind = np.asarray(markers.kind if not isinstance(markers, dict) else markers["kind"]).astype(str)
    if image_size is None:
        image_size = getattr(markers, "image_size", None) if not isinstance(markers, dict) else markers.get("image_size")
    dots = np.nonzero(kind == "dot")[0]
    gen = _gen(target)
    try:
        if gen == "stepped-field":
            lat = grow_lattice(uv[dots])
            steps = [((2, 2), (2, -2)), ((2, -2), (-2, -2)), ((-2, -2), (-2, 2)), ((-2, 2), (2, 2))]
            tri = lattice_right_angle_triples(lat.pq, lat.mask, steps)
            pc = precorrect(uv[dots], image_size, n_k=n_k, neighbours=tri)
            pc.lattice = lat  # reused by the assignment (same dots, same order)
        elif gen == "circle-grid":
            lat = grow_lattice(uv[dots])
            dirs = [(1, 0), (0, 1), (1, 1), (1, -1)]
            lines = [ln for d in dirs for ln in lattice_lines(lat.pq, lat.mask, d, min_points=4)]
            pc = precorrect_lines(uv[dots], lines, image_size, n_k=min(n_k, 2))
        elif gen == "glass-field" or not hasattr(target, "kind"):
            pc = precorrect(uv[dots], image_size, n_k=n_k)
        else:
            pc = _precorrect_any(uv[dots], target, image_size, n_k, _shape_of(markers, dots))
            if pc is None:
                return _identity(uv, image_size, "the levels of this lattice break its lines and angles")
    except (DegenerateGeometryError, CorrespondenceError) as exc:
        return _identity(uv, image_size, str(exc))
    # correct every marker (special markers too) with the same coefficients
    pc.uv_corrected = pc.apply(uv)
    return pc


#: perpendicular pairs of same-level lattice steps (H Eq. 15's right angles on one level)
_SAME_LEVEL_RIGHT = {
    "staggered-two-level": [((1, 1), (1, -1)), ((1, -1), (-1, -1)), ((-1, -1), (-1, 1)), ((-1, 1), (1, 1))],
    "square": [((1, 0), (0, 1)), ((0, 1), (-1, 0)), ((-1, 0), (0, -1)), ((0, -1), (1, 0))],
}
#: lattice lines that stay on one level
_SAME_LEVEL_LINES = {"staggered-two-level": [(1, 1), (1, -1)], "square": [(1, 0), (0, 1), (1, 1), (1, -1)],
                     "hexagonal": [(1, 0), (0, 1), (1, -1)], "rectangular": [(1, 0), (0, 1)],
                     "oblique": [(1, 0), (0, 1)]}


def _shape_of(markers, rows):
    """(axes_px, angle_deg) of the given marker rows (NaN when not given)."""
    get = markers.get if isinstance(markers, dict) else lambda k, d=None: getattr(markers, k, d)
    n = len(np.asarray(get("uv")).reshape(-1, 2))
    axes = get("axes_px")
    ang = get("angle_deg")
    axes = np.full((n, 2), np.nan) if axes is None else np.asarray(axes, float).reshape(n, 2)
    ang = np.full(n, np.nan) if ang is None else np.asarray(ang, float).reshape(n)
    return axes[rows], ang[rows]


def _precorrect_per_level(uv, lay, image_size, n_k, shape):
    """Pre-correction for a target whose levels have their own lattices: the
    dots split into levels (:func:`microcal.correspond.levels.split_levels`),
    then H Eq. 15 over each level's right angles (a view square to the
    target) or the straightness of each level's lines (an oblique view)."""
    from microcal.correspond.assign import _candidates, _lattice_J
    from microcal.correspond.levels import split_levels

    splits = split_levels(uv, shape[0], shape[1], lay, grow_lattice)
    by_level = {ll.level: ll for ll in lay.level_lattices}
    first = max(splits, key=lambda s: int(s.lattice.mask.sum()))
    ll0 = by_level[first.level]
    A, _ = _lattice_J(first.lattice, uv[first.index])
    cands = _candidates(A, ll0.basis_mm.T, ll0.steps, x_dir=None, mirrored=False, max_metric=np.inf)
    frontal = bool(cands) and cands[0][0] < 0.05
    tri, lines = [], []
    for sp in splits:
        kind = by_level[sp.level].lattice_kind
        if frontal and kind in _SAME_LEVEL_RIGHT:
            t = lattice_right_angle_triples(sp.lattice.pq, sp.lattice.mask, _SAME_LEVEL_RIGHT[kind])
            tri.append(sp.index[t])
        else:
            lines += [sp.index[ln] for d in _SAME_LEVEL_LINES[kind]
                      for ln in lattice_lines(sp.lattice.pq, sp.lattice.mask, d, min_points=4)]
    if frontal and tri:
        pc = precorrect(uv, image_size, n_k=n_k, neighbours=np.concatenate(tri).reshape(-1, 3))
    else:
        pc = precorrect_lines(uv, lines, image_size, n_k=min(n_k, 2))
    pc.levels = splits
    return pc


def _precorrect_any(uv, target, image_size, n_k, shape=None):
    """Pre-correction for any dot target's lattice (levels from the target).

    A view square to the target (its lattice's image metric a similarity
    within 5 %): H Eq. 15 over right angles whose legs stay on one level.
    An oblique view (right angles do not survive perspective, straight lines
    do): straightness of the lattice lines that stay on one level. None when
    the target's levels leave no such angles or lines (e.g. a multi-level
    hexagonal plate).
    """
    from microcal.correspond.assign import _candidates, _lattice_J, _target_layout

    lay = _target_layout(target)
    kind = lay.lattice_kind
    if lay.level_lattices:
        return _precorrect_per_level(uv, lay, image_size, n_k, shape)
    if lay.n_levels > 1 and kind != "staggered-two-level":
        return None
    lat = grow_lattice(uv, two_level=kind == "staggered-two-level")
    A, _ = _lattice_J(lat, uv)
    cands = _candidates(A, lay.basis_mm.T, lay.steps, x_dir=None, mirrored=False, max_metric=np.inf)
    frontal = bool(cands) and cands[0][0] < 0.05
    if frontal and kind in _SAME_LEVEL_RIGHT:
        tri = lattice_right_angle_triples(lat.pq, lat.mask, _SAME_LEVEL_RIGHT[kind])
        pc = precorrect(uv, image_size, n_k=n_k, neighbours=tri)
    else:
        lines = [ln for d in _SAME_LEVEL_LINES[kind] for ln in lattice_lines(lat.pq, lat.mask, d, min_points=4)]
        pc = precorrect_lines(uv, lines, image_size, n_k=min(n_k, 2))
    pc.lattice = lat
    return pc


def correspond_markers(markers, target, image_size=None, *, precorrection=True, **options):
    """Pre-correct and assign one image's markers.

    Returns
    -------
    (Correspondences, PreCorrection)
    """
    pc = precorrect_markers(markers, target, image_size) if precorrection else None
    lat = getattr(pc, "lattice", None)
    if lat is not None and _gen(target) not in ("glass-field", "circle-grid") and "lattice" not in options:
        options = dict(options, lattice=lat)
    levels = getattr(pc, "levels", None)
    if levels is not None and "levels" not in options:
        options = dict(options, levels=levels)  # same dots, same order (the image's dots)
    corr = assign(markers, target, pc, **options)
    return corr, pc


def correspond_dataset(dataset_dir, progress=None, *, roles=None) -> dict:
    """:func:`correspond_images` as the correspondences JSON (``microcal correspond``)."""
    return correspondences_json(correspond_images(dataset_dir, progress, roles=roles))


def correspondences_json(res: dict) -> dict:
    """The JSON form of :func:`correspond_images`' result (the file edge)."""
    pcs = res.get("precorrection", {})
    images = []
    for c in res["images"]:
        d = c.to_dict()
        pc = pcs.get(c.path)
        d["precorrection"] = pc if pc is None or isinstance(pc, dict) else pc.to_dict()
        images.append(d)
    return {**{k: v for k, v in res.items() if k != "precorrection"}, "images": images}


def correspond_images(dataset_dir, progress=None, *, roles=None) -> dict:
    """Detect, pre-correct and assign the images of a dataset.

    Parameters
    ----------
    dataset_dir : path or microcal.pipeline.dataset.OpenDataset
        Folder with ``dataset.json`` (the dataset manifest), or the dataset
        a job has opened already (its targets are then reused).
    progress : callable or None
        Called as ``progress(i, n, name)`` before each image.
    roles : collection of str, optional
        Only the images with these roles (default: all); the others are
        neither read nor detected.

    Returns
    -------
    dict
        ``{"images": [Correspondences], "precorrection": {path:
        PreCorrection or None}, "failed": [{"path", "error"}], "skipped":
        [{"path", "reason"}], "note": ...}``; each image's correspondences
        carry its ``path``, ``role`` and ``stage_xy_mm``.  Chessboard images
        (Zhang baseline) are left to their own detector and listed in
        ``"skipped"``.  A detection made before of the same image bytes and
        target is read from the cache (:mod:`microcal.pipeline.cache`).

    Raises
    ------
    CorrespondenceError
        No image of the dataset could be assigned.
    InputError
        A target file the images name is missing or malformed.
    """
    ds = open_dataset(dataset_dir)
    records = [r for r in ds.images if roles is None or r.role in roles]
    out_images, failed, skipped, pcs = [], [], [], {}
    pending = []  # stepped-field images waiting for an up direction
    ups = []
    n = len(records)
    for i, rec in enumerate(records):
        if progress is not None:
            progress(i, n, rec.name)
        target = ds.target_of(rec)  # a bad target file stops the job (InputError), it is no image's fault
        if not hasattr(target, "lattice"):
            skipped.append({"path": rec.name, "reason": f"target {getattr(target, 'name', '?')} is a chessboard "
                                                        "(its corners are found by calibrate)"})
            continue
        try:
            key = cache.marker_key(rec.path, target)
            ckey = cache.correspondence_key(key)
            hit = cache.load_correspondences(ckey)
            if hit is None:
                ms, image_size = _markers_of(rec, target, key)
                corr, pc = correspond_markers(ms, target, image_size)
                cache.store_correspondences(ckey, corr, pc)
            else:
                corr, pc = hit
        except CorrespondenceError as exc:
            if "orientation unknown" in str(exc):
                pending.append((rec, target, ms, image_size))
                continue
            failed.append({"path": rec.name, "error": str(exc)})
            continue
        except MicrocalError as exc:
            failed.append({"path": rec.name, "error": str(exc)})
            continue
        if "y_direction" in corr.info:
            ups.append(np.asarray(corr.info["y_direction"], float))
        out_images.append(_image_entry(rec, corr, pc, pcs))
    for rec, target, ms, image_size in pending:
        # the normal case moves the stage in x-y only: the field keeps its
        # orientation from image to image, so borrow it from the others
        if not ups:
            failed.append({"path": rec.name, "error": f"{rec.name}: neither triangle nor cross visible and no other image gives the field orientation"})
            continue
        up = np.mean(ups, axis=0)
        try:
            corr, pc = correspond_markers(ms, target, image_size, up_direction=up / np.linalg.norm(up))
            out_images.append(_image_entry(rec, corr, pc, pcs))
        except MicrocalError as exc:
            failed.append({"path": rec.name, "error": str(exc)})
    if not out_images:
        first = failed[0]["error"] if failed else "no image with a dot target"
        raise CorrespondenceError(f"{ds.root}: no image could be assigned ({first})")
    order = {r.name: k for k, r in enumerate(ds.images)}
    out_images.sort(key=lambda e: order.get(e.path, 0))
    return {"images": out_images, "precorrection": pcs, "failed": failed, "skipped": skipped, "note": NOTE}


def _markers_of(rec, target, key):
    """``(MarkerSet, image_size)`` of one image: from the cache, else detected
    (and kept there).  A detector failure that is a bug raises DetectionError
    naming the image, so it fails that image, not the dataset."""
    hit = cache.load_markers(key, rec.name)
    if hit is not None:
        return hit
    img = read_image(rec.path)
    image_size = (img.shape[1], img.shape[0])
    try:
        ms = _dm.detect_markers(img, target, path=rec.name)
    except (ValueError, IndexError, ZeroDivisionError) as exc:  # a detector bug must not sink the dataset
        raise DetectionError(f"{rec.name}: detection failed ({type(exc).__name__}: {exc})") from None
    cache.store_markers(key, ms, image_size)
    return ms, image_size


def _image_entry(rec, corr, pc, pcs):
    """The image's correspondences with its dataset facts attached."""
    pcs[rec.name] = pc
    return replace(corr, path=rec.name, role=rec.role, stage_xy_mm=rec.stage_xy_mm)
