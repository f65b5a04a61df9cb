"""The self-contained HTML report: one file, images as base64 data URIs, no network.

The report is drawn from one *results* dict (what ``microcal demo`` and
``microcal study`` write as ``results.json``); every section is optional and
appears only when its key is present:

``{"microcal_results": 1, "title", "created_utc",``
`` "steps": [{"name", "status": "ran"|"skipped"|"failed", "time_s", "detail"}],``
`` "perspective": {"preset", "dataset", "image_size", "detection": {...},``
``                 "precorrection": [{"path", "angle_error_deg": [...], "uv": [[u, v]], "uv_corrected": [[u, v]]}],``
``                 "methods": [{"method", "lens", "camera": <camera model JSON>, "errors": <evaluate JSON>,``
``                              "time_s", "error": null | "message"}]},``
`` "telecentric": <run_telecentric output> (+ "dataset"),``
`` "study": {"rows": [{"preset", "lens_mm", "spacer_mm", "method", "lens_model", "seed", "repro_px",``
``                     "recon_um", "recon_xy_um", "recon_z_um", "status", "error", "time_s"}], "csv", "wall_s"}}``

Nothing is fetched: CSS is inline, there is no script, every figure is a PNG
from :mod:`microcal.report.plots` embedded as a data URI.
"""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from microcal import __version__
from microcal.camera.distortion import Distortion
from microcal.camera.triangulate import normalise_pixels, pixels_from_normalised
from microcal.errors import InputError
from microcal.io import atomic_write, read_json

from microcal.report import plots

