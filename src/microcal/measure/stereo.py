"""Dense normal-case multi-view stereo: images from x-y stage positions of
one calibrated camera -> one height map on a board grid, with a confidence
per cell.

The method
----------
1. *Undistort and rectify* (:func:`ortho_image`): every image is resampled
   onto the board grid at a reference plane ``Z = z_ref`` through the camera
   model (distortion included).  In the normal case (R fixed, the camera
   moved by the stage in x-y only) a point at height ``Z`` then appears in
   view ``i`` displaced by ``(x - C_i) k`` with ``k = (Z - z_ref) /
   (C_z - Z)``: two views differ by ``(C_j - C_i) k``, a pure x-y
   translation along the baseline (the rectified pair of a stage move).
   This is the exact intersection of the two rays, so the heights below are
   a triangulation with the camera model, in closed form.
2. *Board plane* (:func:`board_plane_z`): the mode of the heights of a
   coarse StereoSGBM (4 x 4 cells, +-2 mm), then of StereoSGBM on 2 x 2
   cells and at full resolution over a window (StereoSGBM locks onto whole
   disparities, so each scale mostly keeps the plane it is given unless
   that is far off), the views resampled at each plane found (at 4 x 4
   and 2 x 2 cells from the images blurred to that scale).
3. *Half resolution* (:func:`_half_resolution`): OpenCV's StereoSGBM
   (:func:`sgbm_heights`) on each rectified pair with an axis-aligned
   baseline (a y baseline is transposed), on the views at 2 x 2 cells,
   disparity -> height by the relation above, refined there (step
   4); the mode of its refined board heights is the board plane, at which
   the views are resampled for the full-resolution refinement.
4. *Refinement* (:func:`refine_heights`): Gauss-Newton on the heights of
   all cells at once, over every image that sees a cell: the locally
   normalised (zero-mean, unit-variance in a Gaussian window: normalised
   cross-correlation) samples of all views at the cell's current 3D point
   are pulled together, the update is solved per window (sigma shrinking
   from 2.5 to 1.5 cells over three iterations at half resolution; 2.0 and
   1.5 at full resolution, from the half-resolution surface), textureless
   cells stay on the board plane, and cells whose views agree better on
   the board plane than on the refined surface go onto it.  The confidence
   of a cell is the windowed information ``sum a^2`` against the prior's
   weight, times the agreement of the views.

Frames: the world is the calibrated camera's (mm), x-y as the stage moves;
the camera of each image is given (:mod:`microcal.pipeline.inspect` moves
the calibrated camera by the stage); docs/inspection.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from microcal.errors import DegenerateGeometryError, InputError

__all__ = ["BoardGrid", "HeightMap", "View", "grid_for", "ortho_image", "view_ortho", "board_plane_z",
           "fit_board_plane",
           "sgbm_heights", "refine_heights", "coarse_plane", "reconstruct", "height_to_z", "Registration",
           "register_views", "ortho_gradients", "remap_points"]


@dataclass(frozen=True)
class BoardGrid:
    """A regular grid of cell centres in the world x-y plane.

    ``origin_mm`` is the centre of cell ``[0, 0]``; row ``i`` is
    ``y = origin_y + i cell_mm``, column ``j`` is ``x = origin_x + j cell_mm``.
    """

    origin_mm: tuple
    cell_mm: float
    shape: tuple  # (rows, cols)

    def xy(self) -> tuple[np.ndarray, np.ndarray]:
        """World X, Y (mm) of every cell, each ``shape``."""
        x = self.origin_mm[0] + np.arange(self.shape[1]) * self.cell_mm
        y = self.origin_mm[1] + np.arange(self.shape[0]) * self.cell_mm
        return np.meshgrid(x, y)

    def to_cell(self, xy_mm) -> np.ndarray:
        """World (N, 2) mm -> fractional (col, row)."""
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        return (xy - np.asarray(self.origin_mm)) / self.cell_mm

    def to_dict(self) -> dict:
        return {"origin_mm": list(map(float, self.origin_mm)), "cell_mm": float(self.cell_mm),
                "shape": [int(self.shape[0]), int(self.shape[1])]}


@dataclass
class HeightMap:
    """The fused reconstruction.

    Attributes
    ----------
    grid : BoardGrid
    z_mm : (rows, cols) float32
        Surface Z in the camera's world frame (NaN where fewer than two
        views see the cell).
    z_board_mm : float
        The board plane found by :func:`board_plane_z` (global; the
        inspection references each deposit to its own local plane).
    confidence : (rows, cols) float32
        0 (no texture, views disagree) .. 1.
    n_views : (rows, cols) uint8
    texture_dn : (rows, cols) float32 or None
        Local grey-level standard deviation of the mean ortho image (DN,
        Gaussian window of 1.5 cells): the grain texture of the paste.
    views : list of View or None
        With ``reconstruct(keep_views=True)``: the images resampled at
        ``info["z_ortho_mm"]`` on ``grid`` as the refinement used them (for
        :func:`register_views`; the caller drops them when done).
    board_plane : (5,) tuple or None
        The bare board's plane ``(z, dz/dx, dz/dy, x, y)``: its Z at world
        ``(x, y)`` and its slopes (:func:`fit_board_plane`; a board not
        level in its clamp); None: level at ``z_board_mm``.
    """

    grid: BoardGrid
    z_mm: np.ndarray
    z_board_mm: float
    confidence: np.ndarray
    n_views: np.ndarray
    info: dict = field(default_factory=dict)
    texture_dn: np.ndarray | None = None
    views: list | None = None
    board_plane: tuple | None = None

    def board_z(self, X, Y) -> np.ndarray:
        """The bare board's Z (mm) at world ``(X, Y)`` (broadcast): its
        fitted plane, else the level ``z_board_mm``."""
        if self.board_plane is None:
            return np.full(np.broadcast(X, Y).shape, self.z_board_mm)
        z, sx, sy, x, y = self.board_plane
        return z + sx * (np.asarray(X) - x) + sy * (np.asarray(Y) - y)

    @property
    def height_um(self) -> np.ndarray:
        """Height above the board's plane (:meth:`board_z`), um (float32)."""
        X, Y = _grid_axes(self.grid) if self.board_plane is not None else (0.0, 0.0)
        return ((self.z_mm - self.board_z(X, Y)) * 1000.0).astype(np.float32)


def height_to_z(k: np.ndarray, z_ref: float, cz: float) -> np.ndarray:
    """``k = (Z - z_ref) / (C_z - Z)`` -> ``Z``."""
    return (z_ref + k * cz) / (1.0 + k)


def grid_for(cameras: Sequence, z_mm: float, cell_mm: float, bbox_mm=None, margin_px: float = 8.0,
             lattice_mm=None) -> BoardGrid:
    """The board grid over the union of the views' footprints at ``z_mm``
    (clipped to ``bbox_mm = (x0, y0, x1, y1)`` when given; with
    ``lattice_mm = (x, y)`` its cells on the lattice of ``cell_mm`` through
    that point)."""
    xs, ys = [], []
    for cam in cameras:
        w, h = cam.image_size
        uv = np.array([[margin_px, margin_px], [w - 1 - margin_px, margin_px],
                       [w - 1 - margin_px, h - 1 - margin_px], [margin_px, h - 1 - margin_px]], float)
        o, d = cam.backproject(uv)
        lam = (z_mm - o[:, 2]) / d[:, 2]
        p = o + lam[:, None] * d
        xs += [p[:, 0].min(), p[:, 0].max()]
        ys += [p[:, 1].min(), p[:, 1].max()]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    if bbox_mm is not None:
        x0, y0 = max(x0, bbox_mm[0]), max(y0, bbox_mm[1])
        x1, y1 = min(x1, bbox_mm[2]), min(y1, bbox_mm[3])
    if lattice_mm is not None:
        x0 = lattice_mm[0] + math.ceil((x0 - lattice_mm[0]) / cell_mm - 1e-9) * cell_mm
        y0 = lattice_mm[1] + math.ceil((y0 - lattice_mm[1]) / cell_mm - 1e-9) * cell_mm
    if x1 <= x0 or y1 <= y0:
        raise InputError("grid: the area asked for lies outside every image")
    cols = int(math.floor((x1 - x0) / cell_mm)) + 1
    rows = int(math.floor((y1 - y0) / cell_mm)) + 1
    return BoardGrid((float(x0), float(y0)), float(cell_mm), (rows, cols))


#: Nodes of the camera map projected beyond each end of the grid
#: (:func:`_project_map`): the spline's end conditions (scipy's edge
#: padding) make it ring near its last nodes, decaying ~0.27 x a node:
#: ending at the grid's own edge the map was up to 0.5 px off within 5
#: cells of it on the 10mm-5.9 camera, with three nodes beyond 0.01 px;
#: with six, 2e-4 px.
MAP_LEAD_NODES = 6


