"""The perspective job reads what it needs once: ``calibrate`` loads the
manifest once, builds each target once and detects only the calibration
images; ``evaluate`` after it detects only the glass-field images, so no
image is detected twice."""

from pathlib import Path

import pytest

from microcal.pipeline import correspond as pcorr
from microcal.pipeline import dataset as pds
from microcal.pipeline import perspective as pp


@pytest.fixture(scope="module")
def quick_ds(tmp_path_factory):
    from microcal.simulate.scenes import simulate_perspective

    d = tmp_path_factory.mktemp("job10")
    simulate_perspective(d, "10mm-5.9", seed=3, quick=True)
    return d


@pytest.fixture
def counted(monkeypatch):
    calls = {"load_dataset": 0, "load_target": [], "detect": []}
    real_ds, real_t, real_d = pds.load_dataset, pds.load_target, pcorr._dm.detect_markers

    def load_dataset(folder):
        calls["load_dataset"] += 1
        return real_ds(folder)

    def load_target(spec, base=None):
        calls["load_target"].append(spec)
        return real_t(spec, base=base)

    def detect_markers(image, target, path=None, **kw):
        calls["detect"].append(path)
        return real_d(image, target, path=path, **kw)

    monkeypatch.setattr(pds, "load_dataset", load_dataset)
    monkeypatch.setattr(pds, "load_target", load_target)
    monkeypatch.setattr(pcorr._dm, "detect_markers", detect_markers)
    monkeypatch.setattr(pp, "_CACHE", {})
    return calls


def test_calibrate_reads_manifest_and_target_once_and_only_calibration_images(quick_ds, counted):
    cam = pp.calibrate_dataset(quick_ds, "mc", "k1-k2")
    assert counted["load_dataset"] == 1
    assert counted["load_target"] == ["stepped-field"]
    assert counted["detect"] == ["cal_00.png", "cal_01.png", "cal_02.png", "cal_03.png"]
    assert [p["path"] for p in cam["poses"]] == counted["detect"]
    # evaluate after it: the glass-field images only, each once
    counted["detect"].clear()
    counted["load_target"].clear()
    ev = pp.evaluate_dataset(quick_ds, cam)
    assert counted["detect"] == ["eval_00.png", "eval_01.png", "eval_02.png", "eval_03.png"]
    assert counted["load_target"] == ["glass-field"]
    assert ev["recon_error_um"]["n_points"] > 0


def test_correspondences_are_reused_for_a_subset_of_roles(quick_ds, counted):
    job = pds.open_dataset(quick_ds)
    every = pp.correspondences_of(job, roles=("calibration", "evaluation"))
    n = len(counted["detect"])
    assert n == 8
    ev = pp.correspondences_of(job, roles=("evaluation",))
    assert len(counted["detect"]) == n  # no second detection
    assert [im.path for im in ev["images"]] == [im.path for im in every["images"]
                                              if im.role == "evaluation"]


_NEW_PROCESS = """
import json, sys
from microcal.pipeline import correspond as pcorr, perspective as pp
calls = []
real = pcorr._dm.detect_markers
def counted(image, target, path=None, **kw):
    calls.append(path)
    return real(image, target, path=path, **kw)
pcorr._dm.detect_markers = counted
ev = pp.evaluate_dataset(sys.argv[1], sys.argv[2])
print(json.dumps({"detected": calls, "recon_error_um": ev["recon_error_um"]}))
"""


def test_a_second_command_reads_the_detections_from_disk(quick_ds, counted, tmp_path, monkeypatch):
    """calibrate, then evaluate (a new process each time): every image is
    detected once; the second evaluate and a second calibrate detect nothing
    and give the same figures."""
    import json
    import os
    import subprocess
    import sys

    monkeypatch.setenv("MICROCAL_CACHE_DIR", str(tmp_path / "cache"))
    cam = pp.calibrate_dataset(quick_ds, "mc", "k1-k2")
    assert counted["detect"] == ["cal_00.png", "cal_01.png", "cal_02.png", "cal_03.png"]
    pp._CACHE.clear()  # what a new process starts with
    ev1 = pp.evaluate_dataset(quick_ds, cam)
    assert counted["detect"][4:] == ["eval_00.png", "eval_01.png", "eval_02.png", "eval_03.png"]
    counted["detect"].clear()
    pp._CACHE.clear()
    cam2 = pp.calibrate_dataset(quick_ds, "mc", "k1-k2")
    assert counted["detect"] == []
    assert cam2["K"] == cam["K"] and cam2["repro_error_px"] == cam["repro_error_px"]
    cam_path = tmp_path / "camera.json"
    cam_path.write_text(json.dumps(cam))
    src = str(Path(pp.__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", _NEW_PROCESS, str(quick_ds), str(cam_path)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["detected"] == []
    for key in ("mean", "rms", "xy", "z"):
        assert out["recon_error_um"][key] == pytest.approx(ev1["recon_error_um"][key], rel=1e-12)


def test_the_cache_key_changes_with_the_image_bytes_and_the_target(tmp_path, monkeypatch):
    from microcal.pipeline import cache
    from microcal.targets import load_target

    monkeypatch.setenv("MICROCAL_CACHE_DIR", str(tmp_path / "cache"))
    a = tmp_path / "a.png"
    a.write_bytes(b"\x89PNG not really an image")
    b = tmp_path / "b.png"
    b.write_bytes(a.read_bytes() + b"\x00")
    sf, gf = load_target("stepped-field"), load_target("glass-field")
    assert cache.marker_key(a, sf) == cache.marker_key(a, sf)
    assert len({cache.marker_key(a, sf), cache.marker_key(b, sf), cache.marker_key(a, gf)}) == 3
    assert cache.marker_key(tmp_path / "missing.png", sf) is None  # its reader says why
    monkeypatch.setenv("MICROCAL_CACHE_DIR", "off")
    assert cache.marker_key(a, sf) is None and cache.load_markers(None, "a.png") is None
