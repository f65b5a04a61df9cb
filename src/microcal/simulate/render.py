"""The perspective renderer: dot fields and chessboards through a
:class:`~microcal.camera.pinhole.PinholeCamera` with distortion, with
area-sampled edges, defocus per depth, shading, sensor noise and the
artefacts of H Sec. 2.4, plus the ground truth of every marker.

How a marker is drawn
---------------------
Nothing is drawn around a projected centre.  For each marker the renderer
maps the corners of every pixel of the marker's bounding box back into the
marker's plane, exactly: pixel -> normalised observed coordinates -> ideal
coordinates (Newton inverse of the lens's distortion, converged to 1e-13)
-> ray from the projection centre -> intersection with the marker's plane
(the marker's true Z).  A signed distance to the marker's outline (circle,
square, triangle, cross, chessboard squares) is evaluated in that plane.
Pixels whose centre is further from the outline than one pixel footprint are
0 or 1; the others (the edge pixels) are supersampled on an ``n x n`` grid
(default 8 x 8), each sub-sample's coverage given by a linear ramp of its
signed distance over its own width (the box-filtered straight edge), with
the plane coordinates of sub-samples bilinearly interpolated from the exact
pixel corners (the mapping's curvature over one pixel is below 1e-6 px).
So perspective and distortion bias of ellipse centres is in the image as it
is in a real photograph.

Image formation (in DN, 0..255, float until quantisation)
--------------------------------------------------------
1. ground + sum over depth layers of ``blur_z(coverage * (I_marker - I_ground))``
   where blur_z is the defocus PSF (Gaussian or pillbox, each with a 0.5 px
   in-focus Gaussian floor) of the layer's distance from the focus plane
   (:mod:`microcal.simulate.optics`);
2. times the illumination shading of two bar lights left and right of the
   camera (H Sec. 2.1, Fig. 2) and a mild vignetting, a few % in all;
3. plus artefacts (H Sec. 2.4): dust specks (bright on the ground), fibres,
   scratches (thin bright curves), specular reflections (small saturated
   glints), out-of-focus sensor dust (dark soft discs);
4. sensor: shot noise from a full well of 10 000 e- at 255 DN (gain
   39.2 e-/DN, Gaussian approximation of Poisson), read noise 2 DN, 8-bit
   quantisation (round), saturation at 255.
Defaults are those of a real bench, see :func:`render_dots`.

Truth
-----
For each marker: ``(u, v)`` the centroid of the area enclosed by its
projected outline (the outline sampled at 720 points per circle, through the
camera's own ``project``; shoelace centroid), ``(u_ell, v_ell)`` the centre
of the conic fitted to the same projected boundary, ``(u_proj, v_proj)`` the
projection of the marker's centre, and ``visible`` (the whole outline inside
the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from microcal.errors import ConvergenceError, InputError

__all__ = [
    "DEFAULTS",
    "Shape",
    "pixel_to_ideal",
    "warm_ideal_cache",
    "outline_points",
    "outline_truth",
    "coverage_patch",
    "render_dots",
    "render_chessboard",
    "shading_map",
    "add_sensor_noise",
    "add_artefacts",
]


# ---------------------------------------------------------------------------
# defaults of a real bench
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Defaults:
    #: full well in electrons (typical 5.5 um CMOS pixel, about 10 000 e-)
    full_well_e: float = 10000.0
    #: read noise in DN (8-bit machine-vision camera, about 2 DN)
    read_noise_dn: float = 2.0
    #: peak-to-peak shading of the two bar lights (a few percent)
    shading_bars: float = 0.04
    #: vignetting drop at the image corner (assumption, mild for a lens at f/8)
    shading_vignetting: float = 0.03
    #: grey levels (DN before shading/noise) of ground and marks; our choice,
    #: matching H Fig. 3/5: white laser marks ~200 DN on black anodised ~14 DN;
    #: chromium dots on glass in reflected light ~190 DN on ~20 DN
    stepped_ground_dn: float = 14.0
    stepped_mark_dn: float = 200.0
    glass_ground_dn: float = 20.0
    glass_mark_dn: float = 190.0
    chess_white_dn: float = 205.0
    chess_black_dn: float = 22.0
    #: sub-samples per edge pixel side
    supersample: int = 8


DEFAULTS = _Defaults()


# ---------------------------------------------------------------------------
# camera helpers (duck-typed on PinholeCamera's attributes)
# ---------------------------------------------------------------------------
def pixel_to_ideal(camera, uv: np.ndarray) -> np.ndarray:
    """Observed pixels ``(..., 2)`` -> ideal normalised coordinates ``(..., 2)``.

    Removes K (with skew) and inverts the camera's distortion with the
    camera model's own :meth:`~microcal.camera.Distortion.undistort` (the
    Newton inverse for the ``"opencv"`` convention, converged to 1e-14 in
    normalised units, raising ConvergenceError where the distortion folds;
    the polynomial itself for ``"undistort"``).
    """
    uv = np.asarray(uv, dtype=np.float64)
    xy = camera.pixel_to_normalised(uv.reshape(-1, 2))
    if not camera.distortion.is_identity:
        xy = camera.distortion.undistort(xy)
    return xy.reshape(uv.shape)


_IDEAL_CACHE: dict = {}


def _camera_key(camera) -> tuple:
    d = camera.distortion
    return (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
            float(camera.s), d.convention, tuple(d.k), tuple(d.t), tuple(camera.image_size))


def warm_ideal_cache(camera) -> None:
    """Compute and keep (one camera at a time, ~67 MB for 2048 x 2048) the
    ideal normalised coordinates of every pixel corner of ``camera``'s image,
    so that later renders with the same intrinsics and distortion slice it
    instead of inverting the distortion again."""
    key = _camera_key(camera)
    if key in _IDEAL_CACHE:
        return
    w, h = camera.image_size
    out = np.empty((h + 1, w + 1, 2), dtype=np.float64)
    u = np.arange(w + 1, dtype=np.float64) - 0.5
    for r0 in range(0, h + 1, 256):
        r1 = min(h + 1, r0 + 256)
        U, V = np.meshgrid(u, np.arange(r0, r1, dtype=np.float64) - 0.5)
        out[r0:r1] = pixel_to_ideal(camera, np.stack([U, V], axis=-1))
    _IDEAL_CACHE.clear()
    _IDEAL_CACHE[key] = out


def _ideal_corners(camera, box: tuple[int, int, int, int]) -> np.ndarray:
    """Ideal normalised coordinates of the pixel corners of box (r0, r1, c0, c1)."""
    r0, r1, c0, c1 = box
    cached = _IDEAL_CACHE.get(_camera_key(camera))
    if cached is not None:
        return cached[r0:r1 + 1, c0:c1 + 1]
    U, V = np.meshgrid(np.arange(c0, c1 + 1, dtype=np.float64) - 0.5,
                       np.arange(r0, r1 + 1, dtype=np.float64) - 0.5)
    return pixel_to_ideal(camera, np.stack([U, V], axis=-1))


def _rays_to_plane(camera, xy_n: np.ndarray, origin: np.ndarray, e1: np.ndarray,
                   e2: np.ndarray) -> np.ndarray:
    """Ideal normalised coordinates -> (s, t) coordinates in the plane
    ``origin + s e1 + t e2`` (world, mm), ``(..., 2)``."""
    R = np.asarray(camera.R, dtype=np.float64)
    C = np.asarray(camera.C, dtype=np.float64)
    n = np.cross(e1, e2)
    # world direction of the ray: R.T @ (x, y, 1)
    dx = R[0, 0] * xy_n[..., 0] + R[1, 0] * xy_n[..., 1] + R[2, 0]
    dy = R[0, 1] * xy_n[..., 0] + R[1, 1] * xy_n[..., 1] + R[2, 1]
    dz = R[0, 2] * xy_n[..., 0] + R[1, 2] * xy_n[..., 1] + R[2, 2]
    w = origin - C
    lam = (w @ n) / (dx * n[0] + dy * n[1] + dz * n[2])
    px = C[0] + lam * dx - origin[0]
    py = C[1] + lam * dy - origin[1]
    pz = C[2] + lam * dz - origin[2]
    s = px * e1[0] + py * e1[1] + pz * e1[2]
    t = px * e2[0] + py * e2[1] + pz * e2[2]
    return np.stack([s, t], axis=-1)


# ---------------------------------------------------------------------------
# shapes: signed distance in the marker plane (mm), negative inside,
# 1-Lipschitz, exact or a conservative under-estimate of |distance|
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Shape:
    """A marker outline in its own plane, centred on the marker position.

    kind : "circle" (size = diameter), "square" (size = side), "triangle"
    (size = base, height = height, apex towards +t, centroid at the centre),
    "cross" (size = arm length, width = arm width).
    """

    kind: str
    size: float
    height: float = 0.0
    width: float = 0.0

    def sdf(self, st: np.ndarray) -> np.ndarray:
        s, t = st[..., 0], st[..., 1]
        if self.kind == "circle":
            return np.hypot(s, t) - 0.5 * self.size
        if self.kind == "square":
            return np.maximum(np.abs(s), np.abs(t)) - 0.5 * self.size
        if self.kind == "cross":
            L, w = 0.5 * self.size, 0.5 * self.width
            a = np.maximum(np.abs(s) - L, np.abs(t) - w)
            b = np.maximum(np.abs(s) - w, np.abs(t) - L)
            return np.minimum(a, b)
        if self.kind == "triangle":
            v = self.vertices()
            d = None
            for i in range(3):
                p, q = v[i], v[(i + 1) % 3]
                e = q - p
                nrm = np.array([e[1], -e[0]]) / np.hypot(*e)  # outward for CCW
                di = (s - p[0]) * nrm[0] + (t - p[1]) * nrm[1]
                d = di if d is None else np.maximum(d, di)
            return d
        raise InputError(f"shape: unknown kind {self.kind!r}")

    def vertices(self) -> np.ndarray:
        """Polygon vertices (CCW) for polygonal shapes."""
        if self.kind == "triangle":
            b, h = self.size, self.height
            return np.array([[-b / 2, -h / 3], [b / 2, -h / 3], [0.0, 2 * h / 3]])
        if self.kind == "square":
            a = self.size / 2
            return np.array([[-a, -a], [a, -a], [a, a], [-a, a]])
        if self.kind == "cross":
            L, w = self.size / 2, self.width / 2
            return np.array([[w, -L], [w, -w], [L, -w], [L, w], [w, w], [w, L], [-w, L],
                             [-w, w], [-L, w], [-L, -w], [-w, -w], [-w, -L]])
        raise InputError(f"shape {self.kind!r} has no vertices")

    @property
    def radius(self) -> float:
        """Radius of a circle enclosing the shape."""
        if self.kind == "circle":
            return self.size / 2
        return float(np.hypot(*self.vertices().T).max())


def outline_points(shape: Shape, n: int = 720) -> np.ndarray:
    """Densely sampled closed outline (CCW, ``(n, 2)``) in the shape's plane."""
    if shape.kind == "circle":
        a = 2 * np.pi * np.arange(n) / n
        return 0.5 * shape.size * np.stack([np.cos(a), np.sin(a)], axis=1)
    v = shape.vertices()
    per = max(8, n // len(v))
    f = np.arange(per) / per
    pts = [v[i] + f[:, None] * (v[(i + 1) % len(v)] - v[i]) for i in range(len(v))]
    return np.concatenate(pts, axis=0)


def _polygon_centroid(p: np.ndarray) -> tuple[np.ndarray, float]:
    x, y = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    a = cr.sum() / 2.0
    cx = ((x + x1) * cr).sum() / (6.0 * a)
    cy = ((y + y1) * cr).sum() / (6.0 * a)
    return np.array([cx, cy]), abs(a)


def _conic_centre(p: np.ndarray) -> np.ndarray:
    """Centre of the least-squares conic through points (centred, scaled)."""
    m = p.mean(axis=0)
    sc = np.abs(p - m).max() or 1.0
    q = (p - m) / sc
    x, y = q[:, 0], q[:, 1]
    A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    a, b, c, d, e, _ = vt[-1]
    M = np.array([[2 * a, b], [b, 2 * c]])
    ctr = np.linalg.solve(M, [-d, -e])
    return ctr * sc + m


def outline_truth(camera, centres_xyz: np.ndarray, shapes: "list[Shape]", e1=None, e2=None,
                  n: int = 720) -> list[dict]:
    """Truth of markers: centroid of each projected outline (``u, v``), the
    centre of the conic fitted to it (``u_ell, v_ell``; circles only, else
    the centroid), the projected centre (``u_proj, v_proj``), the outline's
    pixel bounding box (``bbox``), its area and whether it lies fully inside
    the image (``visible``).

    ``e1, e2``: the plane's world axes (default world X, Y: horizontal
    markers).  All outlines go through ``camera.project`` in one batch.
    """
    e1 = np.array([1.0, 0, 0]) if e1 is None else np.asarray(e1, float)
    e2 = np.array([0.0, 1, 0]) if e2 is None else np.asarray(e2, float)
    centres = np.asarray(centres_xyz, dtype=np.float64).reshape(-1, 3)
    if len(centres) == 0:
        return []
    cache: dict = {}
    outl = []
    for sh in shapes:
        if sh not in cache:
            cache[sh] = outline_points(sh, n)
        outl.append(cache[sh])
    counts = np.array([len(o) for o in outl])
    st = np.concatenate(outl, axis=0) if outl else np.zeros((0, 2))
    rep = np.repeat(centres, counts, axis=0)
    X = rep + st[:, :1] * e1[None, :] + st[:, 1:] * e2[None, :]
    uv_all = camera.project(X, on_fail="nan") if len(X) else np.zeros((0, 2))
    proj = camera.project(centres, on_fail="nan") if len(centres) else np.zeros((0, 2))
    w, h = camera.image_size
    out = []
    start = 0
    for k, sh in enumerate(shapes):
        uv = uv_all[start:start + counts[k]]
        start += counts[k]
        d = {"u_proj": float(proj[k, 0]), "v_proj": float(proj[k, 1])}
        if not np.all(np.isfinite(uv)):
            d.update(u=float("nan"), v=float("nan"), u_ell=float("nan"), v_ell=float("nan"),
                     visible=False, bbox=None, area_px=0.0)
            out.append(d)
            continue
        umin, umax = float(uv[:, 0].min()), float(uv[:, 0].max())
        vmin, vmax = float(uv[:, 1].min()), float(uv[:, 1].max())
        vis = bool(umin >= -0.5 and umax <= w - 0.5 and vmin >= -0.5 and vmax <= h - 0.5)
        far = umax < -3 or umin > w + 2 or vmax < -3 or vmin > h + 2
        c, area = _polygon_centroid(uv)
        if sh.kind == "circle" and not far:
            ce = _conic_centre(uv)
        else:
            ce = c
        d.update(u=float(c[0]), v=float(c[1]), u_ell=float(ce[0]), v_ell=float(ce[1]),
                 visible=vis, area_px=float(area), bbox=None if far else (umin, umax, vmin, vmax))
        out.append(d)
    return out


# ---------------------------------------------------------------------------
# coverage of one outline over a pixel box
# ---------------------------------------------------------------------------
_SUBW: dict[int, np.ndarray] = {}


def _sub_weights(n: int) -> np.ndarray:
    """Bilinear weights (n*n, 4) of sub-sample centres w.r.t. corners
    (top-left, top-right, bottom-left, bottom-right)."""
    if n not in _SUBW:
        f = (np.arange(n) + 0.5) / n
        a, b = np.meshgrid(f, f)  # a along u, b along v
        a, b = a.ravel(), b.ravel()
        _SUBW[n] = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1)
    return _SUBW[n]


