"""The study grid on a LocalCluster of 2 workers: one cell fails (a broken dataset), the other finishes."""

from __future__ import annotations

import csv
import json
import math

import pytest

from microcal.errors import InputError
from microcal.pipeline.study import rows_to_csv, run_study, study_cells


def test_cells_cover_the_grid_in_a_stable_order():
    cells = study_cells(["10mm-5.9", "16mm-10.1"], ["sc", "mcco"], ["k1", "k1-k2"], seeds=2)
    assert len(cells) == 2 * 2 * 2 * 2
    assert cells[0] == {"preset": "10mm-5.9", "dataset": None, "seed": 0, "lens_mm": 10.0, "spacer_mm": 5.9,
                        "method": "sc", "lens_model": "k1"}
    assert {(c["preset"], c["seed"], c["lens_model"], c["method"]) for c in cells} == {
        (p, s, lm, m) for p in ("10mm-5.9", "16mm-10.1") for s in (0, 1) for lm in ("k1", "k1-k2") for m in ("sc", "mcco")}
    with pytest.raises(InputError, match="unknown preset"):
        study_cells(["10mm-99"], ["sc"], ["k1"])
    with pytest.raises(InputError, match="seeds"):
        study_cells(["10mm-5.9"], ["sc"], ["k1"], seeds=0)


def test_csv_leaves_nan_empty():
    text = rows_to_csv([{"preset": "p", "method": "sc", "recon_um": float("nan"), "repro_px": 0.25, "status": "ok"}])
    row = next(csv.DictReader(text.splitlines()))
    assert row["recon_um"] == "" and row["repro_px"] == "0.25" and row["status"] == "ok"


def test_a_failed_cell_is_recorded_and_the_other_finishes(tmp_path):
    broken = tmp_path / "broken-dataset"
    broken.mkdir()
    (broken / "dataset.json").write_text("{ not json")
    res = run_study(tmp_path / "out", presets=["10mm-5.9"], methods=["sc"], lens_models=["k1-k2"],
                    datasets=[broken], n_workers=2, quick=True, progress=False,
                    simulate_opts={"grid": (2, 2), "zhang_views": 4})
    assert res["n_workers"] == 2 and res["n_cells"] == 2 and res["n_failed"] == 1
    good, bad = res["rows"]
    assert good["preset"] == "10mm-5.9" and good["status"] == "ok", good
    assert bad["preset"] == "broken-dataset" and bad["status"] == "failed"
    assert "dataset.json" in bad["error"] and "InputError" in bad["error"]
    # the finished cell's numbers are the pipeline's: recompute them from its dataset
    from microcal.io import read_json
    from microcal.pipeline.perspective import calibrate_dataset, evaluate_dataset

    corr = read_json(next((tmp_path / "out" / "datasets").glob("10mm-5.9-*")) / "correspondences.json")
    cam = calibrate_dataset(good["dataset"], "sc", "k1-k2", correspondences=corr)
    ev = evaluate_dataset(good["dataset"], cam, correspondences=corr)
    assert math.isclose(good["recon_um"], ev["recon_error_um"]["mean"], rel_tol=1e-9)
    assert math.isclose(good["repro_px"], cam["repro_error_px"]["mean"], rel_tol=1e-9)
    assert 0 < good["recon_um"] < 1000
    # the outputs: CSV (both rows), results.json, report with the failed cell's message
    rows = list(csv.DictReader((tmp_path / "out" / "study.csv").read_text().splitlines()))
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert rows[1]["error"] == bad["error"]
    assert json.loads((tmp_path / "out" / "results.json").read_text())["study"]["n_failed"] == 1
    html = (tmp_path / "out" / "report.html").read_text()
    assert "Setup study" in html and bad["error"].split(":")[0] in html


def test_study_cli_rejects_an_unknown_preset_before_starting(tmp_path):
    from microcal.cli import main

    out = tmp_path / "st"
    assert main(["study", "--presets", "10mm-77", "--out", str(out)]) == 2
    assert not out.exists()  # nothing started, nothing written


def test_an_existing_scheduler_is_used(tmp_path):
    from distributed import LocalCluster

    broken = tmp_path / "no-manifest"
    broken.mkdir()
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        res = run_study(tmp_path / "out", datasets=[broken], methods=["mc"], scheduler=cluster.scheduler_address,
                        progress=False, report=False)
    assert res["scheduler"] == cluster.scheduler_address and res["n_workers"] == 1
    (row,) = res["rows"]
    assert row["status"] == "failed" and "dataset.json" in row["error"]
    assert row["worker"].startswith(("tcp://", "inproc://"))
