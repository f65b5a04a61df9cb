"""Image pre-processing for marker detection (H Sec. 2.4, Fig. 4 and 5): input
validation, polarity, shading correction, small-reflection removal, the
Gaussian scale space and the Otsu threshold.

Every function here works on pixels only; nothing knows a camera model.
Images are numpy arrays ``(rows, cols)``; see docs/conventions.md.
"""

from __future__ import annotations

import cv2
import numpy as np

from microcal.errors import DetectionError

__all__ = [
    "as_grey_float",
    "check_image_quality",
    "to_bright_on_dark",
    "estimate_polarity",
    "shading_correction",
    "remove_small_reflections",
    "scale_space",
    "otsu_threshold",
    "otsu_mask",
]


def as_grey_float(image, name: str = "image") -> np.ndarray:
    """Return ``image`` as a C-contiguous float32 grey image.

    Parameters
    ----------
    image : (M, N) or (M, N, 3|4) ndarray
        uint8, uint16 or float grey or colour image (colour is averaged).
    name : str
        Used in the error message.

    Returns
    -------
    (M, N) ndarray of float32, in the input's digital numbers (DN).

    Raises
    ------
    DetectionError
        If the image is empty, not 2-D/3-D or not finite.
    """
    if image is None:
        raise DetectionError(f"poor image quality: {name} is None (no image)")
    a = np.asarray(image)
    if a.size == 0:
        raise DetectionError(f"poor image quality: {name} is empty (shape {a.shape})")
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[..., :3].astype(np.float32).mean(axis=2)
    if a.ndim != 2:
        raise DetectionError(f"poor image quality: {name} must be a 2-D grey image, got shape {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise DetectionError(f"poor image quality: {name} is too small ({a.shape[1]}x{a.shape[0]} px)")
    was_int = a.dtype.kind in "uib"
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not was_int and not np.all(np.isfinite(a)):  # integers are always finite
        raise DetectionError(f"poor image quality: {name} contains NaN or inf")
    return a


def full_scale(image_dtype) -> float:
    """Digital full scale for an input dtype (255 for uint8, 65535 for uint16, 1 else)."""
    dt = np.dtype(image_dtype)
    if dt == np.uint8:
        return 255.0
    if dt == np.uint16:
        return 65535.0
    return 1.0


def check_image_quality(img: np.ndarray, full_scale_dn: float, name: str = "image") -> None:
    """Reject images with no usable contrast: black, saturated or flat.

    Parameters
    ----------
    img : (M, N) float32 ndarray
    full_scale_dn : float
        Digital full scale of the input (255 for 8-bit).

    Raises
    ------
    DetectionError
        ``"poor image quality: ..."`` naming what is wrong (black, saturated,
        no contrast).
    """
    lo, hi = np.percentile(img[:: max(1, img.shape[0] // 256), :: max(1, img.shape[1] // 256)], [1.0, 99.9])
    span = float(hi - lo)
    if hi <= 0.02 * full_scale_dn:
        raise DetectionError(f"poor image quality: {name} is black (99.9th percentile {hi:.1f} DN)")
    if lo >= 0.98 * full_scale_dn:
        raise DetectionError(f"poor image quality: {name} is saturated (1st percentile {lo:.1f} DN)")
    if span < 0.03 * full_scale_dn:
        raise DetectionError(
            f"poor image quality: {name} has no contrast (1st..99.9th percentile span {span:.1f} DN)"
        )


def estimate_polarity(img: np.ndarray) -> str:
    """Guess whether the markers are bright on dark (``"bright"``) or dark on bright.

    The markers are assumed to be the minority phase of an Otsu split of the
    shading-free image: a dot field covers less of the frame than its ground.
    """
    small = img[:: max(1, img.shape[0] // 512), :: max(1, img.shape[1] // 512)]
    t = otsu_threshold(small)
    frac_bright = float(np.mean(small > t))
    return "bright" if frac_bright < 0.5 else "dark"


def to_bright_on_dark(img: np.ndarray, polarity: str) -> np.ndarray:
    """Return the image with markers bright on a dark ground.

    Parameters
    ----------
    img : (M, N) float32 ndarray
    polarity : {"bright", "dark"}
        ``"dark"`` (dark dots on a bright ground) is inverted.
    """
    if polarity == "bright":
        return img
    if polarity == "dark":
        return (float(img.max()) - img).astype(np.float32)
    raise DetectionError(f"polarity must be 'bright' or 'dark', got {polarity!r}")


def shading_correction(img: np.ndarray, marker_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Remove a slowly varying background (vignetting, uneven light).

    The background is a grey-level morphological opening (bright markers
    removed) with a square element larger than the markers, computed on a
    down-sampled copy for speed and smoothed back to full size (H Fig. 5b).

    Parameters
    ----------
    img : (M, N) float32 ndarray
        Bright markers on a dark ground.
    marker_px : float, optional
        Largest marker extent in px; the element is ``~2.5 x`` that.  Default:
        1/12 of the short image side.

    Returns
    -------
    flat : (M, N) float32 ndarray
        ``img - background`` (ground near 0).
    background : (M, N) float32 ndarray
    """
    h, w = img.shape
    if marker_px is None:
        marker_px = min(h, w) / 12.0
    # work at a resolution where the element is ~15 px
    f = int(max(1, min(16, np.floor(2.5 * marker_px / 15.0))))
    small = cv2.resize(img, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA) if f > 1 else img
    k = int(max(3, np.ceil(2.5 * marker_px / f))) | 1
    el = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    bg = cv2.morphologyEx(small, cv2.MORPH_OPEN, el)
    bg = cv2.blur(bg, (k, k))
    if f > 1:
        bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
    flat = img - bg
    return flat.astype(np.float32), bg.astype(np.float32)


def remove_small_reflections(mask: np.ndarray, size_px: int = 3) -> np.ndarray:
    """Binary opening that removes specks and thin scratches narrower than ``size_px``.

    Parameters
    ----------
    mask : (M, N) uint8 ndarray (0/255)
    size_px : int
        Element diameter; 0 or 1 disables.
    """
    if size_px <= 1:
        return mask
    el = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(size_px), int(size_px)))
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, el)


def scale_space(img: np.ndarray, n_scales: int = 5) -> list[np.ndarray]:
    """Gaussian pyramid: level 0 is the image, level k+1 Gaussian-filtered and down-sampled by 2.

    Parameters
    ----------
    img : (M, N) float32 ndarray
    n_scales : int
        Up to five levels (H Sec. 2.4); fewer if the image gets below 32 px.
    """
    levels = [img]
    for _ in range(1, int(n_scales)):
        a = levels[-1]
        if min(a.shape) < 64:
            break
        levels.append(cv2.pyrDown(a))
    return levels


def otsu_threshold(img: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold on the grey-level histogram of ``img`` (any float range)."""
    a = np.asarray(img, dtype=np.float32)
    lo, hi = float(a.min()), float(a.max())
    if not hi > lo:
        return lo
    hist, edges = np.histogram(a, bins=bins, range=(lo, hi))
    hist = hist.astype(np.float64)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mt = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        mu0 = m0 / w0
        mu1 = (mt - m0) / w1
        between = w0 * w1 * (mu0 - mu1) ** 2
    between[~np.isfinite(between)] = -1
    return float(edges[int(np.argmax(between)) + 1])


def otsu_mask(img: np.ndarray, sample: int = 1) -> tuple[np.ndarray, float]:
    """Binary mask (uint8 0/255) of pixels above Otsu's threshold (H Fig. 5e).

    The image is mapped linearly to 8 bits (its 0.01 % .. 99.99 % range) and
    ``cv2.threshold(THRESH_OTSU)`` applied, which is fast on full frames.

    Parameters
    ----------
    img : (M, N) float32 ndarray, bright markers.
    sample : int
        Range from every ``sample``-th pixel (speed).

    Returns
    -------
    mask : (M, N) uint8 ndarray
    threshold : float (in the units of ``img``)
    """
    a = np.asarray(img, dtype=np.float32)
    sub = a[::sample, ::sample]
    lo, hi = float(sub.min()), float(sub.max())
    if not hi > lo:
        return np.zeros(a.shape, np.uint8), lo
    scale = 255.0 / (hi - lo)
    u8 = cv2.convertScaleAbs(a, alpha=scale, beta=-lo * scale)
    t8, mask = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return mask, lo + (t8 + 0.5) / scale
