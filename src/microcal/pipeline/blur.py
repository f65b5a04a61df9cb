"""The imaging blur by depth, measured where it can be measured without
bias: on the sharp rims of the calibration plate's dots, at the plate's
heights (:mod:`microcal.detect.rim_blur`), written to camera.json and read
back by the inspection at the board's depth.

camera.json key ``blur``::

    {"method": "dot-rim edge spread",
     "depth_mm": [...],   # camera depth of each plate level (mean over its dots)
     "sigma_px": [...],   # blur of the level, px (rms over its dots)
     "u_sigma_px": [...], # standard error of the level's blur
     "n_dots": [...]}

Depth is the distance along the optical axis (camera frame z).  Between
levels the defocus blur follows ``sigma^2 = s0 + c (D - D_f)^2`` (a blur
circle growing linearly with the distance from focus, on the in-focus
floor), which with three or more levels is fitted as a quadratic in ``D``
by weighted least squares; with fewer, or when the fit is not a valley,
``sigma^2`` is interpolated linearly.  A depth outside the plate's levels
is extrapolated only over half a level spacing (0.1 mm for one level)
and gets a warning beyond.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from microcal.camera.rig import CalibrationResult
from microcal.detect.ball import mad_inliers
from microcal.detect.rim_blur import dot_rim_blur
from microcal.errors import InputError
from microcal.io import read_image

__all__ = ["rim_blur_table", "BlurCurve", "blur_at_depth", "check_blur_table", "METHOD"]

METHOD = "dot-rim edge spread"
#: Depths closer than this (mm) are one level of the plate.
LEVEL_GAP_MM = 0.05


def _levels(depth: np.ndarray, sigma: np.ndarray) -> dict:
    o = np.argsort(depth)
    depth, sigma = depth[o], sigma[o]
    cuts = np.nonzero(np.diff(depth) > LEVEL_GAP_MM)[0] + 1
    out = {"depth_mm": [], "sigma_px": [], "u_sigma_px": [], "n_dots": []}
    for d, s in zip(np.split(depth, cuts), np.split(sigma, cuts)):
        if len(s) < 5:
            continue
        s2 = s * s
        keep = mad_inliers(s2)
        if keep.sum() >= 3:
            s2, d = s2[keep], d[keep]
        sig = float(np.sqrt(s2.mean()))
        out["depth_mm"].append(round(float(d.mean()), 5))
        out["sigma_px"].append(round(sig, 5))
        out["u_sigma_px"].append(round(float(s2.std(ddof=1) / np.sqrt(len(s2)) / (2 * sig)), 5))
        out["n_dots"].append(int(len(s2)))
    return out


#: (file, size, mtime, dots) -> the dots' blur: the blur of an image does
#: not depend on the calibration method, which only places the dots in depth
_SIGMAS: dict = {}


def _rim_sigmas(rec, uv: np.ndarray, radius: np.ndarray) -> np.ndarray:
    st = Path(rec.path).stat()
    key = (str(Path(rec.path).resolve()), st.st_size, st.st_mtime_ns, uv.tobytes(), radius.tobytes())
    if key not in _SIGMAS:
        if len(_SIGMAS) > 256:
            _SIGMAS.clear()
        img = read_image(rec.path)
        img = img if img.ndim == 2 else img.mean(axis=2)
        # 36 segments a dot: the level's figure is the same to 0.001 px as
        # with 72, in half the time
        _SIGMAS[key] = dot_rim_blur(img, uv, radius, name=rec.name, angle_step_deg=10.0,
                                    min_segments=16).sigma_px
    return _SIGMAS[key]


def rim_blur_table(job, views, camera: dict) -> dict | None:
    """The blur by depth from the calibration images' dots (module
    docstring), or None when no image has dots whose rims could be read
    (a chessboard dataset, or correspondences without outline axes).

    ``job``: the OpenDataset; ``views``: the calibration's
    :class:`~microcal.camera.observations.Correspondences`; ``camera``: its
    camera.json (the poses place each dot at its depth)."""
    cal = CalibrationResult.from_dict(camera)
    pose_of = {p: j for j, p in enumerate(cal.paths)}
    rec_of = {r.name: r for r in job.images}
    depth, sigma = [], []
    for im in views:
        j = pose_of.get(im.path)
        rec = rec_of.get(im.path)
        if j is None or rec is None:
            continue
        sel = (np.asarray(im.kind) == "dot") & np.all(np.isfinite(im.axes_px), axis=1)
        if sel.sum() < 5:
            continue
        sig = _rim_sigmas(rec, im.uv[sel], 0.25 * im.axes_px[sel].sum(axis=1))
        cam = cal.camera(j)
        z = (np.asarray(im.xyz[sel], float) - cam.C) @ np.asarray(cam.R).T
        ok = np.isfinite(sig)
        depth.append(z[ok, 2])
        sigma.append(sig[ok])
    if not depth or sum(len(d) for d in depth) < 5:
        return None
    table = _levels(np.concatenate(depth), np.concatenate(sigma))
    if not table["depth_mm"]:
        return None
    return {"method": METHOD, **table}


def check_blur_table(table: dict, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``depth_mm, sigma_px, u_sigma_px`` of a ``blur`` table; InputError
    naming ``where`` when they are not what the module docstring says."""
    try:
        d = np.asarray(table["depth_mm"], float)
        s = np.asarray(table["sigma_px"], float)
        u = np.asarray(table.get("u_sigma_px", np.full(len(d), 0.01)), float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: blur: expected depth_mm, sigma_px and u_sigma_px lists of numbers "
                         f"({exc})") from None
    if d.ndim != 1 or len(d) == 0 or s.shape != d.shape or u.shape != d.shape or \
            not (np.all(np.isfinite(d)) and np.all(np.isfinite(s)) and np.all(np.isfinite(u))) or \
            np.any(d <= 0) or np.any(s <= 0) or np.any(np.diff(d) <= 0):
        raise InputError(f"{where}: blur: expected lists of equal length with depth_mm > 0 increasing and "
                         "sigma_px > 0, all finite")
    return d, s, np.maximum(u, 1e-4)


