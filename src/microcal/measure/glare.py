"""Shiny paste told from matte by what the cap fit leaves: the views'
smooth disagreement over a deposit's footprint.

Why this tells them apart
-------------------------
The cap fit (:mod:`microcal.measure.deposit_fit`) compares every view,
resampled onto the board grid through the fitted surface and given its own
gain and offset, with the mean of all views.  Matte paste's shading
depends on the surface normal alone, the same in every view, so once the
surface is right the views agree up to the sensor noise and the
interpolation of the paste's grains: what is left is fine-grained.  A
specular lobe is seen where the cap's normal bisects the light and the
view, a different place on the cap for every view: a smooth patch of
several DN that moves with the viewpoint, which no per-view gain, offset or
gain gradient takes out and which the fit can only half absorb by bending
the cap (the bias the high-pass of ``deposit_fit._flatten`` is for).  So
the fit's residual, low-passed per view over the cap's footprint, is
small on matte paste and large on shiny, and its RMS over the views and
cells, divided by the RMS of the rest of the residual (the fine-grained
part, the noise), is a dimensionless score (:func:`glare_score`).

Measured (``bench/bench_glare.py``, the first-pass fits of the bench's
default inspection, every deposit the fit kept, defects included): a
matte deposit scores 1.5-1.7 (median), ~1 being uncorrelated noise, and
at most 2.8 (the twelve matte accuracy boards, the three short-baseline
crop boards and boards 0-2 tilted and bowed); with a 20 DN lobe the
50 nl deposits score 8.8-13.8, every deposit of 0.6 mm or more 4.0 at
least; with 40 DN 50 nl 16-27.  The board's verdict is the median over
its deposits of 0.6 mm or more (:func:`board_glare`): 1.51-1.61 on the
21 matte boards, 10.7-11.3 at 20 DN and 20.5-21.3 at 40 DN, so
:data:`GLARE_THRESHOLD` 4 has a factor 2.5-2.7 of margin either side.  The
median grows by ~0.5 per DN of lobe, so the threshold would be crossed at
a lobe of ~5 DN (extrapolated: no board between 0 and 20 DN was made).

Small deposits (5 nl, 330 um) are scored at a finer low-pass (20 um: a
glow on a cap of 0.19 mm radius of curvature is as fine as the grains and
moves little between views) and separate less: matte 1.7 (median), 2.1
at most, against 2.5-3.4 (median 2.9) at 20 DN and 3.9-5.9 at 40 DN;
a board's 5 nl median tells them apart (1.4-1.75 against 2.8-2.9 at
20 DN and 4.4-4.5 at 40 DN).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["GlareScore", "glare_score", "board_glare", "view_residuals", "GLARE_SIGMA_MM", "GLARE_THRESHOLD",
           "GLARE_MIN_DEPOSITS", "glare_sigma_mm", "LARGE_DIAMETER_MM"]

#: The Gaussian sigmas (mm) of the residual's low-pass, for a fitted base
#: diameter below and from :data:`LARGE_DIAMETER_MM` (:func:`glare_sigma_mm`).
#: The smallest 20 DN score over the largest matte one, per deposit on the
#: bench's boards: 5 nl x1.18 at 20 um, x1.00 at 30 um, x0.68 at 45 um;
#: 20 / 35 / 50 nl x1.97 / 1.68 / 2.95 at 20 um, x2.22 / 2.16 / 3.82 at
#: 30 um and x2.33 / 2.54 / 4.69 at 45 um.  (Tied to the base radius,
#: ``0.12 a``, a fit that had found too small a base took too fine a
#: low-pass: the 5 nl matte maximum rose by 1.5 x.)
GLARE_SIGMA_MM = (0.02, 0.045)

#: The base diameter (mm) from which a deposit is large: the high-pass's own
#: (``deposit_fit.SHADING_MIN_DIAMETER_MM``).
LARGE_DIAMETER_MM = 0.6


def glare_sigma_mm(a_mm: float) -> float:
    """The low-pass's sigma (mm) for a deposit of base radius ``a_mm``."""
    return GLARE_SIGMA_MM[int(2.0 * a_mm >= LARGE_DIAMETER_MM)]


