"""The imaging blur read off the rims of a calibration plate's dots: Q's
edge-spread method (Q Sec. III.A, Eqs. 9-11) applied to every dot of an
image at once.

A chrome-on-glass dot has a sharp rim, so the grey values across it are the
edge response of the imaging: the point spread of the optics at the dot's
depth integrated over the pixel.  Along radial segments through the rim
(sampled every ``step_px`` from the image smoothed by ``sigma0``), the
centred-difference gradient is a Gaussian whose variance is
``sigma^2 + sigma0^2 + step_px^2 / 3`` (the centred difference is a box of
width ``2 step_px``); the fit of Q Eq. 9 gives it per segment, and

    sigma_px^2 = mean(sigma_fit^2) - sigma0^2 - step_px^2 / 3

is the blur of the image, pixel area included (unlike
:func:`microcal.detect.ball.edge_spread_width`'s ``esw_psf_px``, which takes
the pixel's 1/12 px^2 out to compare optics): the blur a textured surface
at that depth is seen through, which is what the deposit fit needs
(:mod:`microcal.measure.deposit_fit`, ``blur_mm``).

On discs rendered on 16 x 16 sub-pixels (``tests/detect/test_rim_blur.py``)
it reads 0.5-1.5 px to 2.5 % for dots of radius >= 9 px; on dots of 4-6 px
radius it reads up to 4 % high (the rim's curvature and segments of only
2.5 px), and an edge too wide for the segments gives NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from microcal.detect.ball import gaussian_profile_fit, mad_inliers
from microcal.errors import InputError

__all__ = ["RimBlur", "dot_rim_blur"]


@dataclass(frozen=True)
class RimBlur:
    """Blur of the dots of one image.

    ``sigma_px`` (n,): each dot's blur (standard deviation of the edge's
    line spread, pixel area included), NaN where fewer than
    ``min_segments`` segments fitted; ``u_sigma_px`` its standard error
    from the spread of its segments; ``segments`` the segments kept."""

    sigma_px: np.ndarray
    u_sigma_px: np.ndarray
    segments: np.ndarray


def _segments(uv, radius_px, half_px: float, step_px: float, angle_step_deg: float):
    th = np.radians(np.arange(0.0, 360.0, angle_step_deg))
    t = np.arange(-half_px, half_px + 1e-9, step_px)
    r = radius_px[:, None, None] + t[None, None, :]               # (n, 1, m)
    xs = uv[:, 0, None, None] + np.cos(th)[None, :, None] * r      # (n, a, m)
    ys = uv[:, 1, None, None] + np.sin(th)[None, :, None] * r
    return xs, ys, np.broadcast_to(r, xs.shape)


def _gaps(uv: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Distance from each dot's rim to the nearest other dot's rim, px."""
    if len(uv) < 2:
        return np.full(len(uv), np.inf)
    from scipy.spatial import cKDTree

    k = min(len(uv), 7)
    d, j = cKDTree(uv).query(uv, k=k)
    return np.min(d[:, 1:] - R[j[:, 1:]], axis=1) - R


def dot_rim_blur(image, uv, radius_px, *, name: str = "image", sigma0: float = 0.7,
                 step_px: float = 0.5, angle_step_deg: float = 5.0, half_length_px: float | None = None,
                 min_segments: int = 24) -> RimBlur:
    """Blur at each dot of ``image`` from its rim (module docstring).

    Parameters
    ----------
    image : (H, W) array
        Grey image of bright or dark dots.
    uv : (n, 2) array
        Dot centres, px.
    radius_px : (n,) array or float
        Dot radii, px (the mean of the outline's semi-axes; the segment
        finds the rim within ``half_length_px`` of it).
    half_length_px : float, optional
        Half length of each radial segment; default half the median radius
        or 0.8 of the median gap between neighbouring rims, whichever is
        less, within 2.5-12 px.  A dot whose segments would reach its
        neighbour, or whose edge is too wide for them (sigma > half / 2),
        gets NaN, not a truncated reading.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise InputError(f"{name}: expected a 2-D grey image, got shape {img.shape}")
    uv = np.asarray(uv, float).reshape(-1, 2)
    R = np.broadcast_to(np.asarray(radius_px, float), (len(uv),)).copy()
    n = len(uv)
    nan = np.full(n, np.nan)
    if n == 0:
        return RimBlur(nan, nan, np.zeros(0, int))
    gap = _gaps(uv, R)
    if half_length_px is not None:
        half = float(half_length_px)
    else:   # inside the dot, and short of the neighbour's rim
        half = float(np.clip(min(0.5 * np.nanmedian(R), 0.8 * np.nanmedian(gap)), 2.5, 12.0))
    xs, ys, rr = _segments(uv, R, half, step_px, angle_step_deg)
    H, W = img.shape
    inside = (xs.min(axis=2) >= 2) & (ys.min(axis=2) >= 2) & (xs.max(axis=2) <= W - 3) & (ys.max(axis=2) <= H - 3)
    inside &= (np.isfinite(R) & (R > half + 1.0) & (gap > half))[:, None]
    sm = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigmaX=sigma0, sigmaY=sigma0,
                          borderType=cv2.BORDER_REPLICATE) if sigma0 > 0 else img.astype(np.float32)
    di, ai = np.nonzero(inside)
    if len(di) == 0:
        return RimBlur(nan, nan, np.zeros(n, int))
    vals = ndimage.map_coordinates(sm, [ys[di, ai].ravel(), xs[di, ai].ravel()], order=3,
                                   mode="nearest").reshape(len(di), -1)
    g = (vals[:, 2:] - vals[:, :-2]) / (2 * step_px)
    r_in = rr[di, ai][:, 1:-1]
    # a dark dot on a bright ground rises outwards; a bright one falls
    sgn = np.sign(np.bincount(di, weights=g.sum(axis=1), minlength=n))
    g = g * sgn[di][:, None]
    a, mu, sg = gaussian_profile_fit(g, r_in, step_px, R[di], 2 * half, max_iter=12)
    ok = np.isfinite(sg) & (a > 0) & (np.abs(mu - R[di]) < half / 2) & (sg < half / 2)
    # an edge: its step is a good part of the image's typical rim step (a
    # segment off the dot, on dust or a scratch fits noise)
    if ok.any():
        ok &= a > 0.5 * np.median(a[ok])
    s2 = sg ** 2
    out, u, cnt = nan.copy(), nan.copy(), np.bincount(di[ok], minlength=n)
    for k in np.nonzero(cnt >= min_segments)[0]:
        v = s2[ok & (di == k)]
        v = v[mad_inliers(v)]
        if len(v) < min_segments:
            continue
        var = v.mean() - sigma0 ** 2 - step_px ** 2 / 3.0
        if var <= 0:
            continue
        out[k] = np.sqrt(var)
        u[k] = v.std(ddof=1) / np.sqrt(len(v)) / (2 * out[k])
        cnt[k] = len(v)
    return RimBlur(out, u, cnt)
