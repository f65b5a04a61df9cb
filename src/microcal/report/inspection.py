"""The inspection page: one self-contained HTML file with the height map, the
deposits table with its flags, the volume-error histogram and a zoom of every
flagged deposit."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from microcal.inspect import FLAG_MEANINGS, FLAGS
from microcal.report import plots
from microcal.report.html import _e, _img, _table

__all__ = ["inspection_html", "height_png"]


def _colour(h_um: np.ndarray, vmax: float) -> np.ndarray:
    import matplotlib

    cm = matplotlib.colormaps["viridis"]
    x = np.clip(np.nan_to_num(h_um, nan=0.0) / max(vmax, 1e-6), 0, 1)
    rgb = (cm(x)[..., :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(h_um)] = 0
    return rgb


def height_png(h_um: np.ndarray, vmax: float | None = None) -> bytes:
    """A colour PNG (viridis, 0 .. ``vmax`` um, NaN black) of a height map."""
    import cv2

    v = float(np.nanpercentile(h_um, 99.9)) if vmax is None else float(vmax)
    rgb = _colour(h_um, v)
    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    return buf.tobytes()


def _fig_map(h_um, grid, results, program) -> bytes:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    x0, y0 = grid.origin_mm
    ext = (x0, x0 + grid.shape[1] * grid.cell_mm, y0 + grid.shape[0] * grid.cell_mm, y0)
    im = ax.imshow(np.nan_to_num(h_um, nan=0.0), extent=ext, cmap="viridis",
                   vmin=0, vmax=float(np.nanpercentile(h_um, 99.9)))
    fig.colorbar(im, ax=ax, label="height above the board (um)")
    for r in results:
        if r.flags:
            x, y = program.to_stage([r.x_mm, r.y_mm])
            ax.plot(x, y, "r+", ms=8)
            ax.annotate(f"{r.id}", (x, y), color="r", fontsize=7)
    ax.set_xlabel("x (mm, stage)")
    ax.set_ylabel("y (mm, stage)")
    ax.set_title("fused height map (red: flagged deposits)")
    return plots.fig_to_png(fig)


def _fig_hist(results) -> bytes:
    import matplotlib.pyplot as plt

    v = np.array([r.volume_pct for r in results if np.isfinite(r.volume_pct)])
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.hist(v - 100.0, bins=40, color="#1b9e77")
    ax.set_xlabel("volume error against the program (%)")
    ax.set_ylabel("deposits")
    return plots.fig_to_png(fig)


def _fig_zooms(h_um, grid, results, program, limit: int = 48) -> bytes | None:
    import matplotlib.pyplot as plt

    fl = [r for r in results if r.flags and "not-seen" not in r.flags][:limit]
    if not fl:
        return None
    n = len(fl)
    cols = min(6, n)
    rows = (n + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.3 * rows), squeeze=False)
    vmax = float(np.nanpercentile(h_um, 99.9))
    for ax in axs.ravel():
        ax.axis("off")
    for ax, r in zip(axs.ravel(), fl):
        c = program.to_stage([r.x_mm, r.y_mm])
        half = 0.5 * r.diameter_nominal_um * 1e-3 + 0.3
        j0, i0 = np.floor(grid.to_cell(c - half)[0]).astype(int)
        j1, i1 = np.ceil(grid.to_cell(c + half)[0]).astype(int)
        sub = h_um[max(i0, 0):i1, max(j0, 0):j1]
        ax.imshow(np.nan_to_num(sub, nan=0.0), cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(f"{r.id}: {', '.join(r.flags)}", fontsize=7)
    return plots.fig_to_png(fig)


def inspection_html(h_um: np.ndarray, grid, results: Sequence, program, meta: dict) -> str:
    """The whole page as a string (figures embedded as PNG)."""
    head = ["id", "x mm", "y mm", "volume nl", "volume %", "u volume %", "max height um", "mean height um",
            "area mm2", "offset um", "confidence", "flags"]
    rows, classes = [], []
    for r in results:
        rows.append([str(r.id), r.x_mm, r.y_mm, r.volume_nl, r.volume_pct, r.volume_u_pct, r.height_max_um,
                     r.height_mean_um, r.area_mm2, r.offset_um, r.confidence, ", ".join(r.flags) or "-"])
        classes.append("bad" if r.flags else "")
    zoom = _fig_zooms(h_um, grid, results, program)
    # what each flag on this board means
    seen = {f for r in results for f in r.flags}
    legend = "".join(f"<li><b>{_e(f)}</b>: {_e(FLAG_MEANINGS[f])}</li>" for f in FLAGS if f in seen)
    css = ("body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;"
           "font-size:12px}td,th{padding:2px 6px;border-bottom:1px solid #ddd;text-align:right}"
           ".l{text-align:left}tr.bad td{background:#fde0dd}figure{margin:1em 0}img{max-width:100%}")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>microcal inspection</title>"
             f"<style>{css}</style></head><body><h1>Solder-paste inspection</h1>",
             "<p>" + _e("; ".join(f"{k}: {v}" for k, v in meta.items())) + "</p>",
             _img(_fig_map(h_um, grid, results, program), "fused height map"),
             _img(_fig_hist(results), "volume error against the program"),
             "<h2>Flagged deposits</h2>", f"<ul>{legend}</ul>" if legend else "",
             _img(zoom, "zoom of every flagged deposit (same colour scale)") if zoom else "<p>none</p>",
             "<h2>Deposits</h2>", _table(head, rows, classes), "</body></html>"]
    return "".join(parts)