def _project_map(camera, grid: BoardGrid, z_mm, step: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of every cell at height ``z_mm`` (scalar),
    through the full camera model on every ``step``-th cell (from
    :data:`MAP_LEAD_NODES` nodes before the grid to as many after it),
    bicubic between."""
    rows, cols = grid.shape
    L = MAP_LEAD_NODES
    rs = np.arange(-L * step, rows + step + L * step, step)
    cs = np.arange(-L * step, cols + step + L * step, step)
    X = grid.origin_mm[0] + cs * grid.cell_mm
    Y = grid.origin_mm[1] + rs * grid.cell_mm
    XX, YY = np.meshgrid(X, Y)
    P = np.stack([XX.ravel(), YY.ravel(), np.full(XX.size, float(z_mm))], 1)
    uv = camera.project(P, on_fail="nan").reshape(len(rs), len(cs), 2)
    # bicubic spline upsampling of the smooth map (exact at the nodes); the
    # spline is separable: its prefilter is a small dense matrix on the
    # nodes, its evaluation four taps per cell (a sparse matrix)
    Pr, Br = _spline_factors(len(rs), rows, step, L)
    Pc, Bc = _spline_factors(len(cs), cols, step, L)
    out = []
    for c in (0, 1):
        coef = Pr @ uv[..., c].astype(np.float64) @ Pc.T
        out.append(np.asarray(Br @ (Bc @ coef.T).T).astype(np.float32))
    return out[0], out[1]


@functools.lru_cache(maxsize=64)
def _spline_factors(n_in: int, n_out: int, step: int, lead: int = 0, pad: int = 12):
    """The cubic B-spline interpolation of scipy's ``map_coordinates(order=3,
    mode="nearest")`` of ``n_in`` nodes at ``lead + arange(n_out) / step``
    as two factors: the (n_in + 2 pad, n_in) prefilter of the edge-padded
    nodes (scipy pads 12 nodes for that mode) and the sparse (n_out, n_in +
    2 pad) evaluation (four taps a row); their product is the dense
    interpolation matrix to rounding."""
    from scipy.ndimage import map_coordinates, spline_filter1d
    from scipy.sparse import csr_matrix

    t = lead + np.arange(n_out, dtype=np.float64)[None, :] / step
    P = np.empty((n_in + 2 * pad, n_in))
    for k in range(n_in):
        e = np.zeros(n_in)
        e[k] = 1.0
        P[:, k] = spline_filter1d(np.pad(e, pad, mode="edge"), order=3, mode="nearest")
    B = np.empty((n_out, n_in + 2 * pad))
    for k in range(n_in + 2 * pad):
        e = np.zeros(n_in + 2 * pad)
        e[k] = 1.0
        B[:, k] = map_coordinates(e, t + pad, order=3, mode="nearest", prefilter=False)
    P.flags.writeable = False
    return P, csr_matrix(B)


def ortho_image(image: np.ndarray, camera, grid: BoardGrid, z_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The image resampled onto the board grid at plane ``Z = z_mm``
    (bicubic), float32, and the mask of cells inside the image."""
    import cv2

    u, v = _project_map(camera, grid, z_mm)
    w, h = camera.image_size
    img = np.asarray(image, np.float32)
    out = _remap(img, u, v, cv2.INTER_CUBIC)
    ok = (u >= 2) & (v >= 2) & (u <= w - 3) & (v <= h - 3)
    return out, ok


def _remap(img, u, v, interp):
    import cv2

    if max(u.shape) < 32767:
        return cv2.remap(img, u, v, interp, borderMode=cv2.BORDER_REPLICATE)
    out = np.empty(u.shape, np.float32)
    step = 16384
    for r in range(0, u.shape[0], step):
        for c in range(0, u.shape[1], step):
            out[r:r + step, c:c + step] = cv2.remap(img, np.ascontiguousarray(u[r:r + step, c:c + step]),
                                                    np.ascontiguousarray(v[r:r + step, c:c + step]),
                                                    interp, borderMode=cv2.BORDER_REPLICATE)
    return out


def board_plane_z(z_mm: np.ndarray, bin_mm: float = 0.002) -> float:
    """The board plane's Z: the mode of the reconstructed Z values (the bare
    board covers most of a patch and is flat, deposits spread over their
    heights), refined by the mean of the values within two bins of it."""
    z = np.asarray(z_mm, float)
    z = z[np.isfinite(z)]
    if z.size < 100:
        raise DegenerateGeometryError("no two images overlap on the board: nothing to reconstruct")
    lo, hi = np.percentile(z, [1, 99])
    nb = max(3, int(math.ceil((hi - lo) / bin_mm)))
    hist, edges = np.histogram(z, bins=nb, range=(lo, hi + 1e-12))
    hs = np.convolve(hist, [1, 2, 3, 2, 1], mode="same")
    c = 0.5 * (edges[:-1] + edges[1:])[int(np.argmax(hs))]
    near = z[np.abs(z - c) < 2 * bin_mm]
    return float(near.mean()) if near.size else float(c)


def fit_board_plane(z_mm: np.ndarray, confidence: np.ndarray, grid: BoardGrid, not_board_mm=None,
                    step: int = 4) -> tuple | None:
    """The bare board's plane ``(z, dz/dx, dz/dy, x, y)`` (Z at the grid's
    middle ``(x, y)``, slopes): least squares on every ``step``-th cell
    off the discs ``not_board_mm`` (:func:`_bare_board`) with confidence
    above 0.2, three rounds of rejection beyond 3 sigma (MAD) of the
    residuals, started at their median (a tilt of ~2 mrad across the
    bench's 17 mm area lifts one corner 30 um above the level, where the
    level alone made paste of the bare board).  None with fewer than 100
    cells."""
    bare = _bare_board(grid, not_board_mm)[::step, ::step]
    zs = np.asarray(z_mm, float)[::step, ::step]
    ok = bare & np.isfinite(zs) & (np.asarray(confidence)[::step, ::step] > 0.2)
    if ok.sum() < 100:
        return None
    xm = float(grid.origin_mm[0] + 0.5 * (grid.shape[1] - 1) * grid.cell_mm)
    ym = float(grid.origin_mm[1] + 0.5 * (grid.shape[0] - 1) * grid.cell_mm)
    X = grid.origin_mm[0] + np.arange(0, grid.shape[1], step)[None, :] * grid.cell_mm - xm
    Y = grid.origin_mm[1] + np.arange(0, grid.shape[0], step)[:, None] * grid.cell_mm - ym
    dx, dy, zv = np.broadcast_to(X, ok.shape)[ok], np.broadcast_to(Y, ok.shape)[ok], zs[ok]
    A = np.stack([np.ones_like(dx), dx, dy], 1)
    coef = np.array([np.median(zv), 0.0, 0.0])
    keep = np.ones(zv.size, bool)
    for _ in range(3):
        r = zv - A @ coef
        s = 1.4826 * np.median(np.abs(r[keep])) + 1e-7
        keep = np.abs(r) < 3 * s
        if keep.sum() < 100:
            return None
        coef, *_ = np.linalg.lstsq(A[keep], zv[keep], rcond=None)
    return float(coef[0]), float(coef[1]), float(coef[2]), xm, ym


#: A board tilt that moves the board by less than this (mm) anywhere over
#: the area is left out of the refinement, which then works at the level
#: as on a flat board: well inside the 15 um that segments paste, and the
#: bench's twelve flat boards, in our MCCo camera's frame, read 0.27-0.40
#: and -0.11 to -0.19 mrad (3.4-5.0 um over the area: the calibrated
#: frame's own tilt against the stage, the same on every board).
TILT_MIN_MM = 0.010


def _board_tilt(z_mm, grid: BoardGrid, not_board_mm, step: int = 2) -> tuple | None:
    """The bare board's slopes ``(dz/dx, dz/dy, x, y)`` about the grid's
    middle ``(x, y)`` from the finite heights ``z_mm`` (:func:`fit_board_plane`),
    or None where they move the board by less than :data:`TILT_MIN_MM`."""
    pl = fit_board_plane(z_mm, np.isfinite(z_mm).astype(np.float32), grid, not_board_mm, step)
    if pl is None:
        return None
    half = 0.5 * grid.cell_mm * np.array(grid.shape[::-1], float)
    if abs(pl[1]) * half[0] + abs(pl[2]) * half[1] < TILT_MIN_MM:
        return None
    return pl[1:]


def _on_board(grid: BoardGrid, zb: float, tilt):
    """The board at level ``zb`` (at the tilt's ``(x, y)``) with ``tilt``
    (:func:`_board_tilt`) over ``grid``: a float32 array, the scalar ``zb``
    without a tilt."""
    if tilt is None:
        return zb
    sx, sy, xm, ym = tilt
    Xr, Yc = _grid_axes(grid)
    return (np.float32(zb) + np.float32(sx) * (Xr - np.float32(xm)) + np.float32(sy) * (Yc - np.float32(ym))
            ).astype(np.float32)


def _level(z_mm, grid: BoardGrid, tilt):
    """``z_mm`` less the tilt's share (the heights of a level board)."""
    return z_mm if tilt is None else z_mm - (_on_board(grid, 0.0, tilt))


def _sgbm(left: np.ndarray, right: np.ndarray, max_disp: int, min_disp: int, block: int = 3):
    import cv2

    nd = int(math.ceil((max_disp - min_disp + 1) / 16.0)) * 16
    sg = cv2.StereoSGBM_create(minDisparity=int(min_disp), numDisparities=nd, blockSize=block,
                               P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
                               uniquenessRatio=5, speckleWindowSize=0, speckleRange=0,
                               mode=cv2.STEREO_SGBM_MODE_SGBM)
    L = np.clip(left, 0, 255).astype(np.uint8)
    R = np.clip(right, 0, 255).astype(np.uint8)
    d = sg.compute(L, R).astype(np.float32) / 16.0
    d[d < min_disp] = np.nan
    return d


