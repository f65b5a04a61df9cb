"""The report's figures: each a plain function over arrays or dicts that returns PNG bytes.

Every function draws one matplotlib figure on the Agg backend (no display
needed), closes it and returns the encoded PNG, so a caller can embed it in
HTML, write it to disk or compare it in a test.  Nothing here reads files or
knows a pipeline; the shapes follow docs/conventions.md (``(N, 2)`` pixel
arrays ``(u, v)``, ``(N, 3)`` world arrays, units in the argument names).

The figures mirror the papers:

- :func:`camera_table` - the camera model and its standard deviations;
- :func:`residual_quiver` - per-image residual vectors;
- :func:`distortion_field` - the lens distortion as a vector field;
- :func:`angle_error_iterations` - H Fig. 6 (angle error per iteration);
- :func:`detected_vs_corrected` - H Fig. 7 (detected vs corrected markers);
- :func:`method_bars` - one setup's errors per method (H Table 2 as bars);
- :func:`errors_by_spacer` - H Figs. 8-9 (error against spacer per method);
- :func:`errors_by_lens_model` - H Fig. 10 (error against lens model);
- :func:`esw_curve` - Q Fig. 5 (edge spread width with the DOF band);
- :func:`offset_vs_stage` - Q Fig. 6 (image offset against stage position);
- :func:`measured_vs_true` - Q Table I (measured against true vectors).
"""

from __future__ import annotations

import io
import math
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from microcal.errors import InputError  # noqa: E402

__all__ = [
    "fig_to_png",
    "camera_table",
    "residual_quiver",
    "distortion_field",
    "angle_error_iterations",
    "detected_vs_corrected",
    "method_bars",
    "errors_by_spacer",
    "errors_by_lens_model",
    "esw_curve",
    "offset_vs_stage",
    "measured_vs_true",
    "PNG_MAGIC",
]

#: The first eight bytes of every PNG file.
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

_DPI = 100
_METHOD_COLOURS = {
    "mcco": "#1b9e77", "mcco-joint": "#66a61e", "mc": "#d95f02", "sc": "#7570b3",
    "scco": "#e7298a", "sc2d": "#a6761d", "zhang": "#e6ab02", "dlt": "#666666",
}


