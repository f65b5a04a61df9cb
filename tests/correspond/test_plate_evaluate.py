"""`microcal evaluate` on a plate dataset: evaluation images of a second plate
(its own manufacturing deviations) taken with the camera moved parallel to
it by a stage, triangulated with the calibrated camera (H Sec. 2.6); and the
clear refusal when the evaluation views cannot be triangulated (a fixed
camera that only saw the plate move along its normal). Truth from the
simulator."""

import json

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.io import write_json
from microcal.pipeline.perspective import calibrate_dataset, evaluate_dataset
from microcal.simulate.scenes import simulate_scene
from _cli import run_cli


@pytest.fixture(scope="module")
def plate(tmp_path_factory):
    out = tmp_path_factory.mktemp("plate-eval")
    simulate_scene(out, "plate-oblique", seed=2, artefacts=False, n_planes=2, n_evaluation=2)
    cam = calibrate_dataset(out, "mc", "k1-k2")
    write_json(out / "cam.json", cam)
    from microcal.pipeline.dataset import open_dataset
    from microcal.pipeline.perspective import correspondences_of

    corr = correspondences_of(open_dataset(out), roles=("evaluation",))
    write_json(out / "corr_eval.json", corr)
    return out, corr


def test_evaluate_a_plate_dataset_end_to_end(plate):
    plate, corr = plate
    truth = json.loads((plate / "truth.json").read_text())
    ev = evaluate_dataset(plate, plate / "cam.json", correspondences=corr)
    assert ev["images_not_used"] == []
    assert ev["n_images"] == 2 and ev["n_points"] > 40
    rms = ev["recon_error_um"]["rms"]
    # the triangulation's own scale: 0.02 px centres at 500 mm / 6400 px over
    # a 20-28 mm baseline put depth at ~20-40 um
    assert 5.0 < rms < 60.0
    assert 0.5 < ev["predicted_um"]["rms_um"] / rms < 2.0
    # the plate's true deviations are those of the second plate, not the first
    assert truth["evaluation_field_true"]["xyz"] != truth["field_true"]["xyz"]


def test_evaluation_views_without_a_baseline_are_refused(plate, tmp_path):
    import shutil

    plate, corr = plate
    data = tmp_path / "nostage"
    shutil.copytree(plate, data)
    man = json.loads((data / "dataset.json").read_text())
    # no stage positions, as many evaluation images as calibration planes:
    # placed by order at the planes' poses, which differ along the normal only
    for im in man["images"]:
        im.pop("stage_xy_mm", None)
    (data / "dataset.json").write_text(json.dumps(man))
    with pytest.raises(InputError, match="stage_xy_mm"):
        evaluate_dataset(data, plate / "cam.json", correspondences=corr)
    # a camera calibrated without stage positions: the same refusal from the command line
    cam = json.loads((plate / "cam.json").read_text())
    r = run_cli("evaluate", data, "--camera", plate / "cam.json", "--correspondences", plate / "corr_eval.json",
                "--json")
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if "error" in ln]
    assert len(lines) == 1 and "too few to triangulate" in lines[0] and "Traceback" not in r.stderr
    assert np.isfinite(cam["repro_error_px"]["rms"])
