"""The stage's share of a deposit centre's uncertainty: what the stage
registration (:func:`microcal.measure.stereo.register_views`) cannot
correct of the stage's repeatability errors, and what its own noise adds.

Each board image's camera centre is off by its stage error ``e_i`` (x, y;
independent, standard deviation ``sigma`` per axis: the stage's
repeatability).  The registration measures the differences between the
views on the bare board; their least-squares shifts are taken relative to
their mean, and the pattern a board plane off its resampling plane makes
(shifts proportional to the centres' offsets ``D_i = C_i - mean C``) is
taken out.  So two parts of the stage errors stay, whatever the images:

- their mean ``m = mean e_i``, which moves every reconstructed point alike
  (variance ``sigma^2 / n`` per axis, ``n`` views);
- their component along the plane's pattern, ``k = sum D_i . e_i / |D|^2``
  (variance ``sigma^2 / |D|^2``): cameras moved by ``k D_i`` are the true
  cameras scaled by ``1 + k`` about their mean centre, so the reconstructed
  board is scaled so too, and a point at ``X`` moves by ``k (X - mean C)``
  (its height by ``-k Z_camera``, which the local board plane takes).

A deposit centre at ``X`` is therefore off by ``m + k (X - mean C)`` plus
the registration noise of the views that see it (their mean; the shifts'
covariance from :func:`register_views`).  The radial variance is
``sigma^2 (2 / n + |X - mean C|^2 / |D|^2)`` plus that noise.  Without a
registration every view keeps its own error: ``2 sigma^2 sum w_i^2``
(``w_i``: the views' shares of the deposit, equal over those that see it).

When the board is placed on its fiducials measured in the registered
frame, the mean cancels between deposits and fiducials and a rigid
placement takes up the scale's shift at the fiducials' mean ``F``: what
stays is ``k (X - F)`` and the fiducials' own noise through the fit (per
axis ``sigma_f``: ``2 sigma_f^2 / n_f + sigma_f^2 |X - F|^2 / sum |F_j -
F|^2``, the rotation's term with two or more fiducials).  A placement that
fits the board's scale takes ``k`` whole, and adds the scale's own noise
term, ``sigma_f^2 |X - F|^2 / sum |F_j - F|^2`` again.

``sigma`` is the stage's stated repeatability when the user gives it, else
the registration's own estimate (:func:`stage_repeatability`): the shifts
it found are the stage errors less the two parts above, so their sum of
squares, less the noise's share, over ``2 n - 3`` degrees of freedom is
``sigma^2``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["stage_repeatability", "stage_consistency", "stage_scale_u", "stage_uncertainty"]


def _pattern(reg) -> float:
    """``|D|^2``: the sum of squares of the cameras' centres less their mean (mm^2)."""
    dc = reg.centres_mm - reg.centres_mm.mean(axis=0)
    return float(np.sum(dc * dc))


def stage_scale_u(reg, sigma_mm: float) -> float:
    """The standard uncertainty of the reconstruction's scale (relative)
    from the stage errors' unseen share of the plane's pattern,
    ``sigma / |D|``; 0 when the views' centres coincide or ``sigma`` is
    unknown."""
    dd = _pattern(reg)
    return float(sigma_mm) / np.sqrt(dd) if dd > 0 and np.isfinite(sigma_mm) else 0.0


def _dof(reg) -> int:
    return 2 * len(reg.centres_mm) - 2 - (1 if _pattern(reg) > 0 else 0)


def stage_repeatability(reg) -> tuple[float, int]:
    """The stage's repeatability (mm, standard deviation per axis) the
    registration ``reg`` measured, and its degrees of freedom; NaN and 0
    when it did not register (or two views side by side: one degree of
    freedom is what they give)."""
    s = np.asarray(reg.shifts_mm, float)
    dof = _dof(reg)
    if not np.all(np.isfinite(s)) or dof <= 0:
        return float("nan"), 0
    ss = float(np.sum(s * s) - np.trace(reg.noise_cov_mm2))
    return float(np.sqrt(max(ss, 0.0) / dof)), dof


def stage_consistency(reg, sigma_mm: float) -> float:
    """The probability of shifts at least as large as the registration
    found from a stage repeatable to ``sigma_mm`` (chi-square of their sum
    of squares with :func:`stage_repeatability`'s degrees of freedom); NaN
    when not registered."""
    from scipy.stats import chi2

    s = np.asarray(reg.shifts_mm, float)
    dof = _dof(reg)
    if not np.all(np.isfinite(s)) or dof <= 0 or not sigma_mm >= 0:
        return float("nan")
    var = sigma_mm ** 2 + np.trace(reg.noise_cov_mm2) / (2 * len(s))
    if not var > 0:
        return float("nan")
    return float(chi2.sf(float(np.sum(s * s)) / var, dof))


def _shares(cameras, xy_mm, z_mm: float) -> np.ndarray:
    """(N, n) each view's share of each deposit: equal over the views whose
    image holds its centre at the board plane."""
    P = np.c_[xy_mm, np.full(len(xy_mm), float(z_mm))]
    W, H = cameras[0].image_size
    seen = []
    for c in cameras:
        uv = c.project(P, on_fail="nan")
        seen.append(np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) &
                    (uv[:, 0] <= W - 1) & (uv[:, 1] <= H - 1))
    w = np.array(seen, float).T
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1.0)


def stage_uncertainty(reg, xy_mm, z_board_mm: float, sigma_mm: float, fiducials=None) -> np.ndarray:
    """Radial standard uncertainty (mm, ``sqrt(u_x^2 + u_y^2)``) of each
    deposit centre ``xy_mm`` (world, (N, 2)) from the stage errors and the
    registration ``reg`` (module docstring); ``sigma_mm``: the stage's
    repeatability per axis.  ``fiducials``: ``(F_xy (n_f, 2), sigma_f_mm,
    scale)``, the fiducials the board was placed on, measured in the
    registered frame, their noise per axis and whether the placement
    fitted the board's scale."""
    xy = np.asarray(xy_mm, float).reshape(-1, 2)
    n = len(reg.centres_mm)
    w = _shares(reg.cameras, xy, z_board_mm)
    s2 = float(sigma_mm) ** 2
    if not np.all(np.isfinite(reg.shifts_mm)):
        # not registered: every view keeps its own error
        return np.sqrt(2.0 * s2 * np.sum(w * w, axis=1))
    cbar = reg.centres_mm.mean(axis=0)
    dd = _pattern(reg)
    # the registration noise: the mean of the seeing views' shift errors
    Wk = np.kron(w, np.eye(2)).reshape(len(xy), 2, 2 * n)
    var = np.einsum("nij,jk,nik->n", Wk, reg.noise_cov_mm2, Wk)
    if fiducials is None:
        var += s2 * 2.0 / n + (s2 * np.sum((xy - cbar) ** 2, axis=1) / dd if dd > 0 else 0.0)
        return np.sqrt(var)
    F = np.asarray(fiducials[0], float).reshape(-1, 2)
    sf2 = float(fiducials[1]) ** 2
    scale = len(fiducials) > 2 and bool(fiducials[2])
    fbar = F.mean(axis=0)
    r2 = np.sum((xy - fbar) ** 2, axis=1)
    if not scale:
        var += s2 * r2 / dd if dd > 0 else 0.0
    var += 2.0 * sf2 / len(F)
    spread = float(np.sum((F - fbar) ** 2))
    if len(F) >= 2 and spread > 0:
        var += (2.0 if scale else 1.0) * sf2 * r2 / spread
    return np.sqrt(var)