def fig_to_png(fig) -> bytes:
    """Encode a matplotlib figure as PNG bytes and close it."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=_DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    return buf.getvalue()


def _arr(a: Any, cols: int | None, name: str) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected numbers, got {type(a).__name__}") from exc
    if cols is None:
        return x.reshape(-1)
    if x.size == 0:
        return x.reshape(0, cols)
    if x.ndim != 2 or x.shape[1] != cols:
        raise InputError(f"{name}: expected an (N, {cols}) array, got shape {x.shape}")
    return x


def _colour(method: str, i: int) -> str:
    return _METHOD_COLOURS.get(str(method).lower(), f"C{i % 10}")


def _fmt(v: Any, digits: int = 5) -> str:
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(f):
        return "nan"
    return f"{f:.{digits}g}"


def camera_table(names: Sequence[str], values: Sequence[float], stds: Sequence[float | None] | None = None,
                 units: Sequence[str] | None = None, title: str = "camera model") -> bytes:
    """The camera parameters and their standard deviations drawn as a table.

    Parameters
    ----------
    names, values : sequences of the same length N
        Parameter names (``"c_x"``, ``"k1"``, ...) and their values.
    stds : sequence of N floats or None, optional
        One-sigma standard deviations (None where unknown).
    units : sequence of N str, optional
        Unit of each parameter (``"px"``, ``""`` ...).
    """
    n = len(names)
    if len(values) != n:
        raise InputError(f"camera_table: {n} names but {len(values)} values")
    stds = list(stds) if stds is not None else [None] * n
    units = list(units) if units is not None else [""] * n
    if len(stds) != n or len(units) != n:
        raise InputError("camera_table: names, values, stds and units must have the same length")
    cells = [[str(nm), _fmt(v, 8), _fmt(s, 3), str(u)] for nm, v, s, u in zip(names, values, stds, units)]
    fig, ax = plt.subplots(figsize=(6.0, 0.32 * max(n, 1) + 0.8))
    ax.axis("off")
    ax.set_title(title)
    if cells:
        tab = ax.table(cellText=cells, colLabels=["parameter", "value", "std (1 sigma)", "unit"],
                       loc="center", cellLoc="right")
        tab.auto_set_font_size(False)
        tab.set_fontsize(9)
        tab.scale(1.0, 1.2)
    return fig_to_png(fig)


def residual_quiver(uv_px: Any, residual_px: Any, image_size: Sequence[int] | None = None,
                    title: str = "residuals", scale_px: float | None = None) -> bytes:
    """Residual vectors (observed - projected) drawn at the image points, magnified.

    Parameters
    ----------
    uv_px : (N, 2) array
        Where the residuals sit (observed image points), pixels.
    residual_px : (N, 2) array
        Residual vectors, pixels.
    image_size : (width, height), optional
        Frames the plot; the image's v axis points down as in the image.
    scale_px : float, optional
        Arrow length drawn for a 1 px residual; chosen so the 90th
        percentile residual is about 5 % of the image width when None.
    """
    uv = _arr(uv_px, 2, "uv_px")
    r = _arr(residual_px, 2, "residual_px")
    if uv.shape != r.shape:
        raise InputError(f"residual_quiver: uv_px {uv.shape} and residual_px {r.shape} differ")
    w, h = (image_size if image_size is not None else
            (max(1.0, float(np.nanmax(uv[:, 0], initial=1.0))) * 1.05,
             max(1.0, float(np.nanmax(uv[:, 1], initial=1.0))) * 1.05))
    mag = np.hypot(r[:, 0], r[:, 1])
    finite = np.isfinite(mag)
    if scale_px is None:
        p90 = float(np.percentile(mag[finite], 90)) if finite.any() else 0.0
        scale_px = 0.05 * float(w) / p90 if p90 > 0 else 1.0
    fig, ax = plt.subplots(figsize=(5.2, 5.2 * float(h) / float(w) + 0.4))
    if finite.any():
        q = ax.quiver(uv[finite, 0], uv[finite, 1], r[finite, 0] * scale_px, r[finite, 1] * scale_px,
                      mag[finite], angles="xy", scale_units="xy", scale=1.0, cmap="viridis", width=0.004)
        cb = fig.colorbar(q, ax=ax, shrink=0.8)
        cb.set_label("|residual| (px)")
        rms = float(np.sqrt(np.mean(mag[finite] ** 2)))
        ax.set_title(f"{title}\nN = {int(finite.sum())}, RMS {rms:.3g} px; arrows drawn {scale_px:.0f} times their length")
    else:
        ax.set_title(f"{title}\n(no finite residuals)")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    return fig_to_png(fig)


def distortion_field(grid_uv_px: Any, displacement_px: Any, image_size: Sequence[int],
                     title: str = "distortion (observed - ideal)") -> bytes:
    """The distortion as arrows on a grid with the magnitude as filled contours.

    Parameters
    ----------
    grid_uv_px : (N, 2) array
        Ideal pixel positions of a regular grid (row-major, G x G points).
    displacement_px : (N, 2) array
        Distorted minus ideal position at each grid point, pixels.
    image_size : (width, height)
    """
    g = _arr(grid_uv_px, 2, "grid_uv_px")
    d = _arr(displacement_px, 2, "displacement_px")
    if g.shape != d.shape:
        raise InputError(f"distortion_field: grid {g.shape} and displacement {d.shape} differ")
    w, h = float(image_size[0]), float(image_size[1])
    mag = np.hypot(d[:, 0], d[:, 1])
    fig, ax = plt.subplots(figsize=(5.6, 5.6 * h / w + 0.4))
    n = int(round(math.sqrt(len(g))))
    if n * n == len(g) and n >= 2:
        U = g[:, 0].reshape(n, n)
        V = g[:, 1].reshape(n, n)
        cs = ax.contourf(U, V, mag.reshape(n, n), levels=12, cmap="magma_r", alpha=0.85)
        cb = fig.colorbar(cs, ax=ax, shrink=0.8)
        cb.set_label("|distortion| (px)")
    step = max(1, n // 12) if n * n == len(g) else 1
    sel = np.zeros(len(g), bool)
    if n * n == len(g):
        idx = np.arange(len(g)).reshape(n, n)[::step, ::step].ravel()
        sel[idx] = True
    else:
        sel[:] = True
    mmax = float(np.nanmax(mag, initial=0.0))
    gain = 0.06 * w / mmax if mmax > 0 else 1.0
    ax.quiver(g[sel, 0], g[sel, 1], d[sel, 0] * gain, d[sel, 1] * gain, angles="xy", scale_units="xy",
              scale=1.0, color="k", width=0.003)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(f"{title}\nmax {mmax:.3g} px; arrows drawn {gain:.3g} times their length")
    return fig_to_png(fig)


def angle_error_iterations(curves: Mapping[str, Sequence[float]], zoom_from: int = 2,
                           zoom_to: int = 12) -> bytes:
    """H Fig. 6: mean |angle - 90 deg| per pre-correction iteration, all and zoomed.

    Parameters
    ----------
    curves : mapping label -> sequence of angle errors in degrees
        One curve per image (iteration 0 = before correction).
    zoom_from, zoom_to : int
        Iteration range of the right panel (H: iterations 2-12).
    """
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.0, 3.8), constrained_layout=True)
    any_curve = False
    for i, (label, ys) in enumerate(curves.items()):
        y = _arr(ys, None, f"curves[{label!r}]")
        if y.size == 0:
            continue
        any_curve = True
        x = np.arange(y.size)
        a1.plot(x, y, "o-", ms=3, color=f"C{i % 10}", label=str(label))
        m = (x >= zoom_from) & (x <= zoom_to)
        if m.any():
            a2.plot(x[m], y[m], "o-", ms=3, color=f"C{i % 10}")
    a1.set_title("angle error, all iterations")
    a2.set_title(f"iterations {zoom_from}-{zoom_to}")
    for a in (a1, a2):
        a.set_xlabel("iteration")
        a.set_ylabel("mean |alpha - 90| (deg)")
        a.grid(alpha=0.3)
    if any_curve and len(curves) <= 10:
        a1.legend(fontsize=7)
    fig.suptitle("H Fig. 6: distortion pre-correction")
    return fig_to_png(fig)


def detected_vs_corrected(uv_detected_px: Any, uv_corrected_px: Any, image_size: Sequence[int] | None = None,
                          title: str = "H Fig. 7: detected (x) and corrected (o) markers") -> bytes:
    """H Fig. 7: detected markers as crosses and pre-corrected ones as circles."""
    a = _arr(uv_detected_px, 2, "uv_detected_px")
    b = _arr(uv_corrected_px, 2, "uv_corrected_px")
    if a.shape != b.shape:
        raise InputError(f"detected_vs_corrected: detected {a.shape} and corrected {b.shape} differ")
    fig, ax = plt.subplots(figsize=(5.4, 5.6))
    shift = np.hypot(*(b - a).T) if len(a) else np.zeros(0)
    span = float(np.ptp(a[:, 0])) if len(a) else 1.0
    smax = float(np.nanmax(shift, initial=0.0))
    gain = 1.0
    if smax > 0 and smax < 0.01 * span:  # shifts too small to see: draw them magnified
        gain = 0.03 * span / smax
    if smax > 0:
        ends = a + gain * (b - a)
        ax.plot(np.stack([a[:, 0], ends[:, 0]]), np.stack([a[:, 1], ends[:, 1]]), "-", color="0.5", lw=0.8)
    ax.plot(a[:, 0], a[:, 1], "x", ms=4, color="C3", label="detected")
    ax.plot(b[:, 0], b[:, 1], "o", ms=4, mfc="none", color="C0", label="corrected")
    title = f"{title}\nmax shift {smax:.3g} px" + (f" (grey lines: shift x{gain:.3g})" if gain != 1.0 else "")
    if image_size is not None:
        ax.set_xlim(0, image_size[0])
        ax.set_ylim(image_size[1], 0)
    else:
        ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    return fig_to_png(fig)


def method_bars(methods: Sequence[str], repro_px: Sequence[float], recon_um: Sequence[float],
                title: str = "errors per method") -> bytes:
    """Reprojection (px) and reconstruction (um) error per method, side by side, log scale."""
    m = list(methods)
    r1 = _arr(repro_px, None, "repro_px")
    r2 = _arr(recon_um, None, "recon_um")
    if not (len(m) == r1.size == r2.size):
        raise InputError("method_bars: methods, repro_px and recon_um must have the same length")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.0, 3.6), constrained_layout=True)
    x = np.arange(len(m))
    cols = [_colour(k, i) for i, k in enumerate(m)]
    for ax, vals, lab in ((a1, r1, "reprojection error (px)"), (a2, r2, "reconstruction error (um)")):
        v = np.where(np.isfinite(vals) & (vals > 0), vals, np.nan)
        ax.bar(x, np.nan_to_num(v, nan=0.0), color=cols)
        for xi, vi in zip(x, vals):
            ax.text(xi, vi if np.isfinite(vi) and vi > 0 else 1e-3, _fmt(vi, 3), ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, [k.upper() for k in m])
        fin = v[np.isfinite(v)]
        if fin.size and fin.max() / fin.min() > 20:  # log only for errors spanning decades
            ax.set_yscale("log")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title)
    return fig_to_png(fig)


def _rows_filter(rows: Sequence[Mapping[str, Any]], **eq: Any) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in eq.items())]


def errors_by_spacer(rows: Sequence[Mapping[str, Any]], metric: str = "recon_um",
                     title: str | None = None) -> bytes:
    """H Figs. 8-9: an error against the spacer, one line per method, one panel per lens.

    Parameters
    ----------
    rows : sequence of dicts
        Study rows with at least ``lens_mm``, ``spacer_mm``, ``method`` and
        the ``metric`` key (failed cells have NaN/None there and are left out).
    metric : str
        ``"recon_um"`` or ``"repro_px"`` (any numeric key of the rows).
    """
    ok = [r for r in rows if r.get(metric) is not None and np.isfinite(float(r.get(metric)))]
    lenses = sorted({float(r["lens_mm"]) for r in rows if r.get("lens_mm") is not None})
    if not lenses:
        lenses = [float("nan")]
    fig, axes = plt.subplots(1, len(lenses), figsize=(4.2 * len(lenses), 3.8), squeeze=False,
                             constrained_layout=True)
    methods = list(dict.fromkeys(str(r["method"]) for r in rows))
    for ax, lens in zip(axes[0], lenses):
        for i, meth in enumerate(methods):
            sel = [r for r in ok if float(r.get("lens_mm", float("nan"))) == lens and str(r["method"]) == meth]
            if not sel:
                continue
            sp = np.array([float(r["spacer_mm"]) for r in sel])
            val = np.array([float(r[metric]) for r in sel])
            order = np.argsort(sp)
            # several seeds / lens models per spacer: the mean
            us = np.unique(sp[order])
            mv = np.array([val[sp == s].mean() for s in us])
            ax.plot(us, mv, "o-", ms=4, color=_colour(meth, i), label=meth.upper())
        ax.set_xlabel("spacer (mm)")
        ax.set_ylabel(metric.replace("_um", " (um)").replace("_px", " (px)"))
        ax.set_title(f"{lens:g} mm lens" if math.isfinite(lens) else "")
        if any(float(r[metric]) > 0 for r in ok):
            ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(title or f"H Figs. 8-9: {metric} per method and spacer")
    return fig_to_png(fig)


def errors_by_lens_model(rows: Sequence[Mapping[str, Any]], method: str | None = None,
                         title: str | None = None) -> bytes:
    """H Fig. 10: reprojection and reconstruction error against the lens model, one line per spacer.

    Parameters
    ----------
    rows : sequence of dicts
        Study rows with ``lens_model``, ``spacer_mm``, ``repro_px``, ``recon_um``
        (and ``method`` when ``method`` is given to select one).
    """
    sel = [r for r in rows if method is None or str(r.get("method")) == method]
    models = list(dict.fromkeys(str(r["lens_model"]) for r in sel))
    spacers = sorted({float(r["spacer_mm"]) for r in sel})
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.0, 3.8), constrained_layout=True)
    x = np.arange(len(models))
    for i, sp in enumerate(spacers):
        for ax, key in ((a1, "repro_px"), (a2, "recon_um")):
            ys = []
            for lm in models:
                vals = [float(r[key]) for r in sel if float(r["spacer_mm"]) == sp and str(r["lens_model"]) == lm
                        and r.get(key) is not None and np.isfinite(float(r[key]))]
                ys.append(np.mean(vals) if vals else np.nan)
            ax.plot(x, ys, "o-", ms=4, color=f"C{i % 10}", label=f"spacer {sp:g} mm")
    for ax, lab in ((a1, "reprojection error (px)"), (a2, "reconstruction error (um)")):
        ax.set_xticks(x, models)
        ax.set_xlabel("lens model")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    a1.legend(fontsize=7)
    fig.suptitle(title or f"H Fig. 10: errors per lens model{f' ({method.upper()})' if method else ''}")
    return fig_to_png(fig)


def esw_curve(position_um: Any, esw_px: Any, threshold_px: float, dof_range_um: Sequence[float] | None = None,
              title: str = "Q Fig. 5: edge spread width") -> bytes:
    """Q Fig. 5: ESW against the camera position, ``*`` inside the DOF, ``o`` outside, with the DOF band.

    Parameters
    ----------
    position_um : (N,) array
        Focus stage (camera) positions, micrometres.
    esw_px : (N,) array
        Edge spread width at each position, pixels.
    threshold_px : float
        Maximum acceptable ESW (Q: 11.6 px).
    dof_range_um : (lo, hi), optional
        The calibrated depth-of-field interval, drawn as a band.
    """
    x = _arr(position_um, None, "position_um")
    y = _arr(esw_px, None, "esw_px")
    if x.size != y.size:
        raise InputError(f"esw_curve: {x.size} positions but {y.size} ESW values")
    fig, ax = plt.subplots(figsize=(5.4, 3.6))
    inside = y <= threshold_px
    if dof_range_um is not None and all(v is not None and np.isfinite(v) for v in dof_range_um):
        lo, hi = float(dof_range_um[0]), float(dof_range_um[1])
        ax.axvspan(lo, hi, color="C2", alpha=0.15, label=f"DOF {hi - lo:.4g} um")
    ax.plot(x, y, "-", color="0.6", lw=0.8)
    ax.plot(x[inside], y[inside], "*", ms=8, color="C2", label="ESW <= threshold")
    ax.plot(x[~inside], y[~inside], "o", ms=5, mfc="none", color="C3", label="ESW > threshold")
    ax.axhline(threshold_px, ls="--", color="k", lw=0.8, label=f"threshold {threshold_px:.3g} px")
    return _finish(fig, ax, "camera position (um)", "ESW (px)", title)


def offset_vs_stage(dl_um: Any, dp_px: Any, slope_px_per_um: Sequence[float] | None = None,
                    title: str = "Q Fig. 6: image offset vs. camera translation") -> bytes:
    """Q Fig. 6: the ball centre's image offset (du, dv) against the focus stage translation.

    Parameters
    ----------
    dl_um : (N,) array
        Stage translations from the first position, micrometres.
    dp_px : (N, 2) array
        Image offsets of the ball centre from the first position, pixels.
    slope_px_per_um : (2,), optional
        The fitted image offset matrix, drawn as lines through the origin.
    """
    x = _arr(dl_um, None, "dl_um")
    p = _arr(dp_px, 2, "dp_px")
    if p.shape[0] != x.size:
        raise InputError(f"offset_vs_stage: {x.size} positions but {p.shape[0]} offsets")
    fig, ax = plt.subplots(figsize=(5.4, 3.6))
    for j, (lab, c) in enumerate((("du", "C0"), ("dv", "C1"))):
        ax.plot(x, p[:, j], "o", color=c, label=f"{lab} measured")
        if slope_px_per_um is not None:
            s = float(slope_px_per_um[j])
            xx = np.array([min(0.0, x.min(initial=0.0)), max(0.0, x.max(initial=0.0))])
            ax.plot(xx, s * xx, "-", color=c, lw=1, label=f"{lab} fit {s:.4g} px/um")
    return _finish(fig, ax, "camera translation (um)", "image offset (px)", title)


def _finish(fig, ax, xlabel: str, ylabel: str, title: str) -> bytes:
    """Labels, title, grid and legend of a one-axes figure, as PNG bytes."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig_to_png(fig)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def measured_vs_true(true_um: Any, measured_um: Any, baseline_measured_um: Any = None,
                     title: str = "Q Table I: measured vs true vectors") -> bytes:
    """Q Table I: measured against true vector lengths, and the errors ``e_l`` and ``e_psi`` per vector.

    The ball-calibrated measurement is in camera 1's frame and the true moves
    in the manipulator's, so only frame-free figures are compared (as Q
    does): lengths, ``e_l = |dP_measured| - |dP_true|`` and the change of
    the angle between consecutive vectors, ``e_psi``.

    Parameters
    ----------
    true_um, measured_um : (N, 3) arrays
    baseline_measured_um : (N, 3) array, optional
        The active-motion baseline's measurement (drawn beside).
    """
    t = _arr(true_um, 3, "true_um")
    m = _arr(measured_um, 3, "measured_um")
    if t.shape != m.shape:
        raise InputError(f"measured_vs_true: true {t.shape} and measured {m.shape} differ")
    sets = [("two-ball", m, "C0")]
    if baseline_measured_um is not None:
        b = _arr(baseline_measured_um, 3, "baseline_measured_um")
        if b.shape != t.shape:
            raise InputError(f"measured_vs_true: true {t.shape} and baseline {b.shape} differ")
        sets.append(("active motion", b, "C1"))
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(12.5, 3.9), constrained_layout=True)
    lt = np.linalg.norm(t, axis=1)
    lim = float(np.nanmax(lt, initial=1.0)) * 1.1
    a1.plot([0, lim], [0, lim], "k-", lw=0.7)
    idx = np.arange(1, len(t) + 1)
    width = 0.8 / len(sets)
    for k, (lab, v, c) in enumerate(sets):
        lv = np.linalg.norm(v, axis=1)
        a1.plot(lt, lv, "o", ms=5, color=c, label=lab)
        a2.bar(idx + (k - (len(sets) - 1) / 2) * width, lv - lt, width=width, color=c, label=lab)
        if len(t) > 1:
            e_psi = _angle_deg(v[1:], v[:-1]) - _angle_deg(t[1:], t[:-1])
            a3.bar(idx[1:] + (k - (len(sets) - 1) / 2) * width, e_psi, width=width, color=c, label=lab)
    a1.set_xlim(0, lim)
    a1.set_ylim(0, lim)
    a1.set_aspect("equal")
    a1.set_xlabel("true length (um)")
    a1.set_ylabel("measured length (um)")
    a1.legend(fontsize=7)
    for ax, lab in ((a2, "length error e_l (um)"), (a3, "angle error e_psi (deg)")):
        ax.axhline(0, color="k", lw=0.7)
        ax.set_xticks(idx)
        ax.set_xlabel("vector i")
        ax.set_ylabel(lab)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    for ax in (a1, a2, a3):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    return fig_to_png(fig)


def budget_bars(sources: Sequence[str], shares: Mapping[str, Mapping[str, float]],
                title: str = "error budget: share of each source") -> bytes:
    """Share (%) of each error source in each budgeted figure, grouped bars (one group per source)."""
    src = list(sources)
    figs = list(shares)
    if not src or not figs:
        raise InputError("budget_bars: need at least one source and one figure")
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(src) + 2), 3.8), constrained_layout=True)
    x = np.arange(len(src))
    wbar = 0.8 / len(figs)
    for i, f in enumerate(figs):
        v = [100.0 * float(shares[f].get(s, 0.0)) for s in src]
        ax.bar(x + (i - (len(figs) - 1) / 2) * wbar, v, wbar, label=f, color=_colour(f, i))
    ax.set_xticks(x, src, rotation=20, ha="right")
    ax.set_ylim(0, 100)
    return _finish(fig, ax, "error source", "share of the variance (%)", title)
