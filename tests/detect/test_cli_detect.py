"""``microcal detect`` and ``pipeline.detect.detect_dataset``: markers JSON,
overlays, exit code 2 with one line on stderr for bad input."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _sim import render  # noqa: E402

from microcal.errors import DetectionError  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from microcal.io import write_dataset, write_image

    d = tmp_path_factory.mktemp("ds")
    img, truth, _ = render("10mm-2.4", "stepped-field", seed=11, image_size=(1024, 1024))
    write_image(d / "cal_00.png", img)
    write_image(d / "black.png", np.zeros((1024, 1024), np.uint8))
    write_dataset(d, {"kind": "perspective", "target": "stepped-field",
                      "camera": {"pixel_pitch_um": 5.5, "image_size": [1024, 1024]},
                      "images": [{"path": "cal_00.png", "role": "calibration"},
                                 {"path": "black.png", "role": "calibration"}]})
    n_vis = sum(1 for m in truth["markers"] if m["visible"])
    return d, n_vis


def test_detect_dataset_json_format_and_overlays(dataset, tmp_path):
    from microcal.pipeline.detect import detect_dataset

    d, n_vis = dataset
    seen = []
    res = detect_dataset(d, overlay_dir=tmp_path / "ov", progress=lambda i, n, p: seen.append((i, n)))
    assert seen == [(0, 2), (1, 2)]
    good, bad = res["images"]
    assert good["path"] == "cal_00.png" and len(good["markers"]) == n_vis
    assert set(good["markers"][0]) >= {"u", "v", "kind", "area_px", "axes_px", "angle_deg"}
    assert {"scale", "timings_s", "centre"} <= set(good)
    assert "biased" in good["centre"]
    assert "black" in bad["error"] and bad["markers"] == []
    assert res["n_failed"] == 1
    assert (tmp_path / "ov" / "cal_00.png").stat().st_size > 1000
    with pytest.raises(DetectionError, match="black"):
        detect_dataset([d / "black.png"], target="stepped-field")


def test_cli_detect_out_and_json(dataset, tmp_path, capsys):
    cli = pytest.importorskip("microcal.cli")
    d, n_vis = dataset
    out = tmp_path / "markers.json"
    rc = cli.main(["detect", str(d / "cal_00.png"), "--target", "stepped-field", "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    summary = json.loads(cap.out)
    assert summary["markers_per_image"]["cal_00.png"] == n_vis
    m = json.loads(out.read_text())
    assert len(m["images"][0]["markers"]) == n_vis


@pytest.mark.parametrize("which", ["black", "wrong-target", "missing"])
def test_cli_detect_bad_input_exit_2_no_traceback(dataset, tmp_path, capsys, which):
    cli = pytest.importorskip("microcal.cli")
    d, _ = dataset
    args = {
        "black": [str(d / "black.png"), "--target", "stepped-field"],
        "wrong-target": [str(d / "cal_00.png"), "--target", "glass-field"],
        "missing": [str(tmp_path / "nope.png"), "--target", "stepped-field"],
    }[which]
    rc = cli.main(["detect", *args, "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    last = [ln for ln in err.splitlines() if ln.startswith("microcal: error")]
    assert len(last) == 1, err
