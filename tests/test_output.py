"""Output people can read: key columns whole at 80 columns and when piped,
units in the headers, the telecentric Jacobians as a table."""


import numpy as np
from _cli import run_cli


def _run(*args, columns=80):
    return run_cli(*args, timeout=120, COLUMNS=columns)


def test_info_keeps_preset_names_and_numbers_whole():
    from microcal.simulate.optics import PRESETS

    r = _run("info")
    assert r.returncode == 0, r.stderr
    assert "…" not in r.stdout and "e+" not in r.stdout
    for name in PRESETS:
        assert f"│ {name} " in r.stdout, name
    assert "H DOF um" in r.stdout and "true DOF um" in r.stdout
    assert max(len(line) for line in r.stdout.splitlines() if line[:1] in "┏┃┡│└") <= 80


def test_telecentric_jacobians_print_as_a_table(monkeypatch, capsys, tmp_path):
    import microcal.cli.telecentric as ct
    from microcal.cli import main

    class _S:
        jacobians = {"J1": np.arange(6.0).reshape(2, 3), "J2": np.ones((2, 3))}
        active_jacobians = {"J1": np.zeros((2, 3))}
        report = {"jacobians": {k: v.tolist() for k, v in jacobians.items()},
                  "active_motion": {"1": {"J": np.zeros((2, 3)).tolist()}}}

    monkeypatch.setattr(ct, "_cal", lambda dataset, steps, con: _S())
    assert main(["telecentric", "jacobians", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "d/dx px/um" in out and "J1 (ball-calibrated)" in out and "J1 (active-motion)" in out
    assert "camera 1's frame" in " ".join(out.split())
    assert "{" not in out  # a table, not a JSON dump


def test_report_truth_table_uses_words():
    from microcal.report.html import _words

    keys = ["dof_error_um_1", "dof_q_error_um_3", "alpha_rel_error_cam1", "beta_rel_error_cam2",
            "gamma_abs_error_cam1", "offset_rel_error_cam2", "rotation_error_deg", "rotation_error_deg_kabsch",
            "rotation_error_deg_q_lm", "max_abs_e_l_um", "max_abs_e_psi_deg", "baseline_max_abs_e_l_um",
            "baseline_max_abs_e_psi_deg"]
    words = [_words(k) for k in keys]
    assert all("_" not in w.replace("e_l", "").replace("e_psi", "") and ("camera" in w or "aperture" in w or "(" in w) for w in words), words
    assert len(set(words)) == len(words)


def test_telecentric_measure_reuses_the_datasets_system_json(monkeypatch, capsys, tmp_path):
    import json

    import microcal.calibrate.telecentric as calt
    import microcal.cli.telecentric as ct
    import microcal.pipeline.telecentric as pt
    from microcal.cli import main
    from microcal.io import write_image

    write_image(tmp_path / "m.png", np.zeros((8, 8), np.uint8))
    (tmp_path / "dataset.json").write_text(json.dumps({"kind": "telecentric", "images": [
        {"path": "m.png", "role": "measure", "camera_id": 1, "focus_um": 0.0}]}))
    # a system.json that passes its schema (its content is replaced by the stub below)
    cam = {"model": "telecentric", "version": 1, "alpha": 1.0, "beta": 1.0, "gamma": 0.0, "u0": 4.0,
           "v0": 4.0, "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "offset": [0.0, 0.0]}
    (tmp_path / "system.json").write_text(json.dumps({
        "model": "telecentric-system", "version": 1, "cameras": {"1": cam},
        "rotation": {"R_c2_c1": cam["R"]}, "jacobians": {"J1": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]}}))

    def no_calibration(*a, **k):
        raise AssertionError("calibrated although DATASET/system.json is there")

    monkeypatch.setattr(ct, "_cal", no_calibration)
    monkeypatch.setattr(calt.TelecentricSystem, "from_dict", classmethod(lambda cls, d: "the saved system"))
    # a narrow terminal: the path is printed whole, not wrapped across lines
    # (a wrapped path cannot be pasted back)
    monkeypatch.setenv("COLUMNS", "40")
    seen = {}

    def fake_measure(ds, system, **kw):
        seen["system"] = system
        return {"reference": "commanded manipulator moves", "vectors": [
            {"measured_um": [1.0, 2.0, 3.0], "true_um": None, "e_l_um": 0.5, "e_psi_deg": 0.01}]}

    monkeypatch.setattr(pt, "measure_table", fake_measure)
    monkeypatch.setattr(pt, "load_truth", lambda ds: None)
    assert main(["telecentric", "measure", str(tmp_path)]) == 0
    cap = capsys.readouterr()
    assert seen["system"] == "the saved system" and f"using {tmp_path / 'system.json'}" in cap.err
    assert "measured in camera 1's frame" in " ".join(cap.out.split()) and "[1, 2, 3]" in cap.out
