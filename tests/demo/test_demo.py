"""``microcal demo --quick`` end to end through the CLI: every stage runs, the printed tables carry the pipelines' numbers."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from microcal.errors import InputError


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    from typer.testing import CliRunner

    from microcal.cli import app

    out = tmp_path_factory.mktemp("demo") / "run"
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(out)], env={"COLUMNS": "200"})
    return r, out


def _g(v):
    return f"{v:.4g}"


def test_demo_runs_every_stage_and_writes_the_report(demo_run):
    r, out = demo_run
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    steps = {s["name"]: s for s in res["steps"]}
    assert all(s["status"] == "ran" for s in res["steps"]), [(s["name"], s["detail"]) for s in res["steps"]
                                                                if s["status"] != "ran"]
    names = " ".join(steps)
    for stage in ("simulate perspective", "detect markers", "calibrate SC", "calibrate MC ", "calibrate MCCO",
                  "calibrate ZHANG", "evaluate MCCO", "simulate telecentric", "telecentric: DOF"):
        assert stage in names, stage
    html = (out / "report.html").read_text()
    assert html.count("<img ") >= 15
    for h in ("Perspective system", "Telecentric micro-vision system", "H Fig. 6", "H Fig. 7", "Q Fig. 5", "Q Fig. 6",
              "Q Table I"):
        assert h in html, h
    assert (out / "perspective" / "dataset.json").exists() and (out / "telecentric" / "dataset.json").exists()


def test_printed_h_table_carries_the_pipeline_numbers(demo_run):
    r, out = demo_run
    res = json.loads((out / "results.json").read_text())
    methods = {m["method"]: m for m in res["perspective"]["methods"]}
    assert set(methods) == {"sc", "mc", "mcco", "zhang"}
    for name, m in methods.items():
        rec = m["errors"]["recon_error_um"]
        line = next(ln for ln in r.stdout.splitlines() if re.search(rf"\b{name.upper()}\b", ln))
        for v in (m["camera"]["repro_error_px"]["mean"], rec["mean"], rec["xy"], rec["z"]):
            assert _g(v) in line, (name, v, line)
        assert 0 < rec["mean"] < 500  # a real reconstruction on the glass field, in um
    # the numbers are the pipeline's: evaluating the saved MCCo model again gives the printed error
    from microcal.pipeline.perspective import evaluate_dataset

    ev = evaluate_dataset(out / "perspective", json.loads((out / "cameras" / "mcco.json").read_text()))
    assert math.isclose(ev["recon_error_um"]["mean"], methods["mcco"]["errors"]["recon_error_um"]["mean"],
                        rel_tol=1e-9)


def test_residual_plots_match_the_models_reprojection_error(demo_run):
    """The quiver plots' residuals, recomputed from K, distortion and poses, agree with the calibration's RMS."""
    _, out = demo_run
    res = json.loads((out / "results.json").read_text())
    for m in res["perspective"]["methods"]:
        d = np.concatenate([np.asarray(x["residual_px"], float) for x in m["camera"]["residuals"]])
        rms = float(np.sqrt(np.nanmean(np.sum(d ** 2, axis=1))))
        assert rms == pytest.approx(m["camera"]["repro_error_px"]["rms"], rel=0.05), m["method"]


def test_printed_inspection_carries_the_measurement(demo_run):
    """The demo's board is inspected with the MCCo camera it calibrated,
    whose dot-rim blur is corrected; the printed row is results.json's."""
    r, out = demo_run
    ins = json.loads((out / "results.json").read_text())["inspection"]
    assert ins["good"] > 0 and ins["blur_source"].startswith("camera: ")
    assert 3.0 < ins["blur_um"] < 15.0          # the 10mm-5.9 optics: ~7 um on the board
    line = next(ln for ln in r.stdout.splitlines() if f"{ins['deposits']}" in ln and _g3(ins["blur_um"]) in ln)
    for v in (ins["volume_error_rms_pct"], ins["height_error_rms_um"]):
        assert _g3(v) in line, (v, line)


def _g3(v):
    return f"{v:.3g}"


def test_printed_q_table_carries_the_measurement(demo_run):
    r, out = demo_run
    res = json.loads((out / "results.json").read_text())
    vecs = res["telecentric"]["measure"]["vectors"]
    assert len(vecs) == 8
    truth = json.loads((out / "telecentric" / "truth.json").read_text())
    actual = np.asarray(truth["manipulator"]["table1"]["actual_um"], float)
    lines = [ln for ln in r.stdout.splitlines() if re.match(r"\W*\d\W", ln)]
    for i, v in enumerate(vecs):
        # e_l recomputed from the measured and the simulator's true vector (consecutive positions)
        true = actual[i + 1] - actual[i] if len(actual) == len(vecs) + 1 else np.asarray(v["true_um"])
        np.testing.assert_allclose(v["true_um"], true, atol=1e-6)
        e_l = np.linalg.norm(v["measured_um"]) - np.linalg.norm(true)
        assert e_l == pytest.approx(v["e_l_um"], abs=1e-9)
        assert abs(e_l) < 10  # Q Table I: |e_l| up to 7.3 um
        assert any(f"{v['e_l_um']:.3g}" in ln for ln in lines), v["e_l_um"]


def test_demo_never_overwrites(tmp_path):
    from microcal.pipeline.demo import new_output_folder

    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="not empty"):
        new_output_folder(tmp_path / "x")
    assert (tmp_path / "x" / "keep.txt").read_text() == "mine"
    a = new_output_folder(None, prefix=str(tmp_path / "d"))
    b = new_output_folder(None, prefix=str(tmp_path / "d"))
    assert a != b and a.exists() and b.exists()
