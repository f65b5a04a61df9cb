"""Detection of planar dot grids (BoofCV regular and hexagonal circle grids,
dense dot patterns such as discorpy's) despite perspective, shading and
cluttered backgrounds: pixels in, a :class:`~microcal.detect.markers.MarkerSet`
out, no camera model.

The false-dot filter is geometric and needs no lattice model: a dot must
have at least ``min_neighbours`` neighbours of similar size and shape within
``max_gap`` of their mean diameter, and only the largest connected group of
such dots is kept (the grid); everything else (text, holes, clips, wood
grain) is dropped.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from microcal.errors import DetectionError

from microcal.detect import preprocess as pp
from microcal.detect.centres import refine_markers
from microcal.detect.markerset import _finish
from microcal.detect.regions import property_filter, region_properties

__all__ = ["detect_dot_grid", "grid_consistency_filter", "estimate_dot_diameter_px"]


def estimate_dot_diameter_px(img_bright: np.ndarray, max_eccentricity: float = 0.95) -> float:
    """Most common blob diameter (px) of an Otsu split of a bright-marker image.

    The mode of the log-area histogram of regions that pass the property
    filter; used to size the shading-correction element.
    """
    m, _ = pp.otsu_mask(img_bright, sample=1)
    reg = region_properties(m, min_area_px=10)
    k = property_filter(reg, max_eccentricity=max_eccentricity)
    if k.sum() < 3:
        raise DetectionError("poor image quality: fewer than 3 blob-like regions after Otsu threshold")
    la = np.log(reg.area[k])
    h, e = np.histogram(la, bins=max(10, min(60, int(k.sum() // 4))))
    i = int(np.argmax(h))
    return float(2.0 * np.sqrt(np.exp(0.5 * (e[i] + e[i + 1])) / np.pi))


def grid_consistency_filter(
    uv: np.ndarray,
    diameter_px: np.ndarray,
    area_px: np.ndarray,
    max_gap: float = 2.6,
    min_neighbours: int = 2,
    area_ratio: float = 2.2,
    k: int = 8,
) -> np.ndarray:
    """Mask of the dots that belong to the largest group of mutually similar neighbours.

    Parameters
    ----------
    uv : (N, 2) centres
    diameter_px : (N,) mean diameters (e.g. (major + minor) / 2)
    area_px : (N,)
    max_gap : float
        Two dots are neighbours when their distance is below
        ``max_gap x`` their mean diameter (grid pitch / dot diameter of the
        target, with a margin).
    min_neighbours : int
        Dots with fewer similar neighbours are dropped (repeatedly).
    area_ratio : float
        Neighbours differ in area by at most this factor.
    k : int
        Neighbours looked at per dot (scipy cKDTree).

    Returns
    -------
    (N,) bool
    """
    n = uv.shape[0]
    keep = np.ones(n, bool)
    if n < 3:
        return np.zeros(n, bool)
    tree = cKDTree(uv)
    kk = min(k + 1, n)
    dist, idx = tree.query(uv, k=kk)
    dist, idx = dist[:, 1:], idx[:, 1:]
    dm = 0.5 * (diameter_px[:, None] + diameter_px[idx])
    ar = area_px[:, None] / area_px[idx]
    ok = (dist < max_gap * dm) & (ar < area_ratio) & (ar > 1.0 / area_ratio)
    # mutual edges
    edges = set()
    for i in range(n):
        for j in idx[i][ok[i]]:
            edges.add((min(i, int(j)), max(i, int(j))))
    adj = [[] for _ in range(n)]
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    deg = np.array([len(a) for a in adj])
    changed = True
    while changed:
        changed = False
        low = keep & (deg < min_neighbours)
        if low.any():
            changed = True
            for i in np.nonzero(low)[0]:
                keep[i] = False
                for j in adj[i]:
                    deg[j] -= 1
                deg[i] = 0
    # largest connected component among kept
    comp = -np.ones(n, int)
    c = 0
    sizes = []
    for s in np.nonzero(keep)[0]:
        if comp[s] >= 0:
            continue
        stack = [s]
        comp[s] = c
        size = 0
        while stack:
            i = stack.pop()
            size += 1
            for j in adj[i]:
                if keep[j] and comp[j] < 0:
                    comp[j] = c
                    stack.append(j)
        sizes.append(size)
        c += 1
    if not sizes:
        return np.zeros(n, bool)
    best = int(np.argmax(sizes))
    return keep & (comp == best)


def _detect_one_polarity(img, polarity, opts):
    t0 = time.perf_counter()
    bright = pp.to_bright_on_dark(img, polarity)
    d0 = opts.get("dot_diameter_px") or estimate_dot_diameter_px(bright, opts["max_eccentricity"])
    flat, _ = pp.shading_correction(bright, d0 * opts.get("pitch_ratio", 2.0))
    t1 = time.perf_counter()
    mask, thr = pp.otsu_mask(flat)
    mask = pp.remove_small_reflections(mask, opts["reflection_px"])
    reg = region_properties(mask, flat, min_area_px=opts["min_area_px"])
    keep = property_filter(reg, min_area_px=opts["min_area_px"], max_eccentricity=opts["max_eccentricity"])
    reg = reg.take(np.nonzero(keep)[0])
    diam = 0.5 * (reg.major + reg.minor)
    good = grid_consistency_filter(
        reg.centroid, diam, reg.area, max_gap=opts["max_gap"], min_neighbours=opts["min_neighbours"]
    )
    reg = reg.take(np.nonzero(good)[0])
    t2 = time.perf_counter()
    sub = refine_markers(flat, reg.bbox, reg.centroid, blur_px=opts["blur_px"])
    t3 = time.perf_counter()
    return reg, sub, {"preprocess_s": t1 - t0, "regions_s": t2 - t1, "subpixel_s": t3 - t2}, d0


def detect_dot_grid(
    image,
    rows: int | None = None,
    cols: int | None = None,
    hexagonal: bool = False,
    polarity: str = "auto",
    method: str = "ellipse",
    path: str | None = None,
    **options,
):
    """Find every dot of a planar dot grid, with no false dot.

    Parameters
    ----------
    image : (M, N) ndarray
        Grey image (uint8, uint16 or float); colour is averaged.
    rows, cols : int, optional
        Grid size as in BoofCV's ``calibration_target.yaml``; when given the
        number of dots found is checked against ``rows * cols`` (regular) or
        ``ceil(rows * cols / 2)`` (hexagonal) and a mismatch raises.
    hexagonal : bool
    polarity : {"auto", "bright", "dark"}
        ``"dark"`` = dark dots on a bright ground.  ``"auto"`` tries both and
        keeps the one with the larger consistent grid.
    method : {"ellipse", "centroid"}
        Centre estimator put in ``uv``.
    path : str, optional
        Stored in the result.
    **options
        ``max_gap`` (2.6), ``min_neighbours`` (2; 3 for dense grids),
        ``max_eccentricity`` (0.95), ``min_area_px`` (10), ``reflection_px``
        (3), ``blur_px`` (1.0), ``dot_diameter_px`` (estimated),
        ``strict_count`` (True).

    Returns
    -------
    MarkerSet

    Raises
    ------
    DetectionError
        ``"poor image quality: ..."`` when no grid is found or the count differs.
    """
    opts = {
        "max_gap": 2.6, "min_neighbours": 2, "max_eccentricity": 0.95, "min_area_px": 10.0,
        "reflection_px": 3, "blur_px": 1.0, "dot_diameter_px": None, "strict_count": True,
    }
    unknown = set(options) - set(opts) - {"pitch_ratio"}
    if unknown:
        raise DetectionError(f"unknown detect_dot_grid option(s): {sorted(unknown)}")
    opts.update(options)
    name = path or "image"
    raw = np.asarray(image) if image is not None else None
    img = pp.as_grey_float(raw, name)
    pp.check_image_quality(img, pp.full_scale(raw.dtype) if raw.dtype.kind in "ui" else float(img.max() or 1.0), name)
    pols = ["bright", "dark"] if polarity == "auto" else [polarity]
    best = None
    for pol in pols:
        try:
            r = _detect_one_polarity(img, pol, opts)
        except DetectionError:
            continue
        if best is None or len(r[0]) > len(best[1][0]):
            best = (pol, r)
    if best is None or len(best[1][0]) < 3:
        raise DetectionError(f"poor image quality: no dot grid found in {name}")
    pol, (reg, sub, timings, d0) = best
    ms = _finish(reg, sub, method, scale=0, timings=timings, path=path, image_shape=img.shape)
    ms.size_class = np.zeros(len(ms.uv), int)
    ms.extra = {"polarity": pol, "dot_diameter_px": d0}
    if rows is not None and cols is not None:
        expected = int(np.ceil(rows * cols / 2)) if hexagonal else rows * cols
        ms.extra["expected_dots"] = expected
        if opts["strict_count"] and len(ms.uv) > expected:
            raise DetectionError(
                f"wrong target? {name} holds {len(ms.uv)} dots, more than the {rows}x{cols} "
                f"{'hexagonal' if hexagonal else 'regular'} grid's {expected}; give the target the image "
                "shows (--target, or the manifest's 'target')"
            )
        if opts["strict_count"] and len(ms.uv) != expected:
            raise DetectionError(
                f"poor image quality: found {len(ms.uv)} dots in {name}, the {rows}x{cols} "
                f"{'hexagonal' if hexagonal else 'regular'} grid has {expected} (part of the grid out of view or hidden?)"
            )
    return ms