def sgbm_heights(ortho_i, ortho_j, mask_i, mask_j, cam_i, cam_j, grid: BoardGrid, z_ref: float,
                 h_range_mm=(-0.1, 0.4), min_texture_dn: float = 3.0) -> np.ndarray:
    """StereoSGBM on one rectified pair (axis-aligned baseline) -> surface Z
    (mm) on the grid, NaN where SGBM found no match; the disparity is
    triangulated by the module's relation and moved from view ``i``'s
    displaced position onto the grid cell (one fixed-point step)."""
    b = np.asarray(cam_j.C[:2], float) - np.asarray(cam_i.C[:2], float)
    ax = int(np.argmax(np.abs(b)))
    if abs(b[1 - ax]) > 0.05 * abs(b[ax]):
        raise InputError("sgbm_heights: the pair's baseline is not along x or y")
    cz = 0.5 * float(cam_i.C[2] + cam_j.C[2])
    L, R = (ortho_i, ortho_j) if b[ax] > 0 else (ortho_j, ortho_i)
    if ax == 1:
        L, R = L.T, R.T
    bl = abs(float(b[ax]))
    kmin = h_range_mm[0] / (cz - z_ref)
    kmax = h_range_mm[1] / (cz - z_ref)
    dmin = int(math.floor(kmin * bl / grid.cell_mm)) - 1
    dmax = int(math.ceil(kmax * bl / grid.cell_mm)) + 1
    d = _sgbm(np.ascontiguousarray(L), np.ascontiguousarray(R), dmax, dmin)
    if ax == 1:
        d = d.T
    k = d * np.float32(grid.cell_mm / bl)
    m = mask_i & mask_j & (_local_sd(ortho_i) > min_texture_dn)
    k[~m] = np.nan
    # d is at the left view's position q = x + (x - C_left) k: move it onto
    # x.  In cells: column j + k (x_j - C) / cell (the offsets per column and
    # row in float64, the products in float32: 1e-6 cell at the largest)
    cl = cam_i if b[ax] > 0 else cam_j
    x = grid.origin_mm[0] + np.arange(grid.shape[1]) * grid.cell_mm
    y = grid.origin_mm[1] + np.arange(grid.shape[0]) * grid.cell_mm
    kf = np.where(np.isfinite(k), k, np.float32(0.0))
    mx = kf * ((x - cl.C[0]) / grid.cell_mm).astype(np.float32)[None, :]
    mx += np.arange(grid.shape[1], dtype=np.float32)[None, :]
    my = kf * ((y - cl.C[1]) / grid.cell_mm).astype(np.float32)[:, None]
    my += np.arange(grid.shape[0], dtype=np.float32)[:, None]
    del kf
    import cv2

    out = cv2.remap(np.ascontiguousarray(k), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=np.nan)
    del mx, my
    # height_to_z in place: (z_ref + k cz) / (1 + k), in float64
    out = out.astype(np.float64)
    den = out + 1.0
    out *= cz
    out += z_ref
    out /= den
    return out


def _local_sd(img: np.ndarray, s: float = 2.0) -> np.ndarray:
    import cv2

    mu = cv2.GaussianBlur(img, (0, 0), s)
    return np.sqrt(np.maximum(cv2.GaussianBlur(img * img, (0, 0), s) - mu * mu, 0.0))


def worker_threads() -> int:
    """Threads for per-view and per-deposit work: the cores this process may
    use (at most 8)."""
    import os

    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def _per_view(fn, *iterables) -> list:
    """``[fn(*args) for args in zip(*iterables)]``, the views in threads
    (numpy and OpenCV release the GIL on full-size arrays; each view's
    arithmetic is its own, so the results are those of the plain loop)."""
    args = list(zip(*iterables))
    n = min(worker_threads(), len(args))
    if n <= 1:
        return [fn(*a) for a in args]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(n) as ex:
        return list(ex.map(lambda a: fn(*a), args))


def texture_map(views, shape, sigma: float = 1.0) -> np.ndarray:
    """Mean over the views that see each cell of the local grey-level
    standard deviation (DN) in a Gaussian window of ``sigma`` cells: where
    matching has texture (0 where no view sees the cell).  ``views``:
    :class:`View` s on a grid of ``shape``.  (Divided by all the views
    instead, a cell that four of sixteen views see read a quarter of its
    texture: on a 4 x 4 board most of the paste fell below the texture
    threshold and was held on the board plane.)"""
    boxes = [v.box for v in views]
    sds = _per_view(lambda v: _local_sd(v.image, sigma) * v.mask, views)
    acc = _place(sds, boxes, shape)
    n = _place([v.mask for v in views], boxes, shape)
    np.maximum(n, 1.0, out=n)
    acc /= n
    return acc


def _mean_texture(views, shape) -> np.ndarray:
    boxes = [v.box for v in views]
    m = np.maximum(_place([v.mask for v in views], boxes, shape), 1)
    mean = _place([v.image * v.mask for v in views], boxes, shape) / m
    return _local_sd(mean.astype(np.float32), 1.5).astype(np.float32)


def _cell_maps(Xr, Yc, ex, ey, k, ox, oy, cell, out=None):
    """Fractional (col, row) of the points seen at the cells ``(X, Y)``
    displaced by ``(X - C) k``: ``X`` and ``ex = X - C_x`` are (1, cols)
    rows, ``Y`` and ``ey`` (rows, 1) columns, ``k`` a full array (float32;
    the same arithmetic, element by element, as on full X, Y arrays)."""
    u = np.multiply(k, ex, out=None if out is None else out[0])
    u += Xr
    u -= ox
    u /= cell
    v = np.multiply(k, ey, out=None if out is None else out[1])
    v += Yc
    v -= oy
    v /= cell
    return u, v


def _grid_axes(grid: BoardGrid):
    """The float32 world X of the grid's columns (1, cols) and Y of its rows (rows, 1)."""
    x = grid.origin_mm[0] + np.arange(grid.shape[1]) * grid.cell_mm
    y = grid.origin_mm[1] + np.arange(grid.shape[0]) * grid.cell_mm
    return x.astype(np.float32)[None, :], y.astype(np.float32)[:, None]


def _mask8(m) -> np.ndarray:
    """A mask as uint8 (a bool mask's own memory)."""
    m = np.asarray(m)
    return np.ascontiguousarray(m).view(np.uint8) if m.dtype == bool else m.astype(np.uint8)


