"""Connected regions of a binary marker mask and their properties (area,
centroids, normalised second central moments, axes, eccentricity, bounding
box) and the property filter of H Sec. 2.4.

Coordinates follow docs/conventions.md: (u, v) = (column, row) of pixel
centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["Regions", "region_properties", "property_filter"]


@dataclass
class Regions:
    """Properties of N connected regions (one row each).

    Attributes
    ----------
    label : (N,) int         label in ``labels`` image (of the scale they came from)
    area : (N,) float        pixel count
    centroid : (N, 2) float  (u, v) mean of the pixel centres
    weighted_centroid : (N, 2) float  intensity-weighted centroid (H's c_w)
    bbox : (N, 4) int        (u0, v0, width, height)
    major, minor : (N,) float  full axis lengths of the ellipse with the same
                              normalised second central moments (4 sqrt(lambda))
    angle_deg : (N,) float   direction of the major axis, degrees from +u towards +v
    eccentricity : (N,) float
    mean_intensity : (N,) float
    touches_border : (N,) bool
    """

    label: np.ndarray
    area: np.ndarray
    centroid: np.ndarray
    weighted_centroid: np.ndarray
    bbox: np.ndarray
    major: np.ndarray
    minor: np.ndarray
    angle_deg: np.ndarray
    eccentricity: np.ndarray
    mean_intensity: np.ndarray
    touches_border: np.ndarray
    labels: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.area.shape[0])

    def take(self, idx) -> "Regions":
        """Rows ``idx`` (mask or indices) as a new :class:`Regions` (labels image shared)."""
        idx = np.asarray(idx)
        return Regions(
            **{
                k: getattr(self, k)[idx]
                for k in (
                    "label", "area", "centroid", "weighted_centroid", "bbox", "major", "minor",
                    "angle_deg", "eccentricity", "mean_intensity", "touches_border",
                )
            },
            labels=self.labels,
        )


def region_properties(
    mask: np.ndarray, image: np.ndarray | None = None, connectivity: int = 8, min_area_px: float = 0.0
) -> Regions:
    """Label ``mask`` and compute the properties of every region.

    Parameters
    ----------
    mask : (M, N) uint8 ndarray, non-zero = foreground (bright markers).
    image : (M, N) ndarray, optional
        Intensities for the weighted centroid (background-subtracted is best;
        negative values are clipped at 0).  Without it the weighted centroid
        equals the centroid.
    connectivity : {4, 8}
    min_area_px : float
        Regions smaller than this are dropped before their moments are
        computed (speed; H's property filter uses 10 px).

    Returns
    -------
    Regions
        Moments of each region come from ``cv2.moments`` of its bounding-box
        crop; the axes include the 1/12 px^2 of each pixel's own extent.
    """
    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=connectivity, ltype=cv2.CV_32S)
    h, w = mask.shape
    area_all = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    sel = np.nonzero(area_all[1:] >= max(min_area_px, 1))[0] + 1
    m = sel.size
    area = area_all[sel]
    cent = cents[sel].astype(np.float64)
    bbox = stats[sel, :4].astype(int)
    wc = cent.copy()
    mean_i = np.zeros(m)
    img = None if image is None else np.asarray(image, dtype=np.float32)
    if labels.size > 4000 * max(m, 1):
        # few large regions: cv2.moments of each bounding-box crop is faster
        mu20 = np.empty(m)
        mu02 = np.empty(m)
        mu11 = np.empty(m)
        for q in range(m):
            u0, v0, bw, bh = bbox[q]
            crop = (labels[v0:v0 + bh, u0:u0 + bw] == sel[q]).astype(np.uint8)
            mo = cv2.moments(crop, binaryImage=True)
            mu20[q] = mo["mu20"] / mo["m00"]
            mu02[q] = mo["mu02"] / mo["m00"]
            mu11[q] = mo["mu11"] / mo["m00"]
            if img is not None:
                wi = np.maximum(img[v0:v0 + bh, u0:u0 + bw], 0.0) * crop
                if bw == 2:  # cv2.moments reads a float (N, 2) array as N points, not an image
                    wi = wi.astype(np.float64)
                    mw = {"m00": float(wi.sum()), "m10": float(wi[:, 1].sum()),
                          "m01": float(wi.sum(axis=1) @ np.arange(bh, dtype=np.float64))}
                else:
                    mw = cv2.moments(wi, binaryImage=False)
                if mw["m00"] > 0:
                    wc[q] = (u0 + mw["m10"] / mw["m00"], v0 + mw["m01"] / mw["m00"])
                    mean_i[q] = mw["m00"] / area[q]
    else:
        mu20, mu02, mu11 = _moments_all(labels, n, sel, stats, area, bbox, img, wc, mean_i)
    mu20 += 1.0 / 12.0
    mu02 += 1.0 / 12.0
    tr = mu20 + mu02
    disc = np.sqrt(np.maximum(0.25 * (mu20 - mu02) ** 2 + mu11**2, 0.0))
    l1 = 0.5 * tr + disc
    l2 = np.maximum(0.5 * tr - disc, 0.0)
    major = 4.0 * np.sqrt(l1)
    minor = 4.0 * np.sqrt(l2)
    ecc = np.sqrt(np.clip(1.0 - l2 / np.maximum(l1, 1e-12), 0.0, 1.0))
    ang = 0.5 * np.degrees(np.arctan2(2.0 * mu11, mu20 - mu02))
    touches = (bbox[:, 0] <= 0) | (bbox[:, 1] <= 0) | (bbox[:, 0] + bbox[:, 2] >= w) | (bbox[:, 1] + bbox[:, 3] >= h)
    return Regions(
        label=sel.astype(int), area=area, centroid=cent, weighted_centroid=wc, bbox=bbox.reshape(m, 4),
        major=major, minor=minor, angle_deg=ang, eccentricity=ecc, mean_intensity=mean_i,
        touches_border=touches, labels=labels,
    )


def _moments_all(labels, n, sel, stats, area, bbox, img, wc, mean_i):
    """Normalised central second moments of the regions ``sel`` from per-label sums over
    the foreground pixels (many small regions: faster than a crop each); fills the
    intensity-weighted centroid ``wc`` and ``mean_i`` in place."""
    m = sel.size
    w = labels.shape[1]
    # moments of all regions at once: per-label sums over the foreground pixels, in each
    # region's bounding-box coordinates (as cv2.moments of its crop)
    fi = np.flatnonzero(labels)
    lab = labels.ravel()[fi]
    keep_lab = np.zeros(n, bool)
    keep_lab[sel] = True
    ks = keep_lab[lab]
    fi, lab = fi[ks], lab[ks]
    yy, xx = np.divmod(fi, w)
    xl = (xx - stats[lab, cv2.CC_STAT_LEFT]).astype(np.float64)
    yl = (yy - stats[lab, cv2.CC_STAT_TOP]).astype(np.float64)

    def bc(wt):
        return np.bincount(lab, wt, minlength=n)[sel]

    m00 = area
    m10, m01 = bc(xl), bc(yl)
    m20, m02, m11 = bc(xl * xl), bc(yl * yl), bc(xl * yl)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = 1.0 / m00  # the operation order of cv2.moments
        cx, cy = m10 * inv, m01 * inv
        mu20 = (m20 - m10 * cx) / m00
        mu02 = (m02 - m01 * cy) / m00
        mu11 = (m11 - m10 * cy) / m00
    if img is not None and m:
        vals = np.maximum(img.ravel()[fi], 0.0).astype(np.float64)
        w00 = bc(vals)
        w10, w01 = bc(vals * xl), bc(vals * yl)
        pos = w00 > 0
        wc[pos] = np.stack([bbox[pos, 0] + w10[pos] / w00[pos], bbox[pos, 1] + w01[pos] / w00[pos]], axis=1)
        mean_i[pos] = w00[pos] / area[pos]
    return mu20, mu02, mu11


def property_filter(
    regions: Regions,
    min_area_px: float = 10.0,
    max_eccentricity: float = 0.9,
    drop_border: bool = True,
    max_area_px: float | None = None,
) -> np.ndarray:
    """Boolean mask of the regions that pass H's property filter.

    Removes regions with an area below ``min_area_px`` (H: 10 px), an
    eccentricity above ``max_eccentricity`` (scratches, hairs) and, with
    ``drop_border``, a bounding box touching the image border (markers not
    fully visible).
    """
    keep = (regions.area >= min_area_px) & (regions.eccentricity <= max_eccentricity)
    if max_area_px is not None:
        keep &= regions.area <= max_area_px
    if drop_border:
        keep &= ~regions.touches_border
    return keep