#: A board whose large deposits' median score exceeds this is shiny
#: (:func:`board_glare`): the geometric mean of the bench's largest matte
#: board median (1.61) and smallest shiny one (10.7, a 20 DN lobe), x2.5
#: from the one and x2.7 from the other (``bench/bench_glare.py``).
GLARE_THRESHOLD = 4.0

#: The fewest scored deposits a board's verdict is given from.
GLARE_MIN_DEPOSITS = 3


class GlareScore(NamedTuple):
    """One deposit's score: ``score`` = ``low_dn / noise_dn`` (NaN when not
    scored), ``low_dn`` the RMS of the views' low-passed residuals over the
    footprint, ``noise_dn`` the RMS of the rest, ``cells`` the footprint's
    cells and ``views`` the views compared."""

    score: float
    low_dn: float
    noise_dn: float
    cells: int
    views: int


_NONE = GlareScore(float("nan"), float("nan"), float("nan"), 0, 0)


def _fit_views(fit, cameras) -> list:
    """The indices into ``cameras`` of the views the fit compared (its
    ``views``: camera centres x, y, in its order); [] when one is missing."""
    out = []
    C = np.array([[c.C[0], c.C[1]] for c in cameras], float)
    for xy in fit.views:
        d = np.abs(C - np.asarray(xy, float)).sum(1)
        k = int(np.argmin(d))
        if d[k] > 1e-9:
            return []
        out.append(k)
    return out


def view_residuals(fit, ortho, cameras, *, blur_mm: float = 0.0, margin_mm: float = 0.03):
    """Every view's residual of a cap fit over the cells within ``a +
    margin_mm`` of its centre: ``W_i g_i + o_i - T`` at the fitted surface
    and photometric parameters, as the fit's own model computes it
    (``deposit_fit._models``, the numpy path).

    ``fit``: a successful :class:`~microcal.measure.deposit_fit.CapFit` made
    on the views of ``ortho`` (:class:`~microcal.measure.deposit_fit.MapOrthos`,
    resampled at ``ortho.z_ref``) with ``cameras``; ``blur_mm`` as the fit
    was given it.  Returns ``(res, keep, radius)``: ``(views, n, n)`` DN (NaN
    off ``keep``), the cells every view sees inside the disc, and each
    cell's distance from the fitted centre (mm); None when the fit failed,
    its views are not among ``cameras`` or the window leaves the map.
    """
    from microcal.measure.deposit_fit import _models
    from microcal.measure.spline import SPLINE_PAD, spline_coefficients
    from microcal.measure.stereo import BoardGrid

    views = _fit_views(fit, cameras) if fit.success else []
    if len(views) < 2 or len(fit.centre_mm) != 2:
        return None
    V, g, z_ref = ortho
    cell = g.cell_mm
    hw = fit.a_mm + margin_mm
    n = int(np.ceil(hw / cell)) + 4
    j = int(round((fit.x_mm - g.origin_mm[0]) / cell))
    i = int(round((fit.y_mm - g.origin_mm[1]) / cell))
    P = SPLINE_PAD
    if i - n - P < 0 or j - n - P < 0 or i + n + 1 + P > g.shape[0] or j + n + 1 + P > g.shape[1]:
        return None
    sl = (slice(i - n, i + n + 1), slice(j - n, j + n + 1))
    pad = (slice(i - n - P, i + n + 1 + P), slice(j - n - P, j + n + 1 + P))
    crop = (slice(P, P + 2 * n + 1), slice(P, P + 2 * n + 1))
    grid = BoardGrid((float(g.origin_mm[0] + (j - n) * cell), float(g.origin_mm[1] + (i - n) * cell)),
                     cell, (2 * n + 1, 2 * n + 1))
    X, Y = grid.xy()
    radius = np.hypot(X - fit.x_mm, Y - fit.y_mm)
    coefs = [spline_coefficients(V[v].cut(pad)[0])[crop] for v in views]
    keep = np.logical_and.reduce([V[v].cut(sl)[1] for v in views]) & (radius <= hw)
    sel = np.flatnonzero(keep.ravel())
    if sel.size < 20:
        return None
    # the photometric terms are about the fit's window centre, not the cap's
    xc, yc = fit.centre_mm
    geo = (X, Y, float(xc), float(yc), grid.origin_mm, cell)
    model, _ = _models(coefs, [cameras[v] for v in views], geo, z_ref, sel, "soft_l1", blur_mm, kernel=False)
    q = np.r_[fit.x_mm - xc, fit.y_mm - yc, fit.a_mm, fit.h_mm, fit.plane, fit.photometric]
    r, _ = model.evaluate(q)
    res = np.full((len(views),) + X.shape, np.nan)
    res.reshape(len(views), -1)[:, sel] = r.reshape(len(views), -1)
    return res, keep, radius


