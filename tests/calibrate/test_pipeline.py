"""The perspective pipeline and the CLI on a small simulated dataset, through
detection and correspondence: the calibrated camera is close to the
simulator's truth, the model JSON round-trips, evaluate prints its keys."""

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from microcal.cli.calibrate import register
from microcal.errors import InputError


@pytest.fixture(scope="module")
def quick_ds(tmp_path_factory):
    from microcal.pipeline.correspond import correspond_dataset
    from microcal.simulate.scenes import simulate_perspective

    d = tmp_path_factory.mktemp("q10")
    simulate_perspective(d, "10mm-5.9", seed=3, quick=True)
    corr = correspond_dataset(d)
    cj = d / "corr.json"
    cj.write_text(json.dumps(corr))
    truth = json.loads((d / "truth.json").read_text())
    return d, corr, cj, truth


def test_calibrate_dataset_recovers_truth(quick_ds):
    from microcal.pipeline.perspective import calibrate_dataset, evaluate_dataset

    d, corr, _, truth = quick_ds
    cam = calibrate_dataset(d, "mc", "k1-k2", correspondences=corr)
    Kt = np.array(truth["images"][0]["camera"]["K"])
    K = np.array(cam["K"])
    sd = cam["std"]
    # quick set: 2 x 2 views of 1024 px, ~40 markers each, 5 um field errors:
    # MC's intrinsics within three standard deviations of the truth
    for (i, j), name in (((0, 0), "fx"), ((1, 1), "fy"), ((0, 2), "cx"), ((1, 2), "cy")):
        assert abs(K[i, j] - Kt[i, j]) < 3 * sd[name], (name, K[i, j], Kt[i, j], sd[name])
    assert len(cam["poses"]) == 4 and all("rms_px" in p for p in cam["poses"])
    ev = evaluate_dataset(d, cam, correspondences=corr)
    assert set(ev["recon_error_um"]) >= {"mean", "rms", "xy", "z"}
    assert set(ev["repro_error_px"]) >= {"mean", "rms"}
    co = calibrate_dataset(d, "mcco", "k1-k2", correspondences=corr)
    ev_co = evaluate_dataset(d, co, correspondences=corr)
    # ~40 markers in four 1024-px views: the principal distance is uncertain
    # by > 1 %, where the linear prediction is flagged (it overstates the
    # error: measured 2.1 um, predicted ~300 um, docs/calibration.md)
    assert ev_co["predicted_um"]["principal_distance_rel_sd"] > 0.01
    assert ev_co["predicted_um"]["reliable"] is False
    # the corrected field reconstructs the glass field better than MC
    assert ev_co["recon_error_um"]["rms"] < ev["recon_error_um"]["rms"] < 20.0
    with pytest.raises(InputError, match="method"):
        calibrate_dataset(d, "nope", "k1-k2", correspondences=corr)


def test_cli_calibrate_and_evaluate(quick_ds, tmp_path):
    d, _, cj, _ = quick_ds
    app = typer.Typer()
    register(app)
    r = CliRunner()
    out = tmp_path / "camera.json"
    yml = tmp_path / "camera.yml"
    res = r.invoke(app, ["calibrate", str(d), "--method", "mc", "--lens", "k1-k2", "--out", str(out),
                         "--opencv-yaml", str(yml), "--correspondences", str(cj), "--json"])
    assert res.exit_code == 0, res.output
    cam = json.loads(res.stdout)
    assert cam["model"] == "pinhole" and "std" in cam and cam["std"]["fx"] > 0
    assert json.loads(out.read_text())["K"] == cam["K"]
    assert yml.exists()
    res = r.invoke(app, ["evaluate", str(d), "--camera", str(out), "--correspondences", str(cj), "--json"])
    assert res.exit_code == 0, res.output
    ev = json.loads(res.stdout)
    assert ev["recon_error_um"]["rms"] > 0 and ev["repro_error_px"]["rms"] > 0
    # the blur table is written and printed, one entry per level of the plate
    out2 = tmp_path / "camera2.json"
    res = r.invoke(app, ["calibrate", str(d), "--method", "mc", "--lens", "k1-k2", "--out", str(out2),
                         "--correspondences", str(cj)])
    assert res.exit_code == 0, res.output
    b = json.loads(out2.read_text())["blur"]
    assert len(b["depth_mm"]) == 3 and "imaging blur on the dot rims" in res.output
    for z, sg in zip(b["depth_mm"], b["sigma_px"]):
        assert f"{sg:.3f} px at depth {z:.3f} mm" in res.output