class BlurCurve:
    """The blur by depth of a ``blur`` table (module docstring), fitted
    once: :meth:`at` any depth, :meth:`best` the least over the plate's
    levels.  InputError naming ``where`` for a table that is not one."""

    def __init__(self, table: dict, where: str = "camera"):
        d, s, u = check_blur_table(table, where)
        self.depth_mm, self._s2 = d, s * s
        self._mean = float(d.mean())
        self._c = None
        if len(d) >= 3:
            w = 1.0 / (2 * s * u) ** 2
            A = np.c_[np.ones_like(d), d - self._mean, (d - self._mean) ** 2] * np.sqrt(w)[:, None]
            c = np.linalg.lstsq(A, self._s2 * np.sqrt(w), rcond=None)[0]
            # a valley, or no fit: sigma^2 interpolated between the levels
            self._c = c if c[2] > 0 else None

    def _sigma2(self, x: float) -> float:
        if self._c is not None:
            t = x - self._mean
            val = float(self._c[0] + self._c[1] * t + self._c[2] * t * t)
            if val > 0:
                return val
        return float(np.interp(x, self.depth_mm, self._s2))

    def at(self, depth_mm: float) -> tuple[float, str | None]:
        """The blur (px) at camera depth ``depth_mm``, and a warning (or
        None) when the depth lies beyond the measured levels."""
        d = self.depth_mm
        x = float(depth_mm)
        reach = 0.5 * float(np.min(np.diff(d))) if len(d) > 1 else 0.1
        warn = None
        if x < d[0] - reach or x > d[-1] + reach:
            warn = (f"the board's depth {x:.3f} mm lies beyond the calibration plate's levels "
                    f"({d[0]:.3f} to {d[-1]:.3f} mm); its blur is extrapolated")
        return float(np.sqrt(self._sigma2(x))), warn

    def best(self) -> tuple[float, float]:
        """``(depth_mm, sigma_px)`` of the least blur over the plate's
        levels: the valley's bottom (clipped to the levels' span), else
        the sharpest level."""
        d = self.depth_mm
        xs = list(d)
        if self._c is not None:
            xs.append(float(np.clip(self._mean - self._c[1] / (2 * self._c[2]), d[0], d[-1])))
        k = int(np.argmin([self._sigma2(x) for x in xs]))
        return float(xs[k]), float(np.sqrt(self._sigma2(xs[k])))


def blur_at_depth(table: dict, depth_mm: float, *, where: str = "camera") -> tuple[float, str | None]:
    """The blur (px) at camera depth ``depth_mm`` from a ``blur`` table
    (module docstring, :class:`BlurCurve`), and a warning (or None) when
    the depth lies beyond the measured levels."""
    return BlurCurve(table, where).at(depth_mm)
