"""End to end on the quick simulated telecentric set: every issue-7 target against the simulator's truth, the CLI, reproducibility."""

import filecmp
import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from microcal.cli.telecentric import register
from microcal.io import read_json
from microcal.pipeline.telecentric import run_telecentric
from microcal.simulate.telecentric import TABLE1_VECTORS_UM, simulate_telecentric


@pytest.fixture(scope="module")
def quick_set(tmp_path_factory):
    return simulate_telecentric(tmp_path_factory.mktemp("tele") / "quick", seed=0, quick=True, ideal=True)


@pytest.fixture(scope="module")
def result(quick_set):
    return run_telecentric(quick_set)


def test_manifest_is_the_design_format(quick_set):
    m = read_json(quick_set / "dataset.json")
    assert m["kind"] == "telecentric"
    roles = {im["role"] for im in m["images"]}
    assert roles == {"focus-sweep", "offset-sweep", "intrinsics", "two-ball", "measure"}
    for im in m["images"]:
        assert {"path", "role", "camera_id", "focus_um"} <= set(im)
        if im["role"] == "two-ball":
            assert im["ball"] in ("A", "B") and "attitude" in im
        if im["role"] == "measure":
            assert len(im["move_um"]) == 3
    att = {(im["attitude"], im["camera_id"], im["ball"]) for im in m["images"] if im["role"] == "two-ball"}
    assert len(att) >= 7 * 4  # >= 7 attitudes, both cameras, each ball
    t = read_json(quick_set / "truth.json")
    assert np.allclose(np.diff(np.array(t["manipulator"]["table1"]["commanded_um"]), axis=0), TABLE1_VECTORS_UM)


def test_intrinsics_targets(result):
    c = result["truth_comparison"]
    for cam in ("1", "2"):
        assert abs(c[f"alpha_rel_error_cam{cam}"]) < 1e-4
        assert abs(c[f"beta_rel_error_cam{cam}"]) < 1e-4
        assert abs(c[f"gamma_abs_error_cam{cam}"]) < 1e-5


def test_dof_within_one_step(result):
    assert len(result["dof"]) == 3
    for k, v in result["dof"].items():
        assert abs(v["dof_fit_um"] - v["true_dof_um"]) <= 50.0, k
        assert abs(v["dof_um"] - v["true_dof_um"]) <= 50.0, k  # Q's own count too
        assert abs(v["best_focus_um"] - v["true_best_focus_um"]) <= 10.0, k


def test_offset_matrix_within_2_percent(result):
    c = result["truth_comparison"]
    assert c["offset_rel_error_cam1"] < 0.02
    assert c["offset_rel_error_cam2"] < 0.02


def test_rotation_within_0_05_deg(result):
    c = result["truth_comparison"]
    assert c["rotation_error_deg"] < 0.05
    assert c["rotation_error_deg_kabsch"] < 0.05
    assert result["rotation"]["n_attitudes"] >= 7
    assert c["rotation_error_deg"] < 5 * result["rotation"]["angle_std_deg"] + 1e-3


def test_table1_vectors_with_ball_calibration_and_baseline(result, quick_set):
    m = result["measure"]
    R_wm = np.array(read_json(quick_set / "truth.json")["manipulator"]["R_world_manipulator"])
    assert len(m["vectors"]) == 8
    assert m["max_abs_e_l_um"] <= 2.0
    assert m["max_abs_e_psi_deg"] <= 0.06
    # the active-motion baseline ran on the same images
    assert "baseline_max_abs_e_l_um" in m
    for v in m["vectors"]:
        # measured in camera 1's frame, truth in the manipulator's: compare after the true rotation
        assert np.linalg.norm(np.array(v["measured_um"]) - R_wm @ np.array(v["true_um"])) < 2.0


def test_plots_arrays(result):
    p = result["plots"]
    assert len(p["esw_curves"]) == 3 and len(p["offsets"]) == 2
    e = p["esw_curves"][0]
    assert len(e["focus_um"]) == len(e["esw_px"]) and e["dof_band_um"][0] < e["best_focus_um"] < e["dof_band_um"][1]


def test_cli_measure_json_and_calibrate(quick_set, result, tmp_path, monkeypatch):
    import microcal.pipeline.telecentric as ct
    from microcal.calibrate.telecentric import TelecentricSystem

    app = typer.Typer()
    register(app)

    @app.command()
    def _noop():  # a second command keeps "telecentric" a sub-command
        pass

    run = CliRunner()
    # calibrate: the CLI writes what calibrate_system returns (the module fixture already ran it once)
    done = TelecentricSystem.from_dict(result["system"])
    monkeypatch.setattr(ct, "calibrate_system", lambda ds, progress=None, steps=None: done)
    r = run.invoke(app, ["telecentric", "calibrate", str(quick_set), "--out", str(tmp_path / "system.json")])
    assert r.exit_code == 0, r.output
    monkeypatch.undo()
    sysd = read_json(tmp_path / "system.json")
    assert sysd["cameras"]["1"]["model"] == "telecentric" and "J2" in sysd["jacobians"]
    assert np.allclose(sysd["jacobians"]["J2"], result["system"]["jacobians"]["J2"])
    r = run.invoke(app, ["telecentric", "measure", str(quick_set), "--system", str(tmp_path / "system.json"), "--json"])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert len(obj["vectors"]) == 8
    for v, ref in zip(obj["vectors"], result["measure"]["vectors"]):
        assert {"measured_um", "true_um", "e_l_um", "e_psi_deg"} <= set(v)
        assert np.allclose(v["measured_um"], ref["measured_um"])
    r = run.invoke(app, ["telecentric", "offset", str(quick_set), "--json"])
    assert r.exit_code == 0 and "offset" in json.loads(r.stdout)
    r = run.invoke(app, ["telecentric", "autofocus", str(quick_set), "--json"])
    assert r.exit_code == 0, r.output
    af = json.loads(r.stdout)
    t = read_json(quick_set / "truth.json")
    assert abs(af["best_focus_um"] - t["best_focus_um"]["one_ball_camera_1"]) < 15.0
    # a user error is an exception from microcal.errors (main() turns it into one line)
    r = run.invoke(app, ["telecentric", "dof", str(tmp_path / "nowhere"), "--json"])
    assert r.exit_code != 0 and "dataset folder not found" in str(r.exception)


def test_same_seed_identical_files(quick_set, tmp_path):
    again = simulate_telecentric(tmp_path / "again", seed=0, quick=True, ideal=True)
    names = sorted(p.name for p in quick_set.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    _, mismatch, errors = filecmp.cmpfiles(quick_set, again, names, shallow=False)
    assert not mismatch and not errors