def coverage_patch(corner_st: np.ndarray, sdf: Callable[[np.ndarray], np.ndarray],
                   n_sub: int = DEFAULTS.supersample) -> np.ndarray:
    """Area coverage of each pixel of a box by the region ``sdf < 0``.

    Parameters
    ----------
    corner_st : (h + 1, w + 1, 2) ndarray
        Plane coordinates (mm) of the pixel corners, exact.
    sdf : callable
        Signed distance (mm, negative inside, 1-Lipschitz) on ``(..., 2)``.
    n_sub : int
        Sub-samples per pixel side for edge pixels.

    Returns
    -------
    (h, w) float64 ndarray in [0, 1].
    """
    g = corner_st
    tl, tr, bl, br = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
    centre = 0.25 * (tl + tr + bl + br)
    d = sdf(centre)
    # pixel footprint in the plane (max edge length over the box, per pixel)
    eu = np.hypot(*(tr - tl).transpose(2, 0, 1))
    ev = np.hypot(*(bl - tl).transpose(2, 0, 1))
    foot = np.maximum(eu, ev)
    cov = (d < 0).astype(np.float64)
    edge = np.abs(d) < 1.0 * foot + foot / n_sub
    if edge.any():
        W = _sub_weights(n_sub)
        corners = np.stack([tl[edge], tr[edge], bl[edge], br[edge]], axis=1)  # (E, 4, 2)
        pts = np.matmul(corners.transpose(0, 2, 1), W.T).transpose(0, 2, 1)  # (E, n*n, 2)
        ds = sdf(pts)
        hs = foot[edge][:, None] / n_sub
        cov[edge] = np.clip(0.5 - ds / hs, 0.0, 1.0).mean(axis=1)
    return cov


