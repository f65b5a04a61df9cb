"""Ball silhouettes in telecentric images: segmentation, sub-pixel outline points, the edge spread width (Q Sec. III.A-B) and the outline conic and centre (Q Eq. 14).

Nothing here knows a camera model: the functions take an image (and, for a
cropped sensor window, its offset) and return pixel-space features.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from microcal.detect.centres import conic_sampson_distance, fit_ellipse
from microcal.errors import CalibrationError, DegenerateGeometryError, DetectionError, InputError
from microcal.geometry import hartley_normalise

__all__ = ["Blob", "EdgePoints", "ESWResult", "segment_balls", "edge_points", "edge_spread_width",
           "gaussian_profile_fit", "mad_inliers", "ConicFit", "fit_conic", "conic_centre", "ball_centre"]


@dataclass
class Blob:
    """A dark silhouette (one ball, or two touching balls).

    ``centroid_px`` and ``bbox`` (x0, y0, w, h) are in the image's own pixels.
    """

    label: int
    area_px: float
    centroid_px: np.ndarray
    bbox: tuple[int, int, int, int]
    solidity: float
    mask: np.ndarray  # bool, full image shape

    @property
    def radius_px(self) -> float:
        """Radius of the circle of the same area."""
        return float(np.sqrt(self.area_px / np.pi))


@dataclass
class EdgePoints:
    """Sub-pixel outline points.

    Attributes
    ----------
    uv : (N, 2) ndarray
        Points in px (image offset added).
    normal : (N, 2) ndarray
        Unit gradient directions (dark to bright, i.e. out of the ball).
    sigma_px : (N,) ndarray
        Edge width (sigma of the fitted erf profile, smoothing included).
    contrast : (N,) ndarray
        Step height in DN.
    rms : (N,) ndarray
        RMS residual of the profile fit in DN.
    """

    uv: np.ndarray
    normal: np.ndarray
    sigma_px: np.ndarray
    contrast: np.ndarray
    rms: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    def subset(self, keep) -> "EdgePoints":
        return EdgePoints(self.uv[keep], self.normal[keep], self.sigma_px[keep], self.contrast[keep], self.rms[keep])


def _check_image(image, name) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise InputError(f"{name}: expected a 2-D grey image, got shape {img.shape}")
    return img.astype(np.float32)


def segment_balls(image, *, name: str = "image", expect: str = "one", sigma0: float = 1.0, min_area_px: float = 200.0) -> list[Blob]:
    """Find the dark ball silhouette(s) of a backlit image.

    Parameters
    ----------
    image : (H, W) array
    name : str
        Used in error messages.
    expect : {"one", "two-ball", "any"}
        ``"one"``: exactly one convex silhouette; ``"two-ball"``: the two
        tangent balls (one silhouette or two); ``"any"``: no check but
        "no ball".
    sigma0 : float
        Smoothing before thresholding.
    min_area_px : float
        Smaller dark regions are noise or dust.

    Raises
    ------
    DetectionError
        No ball; a ball cut by the image border; two balls where one was
        expected.  The message names the image.
    """
    img = _check_image(image, name)
    sm = cv2.GaussianBlur(img, (0, 0), sigma0)
    lo, hi = np.percentile(sm, [0.5, 99.5])
    if hi - lo < 20.0:
        raise DetectionError(f"{name}: no ball found (no dark silhouette; contrast {hi - lo:.1f} DN)")
    sm8 = np.clip(sm, 0, 255).astype(np.uint8) if img.max() <= 255 else np.clip(sm / 257.0, 0, 255).astype(np.uint8)
    thr, _ = cv2.threshold(sm8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    dark = (sm8 < thr).astype(np.uint8)
    n, lab, stats, cents = cv2.connectedComponentsWithStats(dark, connectivity=8)
    H, W = img.shape
    blobs = []
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        if area < min_area_px:
            continue
        mask = lab == k
        cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        hull = cv2.convexHull(max(cnts, key=cv2.contourArea))
        hull_area = max(cv2.contourArea(hull), 1.0)
        blobs.append(Blob(k, float(area), np.array(cents[k], float), (x, y, w, h), float(area / hull_area), mask))
    if not blobs:
        raise DetectionError(f"{name}: no ball found (no dark region of at least {min_area_px:.0f} px)")
    if dark.mean() > 0.9:
        raise DetectionError(f"{name}: no ball found (the image is dark almost everywhere)")
    for b in blobs:
        x, y, w, h = b.bbox
        if x <= 0 or y <= 0 or x + w >= W or y + h >= H:
            raise DetectionError(f"{name}: ball cut by the image border (silhouette touches the edge at bbox {b.bbox})")
    blobs.sort(key=lambda b: -b.area_px)
    if expect == "one":
        if len(blobs) > 1:
            raise DetectionError(f"{name}: {len(blobs)} balls where one was expected")
        if blobs[0].solidity < 0.985:
            raise DetectionError(
                f"{name}: two touching balls where one was expected (silhouette not convex, solidity {blobs[0].solidity:.3f})"
            )
    elif expect == "two-ball":
        if len(blobs) > 2:
            raise DetectionError(f"{name}: {len(blobs)} dark regions where the two-ball object was expected")
    elif expect != "any":
        raise InputError(f"expect: one of 'one', 'two-ball', 'any', got {expect!r}")
    return blobs


def _fit_erf(t, y, s0):
    """Batched Gauss-Newton fit of y = b + a Phi((t - mu) / s); t (M,), y (N, M)."""
    from scipy.special import ndtr

    N = y.shape[0]
    k = max(2, y.shape[1] // 8)
    b = y[:, :k].mean(axis=1)
    a = y[:, -k:].mean(axis=1) - b
    mu = np.zeros(N)
    s = np.full(N, float(s0))
    sq2pi = np.sqrt(2 * np.pi)
    for _ in range(12):
        z = (t[None, :] - mu[:, None]) / s[:, None]
        Phi = ndtr(z)
        phi = np.exp(-0.5 * z * z) / sq2pi
        f = b[:, None] + a[:, None] * Phi
        r = y - f
        Jm = np.stack([np.ones_like(z), Phi, -a[:, None] * phi / s[:, None], -a[:, None] * phi * z / s[:, None]], axis=-1)
        JmT = Jm.transpose(0, 2, 1)
        JTJ = JmT @ Jm
        JTr = (JmT @ r[..., None])[..., 0]
        JTJ[:, range(4), range(4)] *= 1.0 + 1e-6
        JTJ[:, range(4), range(4)] += 1e-12
        try:
            d = np.linalg.solve(JTJ, JTr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            d = np.zeros((N, 4))
        b, a = b + d[:, 0], a + d[:, 1]
        mu = np.clip(mu + np.clip(d[:, 2], -1.0, 1.0), t[0] / 2, t[-1] / 2)
        s = np.clip(s + np.clip(d[:, 3], -0.5 * s, 0.5 * s), 0.2, t[-1])
        if np.nanmax(np.abs(d[:, 2])) < 1e-5:
            break
    z = (t[None, :] - mu[:, None]) / s[:, None]
    rms = np.sqrt(np.mean((y - b[:, None] - a[:, None] * ndtr(z)) ** 2, axis=1))
    return mu, s, a, rms


def edge_points(
    image,
    *,
    name: str = "image",
    sigma0: float = 1.0,
    mask=None,
    offset_px=(0.0, 0.0),
    low: float = 0.15,
    high: float = 0.35,
    half_width_px: float | None = None,
    step_px: float = 0.5,
) -> EdgePoints:
    """Sub-pixel points of dark-to-bright outlines (Canny, refined along the gradient).

    Canny (Q Sec. III.B) on the image smoothed by a Gaussian of ``sigma0``
    finds the edge pixels; each is then refined along its gradient direction
    by fitting an erf step ``b + a Phi((t - mu) / s)`` to the smoothed
    intensity sampled every ``step_px`` across the edge: the fitted ``mu``
    is the sub-pixel edge (the centre of a symmetric blur, unbiased for any
    PSF width) and ``s`` its width.

    Parameters
    ----------
    image : (H, W) array
    name : str
        For error messages.
    sigma0 : float
        Smoothing (px).
    mask : (H, W) bool array, optional
        Keep only edge pixels where the mask is set (e.g. near a blob).
    offset_px : (2,)
        Added to the points (sensor window offset ``roi_px``).
    low, high : float
        Canny hysteresis thresholds as fractions of the strongest gradient.
    half_width_px : float, optional
        Half length of the refined profile; default adapts to the edge width
        (4 sigma, at least 6 px).
    step_px : float

    Raises
    ------
    DetectionError
        Fewer than 20 edge points.
    """
    img = _check_image(image, name)
    sm = cv2.GaussianBlur(img, (0, 0), sigma0)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = np.hypot(gx, gy)
    gmax = float(np.percentile(mag, 99.99))
    if gmax <= 0:
        raise DetectionError(f"{name}: no edges (flat image)")
    scale = 8000.0 / gmax
    dx = np.clip(gx * scale, -32767, 32767).astype(np.int16)
    dy = np.clip(gy * scale, -32767, 32767).astype(np.int16)
    edges = cv2.Canny(dx, dy, low * 8000.0, high * 8000.0, L2gradient=True)
    if mask is not None:
        edges[~np.asarray(mask, bool)] = 0
    rows, cols = np.nonzero(edges)
    if len(rows) < 20:
        raise DetectionError(f"{name}: only {len(rows)} edge pixels found on the ball outline")
    n = np.stack([gx[rows, cols], gy[rows, cols]], axis=1).astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    p = np.stack([cols, rows], axis=1).astype(np.float64)

    def profiles(T):
        t = np.arange(-T, T + 1e-9, step_px)
        xs = (p[:, 0:1] + t[None, :] * n[:, 0:1]).astype(np.float32)
        ys = (p[:, 1:2] + t[None, :] * n[:, 1:2]).astype(np.float32)
        vals = cv2.remap(sm, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return t, vals.astype(np.float64)

    T = 6.0 if half_width_px is None else float(half_width_px)
    t, y = profiles(T)
    mu, s, a, rms = _fit_erf(t, y, 1.5)
    if half_width_px is None:
        smed = float(np.median(s[np.isfinite(s)])) if np.any(np.isfinite(s)) else 1.5
        T2 = float(np.clip(4.0 * smed, 6.0, 60.0))
        if T2 > T * 1.2:
            t, y = profiles(T2)
            mu, s, a, rms = _fit_erf(t, y, smed)
            T = T2
    good = np.isfinite(mu) & np.isfinite(s) & (a > 0) & (np.abs(mu) < min(3.0, T / 2)) & (s < T / 1.5)
    if good.sum() < 20:
        raise DetectionError(f"{name}: only {int(good.sum())} usable sub-pixel edge points on the ball outline")
    uv = p[good] + mu[good, None] * n[good] + np.asarray(offset_px, float)
    return EdgePoints(uv, n[good], s[good], a[good], rms[good])


@dataclass
class ESWResult:
    """Edge spread width of one ball image (Q Eqs. 9-11).

    ``esw_px`` is Q's ``4 sqrt(mean_sigma^2 - sigma0^2)``; ``esw_psf_px``
    also removes the widening by the centred difference (``h^2 / 3``) and
    by the pixel area (1/12), so it estimates the PSF's ``4 sigma``.
    """

    esw_px: float
    esw_psf_px: float
    sigma_mean_px: float
    sigmas_px: np.ndarray
    angles_deg: np.ndarray
    centre_px: np.ndarray
    radius_px: float


def edge_spread_width(
    image,
    *,
    name: str = "image",
    sigma0: float = 1.0,
    angle_step_deg: float = 1.0,
    length_px: float = 100.0,
    step_px: float = 0.5,
    centre_px=None,
    radius_px=None,
    blob: Blob | None = None,
) -> ESWResult:
    """Edge spread width of a one-ball image by Q Sec. III.A.

    The image is smoothed by a Gaussian of ``sigma0`` (Q IV.B: 1.0 px);
    ``m`` radial segments of ``length_px`` (Q: 100 px) centred on the edge at
    ``angle_step_deg`` steps (Q: 1 degree) are sampled every ``step_px``
    (cubic spline); centred-difference gradients along each are fitted with
    ``G(r) = a / sigma exp(-(r - mu)^2 / 2 sigma^2)`` (Q Eq. 9) by maximum
    likelihood under i.i.d. Gaussian noise on the gradient samples (least
    squares); ``ESW = 4 sqrt(mean_sigma^2 - sigma0^2)`` (Q Eqs. 10-11).
    Segments that leave the image or whose fit fails are dropped; fits more
    than 4 MADs from the median too.

    Parameters
    ----------
    centre_px, radius_px : optional
        Circle to sample around; by default the blob's centroid and
        equivalent radius.
    """
    img = _check_image(image, name)
    if blob is None and (centre_px is None or radius_px is None):
        blob = segment_balls(img, name=name, expect="one", sigma0=sigma0)[0]
    c = np.asarray(centre_px if centre_px is not None else blob.centroid_px, float)
    R = float(radius_px if radius_px is not None else blob.radius_px)
    th = np.radians(np.arange(0.0, 360.0, angle_step_deg))
    r = R + np.arange(-length_px / 2, length_px / 2 + 1e-9, step_px)
    H, W = img.shape
    xs = c[0] + np.cos(th)[:, None] * r[None, :]
    ys = c[1] + np.sin(th)[:, None] * r[None, :]
    inside = (xs.min(axis=1) >= 1) & (ys.min(axis=1) >= 1) & (xs.max(axis=1) <= W - 2) & (ys.max(axis=1) <= H - 2)
    if inside.sum() < 10:
        raise DetectionError(f"{name}: fewer than 10 edge segments of {length_px:.0f} px fit inside the image")
    xs, ys, th = xs[inside], ys[inside], th[inside]
    x0 = int(max(0, np.floor(xs.min()) - 4))
    y0 = int(max(0, np.floor(ys.min()) - 4))
    x1 = int(min(W, np.ceil(xs.max()) + 5))
    y1 = int(min(H, np.ceil(ys.max()) + 5))
    sm = ndimage.gaussian_filter(img[y0:y1, x0:x1].astype(np.float64), sigma0, mode="nearest")
    vals = ndimage.map_coordinates(sm, [ys - y0, xs - x0], order=3, mode="nearest")
    # centred differences -> gradient samples at r[1:-1]
    g = (vals[:, 2:] - vals[:, :-2]) / (2 * step_px)
    rr = r[1:-1]
    a, mu, sg = gaussian_profile_fit(g, rr, step_px, R, length_px)
    good = np.isfinite(sg) & (a > 0) & (np.abs(mu - R) < length_px / 3) & (sg < length_px / 3.5)
    if good.sum() < 10:
        raise DetectionError(f"{name}: edge spread fit failed on all but {int(good.sum())} segments")
    s = sg[good]
    keep = mad_inliers(s)
    s = s[keep]
    sbar = float(s.mean())
    esw = 4.0 * np.sqrt(max(sbar**2 - sigma0**2, 0.0))
    esw_psf = 4.0 * np.sqrt(max(sbar**2 - sigma0**2 - step_px**2 / 3.0 - 1.0 / 12.0, 0.0))
    return ESWResult(float(esw), float(esw_psf), sbar, s, np.degrees(th[good][keep]), c, R)



def mad_inliers(v: np.ndarray, k: float = 4.0) -> np.ndarray:
    """Mask of the values within ``k`` robust standard deviations (1.4826
    MAD) of their median: how the edge-spread fits drop their outliers."""
    v = np.asarray(v, float)
    med = np.median(v)
    return np.abs(v - med) < k * (1.4826 * np.median(np.abs(v - med)) + 1e-12)


def gaussian_profile_fit(g: np.ndarray, rr, step_px: float, mu0, length_px: float, max_iter: int = 30):
    """Fit ``G(r) = a / sigma exp(-(r - mu)^2 / 2 sigma^2)`` (Q Eq. 9) to
    every row of the gradient samples ``g`` (n, m) taken at ``rr`` ((m,) or
    (n, m), spaced ``step_px``): least squares (maximum likelihood under
    i.i.d. Gaussian noise), a batched Gauss-Newton from the rows' moments.
    ``mu0`` (scalar or (n,)) is the start of a row without positive
    gradient; sigma is kept in [0.3, length_px / 3].  Returns ``a, mu, sigma``
    (n,) each; ``max_iter`` bounds the Gauss-Newton steps."""
    rr = np.broadcast_to(np.asarray(rr, float), g.shape)
    w = np.clip(g, 0, None)
    sw = w.sum(axis=1)
    ok = sw > 0
    mu = np.where(ok, (w * rr).sum(axis=1) / np.where(ok, sw, 1), mu0)
    var = np.where(ok, (w * (rr - mu[:, None]) ** 2).sum(axis=1) / np.where(ok, sw, 1), 4.0)
    sg = np.sqrt(np.clip(var, 0.25, (length_px / 4) ** 2))
    a = np.where(ok, sw * step_px / np.sqrt(2 * np.pi), 1.0)
    for _ in range(max_iter):
        z = (rr - mu[:, None]) / sg[:, None]
        e = np.exp(-0.5 * z * z)
        f = a[:, None] / sg[:, None] * e
        res = g - f
        J = np.stack([e / sg[:, None], f * z / sg[:, None], f * (z * z - 1) / sg[:, None]], axis=-1)
        JT = J.transpose(0, 2, 1)
        JTJ = JT @ J
        JTJ[:, range(3), range(3)] *= 1.0 + 1e-6
        JTJ[:, range(3), range(3)] += 1e-12
        d = np.linalg.solve(JTJ, JT @ res[..., None])[..., 0]
        a = a + d[:, 0]
        mu = mu + np.clip(d[:, 1], -2, 2)
        sg = np.clip(sg + np.clip(d[:, 2], -0.3 * sg, 0.3 * sg), 0.3, length_px / 3)
        if np.max(np.abs(d[:, 2])) < 1e-5:
            break
    return a, mu, sg


# ----------------------------------------------------------------------
# the ball's outline conic (Q Eq. 14) and its centre


@dataclass
class ConicFit:
    """A fitted conic ``A u^2 + B uv + C v^2 + D u + E v + F = 0`` (scaled to A = 1)."""

    conic: np.ndarray
    rms_px: float
    n_points: int
    method: str

    @property
    def centre_px(self) -> np.ndarray:
        return conic_centre(self.conic)


def _hartley(uv):
    T, xh = hartley_normalise(uv)
    return T, xh[:, :2]


def _conic_matrix(c):
    A, B, C, D, E, F = c
    return np.array([[A, B / 2, D / 2], [B / 2, C, E / 2], [D / 2, E / 2, F]])


def _from_matrix(M):
    return np.array([M[0, 0], 2 * M[0, 1], M[1, 1], 2 * M[0, 2], 2 * M[1, 2], M[2, 2]])


def _sampson_rms(c, uv):
    d = conic_sampson_distance(c, uv)
    return float(np.sqrt(np.mean(d * d))), d


def conic_centre(conic) -> np.ndarray:
    """Centre ``(u, v)`` of an ellipse conic."""
    A, B, C, D, E, F = np.asarray(conic, float)
    M = np.array([[2 * A, B], [B, 2 * C]])
    if abs(np.linalg.det(M)) < 1e-300:
        raise DegenerateGeometryError("conic_centre: the conic has no centre (parabola)")
    return np.linalg.solve(M, [-D, -E])


def fit_conic(uv, method: str = "normalised", *, name: str = "points") -> ConicFit:
    """Fit a conic to outline points (Q Eq. 14).

    Parameters
    ----------
    uv : (N, 2) array, N >= 6
    method : {"normalised", "fitzgibbon", "sampson"}
        ``"normalised"``: Q's linear least squares on Hartley-normalised
        points (minimise ``|D theta|`` with ``|theta| = 1``).
        ``"fitzgibbon"``: the ellipse-specific direct fit (Fitzgibbon, Pilu,
        Fisher 1999; Halir-Flusser's stable form).  ``"sampson"``: the
        normalised fit refined by Levenberg-Marquardt on the Sampson
        (first-order geometric) distance.
    """
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or len(uv) < 6:
        raise DegenerateGeometryError(f"{name}: need at least 6 outline points (N, 2) to fit a conic, got shape {uv.shape}")
    T, x = _hartley(uv)
    Dm = np.column_stack([x[:, 0] ** 2, x[:, 0] * x[:, 1], x[:, 1] ** 2, x[:, 0], x[:, 1], np.ones(len(x))])
    if method in ("normalised", "sampson"):
        _, _, Vt = np.linalg.svd(Dm, full_matrices=False)
        c = _from_matrix(T.T @ _conic_matrix(Vt[-1]) @ T)
    elif method == "fitzgibbon":
        c = fit_ellipse(uv)  # the detector's direct ellipse fit, in pixel coordinates
        if c is None:
            raise CalibrationError(f"{name}: the outline points are not on an ellipse (direct ellipse fit found none)")
    else:
        raise InputError(f"method: expected 'normalised', 'fitzgibbon' or 'sampson', got {method!r}")
    if abs(c[0]) < 1e-300:
        raise CalibrationError(f"{name}: degenerate conic (A = 0)")
    c = c / c[0]
    if method == "sampson":
        # refine in normalised coordinates on theta (scaled so |theta| = 1 is kept by the solver's scale freedom)
        cn0 = _from_matrix(np.linalg.inv(T).T @ _conic_matrix(c) @ np.linalg.inv(T))
        cn0 = cn0 / np.linalg.norm(cn0)

        def res(th):
            return _sampson_rms(th / np.linalg.norm(th), x)[1]

        sol = least_squares(res, cn0, method="lm", xtol=1e-14, ftol=1e-14)
        th = sol.x / np.linalg.norm(sol.x)
        c = _from_matrix(T.T @ _conic_matrix(th) @ T)
        c = c / c[0]
    rms, _ = _sampson_rms(c, uv)
    return ConicFit(c, rms, len(uv), method)


def _roi(extra) -> np.ndarray:
    r = (extra or {}).get("roi_px", [0, 0])
    return np.asarray(r, float)


def ball_centre(image, *, name: str = "image", roi_px=(0.0, 0.0), method: str = "normalised", sigma0: float = 1.0):
    """Centre of one ball's ellipse (and the conic) in sensor pixels.

    Segments the single silhouette (errors for none, two, cut by the border),
    takes Canny + sub-pixel edge points in a band around its outline, fits
    the conic (Q Eq. 14) with one round of 3-sigma outlier rejection.

    Returns
    -------
    centre_px : (2,) ndarray
    fit : ConicFit
    points : EdgePoints
    """
    blob = segment_balls(image, name=name, expect="one", sigma0=sigma0)[0]
    m = blob.mask.astype(np.uint8)
    band = cv2.dilate(m, np.ones((15, 15), np.uint8)) - cv2.erode(m, np.ones((15, 15), np.uint8))
    pts = edge_points(image, name=name, sigma0=sigma0, mask=band > 0, offset_px=roi_px)
    fit = fit_conic(pts.uv, method, name=name)
    _, d = _sampson_rms(fit.conic, pts.uv)
    s = 1.4826 * np.median(np.abs(d)) + 1e-9
    keep = np.abs(d) < 4 * s
    if keep.sum() < len(d):
        pts = pts.subset(keep)
        fit = fit_conic(pts.uv, method, name=name)
    A, B, C = fit.conic[:3]
    if B * B - 4 * A * C >= 0:
        raise CalibrationError(f"{name}: fitted outline is not an ellipse (B^2 - 4AC >= 0)")
    return fit.centre_px, fit, pts
