"""Interruptions end with "interrupted" and 130 / 143 and leave no partial
output; results that fail their sanity checks are refused (or marked failed
with --force), judged against the simulator's truth."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from microcal.errors import ResultCheckError
from microcal.pipeline.checks import check_calibration, check_telecentric_system
from _cli import cli_command, cli_env


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_exit_code_and_no_partial_folder(tmp_path, sig, code):
    out = tmp_path / "sim"
    p = subprocess.Popen(cli_command("simulate", "perspective", "--quick", "--out", out),
                         env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 30 and not any(q.name.endswith(".partial") for q in tmp_path.iterdir()):
        time.sleep(0.05)  # the simulation has started writing
    time.sleep(0.5)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert err.strip().splitlines()[-1] == "microcal: interrupted"
    assert "Traceback" not in err
    assert os.listdir(tmp_path) == []  # neither the folder nor its temporary sibling


def _cam(**kw):
    cam = {"image_size": [1000, 800], "K": [[2600.0, 0.0, 500.0], [0.0, 2600.0, 400.0], [0.0, 0.0, 1.0]],
           "repro_error_px": {"mean": 0.01, "rms": 0.02}, "poses": [{"path": "a.png", "rms_px": 0.02}],
           "solver": {"status": 2, "success": True, "message": "ftol"}}
    cam.update(kw)
    return cam


def test_check_calibration_unit():
    assert check_calibration(_cam()) == _cam()
    for bad, match in [({"repro_error_px": {"rms": None}}, "not a finite number"),
                       ({"repro_error_px": {"rms": 412.0}}, "far above detection noise"),
                       ({"solver": {"status": 0, "success": False}}, "iteration limit"),
                       ({"K": [[-5.0, 0, 500], [0, 2600.0, 400], [0, 0, 1]]}, "not positive"),
                       ({"K": [[2600.0, 0, 9000], [0, 2600.0, 400], [0, 0, 1]]}, "far outside")]:
        with pytest.raises(ResultCheckError, match=match):
            check_calibration(_cam(**bad))
        marked = check_calibration(_cam(**bad), force=True)
        assert marked["status"] == "failed" and marked["failed_checks"]


def test_check_telecentric_dof_of_a_repeated_image():
    focus = np.linspace(-600, 600, 29).tolist()
    system = {"dof": {"camera1_aperture1": {"dof_um": 5.2e9, "focus_um": focus}}}
    with pytest.raises(ResultCheckError, match="exceeds twice the swept range"):
        check_telecentric_system(system)
    system["dof"]["camera1_aperture1"]["dof_um"] = 300.0
    check_telecentric_system(system)


def test_permuted_stage_positions_are_refused(tmp_path):
    from microcal.io import read_json
    from microcal.pipeline.perspective import calibrate_dataset
    from microcal.simulate.scenes import simulate_perspective

    ds = Path(simulate_perspective(tmp_path / "ds", quick=True, grid=(2, 2), zhang_views=2)).parent
    truth = read_json(ds / "truth.json")
    good = calibrate_dataset(ds, "mc", "k1-k2", use_stage=True, source="truth")
    c_true = float(truth["optics"]["principal_distance_px"])
    assert abs(good["K"][0][0] / c_true - 1) < 0.01  # the honest calibration passes its checks
    man = json.loads((ds / "dataset.json").read_text())
    cal = [im for im in man["images"] if im["role"] == "calibration"]
    st = [im["stage_xy_mm"] for im in cal]
    for im, s in zip(cal, st[1:] + st[:1]):
        im["stage_xy_mm"] = s
    (ds / "dataset.json").write_text(json.dumps(man))
    with pytest.raises(ResultCheckError, match="sanity checks"):
        calibrate_dataset(ds, "mc", "k1-k2", use_stage=True, source="truth")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130)])
def test_study_interrupted_while_its_cluster_starts(tmp_path, sig, code):
    """One line and 130, no traceback (dask's "Nanny failed to start"), and no
    process of the command left when it has returned."""
    import psutil

    out = tmp_path / "st"
    p = subprocess.Popen(cli_command("study", "--out", out, "--quick", "--methods", "sc", "--workers", "2"),
                         env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    me = psutil.Process(p.pid)
    seen: set[int] = set()
    t0 = time.time()
    while time.time() - t0 < 60 and p.poll() is None:
        try:
            kids = me.children(recursive=True)
        except psutil.NoSuchProcess:
            break
        seen |= {k.pid for k in kids}
        if len(kids) >= 2:  # the resource tracker and a first worker: the cluster is starting
            break
        time.sleep(0.05)
    assert len(seen) >= 2, "the cluster never started"
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    left = [q for q in seen if psutil.pid_exists(q)]
    assert p.returncode == code, err
    assert err.strip().splitlines() == ["microcal: interrupted"], err
    assert left == [], f"processes of the command still there when it returned: {left}"
    assert not (out / "results.json").exists()