def _plane_grid(camera, box: tuple[int, int, int, int], origin, e1, e2) -> np.ndarray:
    """Exact plane coordinates of the pixel corners of a box (r0, r1, c0, c1)."""
    xy = _ideal_corners(camera, box)
    return _rays_to_plane(camera, xy, origin, e1, e2)


def _box_from_bbox(bb, size, pad=2) -> tuple[int, int, int, int] | None:
    w, h = size
    c0 = max(0, int(math.floor(bb[0])) - pad)
    c1 = min(w, int(math.ceil(bb[1])) + pad + 1)
    r0 = max(0, int(math.floor(bb[2])) - pad)
    r1 = min(h, int(math.ceil(bb[3])) + pad + 1)
    if c1 <= c0 or r1 <= r0:
        return None
    return (r0, r1, c0, c1)


# ---------------------------------------------------------------------------
# blur, shading, noise, artefacts
# ---------------------------------------------------------------------------
def _blur(img: np.ndarray, sigma: float, pill_d: float | None = None) -> np.ndarray:
    import cv2

    out = img
    if pill_d is not None and pill_d > 0.5:
        from microcal.simulate.optics import pillbox_psf

        out = cv2.filter2D(out, -1, pillbox_psf(pill_d).astype(np.float32),
                           borderType=cv2.BORDER_REFLECT)
    if sigma > 1e-3:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=float(sigma), sigmaY=float(sigma),
                               borderType=cv2.BORDER_REFLECT)
    return out


