"""Repeatability of an inspection: the same board inspected several times
(re-imaged, re-clamped), each deposit's spread over the runs, pooled over
the board, against the standard uncertainty each run stated for it.

What it is for: accuracy needs a truth a user rarely has, but anyone can
inspect one board several times.  The spread over the runs is the
inspection's repeatability (ISO 5725's r, the "gauge" part of an SPI
machine's gauge R&R), and it checks the stated uncertainties from the
inside: the part of a deposit's u that changes from run to run (its fit's
image noise and the pooled board plane; not the calibration's share, which
every run with the same camera shares) should match the spread.  The
ratio ``sqrt(mean(s^2 / u^2))`` over the deposits is 1 for an honest u.

The per-deposit figures (``n`` runs, ``ddof = 1``): mean and standard
deviation of the volume (% of the programmed volume), the maximum height
(um), the centroid's x and y (um, board frame; ``sd_centroid_um`` their
root sum of squares); the pooled figures are the root mean square of the
deposits' standard deviations (equal degrees of freedom).  The centroids'
spread is also split into the whole board's shift from run to run (the
standard deviation over the runs of the deposits' mean displacement,
``sd_board_shift_um``: the placement, pose 0's stage error) and what is
left of each deposit's (``sd_centroid_local_um``).  The volume's
precision-to-tolerance ratio is ``6 s / (excess - insufficient)``
(percentage points of the volume window; gauge studies call <= 0.1 good,
<= 0.3 marginal).  A deposit counts where every run measured it
(``not-seen`` and ``missing`` runs leave it out, counted); it is pooled
where every run measured it by the same method and none read it
``bridged`` (a bridged pair keeps the dense map's figures, without an
uncertainty: listed with ``"pooled": false``, not mixed into the cap
fits' spread); a deposit whose flags differ between runs is listed.
"""

from __future__ import annotations

import numpy as np

from microcal.errors import InputError

__all__ = ["repeatability", "placement_spread", "FIGURES"]

#: The per-run keys read from each deposit (deposits.json rows).
FIGURES = ("volume_pct", "height_max_um", "centroid_x_mm", "centroid_y_mm")


#: The stated uncertainties and their calibration's shares: volume, height, centre.
U_KEYS = (("volume_u_pct", "volume_u_cal_pct"), ("height_u_um", "height_u_cal_um"),
          ("offset_u_um", "offset_u_cal_um"))


def _random_u(row: dict, key: str = "volume_u_pct", cal_key: str = "volume_u_cal_pct") -> float:
    """The part of a deposit's stated u (``key``) that changes between
    runs: the whole u less the calibration's share (``cal_key``)."""
    u = row.get(key)
    c = row.get(cal_key)
    u = float("nan") if u is None else float(u)
    c = 0.0 if c is None or not np.isfinite(float(c)) else float(c)
    return float(np.sqrt(max(u * u - c * c, 0.0))) if np.isfinite(u) else float("nan")


