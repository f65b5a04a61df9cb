"""Output people can read: key columns whole at 80 columns and when piped,
units in the headers, the telecentric Jacobians as a table."""

import os
import subprocess
import sys

import numpy as np


def _run(*args, columns=80):
    env = dict(os.environ, COLUMNS=str(columns))
    return subprocess.run([sys.executable, "-m", "microcal.cli", *args], capture_output=True, text=True,
                          timeout=120, env=env)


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
    import microcal.cli_telecentric as ct
    from microcal.cli import main

    class _S:
        report = {"jacobians": {"J1": np.arange(6.0).reshape(2, 3).tolist(), "J2": np.ones((2, 3)).tolist()},
                  "active_motion": {"J1": np.zeros((2, 3)).tolist()}}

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