def _lowpass(a, m, sigma_cells: float) -> np.ndarray:
    """``a`` low-passed by a Gaussian over the cells of ``m`` alone
    (normalised convolution: the board around the cap and the foot's band
    do not leak in)."""
    import cv2

    m = np.asarray(m, np.float32)
    num = cv2.GaussianBlur(np.where(m > 0, a, 0.0).astype(np.float32), (0, 0), float(sigma_cells))
    den = cv2.GaussianBlur(m, (0, 0), float(sigma_cells))
    return num / np.maximum(den, 1e-3)


def glare_score(fit, ortho, cameras, *, blur_mm: float = 0.0, sigma_mm: float | None = None,
                edge_cells: float = 2.5) -> GlareScore:
    """The glare score of one deposit after its (not high-passed) cap fit.

    The footprint is the fitted base disc less the band of ``edge_cells``
    at its foot (where the blur mixes paste and board, which the fit also
    leaves out).  Each view's residual (:func:`view_residuals`) less its
    mean over the footprint is low-passed there at ``sigma_mm``
    (:func:`_lowpass`; default :func:`glare_sigma_mm` of the fitted base),
    and the score is the RMS of the low-passed residuals over the views and
    cells divided by the RMS of what the low-pass leaves (the residual's
    noise), in units of that ratio for uncorrelated noise, ``1 / (2 sqrt(pi)
    sigma)`` (sigma in cells): the views' smooth disagreement over the
    noise's own, dimensionless and the same for every sigma (matte paste
    reads ~1.5: the resampling correlates neighbouring residuals).

    Each view's mean is taken out because a view-dependent constant over a
    footprint is not glare: it is the paste's brightness against the
    board's, which one gain and offset per view over the window do not
    match in every view (a view that sees the deposit near its corner, a
    half-volume deposit on its bare pad); before, such deposits of the
    bench's matte boards scored up to 5 x the rest, and the shiny
    deposits' scores lost < 10 % by it.  Arguments as
    :func:`view_residuals`'s; NaN score when not scored or the footprint has
    fewer than 20 cells.
    """
    out = view_residuals(fit, ortho, cameras, blur_mm=blur_mm)
    if out is None:
        return _NONE
    res, keep, radius = out
    cell = ortho.grid.cell_mm
    F = keep & (radius < fit.a_mm - edge_cells * cell)
    if F.sum() < 20:
        return _NONE
    s = (glare_sigma_mm(fit.a_mm) if sigma_mm is None else float(sigma_mm)) / cell
    res = res - np.array([np.mean(r[F]) for r in res])[:, None, None]
    low = np.stack([_lowpass(r, F, s)[F] for r in res])
    rest = res[:, F] - low
    low_dn = float(np.sqrt(np.mean(low * low)))
    noise_dn = float(np.sqrt(np.mean(rest * rest)))
    score = low_dn / max(noise_dn, 1e-9) * 2.0 * np.sqrt(np.pi) * s
    return GlareScore(float(score), low_dn, noise_dn, int(F.sum()), len(res))


def board_glare(scores, threshold: float = GLARE_THRESHOLD, min_deposits: int = GLARE_MIN_DEPOSITS):
    """A board's verdict from its large deposits' scores (floats or
    :class:`GlareScore`): ``(shiny, median, n)``, the median over the
    finite scores and their number; ``shiny`` False with fewer than
    ``min_deposits`` of them.  A board's paste is shiny or not as a whole,
    and the median stands against the odd deposit that a satellite drop or
    a neighbour's edge lifts."""
    s = np.array([getattr(v, "score", v) for v in scores], float)
    s = s[np.isfinite(s)]
    if s.size < max(1, int(min_deposits)):
        return False, float("nan"), int(s.size)
    med = float(np.median(s))
    return bool(med > threshold), med, int(s.size)
