"""The HTML report: self-contained (no network), every figure a decodable PNG, the input numbers in it."""

from __future__ import annotations

import base64
import io
import re

import imageio.v3 as iio
import numpy as np
import pytest

from microcal.errors import InputError
from microcal.report import build_report, load_results, write_report


def _camera(rng):
    uv = rng.uniform(50, 1000, (25, 2))
    return {"model": "pinhole", "version": 1, "image_size": [1024, 1024],
            "K": [[4100.0, 0, 512.0], [0, 4100.0, 510.0], [0, 0, 1]],
            "distortion": {"convention": "opencv", "k": [-0.18, 0.04], "t": [0.0, 0.0]},
            "poses": [{"path": "cal_00.png", "R": np.eye(3).tolist(), "C": [1.25, -2.5, 14.5]}],
            "repro_error_px": 0.2137, "std": {"cx": 0.8123},
            "residuals": [{"path": "cal_00.png", "uv": uv.tolist(), "residual_px": rng.normal(0, .2, (25, 2)).tolist()}]}


def _study_rows(rng):
    rows = []
    for p in ("10mm-4.4", "10mm-5.9", "16mm-10.1"):
        lens, sp = float(p.split("mm")[0]), float(p.split("-")[1])
        for m in ("sc", "mcco"):
            rows.append({"preset": p, "lens_mm": lens, "spacer_mm": sp, "method": m, "lens_model": "k1-k2",
                         "seed": 0, "status": "ok", "repro_px": float(rng.uniform(.1, 1)),
                         "recon_um": float(rng.uniform(2, 300)), "recon_xy_um": 1.0, "recon_z_um": 2.0,
                         "time_s": 1.0, "error": None})
    rows.append({"preset": "10mm-1.4", "lens_mm": 10.0, "spacer_mm": 1.4, "method": "mc", "lens_model": "k1-k2",
                 "status": "failed", "error": "DetectionError: cal_03.png: poor image quality"})
    return rows


@pytest.fixture(scope="module")
def results():
    rng = np.random.default_rng(11)
    return {"title": "unit report", "created_utc": "2026-12-15 00:00:00 UTC",
            "steps": [{"name": "simulate", "status": "ran", "time_s": 1.0},
                      {"name": "zhang", "status": "skipped", "detail": "not available"}],
            "perspective": {"preset": "10mm-5.9", "image_size": [1024, 1024],
                            "precorrection": [{"path": "cal_00.png", "angle_error_deg": [4.4871, 0.9, 0.1234],
                                               "uv": [[1, 2], [3, 4]], "uv_corrected": [[1.1, 2], [3, 4.2]]}],
                            "methods": [{"method": "mcco", "lens": "k1-k2", "camera": _camera(rng),
                                         "errors": {"recon_error_um": {"mean": 2.2716, "rms": 3.1, "xy": 1.4, "z": 1.8},
                                                    "repro_error_px": {"mean": 0.3, "rms": 0.4}}},
                                        {"method": "zhang", "lens": "k1-k2",
                                         "error": "CalibrationError: zhang: only 2 chessboards found"}]},
            "telecentric": {"dof": [{"aperture": 2, "position_um": [-100, 0, 100], "esw_px": [14.0, 8.0, 13.0],
                                     "threshold_px": 11.6, "range_um": [-60, 55], "dof_um": 115.0}],
                            "measure": {"vectors": [{"true_um": [-387, -1013, -1125],
                                                     "measured_um": [-386.2, -1014.1, -1124.3],
                                                     "e_l_um": -0.7021, "e_psi_deg": None}]}},
            "study": {"rows": _study_rows(rng), "wall_s": 12.5, "n_workers": 2}}


@pytest.fixture(scope="module")
def html(results):
    return build_report(results)


def _imgs(html):
    return re.findall(r'<img[^>]*src="([^"]*)"', html)


def test_report_is_self_contained_and_every_image_is_a_png(results, html):
    srcs = _imgs(html)
    assert len(srcs) >= 8
    for s in srcs:
        assert s.startswith("data:image/png;base64,")
        png = base64.b64decode(s.split(",", 1)[1])
        assert iio.imread(io.BytesIO(png)).shape[1] > 200
    # nothing to fetch: no external URL in any src/href, no script, no external stylesheet
    assert not re.search(r'(src|href)="(?!data:|#)', html)
    assert "<script" not in html and "@import" not in html and "http://" not in html and "https://" not in html


def test_report_carries_the_input_numbers_and_errors(results, html):
    for text in ("2.272", "0.2137", "0.8123", "4.487", "0.1234", "-0.7021", "115",
                 "CalibrationError: zhang: only 2 chessboards found",
                 "DetectionError: cal_03.png: poor image quality", "not available"):
        assert text in html, text
    for h in ("What was run", "Perspective system", "Telecentric micro-vision system", "Setup study"):
        assert h in html


def test_study_best_per_lens_and_method_is_the_minimum(results, html):
    rows = [r for r in results["study"]["rows"] if r["status"] == "ok"]
    for lens in (10.0, 16.0):
        for m in ("sc", "mcco"):
            sel = [r for r in rows if r["lens_mm"] == lens and r["method"] == m]
            best = min(sel, key=lambda r: r["recon_um"])
            # the best row: method, lens, spacer, lens model, recon
            pat = (rf"<td class=\"l\">{m.upper()}</td><td>{lens:.4g}</td><td>{best['spacer_mm']:.4g}</td>"
                   rf"<td>k1-k2</td><td>{best['recon_um']:.4g}</td>")
            assert re.search(pat, html), (lens, m)


def test_sections_only_for_what_is_there():
    html = build_report({"telecentric": {"dof": [{"position_um": [0, 1], "esw_px": [5, 6], "threshold_px": 11.6}]}})
    assert "Telecentric micro-vision system" in html
    assert "Perspective system" not in html and "Setup study" not in html


SMALL = {"steps": [{"name": "x", "status": "ran", "time_s": 0.1}],
         "study": {"rows": [{"preset": "10mm-5.9", "method": "sc", "lens_model": "k1", "status": "ok", "recon_um": 3.0}]}}


def test_write_and_load(tmp_path):
    from microcal.io import write_json

    write_json(tmp_path / "results.json", SMALL)
    res = load_results(tmp_path)
    out = write_report(res, tmp_path / "r.html")
    assert out.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert not list(tmp_path.glob(".*.tmp"))  # atomic: no temporary left behind
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no results.json"):
        load_results(tmp_path / "empty")
    with pytest.raises(InputError, match="not found"):
        load_results(tmp_path / "missing.json")
    write_json(tmp_path / "other.json", {"a": 1})
    with pytest.raises(InputError, match="not a microcal results file"):
        load_results(tmp_path / "other.json")


def test_report_cli(tmp_path):
    import typer
    from typer.testing import CliRunner

    from microcal.cli.report import register
    from microcal.io import write_json

    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop():  # a second command so typer keeps "report" as a subcommand
        pass

    write_json(tmp_path / "results.json", SMALL)
    r = CliRunner().invoke(app, ["report", str(tmp_path), "--out", str(tmp_path / "x.html"), "--json"])
    assert r.exit_code == 0, r.output
    import json

    out = json.loads(r.stdout)
    assert out["report"].endswith("x.html") and out["bytes"] > 1000
    assert set(out["sections"]) == {"steps", "study"}
    assert "10mm-5.9" in (tmp_path / "x.html").read_text()
