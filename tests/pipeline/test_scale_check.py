"""A calibration whose principal distance contradicts the lens, or whose scale
contradicts the stage moves, is refused (or written marked failed with
--force); judged against the simulator's truth."""

from __future__ import annotations

import copy
import inspect
import json
import shutil

import pytest

from microcal.cli import main
from microcal.errors import ResultCheckError
from microcal.pipeline.perspective import calibrate_dataset


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from microcal.pipeline.correspond import correspond_dataset
    from microcal.simulate.scenes import simulate_perspective

    d = tmp_path_factory.mktemp("scale") / "good"
    simulate_perspective(d, "10mm-5.9", seed=3, quick=True, zhang_views=0)
    truth = json.loads((d / "truth.json").read_text())
    return d, truth, correspond_dataset(d, roles=("calibration",))


def _fx_true(truth) -> float:
    return truth["cameras"]["calibration"]["K"][0][0]


def _variant(d, tmp_path, name, edit):
    v = tmp_path / name
    shutil.copytree(d, v)
    man = json.loads((v / "dataset.json").read_text())
    edit(v, man)
    (v / "dataset.json").write_text(json.dumps(man))
    return v


def test_good_calibration_agrees_with_lens_and_stage(sim):
    d, truth, corr = sim
    cam = calibrate_dataset(d, correspondences=corr)
    rec = cam["scale_check"]
    assert rec["not_checked"] == []
    assert abs(rec["stage_over_calibrated_scale"] - 1) < 0.02
    # the thin-lens figure is an independent estimate of the simulator's principal distance
    assert rec["principal_distance_thin_lens_px"] == pytest.approx(_fx_true(truth), rel=0.02)
    assert cam["K"][0][0] == pytest.approx(_fx_true(truth), rel=0.02)


def test_heights_five_times_too_small_are_refused(sim, tmp_path, capsys):
    """The 531 px for 2644 case: the stepped field's heights / 5 give a
    self-consistent calibration five times off, which only the lens reveals."""
    from microcal.targets.dots import stepped_field

    d, truth, _ = sim
    heights = [h / 5 for h in inspect.signature(stepped_field).parameters["heights_mm"].default]

    def edit(v, man):
        (v / "target.json").write_text(json.dumps({"target": "stepped-field", "params": {"heights_mm": heights}}))
        man["target"] = "target.json"

    v = _variant(d, tmp_path, "heights", edit)
    out = tmp_path / "cam.json"
    assert main(["calibrate", str(v), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "contradicts the lens" in err[-1] and "Traceback" not in "\n".join(err)
    assert not out.exists()
    assert main(["calibrate", str(v), "--out", str(out), "--force"]) == 0
    cam = json.loads(out.read_text())
    assert cam["status"] == "failed" and any("contradicts the lens" in p for p in cam["failed_checks"])
    # the wrong answer the check stops: a fifth of the truth, with a good reprojection error
    assert cam["K"][0][0] == pytest.approx(_fx_true(truth) / 5, rel=0.05)
    assert cam["repro_error_px"]["rms"] < 0.1
    assert cam["scale_check"]["principal_distance_thin_lens_px"] == pytest.approx(_fx_true(truth), rel=0.02)


def test_stage_in_micrometres_is_refused(sim, tmp_path):
    d, _, corr = sim

    def edit(v, man):
        for im in man["images"]:
            if im.get("stage_xy_mm") is not None:
                im["stage_xy_mm"] = [1000 * x for x in im["stage_xy_mm"]]

    v = _variant(d, tmp_path, "stage", edit)
    with pytest.raises(ResultCheckError, match="stage moves show an image scale"):
        calibrate_dataset(v, correspondences=copy.deepcopy(corr))


def test_without_a_focal_length_the_lens_check_is_named_as_not_made(sim, tmp_path):
    d, _, corr = sim
    v = _variant(d, tmp_path, "nolens", lambda v, man: man.pop("lens", None))
    cam = calibrate_dataset(v, correspondences=copy.deepcopy(corr))
    assert any(s.startswith("thin lens") for s in cam["scale_check"]["not_checked"])
    # a stated focal length is used instead of a preset's
    v2 = _variant(d, tmp_path, "focal", lambda v, man: (man.pop("lens", None),
                                                        man["camera"].update(focal_length_mm=2.0)))
    with pytest.raises(ResultCheckError, match="a 2 mm lens"):
        calibrate_dataset(v2, correspondences=copy.deepcopy(corr))