def repeatability(runs: list, names=None, window_pct=(50.0, 150.0)) -> dict:
    """The repeatability of ``runs`` (each a list of deposit rows, dicts
    with ``id``, ``volume_nominal_nl``, ``flags`` and :data:`FIGURES`, as
    deposits.json lists them) of one program (module docstring).
    ``names``: the runs' names for messages; ``window_pct``: the volume
    window of the P/T ratio.

    Returns ``{"runs", "deposits": [...per deposit...], "pooled": {...},
    "by_volume_nl": {nominal: pooled}, "flag_changes": [ids], "left_out": n}``.
    """
    names = [f"run {k + 1}" for k in range(len(runs))] if names is None else list(names)
    if len(runs) < 2:
        raise InputError(f"repeatability: expected two or more inspections of one board, got {len(runs)}")
    ids = [[int(r["id"]) for r in run] for run in runs]
    for k in range(1, len(runs)):
        if ids[k] != ids[0]:
            raise InputError(f"{names[k]}: its deposits (ids {ids[k][:5]}...) are not those of {names[0]} "
                             f"(ids {ids[0][:5]}...): the inspections are not of one program")
    lo, hi = (float(v) for v in window_pct)
    rows, left_out, changes = [], 0, []
    for j, i in enumerate(ids[0]):
        per = [run[j] for run in runs]
        if len({tuple(r["flags"]) for r in per}) > 1:
            changes.append(i)
        if any("not-seen" in r["flags"] or "missing" in r["flags"] for r in per):
            left_out += 1
            continue
        v = np.array([[float(r[k]) if r.get(k) is not None else np.nan for k in FIGURES] for r in per])
        if not np.all(np.isfinite(v)):
            left_out += 1
            continue
        sd = v.std(axis=0, ddof=1)
        same = len({r.get("method") for r in per}) == 1 and not any("bridged" in r["flags"] for r in per)
        u = np.array([[_random_u(r, *k) for k in U_KEYS] for r in per])
        u = np.sqrt(np.mean(u * u, axis=0))
        rows.append({"id": i, "volume_nominal_nl": float(per[0]["volume_nominal_nl"]), "n": len(per),
                     "pooled": same, "method": per[0].get("method"), "_xy": v[:, 2:4],
                     "mean_volume_pct": float(v[:, 0].mean()), "sd_volume_pct": float(sd[0]),
                     "sd_height_um": float(sd[1]),
                     "sd_centroid_um": float(1000.0 * np.hypot(sd[2], sd[3])),
                     "u_volume_random_pct": float(u[0]), "u_height_random_um": float(u[1]),
                     "u_centroid_random_um": float(u[2]),
                     "flags": [list(r["flags"]) for r in per]})
    if not any(r["pooled"] for r in rows):
        raise InputError("repeatability: no deposit was measured in every run by one method and unbridged")

    def pooled(sel):
        s = np.array([[r["sd_volume_pct"], r["sd_height_um"], r["sd_centroid_um"]] for r in sel])
        p = np.sqrt(np.mean(s * s, axis=0))
        def ratio(sd_key, u_key):
            z = np.array([r[sd_key] / r[u_key] for r in sel if np.isfinite(r[u_key]) and r[u_key] > 0])
            return float(np.sqrt(np.mean(z * z))) if z.size else float("nan")

        return {"deposits": len(sel), "sd_volume_pct": float(p[0]), "sd_height_um": float(p[1]),
                "sd_centroid_um": float(p[2]), "p_to_t_volume": float(6.0 * p[0] / (hi - lo)),
                "sd_over_u_volume": ratio("sd_volume_pct", "u_volume_random_pct"),
                "sd_over_u_height": ratio("sd_height_um", "u_height_random_um"),
                "sd_over_u_centroid": ratio("sd_centroid_um", "u_centroid_random_um"),
                "u_volume_random_pct": float(np.sqrt(np.nanmean([r["u_volume_random_pct"] ** 2 for r in sel])))}

    sel = [r for r in rows if r["pooled"]]
    by = {}
    for nl in sorted({r["volume_nominal_nl"] for r in sel}):
        by[f"{nl:g}"] = pooled([r for r in sel if r["volume_nominal_nl"] == nl])
    out = pooled(sel)
    out["median_sd_volume_pct"] = float(np.median([r["sd_volume_pct"] for r in sel]))
    out["not_pooled"] = len(rows) - len(sel)
    # the centroids' spread: the whole board's shift per run, and the rest
    xy = [r.pop("_xy") for r in rows]
    d = np.stack([a for a, r in zip(xy, rows) if r["pooled"]])          # (deposits, runs, 2)
    d = d - d.mean(axis=1, keepdims=True)
    shift = d.mean(axis=0)                                # (runs, 2)
    n_runs = d.shape[1]
    out["sd_board_shift_um"] = float(1000.0 * np.sqrt(np.sum(shift ** 2) / (n_runs - 1)))
    local = d - shift[None]
    # ((deposits - 1) (runs - 1) degrees of freedom per axis, the shifts taken out)
    out["sd_centroid_local_um"] = float(1000.0 * np.sqrt(np.sum(local ** 2) / ((len(sel) - 1) * (n_runs - 1)))) \
        if len(sel) > 1 else float("nan")
    return {"runs": names, "deposits": rows, "pooled": out, "by_volume_nl": by,
            "flag_changes": changes, "left_out": left_out, "window_pct": [lo, hi]}


def placement_spread(placements: list) -> dict | None:
    """The board's placement on its fiducials over the runs (each run's
    deposits.json ``"placement"``): the standard deviations (``ddof = 1``)
    of the origin's x and y (um), the rotation (degrees) and the scale
    (ppm), and the scale's against the u the runs stated (RMS).  A board
    re-clamped between the runs moves its origin and rotation for real, so
    those spreads are the clamp's; its scale is the board's own, so the
    scale's spread is the measurement's whether it was re-clamped or
    re-imaged.  None unless every run has a placement."""
    if not placements or any(not isinstance(p, dict) for p in placements):
        return None
    o = np.array([p["origin_stage_xy_mm"] for p in placements], float)
    rot = np.array([p["rotation_deg"] for p in placements], float)
    ppm = np.array([p.get("scale_ppm", 0.0) for p in placements], float)
    out = {"runs": len(placements), "sd_origin_um": [float(v) for v in 1000.0 * o.std(axis=0, ddof=1)],
           "sd_rotation_deg": float(rot.std(ddof=1)), "sd_scale_ppm": float(ppm.std(ddof=1)),
           "scale_fitted": all(bool(p.get("scale_fitted")) for p in placements)}
    u = [p.get("scale_u_ppm") for p in placements]
    if out["scale_fitted"] and all(v is not None and v > 0 for v in u):
        out["u_scale_ppm"] = float(np.sqrt(np.mean(np.square(u))))
        out["sd_over_u_scale"] = out["sd_scale_ppm"] / out["u_scale_ppm"]
    return out