def shading_map(image_size, bars: float = DEFAULTS.shading_bars,
                vignetting: float = DEFAULTS.shading_vignetting,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """Relative illumination (H, W) float32, mean ~1: two bar lights left and
    right of the field (H Fig. 2: inverse-square fall-off towards the centre,
    ``bars`` peak to peak along u, slightly unequal when ``rng`` is given)
    times a radial vignetting falling by ``vignetting`` at the corners."""
    w, h = image_size
    u = (np.arange(w, dtype=np.float64) - (w - 1) / 2) / (w / 2)  # -1..1
    v = (np.arange(h, dtype=np.float64) - (h - 1) / 2) / (h / 2)
    ratio = 1.0 if rng is None else 1.0 + 0.2 * (rng.random() - 0.5)
    d = 1.6  # bar distance in half-widths
    prof = 1.0 / (1.0 + ((u - d) / 1.2) ** 2) + ratio / (1.0 + ((u + d) / 1.2) ** 2)
    # a gentle fall-off along the bars (finite length)
    profv = 1.0 / (1.0 + (v / 2.5) ** 2)
    su = prof / prof.max()
    su = 1.0 - bars * (su.max() - su) / max(su.max() - su.min(), 1e-12)
    sv = 1.0 - 0.25 * bars * (1.0 - profv / profv.max()) / max(1.0 - profv.min() / profv.max(), 1e-12)
    r2 = ((u ** 2)[None, :].astype(np.float32) + (v ** 2)[:, None].astype(np.float32)) * 0.5
    out = (1.0 - vignetting * r2).astype(np.float32)
    out *= su.astype(np.float32)[None, :]
    out *= sv.astype(np.float32)[:, None]
    return out


def add_sensor_noise(img_dn: np.ndarray, rng: np.random.Generator, *,
                     full_well_e: float = DEFAULTS.full_well_e,
                     read_noise_dn: float = DEFAULTS.read_noise_dn,
                     noise: bool = True) -> np.ndarray:
    """Shot + read noise, 8-bit quantisation and saturation -> uint8.

    Gain ``full_well_e / 255`` e-/DN (full well at saturation).  Shot noise
    is the Gaussian approximation of Poisson (``sqrt(e-)``), read noise
    Gaussian ``read_noise_dn``.  Defaults: a typical 8-bit
    machine-vision camera (read ~2 DN, full well ~10 000 e-).
    """
    x = np.asarray(img_dn, dtype=np.float32)
    if noise:
        gain = full_well_e / 255.0
        sd = np.sqrt(np.maximum(x, 0.0) / gain + read_noise_dn ** 2).astype(np.float32)
        x = x + sd * rng.standard_normal(x.shape, dtype=np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def add_artefacts(img: np.ndarray, rng: np.random.Generator, *, polarity: str = "bright",
                  density: float = 1.0, ground_dn: float = 14.0,
                  avoid_uv: np.ndarray | None = None) -> list[dict]:
    """Draw the artefacts of H Sec. 2.4 into ``img`` (float32, in place).

    Dust specks (bright, 1-30 px), fibres (thin, elongated), scratches (1-2 px
    wide bright curves, 60-600 px long), specular reflections (small
    saturated glints) and out-of-focus sensor dust (dark soft discs, -4..-12 %),
    counts scaled by ``density`` (1.0: ~40 specks, 4 fibres, 3 scratches,
    10 glints, 3 sensor-dust discs per 2048 x 2048 image; our choice of a
    moderately dirty bench).  Returns the list of artefacts (kind, u, v, size).
    """
    import cv2

    h, w = img.shape
    sc = density * (w * h) / (2048 * 2048)
    out: list[dict] = []
    layer = np.zeros_like(img)
    shift = 4
    S = 1 << shift

    def P(x, y):
        return (int(round(x * S)), int(round(y * S)))

    sign = 1.0 if polarity == "bright" else -1.0
    # dust specks: bright particles on the target
    for _ in range(rng.poisson(40 * sc)):
        x, y = rng.random() * w, rng.random() * h
        r = float(np.exp(rng.normal(np.log(1.2), 0.6)))
        a = float(rng.uniform(25, 140))
        ax = (int(r * S), int(r * rng.uniform(0.5, 1.0) * S))
        cv2.ellipse(layer, P(x, y), ax, float(rng.uniform(0, 180)), 0, 360, sign * a, -1,
                    cv2.LINE_AA, shift)
        out.append({"kind": "dust", "u": x, "v": y, "size_px": 2 * r})
    # fibres
    for _ in range(rng.poisson(4 * sc)):
        x, y = rng.random() * w, rng.random() * h
        n = 6
        L = rng.uniform(20, 120)
        ang = rng.uniform(0, 2 * np.pi)
        pts = [(x, y)]
        for _k in range(n):
            ang += rng.normal(0, 0.5)
            x += L / n * np.cos(ang)
            y += L / n * np.sin(ang)
            pts.append((x, y))
        arr = np.array([P(*p) for p in pts], dtype=np.int32)
        cv2.polylines(layer, [arr], False, sign * float(rng.uniform(30, 90)), 1, cv2.LINE_AA, shift)
        out.append({"kind": "fibre", "u": pts[0][0], "v": pts[0][1], "size_px": L})
    # scratches: thin bright curves (exposed aluminium / scratched chromium)
    for _ in range(rng.poisson(3 * sc)):
        x, y = rng.random() * w, rng.random() * h
        L = rng.uniform(60, 600)
        ang = rng.uniform(0, 2 * np.pi)
        curv = rng.normal(0, 0.002)
        n = 24
        pts = []
        for _k in range(n + 1):
            pts.append((x, y))
            ang += curv * L / n
            x += L / n * np.cos(ang)
            y += L / n * np.sin(ang)
        arr = np.array([P(*p) for p in pts], dtype=np.int32)
        th = int(rng.integers(1, 3))
        cv2.polylines(layer, [arr], False, float(rng.uniform(25, 80)), th, cv2.LINE_AA, shift)
        out.append({"kind": "scratch", "u": pts[0][0], "v": pts[0][1], "size_px": L})
    # specular reflections: small elongated glints, often saturating
    for _ in range(rng.poisson(10 * sc)):
        x, y = rng.random() * w, rng.random() * h
        a1 = rng.uniform(1.0, 5.0)
        ax = (int(a1 * S), int(a1 * rng.uniform(0.3, 0.8) * S))
        cv2.ellipse(layer, P(x, y), ax, float(rng.uniform(0, 180)), 0, 360,
                    float(rng.uniform(150, 300)), -1, cv2.LINE_AA, shift)
        out.append({"kind": "reflection", "u": x, "v": y, "size_px": 2 * a1})
    layer = cv2.GaussianBlur(layer, (0, 0), 0.7)
    img += layer
    # sensor dust: dark, far out of focus discs (multiplicative)
    nd = rng.poisson(3 * sc)
    if nd:
        mult = np.ones_like(img)
        for _ in range(nd):
            x, y = rng.random() * w, rng.random() * h
            r = rng.uniform(12, 35)
            depth = rng.uniform(0.04, 0.12)
            cv2.circle(mult, P(x, y), int(r * S), 1.0 - depth, -1, cv2.LINE_AA, shift)
            out.append({"kind": "sensor-dust", "u": x, "v": y, "size_px": 2 * r})
        mult = cv2.GaussianBlur(mult, (0, 0), 4.0)
        img *= mult
    return out


def _ground_texture(shape_hw, rng: np.random.Generator, amp_low: float, amp_grain: float):
    """Low-frequency (~100 px) and grain (~1.5 px) variation, relative units."""
    import cv2

    h, w = shape_hw
    lo = rng.standard_normal((h // 32 + 3, w // 32 + 3)).astype(np.float32)
    lo = cv2.GaussianBlur(lo, (0, 0), 1.0)
    lo = cv2.resize(lo, (w + 96, h + 96), interpolation=cv2.INTER_CUBIC)[48:48 + h, 48:48 + w]
    lo *= amp_low / max(float(lo[::7, ::7].std()), 1e-6)
    gr = rng.standard_normal((h, w), dtype=np.float32)
    gr = cv2.GaussianBlur(gr, (0, 0), 0.8)
    gr *= amp_grain / max(float(gr[::7, ::7].std()), 1e-6)
    gr += lo
    return gr


# ---------------------------------------------------------------------------
# the renderers
# ---------------------------------------------------------------------------
def _focus_depth(camera, focus_z_mm: float) -> float:
    """Camera-frame depth of the focus plane: where the optical axis meets
    the world plane Z = focus_z_mm."""
    R = np.asarray(camera.R, float)
    C = np.asarray(camera.C, float)
    axis_w = R[2]  # world direction of the optical axis
    lam = (focus_z_mm - C[2]) / axis_w[2]
    return float(lam)


def _defocus_px(camera, optics, depth_mm: np.ndarray, z_focus_cam: float):
    """Blur-circle diameter (px) and Gaussian sigma of points at camera
    depths ``depth_mm`` with the focus plane at ``z_focus_cam``.  The
    magnification is the camera's own (principal distance / focus depth)."""
    pitch_mm = optics.pixel_pitch_um / 1000.0
    m = camera.fx * pitch_mm / z_focus_cam
    dz = np.abs(np.asarray(depth_mm, float) - z_focus_cam)
    d_px = m * m * dz / (optics.f_number * (1.0 + m)) / pitch_mm
    return d_px


def render_dots(camera, xyz: np.ndarray, shapes: list[Shape], *, ids=None,
                optics=None, polarity: str = "bright", ground_dn: float | None = None,
                mark_dn: float | None = None, focus_z_mm: float | None = None,
                seed: int | np.random.Generator = 0, noise: bool = True,
                texture: bool | None = None, blur: bool = True, psf: str = "gaussian",
                shading: bool = True, artefacts: bool = False, artefact_density: float = 1.0,
                supersample: int = DEFAULTS.supersample, full_well_e: float = DEFAULTS.full_well_e,
                read_noise_dn: float = DEFAULTS.read_noise_dn, mark_variation: float = 0.03,
                plane_axes=None, mark_grain: float = 0.035,
                ground_texture: tuple[float, float] = (0.06, 0.04),
                return_float: bool = False):
    """Render horizontal markers (dots and special markers) through ``camera``.

    Parameters
    ----------
    camera : PinholeCamera
    xyz : (N, 3) ndarray
        True marker centres, world mm (markers lie in planes Z = const).
    shapes : list of Shape
        One outline per marker.
    ids : (N,) ints, optional
        Marker ids for the truth (default 0..N-1).
    optics : LensPreset or str, optional
        f-number, circle of confusion, pixel pitch and in-focus blur floor
        (default preset "10mm-5.9").  The magnification used for defocus is
        the camera's own (principal distance / focus distance).
    polarity : "bright" | "dark"
        Bright marks on a dark ground (laser marks on anodised aluminium,
        chromium on glass in reflected light) or the reverse.
    ground_dn, mark_dn : float
        Grey levels before shading and noise (default: DEFAULTS.stepped_*).
    focus_z_mm : float, optional
        World Z of the focus plane (default: the median marker Z).
    seed : int or Generator
        All randomness (texture, mark brightness, artefacts, noise).
    noise, texture, blur, psf, shading, artefacts
        Switches; ``texture`` follows ``noise`` unless given; ``psf`` is
        "gaussian" (sigma = d/4 with a 0.5 px floor) or "pillbox" (disc of
        the blur-circle diameter, then the floor Gaussian).
    supersample : int
        Sub-samples per edge-pixel side (default 8).
    full_well_e, read_noise_dn : float
        Sensor (see :func:`add_sensor_noise`).
    mark_variation : float
        Relative sd of the brightness of individual marks (laser marking
        varies, ~3 %: our choice).
    mark_grain : float
        Relative sd of the pixel-scale grain inside each mark (laser
        marking ~3.5 %, chromium on glass ~0.5 %: our choice from H Fig. 3).
    ground_texture : (float, float)
        Relative sd of the ground's low-frequency (~100 px) and grain
        (~1.5 px) variation (anodised aluminium 6 % / 4 %, glass 2 % / 1 %).
    plane_axes : ((3,), (3,)), optional
        World directions of the markers' own s and t axes (default world X
        and Y: markers parallel to the stage); for a target posed with a
        rotation R these are R[:, 0], R[:, 1].

    Returns
    -------
    image : (H, W) uint8 (float32 DN if ``return_float``)
    truth : dict with "markers" (list of per-marker dicts, see module doc),
        "artefacts", "focus_z_mm", "blur_px" (per marker blur-circle diameter).
    """
    from microcal.simulate.optics import get_preset

    optics = get_preset(optics if optics is not None else "10mm-5.9")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    xyz = np.asarray(xyz, dtype=np.float64)
    ground_dn, mark_dn = _dot_levels(xyz, shapes, polarity, ground_dn, mark_dn, psf)
    ids = np.arange(len(xyz)) if ids is None else np.asarray(ids)
    if texture is None:
        texture = noise
    w, h = camera.image_size
    if focus_z_mm is None:
        focus_z_mm = float(np.median(xyz[:, 2])) if len(xyz) else 0.0
    zf = _focus_depth(camera, focus_z_mm)
    R = np.asarray(camera.R, float)
    C = np.asarray(camera.C, float)
    depth = (xyz - C) @ R[2]
    blur_d = _defocus_px(camera, optics, depth, zf)
    # per-marker contrast (random brightness of each mark)
    gains = 1.0 + mark_variation * rng.standard_normal(len(xyz)) if texture else np.ones(len(xyz))
    contrast = mark_dn * gains - ground_dn
    # group markers into layers of equal blur (Gaussian sigma to 0.03 px)
    key = np.round(np.hypot(blur_d / 4.0, optics.blur_floor_px) / 0.03).astype(np.int64)
    e1, e2 = np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    if plane_axes is not None:
        e1 = np.asarray(plane_axes[0], dtype=np.float64)
        e2 = np.asarray(plane_axes[1], dtype=np.float64)
    sel_idx = _near_image(camera, xyz, shapes, depth)
    truths_sel = outline_truth(camera, xyz[sel_idx], [shapes[k] for k in sel_idx], e1, e2)
    truths, layers, extent = _paint_layers(camera, xyz, shapes, sel_idx, truths_sel, ids, blur_d, key, contrast,
                                           e1, e2, supersample, rng if texture else None, mark_grain)
    if texture:
        img = _ground_texture((h, w), rng, float(ground_texture[0]), float(ground_texture[1]))
        img += 1.0
        img *= ground_dn
    else:
        img = np.full((h, w), ground_dn, dtype=np.float32)
    _add_layers(img, layers, extent, key, blur_d, optics, blur, psf)
    if shading:
        img *= shading_map((w, h), rng=rng if texture else None)
    arts: list[dict] = []
    if artefacts:
        arts = add_artefacts(img, rng, polarity=polarity, density=artefact_density,
                             ground_dn=ground_dn)
    for tr in truths:
        tr.pop("bbox", None)
        tr["index"] = int(tr.pop("_k"))
    truth = {"markers": truths, "artefacts": arts, "focus_z_mm": float(focus_z_mm)}
    if return_float:
        return img, truth
    return add_sensor_noise(img, rng, full_well_e=full_well_e, read_noise_dn=read_noise_dn,
                            noise=noise), truth


def _dot_levels(xyz, shapes, polarity, ground_dn, mark_dn, psf):
    """Checked arguments of :func:`render_dots`: (ground, mark) grey levels
    (defaults, swapped for dark marks on a bright ground)."""
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(shapes) != len(xyz):
        raise InputError(f"xyz/shapes: expected (N, 3) centres and N shapes, got {xyz.shape} "
                         f"and {len(shapes)}")
    if ground_dn is None:
        ground_dn = DEFAULTS.stepped_ground_dn
    if mark_dn is None:
        mark_dn = DEFAULTS.stepped_mark_dn
    if polarity not in ("bright", "dark"):
        raise InputError(f"polarity: expected 'bright' or 'dark', got {polarity!r}")
    if polarity == "dark" and mark_dn > ground_dn:
        ground_dn, mark_dn = mark_dn, ground_dn  # dark marks on a bright ground
    if psf not in ("gaussian", "pillbox"):
        raise InputError(f"psf: expected 'gaussian' or 'pillbox', got {psf!r}")
    return ground_dn, mark_dn


def _near_image(camera, xyz, shapes, depth) -> np.ndarray:
    """Rows of the markers whose outline can reach the image (the truth lists
    only markers whose outline lies at least partly inside it)."""
    w, h = camera.image_size
    uvc = camera.project(xyz, on_fail="nan")
    rad = np.array([sh.radius for sh in shapes])
    with np.errstate(invalid="ignore", divide="ignore"):
        r_px = 1.3 * rad * camera.fx / np.where(depth > 0, depth, np.nan) + 4.0
    near = (np.isfinite(uvc).all(axis=1) & np.isfinite(r_px) & (uvc[:, 0] > -r_px)
            & (uvc[:, 0] < w - 1 + r_px) & (uvc[:, 1] > -r_px) & (uvc[:, 1] < h - 1 + r_px))
    return np.flatnonzero(near)


def _paint_layers(camera, xyz, shapes, sel_idx, truths_sel, ids, blur_d, key, contrast, e1, e2, supersample,
                  grain_rng, mark_grain):
    """Each marker's area coverage times its contrast (with the marking's grain
    when ``grain_rng``), summed into one unblurred layer per blur key.
    Returns (truths, layers {key: (H, W) float32}, extent {key: [r0, r1, c0, c1]})."""
    w, h = camera.image_size
    layers: dict[int, np.ndarray] = {}
    extent: dict[int, list[int]] = {}  # bounding box (r0, r1, c0, c1) of each layer
    truths = []
    for k, tr in zip(sel_idx, truths_sel):
        if tr["bbox"] is None:
            continue
        truths.append(tr)
        tr["_k"] = int(k)
        tr["id"] = int(ids[k])
        tr["blur_px"] = float(blur_d[k])
        box = _box_from_bbox(tr["bbox"], (w, h))
        if box is None:
            continue
        g = _plane_grid(camera, box, xyz[k], e1, e2)
        cov = coverage_patch(g, shapes[k].sdf, supersample)
        r0, r1, c0, c1 = box
        lay = layers.get(int(key[k]))
        if lay is None:
            lay = layers[int(key[k])] = np.zeros((h, w), dtype=np.float32)
            extent[int(key[k])] = [r0, r1, c0, c1]
        else:
            ex = extent[int(key[k])]
            ex[0], ex[1], ex[2], ex[3] = min(ex[0], r0), max(ex[1], r1), min(ex[2], c0), max(ex[3], c1)
        patch = cov * contrast[k]
        if grain_rng is not None:
            import cv2

            grain = cv2.GaussianBlur(grain_rng.standard_normal(patch.shape, dtype=np.float32),
                                     (5, 5), 0.7)
            patch = patch * (1.0 + (mark_grain / 0.35) * grain)  # blurred grain has sd 0.35
        lay[r0:r1, c0:c1] += patch.astype(np.float32)
    return truths, layers, extent


def _add_layers(img, layers, extent, key, blur_d, optics, blur, psf):
    """Blur each layer by its defocus (only over its extent plus the kernel's
    reach: zeros beyond) and add it to ``img`` in place."""
    h, w = img.shape
    for kk, lay in layers.items():
        if not blur:
            img += lay
            continue
        sel = key == kk
        d = float(np.mean(blur_d[sel]))
        sig = math.hypot(d / 4.0, optics.blur_floor_px)
        m = int(math.ceil(4.0 * sig + d / 2.0)) + 2
        r0, r1, c0, c1 = extent[kk]
        r0, c0 = max(0, r0 - m), max(0, c0 - m)
        r1, c1 = min(h, r1 + m), min(w, c1 + m)
        sub = np.zeros((r1 - r0 + 2 * m, c1 - c0 + 2 * m), dtype=np.float32)
        sub[m:-m, m:-m] = lay[r0:r1, c0:c1]
        if psf == "gaussian":
            sub = _blur(sub, sig)
        else:
            sub = _blur(sub, optics.blur_floor_px, pill_d=d)
        img[r0:r1, c0:c1] += sub[m:-m, m:-m]


def _checker_sdf(cols: int, rows: int, sq: float, dev_s=None, dev_t=None):
    """Signed distance (negative on black) of a chessboard with ``cols x rows``
    inner corners in its own plane: corner (c, r) at (c sq, -r sq); squares
    from -sq to cols*sq in s and from sq to -rows*sq in t; black where
    floor(s/sq) + floor(-t/sq) is even (the outer top-left square black).

    ``dev_s`` (cols + 2 values) and ``dev_t`` (rows + 2 values) displace the
    board's lines (index -1 .. cols / rows, mm; t along -t): a board whose
    printed lines are not exactly where they should be.
    """
    Ls = np.arange(-1, cols + 1, dtype=np.float64) * sq
    Lt = np.arange(-1, rows + 1, dtype=np.float64) * sq
    if dev_s is not None:
        Ls = Ls + np.asarray(dev_s, dtype=np.float64)
    if dev_t is not None:
        Lt = Lt + np.asarray(dev_t, dtype=np.float64)

    def axis(x, L):
        k = np.clip(np.searchsorted(L, x) - 1, 0, len(L) - 2)  # cell between L[k], L[k+1]
        d = np.minimum(np.abs(x - L[k]), np.abs(L[k + 1] - x))
        outside = np.maximum(L[0] - x, x - L[-1])  # > 0 beyond the board
        return k, d, outside

    def sdf(st):
        ks, ds, os_ = axis(st[..., 0], Ls)
        kt, dt, ot = axis(-st[..., 1], Lt)
        dist = np.minimum(ds, dt)
        par = (ks + kt) % 2 == 0
        d_ch = np.where(par, -dist, dist)
        return np.maximum(d_ch, np.maximum(os_, ot))

    return sdf


def board_height_mm(st: np.ndarray, cols: int, rows: int, sq: float, bow_mm: float) -> np.ndarray:
    """Height (mm, along the board's +z) of a board bowed by ``bow_mm`` at its
    centre, falling parabolically to 0 at the corners of its outer squares."""
    sc, tc = (cols - 1) * sq / 2, -(rows - 1) * sq / 2
    R2 = ((cols + 1) * sq / 2) ** 2 + ((rows + 1) * sq / 2) ** 2
    return bow_mm * (1.0 - ((st[..., 0] - sc) ** 2 + (st[..., 1] - tc) ** 2) / R2)


def render_chessboard(camera, cols: int, rows: int, square_mm: float, R_world_board,
                      t_world_board, *, optics=None, focus_z_mm: float = 0.0,
                      seed: int | np.random.Generator = 0, noise: bool = True,
                      texture: bool | None = None, blur: bool = True, shading: bool = True,
                      artefacts: bool = False, supersample: int = 4,
                      white_dn: float = DEFAULTS.chess_white_dn,
                      black_dn: float = DEFAULTS.chess_black_dn, n_blur_levels: int = 6,
                      line_dev_mm=None, bow_mm: float = 0.0):
    """Render a chessboard (board frame: corners at ``(c sq, -r sq, 0)``)
    posed by ``X_world = R_world_board @ X_board + t_world_board``.

    ``line_dev_mm = (dev_s, dev_t)`` displaces the printed lines (see
    :func:`_checker_sdf`), ``bow_mm`` bows the board towards +z
    (:func:`board_height_mm`); rays are intersected with the bowed surface
    (3 fixed-point iterations, converged far below 1e-6 mm for bows of tens of
    um).  The truth corners are the true, displaced and bowed ones.

    Defocus varies across a tilted board: the sharp image is blurred at
    ``n_blur_levels`` sigmas spanning the board's depth range and blended
    per pixel by its depth.  Returns (uint8 image, truth) with truth
    "corners": [{"id", "u", "v", "visible"}] (the projected inner corners).
    """
    from microcal.simulate.optics import get_preset

    optics = get_preset(optics if optics is not None else "10mm-5.9")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if texture is None:
        texture = noise
    Rb = np.asarray(R_world_board, float)
    tb = np.asarray(t_world_board, float)
    w, h = camera.image_size
    warm_ideal_cache(camera)  # a board fills the image: every corner is needed
    dev_s, dev_t = (None, None) if line_dev_mm is None else line_dev_mm
    sdf = _checker_sdf(cols, rows, square_mm, dev_s, dev_t)
    cov = np.empty((h, w), dtype=np.float32)
    sig = np.empty((h, w), dtype=np.float32)
    zf = _focus_depth(camera, focus_z_mm)
    Rc = np.asarray(camera.R, float)
    Cc = np.asarray(camera.C, float)
    strip = 128  # rows per strip: bounded memory
    for r0 in range(0, h, strip):
        r1 = min(h, r0 + strip)
        xy = _ideal_corners(camera, (r0, r1, 0, w))
        g = _rays_to_plane(camera, xy, tb, Rb[:, 0], Rb[:, 1])
        if bow_mm:
            # intersect the rays with the bowed surface: the plane moved to the
            # local height, along the board normal; s, t are affine in lambda
            Rc_ = np.asarray(camera.R, float)
            Cw = np.asarray(camera.C, float)
            e1, e2, nrm = Rb[:, 0], Rb[:, 1], Rb[:, 2]
            dcoef = Rc_.T  # world direction = dcoef @ (x, y, 1)

            def comp(vec):
                c = dcoef.T @ vec  # (x, y, 1) . c
                return xy[..., 0] * c[0] + xy[..., 1] * c[1] + c[2]

            dn, a1, a2 = comp(nrm), comp(e1), comp(e2)
            c0 = float((tb - Cw) @ nrm)
            k1, k2 = float((Cw - tb) @ e1), float((Cw - tb) @ e2)
            for _ in range(3):
                lam = (c0 + board_height_mm(g, cols, rows, square_mm, bow_mm)) / dn
                g = np.stack([k1 + lam * a1, k2 + lam * a2], axis=-1)
        cov[r0:r1] = coverage_patch(g, sdf, supersample)
        if blur:
            cen = 0.25 * (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:])
            ax = Rc[2]
            depth = (float((tb - Cc) @ ax) + cen[..., 0] * float(Rb[:, 0] @ ax)
                     + cen[..., 1] * float(Rb[:, 1] @ ax))
            d = _defocus_px(camera, optics, depth, zf)
            sig[r0:r1] = np.hypot(d / 4.0, optics.blur_floor_px)
    img = (white_dn + (black_dn - white_dn) * cov).astype(np.float32)
    del cov
    if texture:
        img *= 1.0 + _ground_texture((h, w), rng, 0.02, 0.02)
    if blur:
        levels = np.linspace(float(sig.min()), float(sig.max()) + 1e-6, max(2, n_blur_levels))
        pos = (sig - levels[0]) / (levels[1] - levels[0])
        out = np.zeros_like(img)
        for i, s_i in enumerate(levels):
            wgt = np.clip(1.0 - np.abs(pos - i), 0.0, 1.0).astype(np.float32)
            if wgt.any():
                out += _blur(img, float(s_i)) * wgt
        img = out
    if shading:
        img *= shading_map((w, h), rng=rng if texture else None)
    arts = add_artefacts(img, rng, polarity="bright", density=0.5) if artefacts else []
    cs = np.arange(cols) * square_mm + (0.0 if dev_s is None else np.asarray(dev_s)[1:-1])
    rt = np.arange(rows) * square_mm + (0.0 if dev_t is None else np.asarray(dev_t)[1:-1])
    Xb = np.stack(np.meshgrid(cs, -rt), axis=-1).reshape(-1, 2)
    hz = board_height_mm(Xb, cols, rows, square_mm, bow_mm) if bow_mm else np.zeros(len(Xb))
    Xw = tb[None, :] + Xb[:, :1] * Rb[:, 0] + Xb[:, 1:] * Rb[:, 1] + hz[:, None] * Rb[:, 2]
    uv = camera.project(Xw, on_fail="nan")
    corners = []
    for i, (u, v) in enumerate(uv):
        vis = bool(np.isfinite(u) and -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5)
        corners.append({"id": i, "u": float(u), "v": float(v), "visible": vis})
    truth = {"corners": corners, "artefacts": arts, "focus_z_mm": float(focus_z_mm),
             "R_world_board": Rb.tolist(), "t_world_board": tb.tolist(),
             "corners_world_mm": Xw.tolist(), "bow_mm": float(bow_mm)}
    return add_sensor_noise(img, rng, noise=noise), truth
