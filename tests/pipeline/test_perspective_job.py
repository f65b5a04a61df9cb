"""The perspective job reads what it needs once: ``calibrate`` loads the
manifest once, builds each target once and detects only the calibration
images; ``evaluate`` after it detects only the glass-field images, so no
image is detected twice."""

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
    assert [im["path"] for im in ev["images"]] == [im["path"] for im in every["images"]
                                                  if im["role"] == "evaluation"]