def _warp_mask(m8, u, v):
    """The view's mask (uint8) at the maps, float32 0/1 (0 outside)."""
    import cv2

    out = cv2.remap(m8, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(np.float32)


def _residual(views, cameras, grid, z_ref, z, s) -> np.ndarray:
    """Windowed disagreement (DN^2) of the views' samples at the surface
    ``z`` (Gaussian window ``s`` cells; a scalar: the plane ``Z = z``, which
    within a nanometre of ``z_ref`` is the views as they are)."""
    import cv2

    Xr, Yc = _grid_axes(grid)
    cz = float(np.mean([c.C[2] for c in cameras]))
    if np.ndim(z) == 0:
        if abs(float(z) - float(z_ref)) < 1e-6:
            return _disagreement([v.image.copy() for v in views], [v.mask.astype(np.float32) for v in views],
                                 [v.box for v in views], grid.shape, s)
        z = np.full(grid.shape, z, np.float32)
    k = ((z - z_ref) / (cz - z)).astype(np.float32)

    def view(vw, cam):
        b = vw.box
        x, y = Xr[:, b[1]], Yc[b[0]]
        ox, oy = _box_origin(grid, b)
        u, v = _cell_maps(x, y, x - np.float32(cam.C[0]), y - np.float32(cam.C[1]), k[b], ox, oy, grid.cell_mm)
        return (cv2.remap(vw.image, u, v, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE),
                _warp_mask(_mask8(vw.mask), u, v))

    Ns, Ms = zip(*_per_view(view, views, cameras))
    return _disagreement(list(Ns), list(Ms), [v.box for v in views], grid.shape, s)


def _disagreement(Ns, Ms, boxes, shape, s) -> np.ndarray:
    """The views' samples ``Ns`` (masks ``Ms``, over their ``boxes``)
    against their mean, squared, averaged over the views and windowed
    (Gaussian of ``s`` cells); ``Ns`` are overwritten."""
    import cv2

    Msum = _place(Ms, boxes, shape)
    np.maximum(Msum, 1.0, out=Msum)
    Nbar = _place([n * m for n, m in zip(Ns, Ms)], boxes, shape)
    Nbar /= Msum
    acc = np.zeros_like(Msum)
    for n, m, b in zip(Ns, Ms, boxes):
        n -= Nbar[b]
        n *= n
        n *= m
        acc[b] += n
    acc /= Msum
    return cv2.GaussianBlur(acc, (0, 0), s)


#: Cells kept around a view's footprint when its work is cut to it
#: (:func:`_box`): more than the widest Gaussian window's reach (OpenCV's
#: 4-sigma half width, 10 cells at sigma 2.5) plus the cubic taps and the
#: largest displacement, so every cell a view sees is computed from the
#: same numbers as over the whole grid.
BOX_MARGIN = 32


def _box(mask: np.ndarray, margin: int = BOX_MARGIN) -> tuple:
    """The (rows, cols) slices of ``mask``'s True cells' bounding box,
    widened by ``margin`` cells (clipped to the array); the first cell
    (False there) when it has none.  A view's per-cell work is done over
    its box only: on a board larger than a view the views' footprints are
    a fraction of the grid each."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return slice(0, 1), slice(0, 1)
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    h, w = mask.shape
    return (slice(max(0, rows[0] - margin), min(h, rows[-1] + 1 + margin)),
            slice(max(0, cols[0] - margin), min(w, cols[-1] + 1 + margin)))


def _sub_grid(grid: BoardGrid, box) -> BoardGrid:
    """The grid of the cells ``box`` (slices) of ``grid``."""
    r, c = box
    return BoardGrid((grid.origin_mm[0] + c.start * grid.cell_mm, grid.origin_mm[1] + r.start * grid.cell_mm),
                     grid.cell_mm, (r.stop - r.start, c.stop - c.start))


def _place(arrays, boxes, shape) -> np.ndarray:
    """The sum over the views of their box-sized ``arrays``, each added at
    its box of a zero grid of ``shape``, in order."""
    acc = np.zeros(shape, np.float32)
    for a, b in zip(arrays, boxes):
        acc[b] += a
    return acc


def _box_origin(grid: BoardGrid, box) -> tuple[float, float]:
    """World (x, y) of the first cell of ``box``."""
    return (grid.origin_mm[0] + box[1].start * grid.cell_mm, grid.origin_mm[1] + box[0].start * grid.cell_mm)


class View(NamedTuple):
    """One image resampled onto the part of the board grid it sees: the
    ortho image and its mask (cells inside the image) over ``box``, the
    bounding box of the cells it sees widened by :data:`BOX_MARGIN`
    (clipped to the grid).  Every per-view array is box-sized, so memory
    and time grow with the views' footprints, not with views x board."""

    image: np.ndarray   # (box rows, box cols) float32
    mask: np.ndarray    # (box rows, box cols) bool
    box: tuple          # (rows, cols) slices of the grid

    def cut(self, sl, fill_mask: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The ortho image and mask over the grid slices ``sl``: outside the
        box the image's edge values repeated and the mask False."""
        (r, c), (br, bc) = sl, self.box
        i0, i1 = max(r.start, br.start), min(r.stop, br.stop)
        j0, j1 = max(c.start, bc.start), min(c.stop, bc.stop)
        shape = (r.stop - r.start, c.stop - c.start)
        if i1 <= i0 or j1 <= j0:
            return np.zeros(shape, np.float32), np.zeros(shape, bool)
        inner = (slice(i0 - br.start, i1 - br.start), slice(j0 - bc.start, j1 - bc.start))
        pad = ((i0 - r.start, r.stop - i1), (j0 - c.start, c.stop - j1))
        if not any(pad[0] + pad[1]):
            return self.image[inner], self.mask[inner]
        return np.pad(self.image[inner], pad, mode="edge"), np.pad(self.mask[inner], pad)


def _footprint_box(camera, grid: BoardGrid, z_mm: float, margin: int) -> tuple:
    """The grid slices of the cells within ``margin`` of the image's
    footprint at ``Z = z_mm`` (its border, every 8 px, back-projected onto
    the plane), clipped to the grid; None when it misses the grid."""
    w, h = camera.image_size
    # the border of the cells the mask keeps (2 <= u <= w - 3), every 8 px
    tu, tv = (np.r_[np.arange(2.0, n - 3.0, 8.0), n - 3.0] for n in (w, h))
    uv = np.concatenate([np.c_[tu, np.full_like(tu, 2.0)], np.c_[tu, np.full_like(tu, h - 3.0)],
                         np.c_[np.full_like(tv, 2.0), tv], np.c_[np.full_like(tv, w - 3.0), tv]])
    o, d = camera.backproject(uv, on_fail="nan")
    p = o[:, :2] + ((z_mm - o[:, 2]) / d[:, 2])[:, None] * d[:, :2]
    if not np.all(np.isfinite(p)):
        # a model that cannot back-project its whole border: the whole grid
        return (slice(0, grid.shape[0]), slice(0, grid.shape[1]))
    j = (p[:, 0] - grid.origin_mm[0]) / grid.cell_mm
    i = (p[:, 1] - grid.origin_mm[1]) / grid.cell_mm
    i0, i1 = max(0, int(np.floor(i.min())) - margin), min(grid.shape[0], int(np.ceil(i.max())) + 1 + margin)
    j0, j1 = max(0, int(np.floor(j.min())) - margin), min(grid.shape[1], int(np.ceil(j.max())) + 1 + margin)
    if i1 <= i0 or j1 <= j0:
        return None
    return (slice(i0, i1), slice(j0, j1))


def view_ortho(image: np.ndarray, camera, grid: BoardGrid, z_mm: float) -> View:
    """:func:`ortho_image` over the view's box only (:class:`View`): the
    same cells as over the whole grid where the box is the whole grid."""
    big = _footprint_box(camera, grid, z_mm, BOX_MARGIN + 4)
    if big is None:
        return View(np.zeros((1, 1), np.float32), np.zeros((1, 1), bool), (slice(0, 1), slice(0, 1)))
    o, m = ortho_image(image, camera, _sub_grid(grid, big), z_mm)
    if not m.any():
        return View(np.zeros((1, 1), np.float32), np.zeros((1, 1), bool), (slice(0, 1), slice(0, 1)))
    b = _box(m)
    return View(np.ascontiguousarray(o[b]), np.ascontiguousarray(m[b]), _in_grid(b, big))


def _view_terms(o, m8, Xr, Yc, cam, ks, grid, G, hz, eps):
    """One view's terms of the Gauss-Newton step at the surface ``k = ks[0]``:
    the locally normalised samples N, their derivative in height A (both
    divided by the local standard deviation) and the view's mask there.
    ``ks = (k, k(z + hz), k(z - hz))``; ``grid``: the view's box's (the
    cells of ``o``, ``Xr`` and ``Yc``)."""
    import cv2

    ox, oy = grid.origin_mm
    ex = Xr - np.float32(cam.C[0])
    ey = Yc - np.float32(cam.C[1])
    W = g = mm = None
    maps = None
    for n, kk in enumerate(ks):
        maps = _cell_maps(Xr, Yc, ex, ey, kk, ox, oy, grid.cell_mm, out=maps)
        w = cv2.remap(o, maps[0], maps[1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        if n == 0:
            W = w
            mm = _warp_mask(m8, *maps)
        elif n == 1:
            g = w
        else:
            # the derivative of the interpolated warp itself (a central difference
            # over +-hz of height: exact for the interpolant, unlike a gradient
            # filter, which under-reads fine texture)
            g -= w
            g /= 2 * hz
    mu = G(W)
    sd = G(W * W)
    sd -= mu * mu
    np.maximum(sd, 0.0, out=sd)
    np.sqrt(sd, out=sd)
    sd += eps
    W -= mu
    W /= sd
    gb = G(g)
    g -= gb
    g /= sd
    return W, g, mm


def refine_heights(views: Sequence[View], cameras: Sequence, grid: BoardGrid, z_ref: float,
                   z_start: np.ndarray, *, sigmas=(2.5, 2.0, 1.5), prior_weight: float = 0.002,
                   max_step_mm: float = 0.02, min_texture_dn: float = 6.0,
                   z_board: float | None = None, texture=None, surface: bool = False) -> tuple:
    """Multi-view Gauss-Newton refinement of the surface Z (module docstring).

    ``views``: the :class:`View` s of the images at ``Z = z_ref``
    (:func:`view_ortho`); each view's work is done over its box.
    ``texture``: :func:`texture_map` of ``views`` when the caller has it
    already (the same array; computed otherwise).

    Returns
    -------
    z : (rows, cols) float64, mm
    confidence : (rows, cols) float32
    n_views : (rows, cols) uint8
    surface : (rows, cols) float32, mm
        Only with ``surface=True``: the refined heights before the board-
        plane test (the cells it moves onto the board plane at their own
        heights), from which the board plane is estimated without the gap
        the test leaves just above the plane it was given.
    """
    import cv2

    Xr, Yc = _grid_axes(grid)
    cz = float(np.mean([c.C[2] for c in cameras]))
    z = z_start.astype(np.float32).copy()
    m8s = [_mask8(v.mask) for v in views]
    boxes = [v.box for v in views]
    nv = np.zeros(grid.shape, np.uint8)
    eps = 1.0
    zb = z_ref if z_board is None else z_board
    # cells without texture (bare mask, the middle of a copper pad) keep the start
    free = (texture_map(views, grid.shape) if texture is None else texture) > min_texture_dn
    hz = np.float32(0.003)
    for it, s in enumerate(sigmas):
        G = lambda a: cv2.GaussianBlur(a, (0, 0), s)  # noqa: E731
        ks = ((z - z_ref) / (cz - z), (z + hz - z_ref) / (cz - z - hz), (z - hz - z_ref) / (cz - z + hz))
        Ns, As, Ms = zip(*_per_view(
            lambda v, m8, cam: _view_terms(v.image, m8, Xr[:, v.box[1]], Yc[v.box[0]], cam,
                                           tuple(k[v.box] for k in ks), _sub_grid(grid, v.box), G, hz, eps),
            views, m8s, cameras))
        del ks
        Msum = _place(Ms, boxes, grid.shape)
        nv = Msum.astype(np.uint8)
        den_v = np.maximum(Msum, 1.0)
        Nbar = _place([n * m for n, m in zip(Ns, Ms)], boxes, grid.shape)
        Nbar /= den_v
        Abar = _place([a * m for a, m in zip(As, Ms)], boxes, grid.shape)
        Abar /= den_v
        num = np.zeros(grid.shape, np.float32)
        den = np.zeros(grid.shape, np.float32)
        res = np.zeros(grid.shape, np.float32) if it == len(sigmas) - 1 else None
        for n, a, m, b in zip(Ns, As, Ms, boxes):
            n -= Nbar[b]      # r = (n - Nbar) m
            n *= m
            a -= Abar[b]      # aa = (a - Abar) m
            a *= m
            num[b] += n * a
            a *= a
            den[b] += a
            if res is not None:
                n *= n
                res[b] += n
        del Ns, As, Ms, Nbar, Abar
        num = G(num)
        den = G(den)
        two = Msum >= 2
        lam = np.float32(prior_weight * np.median(den[two], overwrite_input=True) if np.any(two) else 1.0)
        # the prior pulls cells without information towards the board plane
        dz = z - zb
        dz *= lam
        dz += num
        np.negative(dz, out=dz)
        dz /= den + lam
        np.clip(dz, -max_step_mm, max_step_mm, out=dz)
        dz[~two | ~free] = 0.0
        z += dz
    # the board-plane test: a cell whose views agree better on the board plane
    # than on the refined surface lies on the board (the windows fatten a
    # deposit over the flat copper around it; this takes that skirt back)
    # (ties, as on flat copper where every height looks alike, go to the board)
    # on both sides of the plane: moving only the cells above it left the
    # board around a deposit low by the cells below it (the dense figures'
    # volumes read 8 % high for 5 nl; now 4.0 % RMS, mean -0.8 %, on four
    # bench boards)
    zbd = np.float32(zb)
    z_surface = z.copy() if surface else None
    r_board, r_surface = _per_view(lambda zz: _residual(views, cameras, grid, z_ref, zz, 1.0), [zbd, z])
    z = np.where(r_board <= 1.2 * r_surface, zbd, z)
    info = den / (den + lam)
    agree = np.exp(-G(res) / np.maximum(Msum, 1.0))
    conf = (info * agree).astype(np.float32)
    conf[(nv < 2) | ~free] = 0.0
    zz = z.astype(np.float64)
    zz[nv < 2] = np.nan
    return (zz, conf, nv, z_surface) if surface else (zz, conf, nv)


def _nanmedian0(arrays) -> np.ndarray:
    """``np.nanmedian(np.stack(arrays), axis=0)`` (NaN where every array
    is), by one sort along the stack: the middle value, or the mean of the
    two middle values, of the finite ones."""
    s = np.sort(np.stack(arrays), axis=0)     # NaN sorts last
    n = np.isfinite(s).sum(axis=0)
    lo = np.take_along_axis(s, np.maximum((n - 1) // 2, 0)[None], 0)[0]
    hi = np.take_along_axis(s, (n // 2)[None], 0)[0]
    with np.errstate(all="ignore"):
        out = np.where(n % 2 == 1, lo, (lo + hi) / 2)
    out[n == 0] = np.nan
    return out


def _off_deposits(z: np.ndarray, grid: BoardGrid, discs) -> np.ndarray:
    """``z`` with NaN inside the discs ``(x, y, r)`` (world mm)."""
    if discs is None or len(discs) == 0:
        return z
    # the grid's X of each column and Y of each row (as grid.xy(), without the full arrays)
    X = (grid.origin_mm[0] + np.arange(grid.shape[1]) * grid.cell_mm)[None, :]
    Y = (grid.origin_mm[1] + np.arange(grid.shape[0]) * grid.cell_mm)[:, None]
    out = np.array(z, dtype=float, copy=True)
    for x, y, r in np.asarray(discs, float).reshape(-1, 3):
        j0 = max(0, int(np.floor((x - r - grid.origin_mm[0]) / grid.cell_mm)))
        j1 = min(grid.shape[1], int(np.ceil((x + r - grid.origin_mm[0]) / grid.cell_mm)) + 1)
        i0 = max(0, int(np.floor((y - r - grid.origin_mm[1]) / grid.cell_mm)))
        i1 = min(grid.shape[0], int(np.ceil((y + r - grid.origin_mm[1]) / grid.cell_mm)) + 1)
        if j1 <= j0 or i1 <= i0:
            continue
        sub = (X[:, j0:j1] - x) ** 2 + (Y[i0:i1] - y) ** 2 <= r * r
        out[i0:i1, j0:j1][sub] = np.nan
    # keep the plane findable when the discs cover nearly everything
    return out if np.isfinite(out).sum() >= 100 else z


def _orthos(images, cameras, grid, z) -> list:
    """:func:`view_ortho` of every image (in threads)."""
    return _per_view(lambda im, cam: view_ortho(im, cam, grid, z), images, cameras)


def _resampled(images, cameras, grid, z) -> tuple[list, list]:
    """The views of ``images`` resampled onto ``grid`` at ``Z = z``
    (:func:`_orthos`) and the pairs of them that overlap along a stage
    axis (:func:`_axis_pairs`).

    Raises
    ------
    DegenerateGeometryError
        No two views overlap so.
    """
    views = _orthos(images, cameras, grid, z)
    pairs = _axis_pairs(cameras, views)
    if not pairs:
        raise DegenerateGeometryError("no two images overlap along a stage axis on the board: "
                                      "nothing to reconstruct")
    return views, pairs


def _intersect(p, q):
    """The intersection of two boxes (grid slices), or None."""
    r = slice(max(p[0].start, q[0].start), min(p[0].stop, q[0].stop))
    c = slice(max(p[1].start, q[1].start), min(p[1].stop, q[1].stop))
    return (r, c) if r.stop > r.start and c.stop > c.start else None


def _overlap(a: View, b: View):
    """The intersection of two views' boxes (grid slices), or None."""
    return _intersect(a.box, b.box)


def _in_grid(b, outer):
    """The box ``b``, given within the box ``outer``, as grid slices."""
    return (slice(outer[0].start + b[0].start, outer[0].start + b[0].stop),
            slice(outer[1].start + b[1].start, outer[1].start + b[1].stop))


def _in_box(sl, outer):
    """The grid slices ``sl`` within the box ``outer``."""
    return (slice(sl[0].start - outer[0].start, sl[0].stop - outer[0].start),
            slice(sl[1].start - outer[1].start, sl[1].stop - outer[1].start))


def _axis_pairs(cameras, views) -> list:
    """Image pairs whose baseline is along x or y and that share cells
    (two images from one stage position, no baseline, are no pair)."""
    pairs = []
    for i in range(len(cameras)):
        for j in range(i + 1, len(cameras)):
            b = np.asarray(cameras[j].C[:2]) - np.asarray(cameras[i].C[:2])
            ax = int(np.argmax(np.abs(b)))
            if abs(b[ax]) < 1e-6 or abs(b[1 - ax]) > 0.05 * abs(b[ax]):
                continue
            sl = _overlap(views[i], views[j])
            if sl is not None and (views[i].cut(sl)[1] & views[j].cut(sl)[1]).sum() > 100:
                pairs.append((i, j))
    return pairs


def _pair_heights(views, cameras, grid: BoardGrid, z_ref: float, i: int, j: int):
    """:func:`sgbm_heights` of the pair ``(i, j)`` over the box of the cells
    both see (:func:`_box`): ``(box, Z)``, or None when they share none."""
    sl = _overlap(views[i], views[j])
    if sl is None:
        return None
    (oi, mi), (oj, mj) = views[i].cut(sl), views[j].cut(sl)
    both = mi & mj
    if not both.any():
        return None
    b = _box(both)
    box = _in_grid(b, sl)
    return box, sgbm_heights(oi[b], oj[b], mi[b], mj[b], cameras[i], cameras[j], _sub_grid(grid, box), z_ref)


def _fuse_starts(parts, shape, tile: int = 256) -> np.ndarray:
    """The per-cell median of the pairs' starts ``parts = [(box, Z)]``
    (NaN where none has a value: :func:`_nanmedian0` of the pairs' full-grid
    maps), tile by tile over the pairs that reach each tile, so memory
    stays at a tile x the pairs there however large the board."""
    out = np.full(shape, np.nan)
    parts = [p for p in parts if p is not None]
    for r0 in range(0, shape[0], tile):
        for c0 in range(0, shape[1], tile):
            t = (slice(r0, min(shape[0], r0 + tile)), slice(c0, min(shape[1], c0 + tile)))
            here = []
            for (br, bc), z in parts:
                i0, i1 = max(br.start, t[0].start), min(br.stop, t[0].stop)
                j0, j1 = max(bc.start, t[1].start), min(bc.stop, t[1].stop)
                if i1 > i0 and j1 > j0:
                    a = np.full((t[0].stop - r0, t[1].stop - c0), np.nan)
                    a[i0 - r0:i1 - r0, j0 - c0:j1 - c0] = z[i0 - br.start:i1 - br.start, j0 - bc.start:j1 - bc.start]
                    here.append(a)
            if len(here) == 1:
                out[t] = here[0]
            elif here:
                out[t] = _nanmedian0(here)
    return out


def _best_pair(views, pairs, cameras) -> tuple:
    """The pair that fixes the board plane best: its baseline times the
    square root of the cells both see (the widest pair where every view
    sees the grid; on a board larger than the views, the widest pairs share
    a sliver)."""
    def score(p):
        sl = _overlap(views[p[0]], views[p[1]])
        n = int((views[p[0]].cut(sl)[1] & views[p[1]].cut(sl)[1]).sum())
        return np.linalg.norm(np.asarray(cameras[p[1]].C[:2]) - cameras[p[0]].C[:2]) * math.sqrt(n)

    return max(pairs, key=score)


def _sgbm_plane(views, pairs, cameras, grid: BoardGrid, z_ref: float, not_board_mm, bin_mm: float,
                **sgbm) -> float:
    """The board plane's Z from StereoSGBM (:func:`sgbm_heights` with
    ``sgbm``) on the views of the pair that fixes it best
    (:func:`_best_pair`), over the overlap of their boxes, off the
    programmed deposits."""
    i, j = _best_pair(views, pairs, cameras)
    sl = _overlap(views[i], views[j])
    (oi, mi), (oj, mj) = views[i].cut(sl), views[j].cut(sl)
    sub = _sub_grid(grid, sl)
    zc = sgbm_heights(oi, oj, mi, mj, cameras[i], cameras[j], sub, z_ref, **sgbm)
    return board_plane_z(_off_deposits(zc, sub, not_board_mm), bin_mm=bin_mm)


def coarse_plane(images: Sequence[np.ndarray], cameras: Sequence, *, cell_mm: float = 0.01, bbox_mm=None,
                 z_guess_mm: float = 0.0, not_board_mm=None, lattice_mm=None) -> float:
    """The board plane's Z (mm) to some 10-40 um, from StereoSGBM over
    +-2 mm of ``z_guess_mm`` on 4 x 4 cells of ``cell_mm`` (the images
    blurred to that scale and resampled onto those cells: a sixteenth of a
    full resampling), off the discs ``not_board_mm``: the first step of
    :func:`reconstruct`, and where the board's fiducials are looked for."""
    z0 = float(z_guess_mm)
    coarse = _coarse_grid(grid_for(cameras, z0, cell_mm, bbox_mm, lattice_mm=lattice_mm), 4)
    cviews, cpairs = _resampled([_prefilter(im, cam, coarse.cell_mm, z0) for im, cam in zip(images, cameras)],
                                cameras, coarse, z0)
    return _sgbm_plane(cviews, cpairs, cameras, coarse, z0, not_board_mm, 0.004,
                       h_range_mm=(-2.0, 2.0), min_texture_dn=1.0)


def reconstruct(images: Sequence[np.ndarray], cameras: Sequence, *, cell_mm: float = 0.01,
                bbox_mm=None, z_guess_mm: float | None = None, refine: bool = True,
                sigmas=None, min_texture_dn: float = 6.0, not_board_mm=None, lattice_mm=None,
                progress=None, keep_views: bool = False, coarse_z_mm: float | None = None) -> HeightMap:
    """Images of one board from several stage positions -> fused height map.

    Parameters
    ----------
    images : sequence of (H, W) arrays
    cameras : sequence of PinholeCamera
        One per image; same R and intrinsics (normal case), C from the stage.
    cell_mm : float
        Grid cell (default 10 um, about the pixel footprint of 10mm-5.9).
    bbox_mm : (x0, y0, x1, y1), optional
        World area to reconstruct (default: the union of the footprints).
    z_guess_mm : float, optional
        Board Z to start the search from (default 0; the board is searched
        within +-2 mm of it).
    refine : bool
        False: the StereoSGBM start alone (the peer of the bench).
    lattice_mm : (x, y), optional
        Put the grid's cells on the lattice of ``cell_mm`` through this
        point (maps of neighbouring areas then mosaic cell for cell).
    not_board_mm : (N, 3) float, optional
        Discs ``(x, y, radius)`` (world mm) where the board plane is not to
        be looked for (the programmed deposits): on a small patch crowded
        with large deposits the commonest height may be the paste's.
    progress : callable, optional
        ``progress(step_name)`` after each step.
    keep_views : bool
        Keep the views the refinement used in the map (``HeightMap.views``).
    coarse_z_mm : float, optional
        The coarse search's board plane when the caller has it already
        (:func:`coarse_plane`, e.g. where the fiducials were looked for):
        that search is not run again.

    Raises
    ------
    InputError
        An image whose size differs from its camera's.
    DegenerateGeometryError
        No two images overlap.
    """
    if len(images) != len(cameras) or len(images) < 2:
        raise InputError(f"reconstruct: expected two or more images with one camera each, "
                         f"got {len(images)} images and {len(cameras)} cameras")
    for n, (im, cam) in enumerate(zip(images, cameras)):
        a = np.asarray(im)
        if a.ndim != 2 or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise InputError(f"image {n}: expected a 2-D array of grey levels, got shape {a.shape} "
                             f"of {a.dtype}")
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            raise InputError(f"image {n}: {int(np.size(a) - np.isfinite(a).sum())} grey levels are NaN "
                             "or infinite; expected finite grey levels")
        h, w = a.shape
        if (w, h) != tuple(cam.image_size):
            raise InputError(f"image {n}: {w} x {h} px but the camera is calibrated for "
                             f"{cam.image_size[0]} x {cam.image_size[1]} px")
    tick = progress or (lambda name: None)
    z0 = 0.0 if z_guess_mm is None else float(z_guess_mm)

    def rectify(z, grid=None):
        # the views resampled at the plane Z = z (on the grid for it unless
        # given) and the pairs that overlap there
        grid = grid_for(cameras, z, cell_mm, bbox_mm, lattice_mm=lattice_mm) if grid is None else grid
        return (grid, *_resampled(images, cameras, grid, z))

    # the board plane from a coarse SGBM over a wide range (4 x 4 cells: the
    # images blurred to that scale and resampled onto 4 x 4 cells, what the
    # full-resolution views' 4 x 4-cell averages held, for a sixteenth of
    # the resampling)
    zb = float(coarse_z_mm) if coarse_z_mm is not None else \
        coarse_plane(images, cameras, cell_mm=cell_mm, bbox_mm=bbox_mm, z_guess_mm=z0, not_board_mm=not_board_mm,
                     lattice_mm=lattice_mm)
    # then the plane again from SGBM on views resampled onto 2 x 2 cells at
    # that plane (some 10-40 um off the board) and at full resolution over
    # a window, the views resampled at each plane found; there the
    # half-resolution pass (:func:`_half_resolution`) gives the start and
    # the board plane of the one full-resolution refinement.  StereoSGBM's
    # sub-pixel disparities lock onto whole disparities (at full resolution
    # one is ~50 um of height on this bench), so its plane can be several
    # um off and its heights are a poor start; refined at half resolution
    # the board's heights average four cells each.  StereoSGBM alone (the
    # peer, no refinement) runs as it always has: at full resolution from
    # the coarse plane until the board sits at zero disparity (its figures
    # hang on where its locked plane lands: a few um of plane are 10 % of a
    # 5 nl deposit)
    trace = [zb]
    z_ortho = zb
    if refine:
        grid = grid_for(cameras, z_ortho, cell_mm, bbox_mm, lattice_mm=lattice_mm)
        hg = _coarse_grid(grid, 2)
        # the plane searches and the half-resolution pass work on views
        # resampled onto 2 x 2 cells from the images blurred to that scale
        # (:func:`_prefilter`: a quarter of a full resampling each time the
        # plane moves), the full-resolution StereoSGBM window on that window
        # alone (:func:`_window_plane`), and the full-resolution views are
        # resampled once, at the plane found.  (Each search resampled the
        # whole views at full resolution before, three or four times a
        # board, and took 2 x 2-cell averages of them: 0.4-0.5 s of the
        # bench's 2048 x 2048 pair.)
        blurred = [_prefilter(im, cam, hg.cell_mm, z_ortho) for im, cam in zip(images, cameras)]

        def rectify_half(z):
            return _resampled(blurred, cameras, hg, z)

        hv, pairs = rectify_half(z_ortho)
        zb = _sgbm_plane(hv, pairs, cameras, hg, z_ortho, not_board_mm, 0.001, h_range_mm=(-0.1, 0.4))
        trace.append(zb)
        if abs(zb - z_ortho) >= 0.001:
            z_ortho = zb
            hv, pairs = rectify_half(z_ortho)
        zb = _window_plane(images, cameras, grid, hv, pairs, z_ortho, not_board_mm)
        trace.append(zb)
        if abs(zb - z_ortho) >= 0.001:
            z_ortho = zb
            hv, pairs = rectify_half(z_ortho)
        for _ in range(3):
            zh, zb, tilt = _half_resolution(hv, pairs, cameras, hg, z_ortho, not_board_mm, min_texture_dn)
            trace.append(zb)
            moved = abs(zb - z_ortho)
            if moved >= 0.001:
                z_ortho = zb
                if moved >= 0.02:
                    hv, pairs = rectify_half(z_ortho)
            if moved < 0.02:
                break
        del hv, blurred
        grid, views, pairs = rectify(z_ortho, grid)
        # (within a micrometre the plane is the views' own: the board-plane
        # test then compares the views as they are)
        zb = z_ortho
        tick("rectify")
        tick("sgbm")
        hm = _refine_full(images, cameras, grid, views, z_ortho, zb, _full_from_half(zh, zb, grid.shape),
                          min_texture_dn, not_board_mm, sigmas, trace, len(pairs), tick, tilt)
        if not keep_views:
            hm.views = None
        return hm
    for n in range(3):
        if n:
            z_ortho = zb
        grid, views, pairs = rectify(z_ortho)
        zs, _, zb = _sgbm_start(views, pairs, cameras, grid, z_ortho, not_board_mm, min_texture_dn)
        trace.append(zb)
        if abs(zb - z_ortho) < 0.001:
            break
    tick("rectify")
    tick("sgbm")
    zb1 = zb       # the board plane; the ortho images are at z_ortho (within a few um of it)
    nvm = _place([v.mask for v in views], [v.box for v in views], grid.shape).astype(np.uint8)
    conf = np.isfinite(zs).astype(np.float32)
    # a board not level in its clamp: the level under its tilt
    tilt = _board_tilt(zs, grid, not_board_mm, step=4)
    if tilt is not None:
        zb1 = board_plane_z(_off_deposits(_level(zs, grid, tilt), grid, not_board_mm), bin_mm=0.001)
    zz = np.where(np.isfinite(zs), zs, _on_board(grid, zb1, tilt))
    zz[nvm < 2] = np.nan
    return HeightMap(grid, zz.astype(np.float32), zb1, conf, nvm, info={"method": "sgbm", "pairs": len(pairs)},
                     texture_dn=_mean_texture(views, grid.shape),
                     board_plane=(zb1, *tilt) if tilt is not None else None)


#: Cells (per side) of the full-resolution StereoSGBM window that checks
#: the board plane of the 2 x 2-cell search (the middle of the best pair's
#: overlap).  At full resolution a sixteenth of a disparity is a small
#: height on a short baseline too (the scaling section's 2.3 mm: 8.6 um),
#: where at 2 x 2 cells StereoSGBM locked onto the plane it was given
#: (105 um off on those crops) and the refinement could not leave it; on
#: the bench's 6.2 mm the 2 x 2-cell plane is the nearer one (4-17 um off,
#: the window's alone 20-30 um: locked one disparity above), and there the
#: window finds the plane it is given.
PLANE_WINDOW = 1024


def _sgbm_start(views, pairs, cameras, grid: BoardGrid, z_ref: float, not_board_mm, min_texture_dn: float):
    """StereoSGBM on every pair (:func:`_pair_heights`), fused
    (:func:`_fuse_starts`), NaN where the views have no texture
    (:func:`texture_map`), and the mode of it off the deposits:
    ``(heights, texture, plane)``."""
    starts = _per_view(lambda i, j: _pair_heights(views, cameras, grid, z_ref, i, j), *zip(*pairs))
    texm = texture_map(views, grid.shape)
    zs = np.where(texm > min_texture_dn, _fuse_starts(starts, grid.shape), np.nan)
    return zs, texm, board_plane_z(_off_deposits(zs, grid, not_board_mm), bin_mm=0.001)


def _coarse_grid(grid: BoardGrid, f: int) -> BoardGrid:
    """The grid of ``f`` x ``f`` blocks of ``grid``'s cells (each at its
    block's centre; a last partial block dropped)."""
    h = 0.5 * (f - 1) * grid.cell_mm
    return BoardGrid((grid.origin_mm[0] + h, grid.origin_mm[1] + h), f * grid.cell_mm,
                     (max(1, grid.shape[0] // f), max(1, grid.shape[1] // f)))


def _prefilter(image, camera, cell_mm: float, z_mm: float) -> np.ndarray:
    """The image blurred to the scale of ``cell_mm`` cells on the plane
    ``Z = z_mm`` (a Gaussian of a cell's box's standard deviation, in
    pixels of the camera's footprint there), float32."""
    import cv2

    fpx = 0.5 * float(camera.K[0, 0] + camera.K[1, 1])
    sigma = cell_mm / math.sqrt(12.0) * fpx / float(camera.C[2] - z_mm)
    return cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), sigma)


def _refined_plane(z_surface, conf, zb1: float, grid: BoardGrid, not_board_mm):
    """The board plane from the refined surface (before the board-plane
    test, :func:`refine_heights` ``surface=True``) at the cells with
    texture and two views off the deposits, within 20 um of the plane: the
    mode of those heights (:func:`board_plane_z`) about ``zb1`` first, then
    about the plane found (the window centred on a start 10 um off cuts
    one side of the board's spread), or None when 200 or fewer cells
    qualify."""
    ok = (conf > 0) & np.isfinite(z_surface)
    ok &= np.isfinite(_off_deposits(np.where(ok, z_surface, np.nan), grid, not_board_mm))
    zs = z_surface[ok]
    c = float(zb1)
    for _ in range(3):
        near = zs[np.abs(zs - c) < 0.02]
        if near.size <= 200:
            return None
        c_new = board_plane_z(near, bin_mm=0.0005)
        done = abs(c_new - c) < 2e-4
        c = c_new
        if done:
            break
    return c


def _window_plane(images, cameras, grid: BoardGrid, hviews, pairs, z_ref: float, not_board_mm) -> float:
    """The board plane from full-resolution StereoSGBM over the middle
    :data:`PLANE_WINDOW` x :data:`PLANE_WINDOW` cells of the best pair's
    overlap (found on its half-resolution views ``hviews``), the images
    resampled over that window alone."""
    i, j = _best_pair(hviews, pairs, cameras)
    r, c = _overlap(hviews[i], hviews[j])
    r, c = (slice(2 * a.start, min(n, 2 * a.stop)) for a, n in zip((r, c), grid.shape))
    r, c = (slice(max(a.start, (a.start + a.stop - PLANE_WINDOW) // 2), min(a.stop, (a.start + a.stop + PLANE_WINDOW) // 2))
            for a in (r, c))
    wg = _sub_grid(grid, (r, c))
    wv = [_orthos([images[k]], [cameras[k]], wg, z_ref)[0] for k in (i, j)]
    return _sgbm_plane(wv, [(0, 1)], [cameras[i], cameras[j]], wg, z_ref, not_board_mm, 0.001,
                       h_range_mm=(-0.4, 0.4))


def _full_from_half(zh: np.ndarray, zb: float, shape) -> np.ndarray:
    """The half-resolution surface ``zh`` (NaN: ``zb``) interpolated onto the
    full grid of ``shape`` (bilinear; an odd last row or column repeated)."""
    import cv2

    z = np.where(np.isfinite(zh), zh, zb).astype(np.float32)
    up = cv2.resize(z, (2 * z.shape[1], 2 * z.shape[0]), interpolation=cv2.INTER_LINEAR)
    return np.pad(up, ((0, shape[0] - up.shape[0]), (0, shape[1] - up.shape[1])), mode="edge")


def _half_resolution(hv, pairs, cameras, hg: BoardGrid, z_ref: float, not_board_mm,
                     min_texture_dn: float):
    """StereoSGBM on every pair of the views ``hv`` on the 2 x 2-cell grid
    ``hg`` (:func:`_coarse_grid` of the full one), refined there
    (:func:`refine_heights`), and the board plane from it
    (:func:`_refined_plane`): ``(surface on hg, plane, tilt)``, the
    board's level at ``plane`` with ``tilt`` (:func:`_board_tilt`; None:
    level)."""
    import cv2

    zs, texm, zb = _sgbm_start(hv, pairs, cameras, hg, z_ref, not_board_mm, min_texture_dn)
    # each step at most 0.2 of a (half-resolution) cell of parallax on the
    # widest pair, 20 um at least: on a short baseline a cell of parallax is
    # a large height, and a plane 100 um off needs more than 3 x 20 um
    cz = float(np.mean([c.C[2] for c in cameras]))
    b = max(float(np.linalg.norm(np.asarray(cameras[j].C[:2]) - cameras[i].C[:2])) for i, j in pairs)
    step = max(0.02, 0.2 * hg.cell_mm * (cz - z_ref) / b)

    def refined(board):
        # the cells without texture start on the board, and the prior pulls there
        zf = np.where(np.isfinite(zs), zs, board)
        zf = cv2.GaussianBlur(cv2.medianBlur(zf.astype(np.float32), 5), (0, 0), 1.5)
        return refine_heights(hv, cameras, hg, z_ref, zf, min_texture_dn=min_texture_dn, z_board=board,
                              texture=texm, surface=True, max_step_mm=step)

    z, conf, _, zsurf = refined(zb)
    # a board not level in its clamp: its tilt from the refined surface
    # (StereoSGBM's heights lock onto whole disparities, at the plane most
    # of the board's on one), and where it moves the board by
    # TILT_MIN_MM or more, refined again with the board on that plane: the
    # level alone left one corner of a board tilted 5 mrad 55 um below
    # its board and read it as paste
    tilt = _board_tilt(np.where(conf > 0, zsurf, np.nan), hg, not_board_mm)
    if tilt is not None:
        zl = _refined_plane(_level(zsurf, hg, tilt), conf, zb, hg, not_board_mm)
        zb = zb if zl is None else zl
        z, conf, _, zsurf = refined(_on_board(hg, zb, tilt))
    zb2 = _refined_plane(_level(zsurf, hg, tilt), conf, zb, hg, not_board_mm)
    return z, zb if zb2 is None else zb2, tilt


#: The full-resolution refinement's Gaussian windows (cells), one
#: Gauss-Newton step each: it starts from the half-resolution pass's
#: refined surface (:func:`_half_resolution`, windows 2.5, 2.0 and 1.5 of
#: its cells), where the 2.5-cell window added nothing (4 bench boards:
#: the cap fits' figures the same to 0.005 percentage point, the dense
#: map's 5 nl volume error 3.97 % RMS with it against 3.81 % without; one
#: window of 1.5 cells alone: 4.11 %).
FULL_SIGMAS = (2.0, 1.5)


def _refine_full(images, cameras, grid, views, z_ortho: float, zb1: float, zf, min_texture_dn: float,
                 not_board_mm, sigmas, trace: list, n_pairs: int, tick, tilt=None) -> HeightMap:
    """The full-resolution refinement from the start ``zf`` (the
    half-resolution surface) on the views at ``z_ortho`` (the
    half-resolution plane, ``zb1``; :func:`refine_heights`); the board
    plane of its textured cells checks ``zb1``, and where it lies 20 um or
    more off, the views are resampled there and refined again (up to three
    times).  ``tilt``: the board's (:func:`_board_tilt`), the board plane
    then the level ``zb1`` under it."""
    texm = texture_map(views, grid.shape)
    sigmas = FULL_SIGMAS if sigmas is None else sigmas
    board = _on_board(grid, zb1, tilt)
    z, conf, nv, zsurf = refine_heights(views, cameras, grid, z_ortho, zf, min_texture_dn=min_texture_dn,
                                        z_board=board, texture=texm, surface=True, sigmas=sigmas)
    # the board plane stays the half-resolution pass's, at which the views are
    # resampled: there each cell's heights are the mean of four, and the
    # mode of the board's was nearer the cap fits' planes (0.3, 0.3, 4.7
    # and 0.4 um on four bench boards; 1.1, 0.3, 3.4, 0.4 um with the
    # plane search as it is now) than the full-resolution surface's
    # (1.7, 0.9, 5.8, 0.1 um; on the true camera's test board 2.6 um
    # against 0.07 um, the board at Z = 0).  The full-resolution surface
    # only checks that plane: 20 um or more off (the refined board's
    # heights spread by some +-10 um, so a smaller move is no miss), the
    # views are resampled at its plane and refined again from the surface
    for _ in range(3):
        zb2 = _refined_plane(_level(zsurf, grid, tilt), conf, zb1, grid, not_board_mm)
        if zb2 is None or abs(zb2 - z_ortho) < 0.02:
            break
        held = (z == np.float32(board)) | (conf <= 0)
        board = _on_board(grid, zb2, tilt)
        z = np.where(held & np.isfinite(z), board, z)
        zb1 = z_ortho = zb2
        views = _orthos(images, cameras, grid, z_ortho)
        trace.append(zb2)
        z, conf, nv, zsurf = refine_heights(views, cameras, grid, z_ortho,
                                            np.where(np.isfinite(z), z, board).astype(np.float32),
                                            min_texture_dn=min_texture_dn, z_board=board,
                                            surface=True, sigmas=sigmas)
    tick("refine")
    info = {"method": "sgbm+multiview-ncc", "pairs": n_pairs, "z_ortho_mm": z_ortho, "board_plane_trace_mm": trace}
    if tilt is not None:
        info["board_tilt_mrad"] = [1e3 * tilt[0], 1e3 * tilt[1]]
    plane = (zb1, *tilt) if tilt is not None else None
    return HeightMap(grid, z.astype(np.float32), zb1, conf, nv, info=info,
                     texture_dn=_mean_texture(views, grid.shape), views=views, board_plane=plane)


def _bare_board(grid: BoardGrid, not_board_mm) -> np.ndarray:
    """The grid's cells outside the discs ``(x, y, radius)`` (world mm) and
    8 cells in from its edge."""
    board = np.ones(grid.shape, bool)
    if not_board_mm is not None:
        for x, y, r in np.asarray(not_board_mm, float).reshape(-1, 3):
            j0, i0 = (int(np.floor(v)) for v in grid.to_cell([[x - r, y - r]])[0])
            j1, i1 = (int(np.ceil(v)) + 1 for v in grid.to_cell([[x + r, y + r]])[0])
            i0, j0 = max(i0, 0), max(j0, 0)
            i1, j1 = min(max(i1, i0), grid.shape[0]), min(max(j1, j0), grid.shape[1])
            if i1 <= i0 or j1 <= j0:
                continue
            X = grid.origin_mm[0] + np.arange(j0, j1) * grid.cell_mm
            Y = grid.origin_mm[1] + np.arange(i0, i1) * grid.cell_mm
            board[i0:i1, j0:j1] &= np.hypot(X[None, :] - x, Y[:, None] - y) > r
    board[:8] = board[-8:] = False
    board[:, :8] = board[:, -8:] = False
    return board


class Registration(NamedTuple):
    """What :func:`register_views` found.  What it cannot find (the
    stage errors' mean, and their share in the pattern of a board plane off
    its plane) and what its shifts' noise leaves: the module
    :mod:`microcal.measure.stage_uncertainty`."""

    cameras: list              # the corrected cameras C_i - s_i
    shifts_mm: np.ndarray      # (n, 2) s_i; NaN when not registered
    noise_cov_mm2: np.ndarray  # (2n, 2n) the shifts' covariance from the image noise (x0, y0, x1, ...)
    centres_mm: np.ndarray     # (n, 2) the cameras' centres as given (x, y)


def register_views(images, cameras, grid: BoardGrid, z_ref: float, not_board_mm=None, *,
                   iterations: int = 4, highpass_cells: float = 8.0, min_cells: int = 2000, views=None):
    """Correct each view's camera centre for the stage's repeatability error
    by registering the bare board between the views.

    Points of the plane ``Z = z_ref`` appear in an ortho image at their true
    position minus the error of the camera centre (``C_true - C``), whatever
    the height of the camera; so the shift that aligns view ``b``'s ortho
    image with view ``a``'s over the board both see (discs ``not_board_mm =
    (x, y, radius)`` left out, cells with an edge only: pad outlines) is
    ``C_a error - C_b error``.  Every pair of views that shares at least
    ``min_cells`` such cells gives one such difference; the shifts ``s_i``
    are their least-squares solution (each pair weighted by its cells,
    the shifts' mean zero), and ``C_i - s_i`` puts every view in one frame.
    On a board larger than the views' common area (a 4 x 4 grid: no cell
    that every view sees) that is what makes the correction possible at all.
    A board plane off ``z_ref`` appears as shifts proportional to
    the camera centres: that pattern is taken out of the shifts (the
    stage errors' own share of it is lost with it).
    Both images are high-passed (Gaussian of ``highpass_cells``) so the
    sensor-fixed shading does not pull, and a gain per view is fitted.
    ``views``: the images already resampled at ``z_ref`` on ``grid``
    (:func:`view_ortho`, e.g. ``HeightMap.views``), else they are.

    Returns
    -------
    Registration
        The corrected cameras ``C_i - s_i``, the (n, 2) shifts ``s_i``
        taken relative to their mean (the frame of the views' mean, in
        which each view's own error averages) and their covariance from
        the image noise.  Pairs with enough board edges that do not
        connect every view: the cameras as given and shifts of NaN.
    """
    import cv2

    views = _orthos(images, cameras, grid, z_ref) if views is None else views
    board = _bare_board(grid, not_board_mm)
    # each view's cells away from its footprint's edge (the high-pass mixes
    # in the zeros outside it within ~3 of its sigmas)
    e = int(np.ceil(3.0 * highpass_cells)) + 2
    inner = [cv2.erode(_mask8(v.mask), np.ones((2 * e + 1, 2 * e + 1), np.uint8), borderType=cv2.BORDER_CONSTANT,
                       borderValue=0) > 0 for v in views]
    # the boxes of the inner cells (grid slices)
    boxes = [_in_grid(_box(m, 0), v.box) for v, m in zip(views, inner)]

    def highpass(n, ov):
        # view n's high-passed ortho image over the grid slices ov (the
        # overlap of two views' boxes: the blur's reach, 4 sigma, stays
        # inside it from every inner cell, so the values there are those of
        # the whole box) and its gradients; per pair, so that only the views
        # themselves are held at once (a whole board's worth)
        o = views[n].image[_in_box(ov, views[n].box)]
        h = o - cv2.GaussianBlur(o, (0, 0), highpass_cells)
        return h, ortho_gradients(h)

    def pair_shift(a, b):
        # the shift of view b onto view a over the board both see (the cells
        # with an edge in view a): (shift, cells) or None; over the box of
        # the cells both see (the whole grid where every view sees it)
        rc = _intersect(boxes[a], boxes[b])
        if rc is None or (rc[0].stop - rc[0].start) * (rc[1].stop - rc[1].start) < min_cells:
            return None
        r, c = rc
        ra, rb = _in_box(rc, views[a].box), _in_box(rc, views[b].box)
        ok = inner[a][ra] & inner[b][rb] & board[r, c]
        if ok.sum() < min_cells:
            return None
        ov = _overlap(views[a], views[b])
        ha, ga = highpass(a, ov)
        ia = _in_box(rc, ov)
        edge = np.hypot(ga[0][ia], ga[1][ia])
        use = ok & (edge > 4.0 * 1.4826 * float(np.median(edge[ok])))
        if use.sum() < min_cells:
            return None
        ii, jj = np.nonzero(use)
        ref = ha[ia][ii, jj].astype(np.float64)
        del ha, ga
        # view b around that box (a shift is a fraction of a cell; the inner
        # cells lie far inside view b's box)
        r2 = slice(max(0, r.start - 8), min(grid.shape[0], r.stop + 8))
        c2 = slice(max(0, c.start - 8), min(grid.shape[1], c.stop + 8))
        ii = ii + (r.start - r2.start)
        jj = jj + (c.start - c2.start)
        s = np.zeros(2)
        g = 1.0
        hb, gb = highpass(b, ov)
        b2 = _in_box((r2, c2), ov)
        stack = np.dstack([hb[b2], gb[0][b2], gb[1][b2]]).astype(np.float32)
        del hb, gb
        for _ in range(iterations):
            S = remap_points(stack, jj + s[0] / grid.cell_mm, ii + s[1] / grid.cell_mm).astype(np.float64)
            res = g * S[:, 0] - ref
            J = np.stack([g * S[:, 1] / grid.cell_mm, g * S[:, 2] / grid.cell_mm, S[:, 0]], 1)
            w = 1.0 / np.sqrt(1.0 + (res / (3.0 * 1.4826 * np.median(np.abs(res)) + 1e-6)) ** 2)
            N = J.T @ (J * w[:, None])
            step = np.linalg.solve(N, -(J.T @ (w * res)))
            s += step[:2]
            g += step[2]
            if np.max(np.abs(step[:2])) < 1e-6:
                break
        # the shift's covariance from the image noise: the weighted residuals'
        # variance through the last step's normal equations (the step that
        # ended the iteration moved the shift by < 1e-6 cell)
        var = float(np.sum(w * res * res) / max(len(res) - 3, 1))
        return s, int(use.sum()), var * np.linalg.inv(N)[:2, :2]

    # every pair of views that shares enough board edges gives s_b - s_a;
    # the views' shifts are the weighted least-squares solution of those
    # differences (weights: the cells used), their mean zero
    from scipy.linalg import block_diag
    from scipy.sparse import coo_array
    from scipy.sparse.csgraph import connected_components

    nv = len(images)
    pairs, rhs, wts, covs = [], [], [], []
    for a in range(nv):
        for b in range(a + 1, nv):
            got = pair_shift(a, b)
            if got is not None:
                pairs.append((a, b))
                rhs.append(got[0])
                wts.append(np.sqrt(got[1]))
                covs.append(got[2])
    centres = np.array([np.asarray(c.C[:2], float) for c in cameras])
    failed = Registration(list(cameras), np.full((nv, 2), np.nan), np.full((2 * nv, 2 * nv), np.nan), centres)
    if not pairs:
        return failed
    ab = np.asarray(pairs)
    if connected_components(coo_array((np.ones(len(ab)), (ab[:, 0], ab[:, 1])), shape=(nv, nv)),
                            directed=False)[0] > 1:
        return failed
    rows = np.zeros((len(ab), nv))
    rows[np.arange(len(ab)), ab[:, 0]] = -1.0
    rows[np.arange(len(ab)), ab[:, 1]] = 1.0
    A = np.vstack([rows * np.asarray(wts)[:, None], np.ones((1, nv))])
    # the shifts are linear in the pairs' shifts: M (views x pairs), the
    # same for x and y
    M = np.linalg.lstsq(A, np.vstack([np.diag(wts), np.zeros((1, len(ab)))]), rcond=None)[0]
    # in the frame of the views' mean (each view's own error averages in)
    M -= M.mean(axis=0)
    shifts = M @ np.asarray(rhs)
    # a board plane off z_ref shifts the views in proportion to their
    # centres, (C_i - mean C) k: that part is the plane's (the local planes
    # take it), not the stage's; taken as stage error it would scale the
    # board laterally (k of 0.3 % is 14 um at 5 mm from the middle)
    dc = centres - centres.mean(axis=0)
    Q = np.eye(2 * nv)
    if np.sum(dc * dc) > 0:
        k = float(np.sum(dc * shifts) / np.sum(dc * dc))
        shifts -= k * dc
        Q -= np.outer(dc.ravel(), dc.ravel()) / np.sum(dc * dc)
    # the shifts' covariance from the pairs' (view-major x, y): Q M cov M^T Q^T
    Mk = np.kron(M, np.eye(2))
    cov = Mk @ block_diag(*covs) @ Mk.T
    cams = [c.with_pose(c.R, np.asarray(c.C, float) - np.r_[d, 0.0]) for c, d in zip(cameras, shifts)]
    return Registration(cams, shifts, Q @ cov @ Q.T, centres)


def ortho_gradients(o: np.ndarray):
    """Central-difference x and y gradients (DN per cell) of an ortho image."""
    import cv2

    return (cv2.Sobel(o, cv2.CV_32F, 1, 0, ksize=1) * 0.5, cv2.Sobel(o, cv2.CV_32F, 0, 1, ksize=1) * 0.5)


def remap_points(img: np.ndarray, u, v, block: int = 4096) -> np.ndarray:
    """Bicubic samples (N, channels) of ``img`` at N points (cv2.remap's
    maps must stay below 32767 wide: the points go in rows of ``block``)."""
    import cv2

    n = len(u)
    pad = -n % block
    uu = np.concatenate([np.asarray(u, np.float32), np.zeros(pad, np.float32)]).reshape(-1, block)
    vv = np.concatenate([np.asarray(v, np.float32), np.zeros(pad, np.float32)]).reshape(-1, block)
    out = cv2.remap(img, uu, vv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(uu.size, -1)[:n]