__all__ = ["build_report", "write_report", "load_results", "render_section", "camera_parameters", "distortion_grid",
           "residual_sets", "h_table2_rows", "q_table1_rows"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#1d2530;background:#f6f7f9}
header{background:#22313f;color:#fff;padding:18px 32px}
header h1{margin:0;font-size:26px} header p{margin:4px 0 0;color:#c9d3dd}
nav{background:#fff;border-bottom:1px solid #dde2e7;padding:8px 32px;font-size:14px}
nav a{margin-right:18px;color:#22558c;text-decoration:none}
main{padding:8px 32px 40px;max-width:1280px}
section{background:#fff;border:1px solid #dde2e7;border-radius:6px;margin:18px 0;padding:6px 22px 18px}
h2{border-bottom:2px solid #22558c;padding-bottom:4px} h3{margin-top:26px;color:#22313f}
table{border-collapse:collapse;margin:10px 0;font-size:13px}
th,td{border:1px solid #d4d9de;padding:4px 9px;text-align:right}
th{background:#eef2f6} td.l,th.l{text-align:left}
tr.best td{background:#e7f6ee;font-weight:600}
tr.failed td{background:#fdecec;color:#8a1c1c}
.ran{color:#137333;font-weight:600}.skipped{color:#9a6700;font-weight:600}.failed{color:#b3261e;font-weight:600}
figure{display:inline-block;margin:8px 14px 8px 0;vertical-align:top}
figure img{max-width:100%;border:1px solid #e1e5ea}
figcaption{font-size:12px;color:#4a5663;max-width:640px}
.note{font-size:13px;color:#4a5663}
code{background:#eef2f6;padding:1px 4px;border-radius:3px}
"""


# ----------------------------------------------------------------------------- helpers
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return _e(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    if not math.isfinite(f):
        return "nan"
    if f != 0 and (abs(f) >= 1e5 or abs(f) < 1e-3):
        return f"{f:.{digits}e}"
    return f"{f:.{digits}g}"


def _img(png: bytes, caption: str = "", alt: str = "") -> str:
    if not png.startswith(plots.PNG_MAGIC):
        raise InputError("report: a figure is not a PNG image")
    data = base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{_e(caption)}</figcaption>" if caption else ""
    return f'<figure><img alt="{_e(alt or caption)}" src="data:image/png;base64,{data}">{cap}</figure>'


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], classes: Sequence[str] | None = None,
           left: int = 1) -> str:
    out = ["<table><thead><tr>"]
    out += [f'<th class="l">{_e(h)}</th>' if i < left else f"<th>{_e(h)}</th>" for i, h in enumerate(header)]
    out.append("</tr></thead><tbody>")
    for k, row in enumerate(rows):
        cls = f' class="{classes[k]}"' if classes and classes[k] else ""
        out.append(f"<tr{cls}>")
        for i, v in enumerate(row):
            cell = _e(v) if isinstance(v, str) else _num(v)
            out.append(f'<td class="l">{cell}</td>' if i < left else f"<td>{cell}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _safe_fig(fn, *args, caption: str = "", **kw) -> str:
    """Draw one figure; a figure that cannot be drawn becomes a note, not a broken report."""
    try:
        return _img(fn(*args, **kw), caption)
    except Exception as exc:  # noqa: BLE001 - a bad figure must not lose the whole report
        return f'<p class="note">figure "{_e(caption)}" not drawn: {_e(type(exc).__name__)}: {_e(exc)}</p>'


def _get(d: Mapping | None, *keys: str, default: Any = None) -> Any:
    """The first of ``keys`` present in ``d``."""
    if not isinstance(d, Mapping):
        return default
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    return default


def _scalar(v: Any) -> float | None:
    """A number from a scalar or from ``{"mean": ...}`` / ``{"rms": ...}``."""
    if isinstance(v, Mapping):
        v = _get(v, "mean", "rms", "value")
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f


# ----------------------------------------------------------------------------- extraction
def camera_parameters(camera: Mapping) -> list[tuple[str, float, float | None, str]]:
    """(name, value, std, unit) rows of a pinhole camera model JSON.

    ``std`` is read from ``camera["std"]`` when it is a mapping with the same
    names (``c_x``/``cx``, ``k1`` ...) or a list in the order of the rows.
    """
    K = np.asarray(camera.get("K", np.eye(3)), float)
    dist = camera.get("distortion") or {}
    rows: list[list] = [["c_x", K[0, 0], "px"], ["c_y", K[1, 1], "px"], ["h_x", K[0, 2], "px"],
                        ["h_y", K[1, 2], "px"], ["s", K[0, 1], "px"]]
    for i, k in enumerate(dist.get("k", []) or []):
        rows.append([f"k{i + 1}", float(k), ""])
    t = dist.get("t", []) or []
    if any(float(v) != 0.0 for v in t) or "t1" in (camera.get("std") or {}):
        for i, v in enumerate(t):
            rows.append([f"t{i + 1}", float(v), ""])
    std = camera.get("std")
    if camera.get("version", 1) >= 2:  # fx, fy, cx, cy: the ecosystem's names (docs/conventions.md)
        aliases = {"c_x": ("c_x", "fx"), "c_y": ("c_y", "fy"), "h_x": ("h_x", "cx", "u0"),
                   "h_y": ("h_y", "cy", "v0"), "s": ("s", "skew")}
    else:
        aliases = {"c_x": ("c_x", "cx", "fx"), "c_y": ("c_y", "cy", "fy"), "h_x": ("h_x", "hx", "u0"),
                   "h_y": ("h_y", "hy", "v0"), "s": ("s", "skew")}
    out = []
    for i, (name, val, unit) in enumerate(rows):
        sd = None
        if isinstance(std, Mapping):
            src = std.get("intrinsics") if isinstance(std.get("intrinsics"), Mapping) else std
            for a in aliases.get(name, (name,)):
                if a in src:
                    sd = _scalar(src[a])
                    break
                if isinstance(std.get("distortion"), Mapping) and a in std["distortion"]:
                    sd = _scalar(std["distortion"][a])
                    break
        elif isinstance(std, (list, tuple)) and i < len(std):
            sd = _scalar(std[i])
        out.append((name, float(val), sd, unit))
    return out


def distortion_grid(camera: Mapping, n: int = 25) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Ideal pixel grid (n*n, 2) and its distortion displacement (observed - ideal), px."""
    size = tuple(int(v) for v in camera.get("image_size", (2048, 2048)))
    K = np.asarray(camera["K"], float)
    dist = Distortion.from_dict(camera["distortion"])
    u = np.linspace(0, size[0] - 1, n)
    v = np.linspace(0, size[1] - 1, n)
    U, V = np.meshgrid(u, v)
    uv = np.stack([U.ravel(), V.ravel()], axis=1)
    xd = dist.distort(normalise_pixels(uv, K), on_fail="nan")
    return uv, pixels_from_normalised(xd, K) - uv, size


def residual_sets(camera: Mapping) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """[(label, uv (N,2), residual (N,2))] from a camera model's ``residuals`` entry.

    Accepts a list of per-image dicts with ``uv``/``uv_px``/``observed`` and
    ``residual_px``/``residuals_px``/``residual``/``duv_px`` (or ``projected``
    to subtract), or a dict keyed by image path.
    """
    res = camera.get("residuals")
    items: list[tuple[str, Mapping]] = []
    if isinstance(res, Mapping):
        if "images" in res and isinstance(res["images"], list):
            res = res["images"]
        else:
            items = [(str(k), v) for k, v in res.items() if isinstance(v, Mapping)]
    if isinstance(res, list):
        for i, r in enumerate(res):
            if isinstance(r, Mapping):
                items.append((str(r.get("path", f"image {i}")), r))
    out = []
    for label, r in items:
        uv = _get(r, "uv_px", "uv", "observed_px", "observed")
        d = _get(r, "residual_px", "residuals_px", "residual", "duv_px", "du_dv_px")
        if d is None and uv is not None and _get(r, "projected_px", "projected") is not None:
            d = np.asarray(uv, float) - np.asarray(_get(r, "projected_px", "projected"), float)
        if uv is None or d is None:
            continue
        uv = np.asarray(uv, float).reshape(-1, 2)
        d = np.asarray(d, float).reshape(-1, 2)
        if len(uv) == len(d) and len(uv):
            out.append((Path(label).name, uv, d))
    return out


def _errors_of(m: Mapping) -> dict:
    e = m.get("errors") or {}
    rec = e.get("recon_error_um") or {}
    rep = e.get("repro_error_px") or {}
    cam = m.get("camera") or {}
    repro_cal = _scalar(cam.get("repro_error_px"))
    return {"recon_mean_um": _scalar(rec.get("mean")) if isinstance(rec, Mapping) else _scalar(rec),
            "recon_rms_um": _scalar(rec.get("rms")) if isinstance(rec, Mapping) else None,
            "recon_xy_um": _scalar(rec.get("xy")) if isinstance(rec, Mapping) else None,
            "recon_z_um": _scalar(rec.get("z")) if isinstance(rec, Mapping) else None,
            "repro_eval_px": _scalar(rep.get("mean")) if isinstance(rep, Mapping) else _scalar(rep),
            "repro_cal_px": repro_cal}


def h_table2_rows(methods: Sequence[Mapping]) -> list[dict]:
    """One row per calibrated method: method, lens model, repro (px), recon mean/rms/xy/z (um), time (s), error."""
    rows = []
    for m in methods:
        r = {"method": str(m.get("method", "?")), "lens": str(m.get("lens", "")), "time_s": m.get("time_s"),
             "error": m.get("error")}
        r.update(_errors_of(m))
        rows.append(r)
    return rows


def q_table1_rows(tele: Mapping) -> list[dict]:
    """Rows ``{"true_um", "measured_um", "e_l_um", "e_psi_deg"}`` of the telecentric measurement."""
    meas = _get(tele, "measure", "measurement", "vectors", default=None)
    vecs = meas.get("vectors") if isinstance(meas, Mapping) else meas
    if not isinstance(vecs, list):
        return []
    rows = []
    for v in vecs:
        if not isinstance(v, Mapping):
            continue
        rows.append({"true_um": v.get("true_um"), "measured_um": _get(v, "measured_um", "measured"),
                     "e_l_um": v.get("e_l_um"), "e_psi_deg": v.get("e_psi_deg"),
                     "baseline_e_l_um": v.get("baseline_e_l_um"), "baseline_e_psi_deg": v.get("baseline_e_psi_deg"),
                     "baseline_measured_um": v.get("baseline_measured_um")})
    return rows


# ----------------------------------------------------------------------------- sections
def _section_steps(steps: Sequence[Mapping]) -> str:
    rows, cls = [], []
    for s in steps:
        st = str(s.get("status", "ran"))
        rows.append([str(s.get("name", "")), st, s.get("time_s"), str(s.get("detail", "") or "")])
        cls.append("failed" if st == "failed" else "")
    tab = _table(["step", "status", "time (s)", "detail"], rows, cls, left=2)
    return f'<section id="steps"><h2>What was run</h2>{tab}</section>'


def _main_method(methods: Sequence[Mapping]) -> int:
    """Index of the method whose residuals are all drawn: MCCo if there, else the first."""
    for i, m in enumerate(methods):
        if str(m.get("method")).lower() == "mcco" and m.get("camera"):
            return i
    return 0


def _section_perspective(p: Mapping) -> str:
    out = ['<section id="perspective"><h2>Perspective system (normal case, ultra-close range)</h2>']
    info = []
    for key in ("preset", "dataset", "image_size", "n_calibration_images", "n_evaluation_images"):
        if key in p:
            info.append(f"<b>{_e(key)}</b>: <code>{_e(p[key])}</code>")
    if info:
        out.append('<p class="note">' + " &middot; ".join(info) + "</p>")
    det = p.get("detection")
    if isinstance(det, Mapping) and det.get("images"):
        rows = []
        for im in det["images"][:40]:
            n = im.get("n_markers", len(im.get("markers", []) or []))
            rows.append([Path(str(im.get("path", ""))).name, str(im.get("role") or ""), n, im.get("n_assigned"),
                         im.get("lattice_residual_px")])
        out.append("<h3>Detection and assignment</h3>" + _table(["image", "role", "markers detected", "assigned",
                                                                 "lattice check RMS (px)"], rows, left=2))
        bad = list(det.get("failed") or [])
        if bad:
            out.append(_table(["image", "error"], [[str(b.get("path")), str(b.get("error"))] for b in bad], left=2))
    methods = p.get("methods") or []
    rows = h_table2_rows(methods)
    if rows:
        finite = [r["recon_mean_um"] for r in rows if r["recon_mean_um"] is not None and math.isfinite(r["recon_mean_um"])]
        best = min(finite) if finite else None
        trows, cls = [], []
        for r in rows:
            trows.append([r["method"].upper(), r["lens"], r["repro_cal_px"], r["repro_eval_px"], r["recon_mean_um"],
                          r["recon_rms_um"], r["recon_xy_um"], r["recon_z_um"], r["time_s"], r["error"] or ""])
            cls.append("failed" if r["error"] else ("best" if best is not None and r["recon_mean_um"] == best else ""))
        out.append("<h3>Errors per method (like H Tables 2 and 3)</h3>")
        out.append('<p class="note">repro: mean reprojection error of the calibration (px) and of the independent '
                   "glass field (px); recon: 3D reconstruction error of the glass field (um), total mean, RMS, "
                   "lateral (x, y) and along z. Best reconstruction highlighted.</p>")
        out.append(_table(["method", "lens model", "repro cal (px)", "repro eval (px)", "recon mean (um)",
                           "recon RMS (um)", "recon xy (um)", "recon z (um)", "time (s)", "error"], trows, cls, left=2))
        ok = [r for r in rows if not r["error"]]
        if ok:
            out.append(_safe_fig(plots.method_bars, [r["method"] for r in ok],
                                 [r["repro_cal_px"] if r["repro_cal_px"] is not None else np.nan for r in ok],
                                 [r["recon_mean_um"] if r["recon_mean_um"] is not None else np.nan for r in ok],
                                 title=f"errors per method, preset {p.get('preset', '')}",
                                 caption="Reprojection (calibration) and reconstruction error per method."))
    # the camera models: every image's residuals for the first (best-known) method, one for the others
    for mi, m in enumerate(methods):
        cam = m.get("camera")
        if not isinstance(cam, Mapping) or "K" not in cam:
            continue
        name = str(m.get("method", "?")).upper()
        out.append(f"<h3>Camera model: {_e(name)} ({_e(m.get('lens', ''))})</h3>")
        params = camera_parameters(cam)
        out.append(_table(["parameter", "value", "std (1 sigma)", "unit"],
                          [[n, v, s, u] for n, v, s, u in params], left=1))
        poses = cam.get("poses") or []
        if poses:
            prow = []
            own = any(ps.get("K") is not None for ps in poses)
            for ps in poses[:12]:
                C = ps.get("C_world", ps.get("C", [None] * 3))
                row = [Path(str(ps.get("path", ""))).name, *(C if len(C) == 3 else [None] * 3), ps.get("rms_px")]
                if own and ps.get("K") is not None:
                    Kp = np.asarray(ps["K"], float)
                    kk = list((ps.get("distortion") or {}).get("k") or [])
                    row += [Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2], " ".join(_num(x) for x in kk)]
                prow.append(row)
            head = ["pose (image)", "C_x (mm)", "C_y (mm)", "C_z (mm)", "RMS (px)"]
            if own:
                head += ["c_x (px)", "c_y (px)", "h_x (px)", "h_y (px)", "k"]
                out.append('<p class="note">A single-image method: every image has its own intrinsics and '
                           "distortion (the table above shows the first image's).</p>")
            out.append(_table(head, prow))
        figs = []
        try:
            uv, d, size = distortion_grid(cam)
            figs.append(_safe_fig(plots.distortion_field, uv, d, size, title=f"{name}: distortion (observed - ideal)",
                                  caption=f"{name}: the lens distortion field."))
        except Exception as exc:  # noqa: BLE001
            figs.append(f'<p class="note">distortion field not drawn: {_e(exc)}</p>')
        for label, uv, d in residual_sets(cam)[:(9 if mi == _main_method(methods) else 1)]:
            figs.append(_safe_fig(plots.residual_quiver, uv, d, cam.get("image_size"), title=f"{name}: {label}",
                                  caption=f"{name}: residual vectors of {label}."))
        out.append("".join(figs))
    pre = p.get("precorrection") or []
    curves = {Path(str(c.get("path", f"image {i}"))).name: c.get("angle_error_deg") or []
              for i, c in enumerate(pre) if c.get("angle_error_deg")}
    if curves:
        out.append("<h3>Distortion pre-correction (H Eq. 15)</h3>")
        first = [(k, v) for k, v in curves.items()]
        rows = [[k, v[0], v[-1], len(v) - 1] for k, v in first[:20]]
        out.append(_table(["image", "angle error before (deg)", "after (deg)", "iterations"], rows))
        shown = min(8, len(curves))
        sample = "" if shown == len(curves) else f" (the first {shown} of {len(curves)} images; the table lists them)"
        out.append(_safe_fig(plots.angle_error_iterations, dict(list(curves.items())[:8]),
                             caption=f"H Fig. 6: the mean angle error falling per iteration{sample}."))
        for c in pre[:1]:
            if c.get("uv") is not None and c.get("uv_corrected") is not None:
                out.append(_safe_fig(plots.detected_vs_corrected, c["uv"], c["uv_corrected"], p.get("image_size"),
                                     caption=f"H Fig. 7: {Path(str(c.get('path', ''))).name}, detected (x) "
                                             "and pre-corrected (o) markers."))
    out.append("</section>")
    return "".join(out)


def _aperture_list(dof: Any) -> list[tuple[str, Mapping]]:
    if isinstance(dof, Mapping):
        if "apertures" in dof:
            dof = dof["apertures"]
        elif any(k in dof for k in ("esw_px", "esw")):
            return [("", dof)]
        else:
            return [(str(k), v) for k, v in dof.items() if isinstance(v, Mapping)]
    if isinstance(dof, list):
        return [(str(d.get("aperture", i + 1)), d) for i, d in enumerate(dof) if isinstance(d, Mapping)]
    return []


def _cameras_of(x: Any) -> list[tuple[str, Mapping]]:
    if isinstance(x, list):
        return [(str(v.get("camera_id", v.get("camera", i + 1))), v) for i, v in enumerate(x) if isinstance(v, Mapping)]
    if isinstance(x, Mapping):
        subs = [(str(k), v) for k, v in x.items() if isinstance(v, Mapping)]
        return subs if subs else [("", x)]
    return []


def _matrix_html(M: Any, title: str) -> str:
    try:
        A = np.atleast_2d(np.asarray(M, float))
    except (TypeError, ValueError):
        return ""
    return f"<p><b>{_e(title)}</b></p>" + _table([""] * A.shape[1], [list(r) for r in A], left=0).replace(
        "<thead><tr>" + "<th></th>" * A.shape[1] + "</tr></thead>", "")


def _section_telecentric(t: Mapping) -> str:
    out = ['<section id="telecentric"><h2>Telecentric micro-vision system</h2>']
    if "dataset" in t:
        out.append(f'<p class="note"><b>dataset</b>: <code>{_e(t["dataset"])}</code></p>')
    out += _tele_dof(t)
    out += _tele_intrinsics(t)
    out += _tele_offsets(t)
    out += _tele_rotation(t)
    out += _tele_jacobians(t)
    out += _tele_vectors(t)
    out += _tele_truth(t, q_table1_rows(t))
    out += _tele_budget(t)
    out.append("</section>")
    return "".join(out)


def _tele_dof(t: Mapping) -> list[str]:
    """Depth of field from the ESW per aperture (Q Sec. III.A), with the Q Fig. 5 curves."""
    out: list[str] = []
    aps = _aperture_list(_get(t, "dof", "DOF"))
    if aps:
        out.append("<h3>Depth of field from the edge spread width (Q Sec. III.A)</h3>")
        rows, figs = [], []
        for name, d in aps:
            pos = _get(d, "position_um", "positions_um", "focus_um")
            esw = _get(d, "esw_px", "esw")
            thr = _scalar(_get(d, "threshold_px", "esw_threshold_px", default=float("nan")))
            rng = _get(d, "range_um", "dof_range_um", "dof_band_um", "in_focus_range_um")
            if rng is None and d.get("near_um") is not None and d.get("far_um") is not None:
                rng = [d["near_um"], d["far_um"]]
            dof_v = _scalar(_get(d, "dof_um"))
            if d.get("aperture") is not None and not str(name).endswith(str(d["aperture"])):
                name = f"{name} {d['aperture']}".strip()
            rows.append([str(name).replace("_", " ") or "-", dof_v, _scalar(d.get("dof_fit_um")),
                         _scalar(_get(d, "true_dof_um", "dof_true_um")), _scalar(d.get("best_focus_um")), thr])
            if pos is not None and esw is not None:
                figs.append(_safe_fig(plots.esw_curve, pos, esw, thr if thr is not None else np.inf, rng,
                                      title=f"Q Fig. 5: ESW, {str(name).replace('_', ' ')}",
                                      caption=f"Q Fig. 5: ESW against position, {str(name).replace('_', ' ')}."))
        out.append(_table(["camera / aperture", "DOF, samples (um)", "DOF, fitted (um)", "DOF true (um)",
                           "best focus (um)", "ESW threshold (px)"], rows))
        out.append("".join(figs))
    return out


def _tele_intrinsics(t: Mapping) -> list[str]:
    """Intrinsics per camera from the ball's ellipse (Q Eq. 16), with the truth."""
    out: list[str] = []
    intr = _cameras_of(_get(t, "intrinsics"))
    if intr:
        out.append("<h3>Intrinsics from the ball's ellipse (Q Eq. 16)</h3>")
        keys = ["alpha", "beta", "gamma", "u0", "v0"]
        rows = []
        sys_cams = (_get(t, "system") or {}).get("cameras") or {}
        for cid, d in intr:
            est = dict(d.get("estimate", d) if isinstance(d.get("estimate"), Mapping) else d)
            for k in ("u0", "v0"):
                if est.get(k) is None and isinstance(sys_cams.get(cid), Mapping):
                    est[k] = sys_cams[cid].get(k)
            rows.append([f"camera {cid}"] + [_scalar(est.get(k)) for k in keys])
            tr = _get(d, "true", "truth")
            if isinstance(tr, Mapping):
                rows.append([f"camera {cid} (true)"] + [_scalar(tr.get(k)) for k in keys])
        out.append(_table(["camera"] + keys, rows))
    return out


def _tele_offsets(t: Mapping) -> list[str]:
    """Image offset matrices of the focus stage (Q Sec. III.C), with the Q Fig. 6 plots."""
    out: list[str] = []
    offs = _cameras_of(_get(t, "offset", "offsets"))
    if offs:
        out.append("<h3>Image offset matrices of the focus stage (Q Sec. III.C)</h3>")
        rows, figs = [], []
        for cid, d in offs:
            mat = _get(d, "matrix_px_per_um", "offset_px_per_um", "matrix", "offset")
            mat = np.asarray(mat, float).ravel() if mat is not None else np.full(2, np.nan)
            rms = _get(d, "rms_px", "residual_rms_px")
            rms = np.asarray(rms, float).ravel() if rms is not None else np.full(2, np.nan)
            tru = d.get("true_offset_px_per_um")
            tru = np.asarray(tru, float).ravel() if tru is not None else np.full(2, np.nan)
            rows.append([f"camera {cid}", *mat[:2], *tru[:2], *rms[:2]])
            dl = _get(d, "dl_um", "delta_l_um", "stage_um")
            if dl is None and d.get("focus_um") is not None:
                fu = np.asarray(d["focus_um"], float)
                dl = (fu - fu[0]).tolist()
            dp = _get(d, "dp_px", "delta_p_px", "offsets_px")
            if dl is not None and dp is not None:
                figs.append(_safe_fig(plots.offset_vs_stage, dl, dp, mat[:2],
                                      title=f"Q Fig. 6: camera {cid}", caption=f"Q Fig. 6: image offset, camera {cid}."))
        out.append(_table(["camera", "du/dl (px/um)", "dv/dl (px/um)", "du/dl true", "dv/dl true", "RMS u (px)",
                           "RMS v (px)"], rows))
        out.append("".join(figs))
    return out


def _tele_rotation(t: Mapping) -> list[str]:
    """Rotation between the cameras from the two-ball object (Q Sec. III.D)."""
    out: list[str] = []
    rot = _get(t, "rotation")
    if isinstance(rot, Mapping):
        out.append("<h3>Rotation between the cameras from the two-ball object (Q Sec. III.D)</h3>")
        eul = _get(rot, "euler_deg", "omega_phi_kappa_deg")
        if eul is not None:
            rows = [["estimated", *np.asarray(eul, float).ravel()[:3]]]
            te = _get(rot, "true_euler_deg", "euler_true_deg")
            if te is not None:
                rows.append(["true", *np.asarray(te, float).ravel()[:3]])
            out.append(_table(["", "omega (deg)", "phi (deg)", "kappa (deg)"], rows))
        for key in ("R_c2_c1", "R", "R_estimated"):
            if key in rot:
                out.append(_matrix_html(rot[key], f"rotation {key} (estimated)"))
                break
        for key in ("true_R_c2_c1", "R_true"):
            if key in rot:
                out.append(_matrix_html(rot[key], f"rotation {key.replace('true_', '')} (true)"))
        notes = []
        for key in ("E", "angle_std_deg", "rms_um", "n_attitudes", "method"):
            if key in rot:
                notes.append(f"{_e(key)} = {_num(rot[key]) if not isinstance(rot[key], str) else _e(rot[key])}")
        err = (_get(t, "truth_comparison") or {}).get("rotation_error_deg")
        if err is not None:
            notes.append(f"rotation error against the truth = {_num(err)} deg")
        if notes:
            out.append('<p class="note">' + " &middot; ".join(notes) + "</p>")
    return out


def _tele_jacobians(t: Mapping) -> list[str]:
    """Image Jacobians (Q Eqs. 23-24), two-ball and active-motion."""
    out: list[str] = []
    jac = _get(t, "jacobians", "jacobian")
    if isinstance(jac, Mapping):
        out.append("<h3>Image Jacobians (Q Eqs. 23-24)</h3>")
        for k, v in jac.items():
            if isinstance(v, (list, tuple)) and v and isinstance(v[0], (list, tuple)):
                out.append(_matrix_html(v, f"{k} (two-ball method)"))
        act = _get(t, "active_jacobians")
        for cid, v in _cameras_of(act):
            J = v.get("J") if isinstance(v, Mapping) else None
            if J is not None:
                out.append(_matrix_html(J, f"J{cid} (active-motion baseline, RMS {_num(v.get('rms_px'))} px)"))
    return out


def _tele_vectors(t: Mapping) -> list[str]:
    """3D relative vector measurement (like Q Table I) and its plot."""
    out: list[str] = []
    rows = q_table1_rows(t)
    if rows:
        out.append("<h3>3D relative vector measurement (like Q Table I)</h3>")
        trows = []
        for i, r in enumerate(rows, 1):
            tr = r["true_um"]
            me = r["measured_um"]
            trows.append([str(i), " ".join(_num(x, 5) for x in tr) if tr else "-",
                          " ".join(_num(x, 5) for x in me) if me else "-", r["e_l_um"], r["e_psi_deg"],
                          r["baseline_e_l_um"], r["baseline_e_psi_deg"]])
        out.append(_table(["i", "true vector (um)", "measured vector (um)", "e_l (um)", "e_psi (deg)",
                           "e'_l active motion (um)", "e'_psi active motion (deg)"], trows, left=3))
        good = [r for r in rows if r["true_um"] and r["measured_um"]]
        if good:
            base = [r["baseline_measured_um"] for r in good]
            out.append(_safe_fig(plots.measured_vs_true, [r["true_um"] for r in good], [r["measured_um"] for r in good],
                                 base if all(b for b in base) else None,
                                 caption="Q Table I: measured against true lengths, e_l and e_psi per vector "
                                         "(two-ball calibration in camera 1's frame; active motion in the "
                                         "manipulator's)."))
    return out


def _tele_truth(t: Mapping, vector_rows) -> list[str]:
    """The comparison with the simulator's truth, and a plain results table."""
    out: list[str] = []
    cmp = _get(t, "truth_comparison")
    if isinstance(cmp, Mapping) and cmp:
        out.append("<h3>Against the simulator's truth</h3>")
        out.append(_table(["quantity", "error"], [[_words(k), _scalar(v)] for k, v in cmp.items()]))
    tab = _get(t, "table", "table1", "rows")
    if isinstance(tab, list) and tab and isinstance(tab[0], Mapping) and not vector_rows:
        keys = list(tab[0].keys())
        out.append(_table(keys, [[r.get(k) if not isinstance(r.get(k), list) else str(r.get(k)) for k in keys]
                                 for r in tab]))
    return out


def _tele_budget(t: Mapping) -> list[str]:
    """The Monte Carlo error budget: each source alone and all together."""
    out: list[str] = []
    bud = t.get("budget")
    if isinstance(bud, Mapping) and isinstance(bud.get("figures"), Mapping):
        out.append("<h3>Error budget: each bench error source alone and all together (Monte Carlo)</h3>")
        figs = bud["figures"]
        srcs = list(bud.get("sources") or [])
        head = ["source"] + [f"u {f} ({figs[f].get('unit', '')}) / share %" for f in figs]
        rows = [[s] + [f"{_num(figs[f]['u'].get(s))} / {_num(100 * figs[f]['share'].get(s, 0.0))}" for f in figs] for s in srcs]
        rows.append(["all together"] + [_num(figs[f].get("u_all")) for f in figs])
        rows.append(["sum of parts - all (variance) +- MC s.e."] + [f"{_num(figs[f].get('variance_sum_minus_all'))} +- {_num(figs[f].get('variance_sum_minus_all_se'))}" for f in figs])
        out.append(_table(head, rows))
        out.append(_safe_fig(plots.budget_bars, srcs, {f: figs[f]["share"] for f in figs},
                             caption="Share of each error source in each figure's variance."))
    return out


#: Words for the telecentric truth comparison's keys (regex -> template).
_TRUTH_WORDS = (
    (r"dof_error_um_(\w+)", "DOF error, fitted, aperture {0} (um)"),
    (r"dof_q_error_um_(\w+)", "DOF error, Q's count, aperture {0} (um)"),
    (r"(alpha|beta)_rel_error_cam(\d+)", "{0} relative error, camera {1}"),
    (r"gamma_abs_error_cam(\d+)", "gamma error, camera {0} (px/um)"),
    (r"offset_rel_error_cam(\d+)", "image offset matrix relative error, camera {0}"),
    (r"rotation_error_deg", "rotation error, vector LM (deg)"),
    (r"rotation_error_deg_kabsch", "rotation error, Kabsch (deg)"),
    (r"rotation_error_deg_q_lm", "rotation error, Q's LM (deg)"),
    (r"max_abs_e_l_um", "max |e_l|, ball-calibrated (um)"),
    (r"max_abs_e_psi_deg", "max |e_psi|, ball-calibrated (deg)"),
    (r"baseline_max_abs_e_l_um", "max |e_l|, active-motion baseline (um)"),
    (r"baseline_max_abs_e_psi_deg", "max |e_psi|, active-motion baseline (deg)"),
)


def _words(key) -> str:
    """A truth-comparison key as words (``"alpha_rel_error_cam1"`` -> ``"alpha relative error, camera 1"``)."""
    for pat, words in _TRUTH_WORDS:
        m = re.fullmatch(pat, str(key))
        if m:
            return words.format(*m.groups())
    return str(key).replace("_", " ")


def _section_study(s: Mapping) -> str:
    rows = s.get("rows") or []
    out = ['<section id="study"><h2>Setup study (lens x spacer x method x lens model)</h2>']
    info = []
    for key in ("csv", "wall_s", "n_workers", "scheduler", "n_cells", "n_failed"):
        if key in s:
            info.append(f"<b>{_e(key)}</b>: <code>{_e(_num(s[key]) if key == 'wall_s' else s[key])}</code>")
    if info:
        out.append('<p class="note">' + " &middot; ".join(info) + "</p>")
    if rows:
        ok = [r for r in rows if r.get("status", "ok") == "ok"]
        # best per (lens, method) like H Table 2
        best: dict[tuple, Mapping] = {}
        for r in ok:
            v = r.get("recon_um")
            if v is None or not math.isfinite(float(v)):
                continue
            key = (r.get("lens_mm"), str(r.get("method")))
            if key not in best or float(v) < float(best[key]["recon_um"]):
                best[key] = r
        if best:
            out.append("<h3>Best reconstruction error per lens and method (like H Table 2)</h3>")
            brow = [[str(m).upper(), lens, b.get("spacer_mm"), b.get("lens_model"), b.get("recon_um"),
                     b.get("recon_xy_um"), b.get("recon_z_um"), b.get("repro_px")]
                    for (lens, m), b in sorted(best.items(), key=lambda kv: (kv[0][0] or 0, kv[0][1]))]
            out.append(_table(["method", "lens (mm)", "spacer (mm)", "lens model", "recon (um)", "recon xy (um)",
                               "recon z (um)", "repro (px)"], brow))
        if ok and any(r.get("spacer_mm") is not None for r in ok):
            out.append(_safe_fig(plots.errors_by_spacer, ok, "repro_px",
                                 title="H Figs. 8-9 (a, c): reprojection error per method and spacer",
                                 caption="Reprojection error against spacer, per lens and method."))
            out.append(_safe_fig(plots.errors_by_spacer, ok, "recon_um",
                                 title="H Figs. 8-9 (b, d): reconstruction error per method and spacer",
                                 caption="Reconstruction error against spacer, per lens and method."))
        if len({str(r.get("lens_model")) for r in ok}) > 1:
            meth = "mcco" if any(r.get("method") == "mcco" for r in ok) else None
            out.append(_safe_fig(plots.errors_by_lens_model, ok, meth,
                                 caption="H Fig. 10: errors against the number of distortion coefficients."))
        out.append("<h3>All cells</h3>")
        keys = ["preset", "method", "lens_model", "seed", "status", "repro_px", "recon_um", "recon_xy_um",
                "recon_z_um", "time_s", "error"]
        out.append(_table(keys, [[r.get(k) if k not in ("preset", "method", "lens_model", "status", "error")
                                  else str(r.get(k) if r.get(k) is not None else "") for k in keys] for r in rows],
                          ["failed" if r.get("status", "ok") != "ok" else "" for r in rows], left=5))
    out.append("</section>")
    return "".join(out)


# ----------------------------------------------------------------------------- public
def load_results(path) -> dict:
    """Read a results JSON file, or ``results.json`` in a results folder (InputError otherwise)."""

    p = Path(path)
    if p.is_dir():
        cand = p / "results.json"
        if not cand.exists():
            raise InputError(f"{p}: no results.json in this folder (written by `microcal demo` or `microcal study`)")
        p = cand
    if not p.exists():
        raise InputError(f"{p}: results file not found")
    obj = read_json(p)
    if not isinstance(obj, dict) or not any(k in obj for k in ("perspective", "telecentric", "study", "steps")):
        raise InputError(f"{p}: not a microcal results file (no perspective/telecentric/study/steps key)")
    return obj


def render_section(results: Mapping, key: str) -> str:
    """The HTML of one section (``"steps"``, ``"perspective"``, ``"telecentric"``, ``"study"``), '' if absent.

    Lets a caller draw a finished section early (the demo draws the
    perspective figures while the telecentric branch still runs) and hand it
    to :func:`build_report` as ``sections={key: html}``.
    """
    value = results.get(key)
    if key == "steps":
        return _section_steps(value) if value else ""
    if not isinstance(value, Mapping):
        return ""
    return {"perspective": _section_perspective, "telecentric": _section_telecentric,
            "study": _section_study}[key](value)


def build_report(results: Mapping, sections: Mapping[str, str] | None = None) -> str:
    """The report for a results dict as one self-contained HTML string.

    ``sections`` may hold sections already drawn by :func:`render_section`
    (for the same results); the others are drawn here.
    """
    if not isinstance(results, Mapping):
        raise InputError(f"results: expected a mapping, got {type(results).__name__}")
    title = str(results.get("title", "microcal report"))
    created = results.get("created_utc", "")
    parts, nav = [], []
    pre = dict(sections or {})
    for key, label in (("steps", "What was run"), ("perspective", "Perspective"), ("telecentric", "Telecentric"),
                       ("study", "Study")):
        text = pre[key] if key in pre else render_section(results, key)
        if text:
            parts.append(text)
            nav.append((key, label))
    if not parts:
        parts.append('<section><h2>Empty</h2><p>No results to report.</p></section>')

    navhtml = "".join(f'<a href="#{a}">{_e(b)}</a>' for a, b in nav)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        '<link rel="icon" href="data:,">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{_e(title)}</h1><p>microcal {_e(__version__)} &middot; {_e(created)}</p></header>"
        f"<nav>{navhtml}</nav><main>{''.join(parts)}</main></body></html>\n"
    )


def write_report(results: Mapping, out_path, *, overwrite: bool = True,
                 sections: Mapping[str, str] | None = None) -> Path:
    """Build the report and write it atomically to ``out_path``; returns the path."""

    text = build_report(results, sections)
    out = Path(out_path)
    with atomic_write(out, "w", overwrite=overwrite) as fh:
        fh.write(text)
    return out
