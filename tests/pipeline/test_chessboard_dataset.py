"""A user's ordinary chessboard dataset goes through `microcal calibrate` (zhang
and our mc) and matches OpenCV's own calibration of the same views."""

import json
import os

import numpy as np
import pytest

from microcal.cli import main
from microcal.io import read_opencv_yaml


@pytest.fixture
def chess_dataset(real_data, tmp_path):
    src = real_data / "opencv-chessboard"
    imgs = sorted(src.glob("left*.jpg"))
    m = {"kind": "perspective", "target": "chessboard-9x6", "camera": {"image_size": [640, 480]},
         "allow_outside": True,  # the images stay in the real-data folder
         "images": [{"path": os.path.relpath(p, tmp_path), "role": "zhang"} for p in imgs]}
    (tmp_path / "dataset.json").write_text(json.dumps(m))
    return tmp_path, read_opencv_yaml(src / "left_intrinsics.yml")


@pytest.mark.parametrize("method", ["zhang", "mc"])
def test_chessboard_dataset_matches_opencv_file(chess_dataset, method, capsys):
    root, ref = chess_dataset
    out = root / f"cam_{method}.json"
    yml = root / f"cam_{method}.yml"
    assert main(["calibrate", str(root), "--method", method, "--lens", "opencv", "--out", str(out),
                 "--opencv-yaml", str(yml)]) == 0
    cam = json.loads(out.read_text())
    K, Kref = np.array(cam["K"]), ref["camera_matrix"]
    # left_intrinsics.yml was made with CALIB_FIX_ASPECT_RATIO and OpenCV 4's corners (about 0.2 px away)
    assert abs(K[0, 0] - Kref[0, 0]) < 0.5 and abs(K[1, 1] - Kref[1, 1]) < 0.5
    assert abs(K[0, 2] - Kref[0, 2]) < 0.5 and abs(K[1, 2] - Kref[1, 2]) < 0.5
    assert cam["repro_error_px"]["rms"] == pytest.approx(0.3926, abs=0.03)
    assert read_opencv_yaml(yml)["camera_matrix"].shape == (3, 3)


def test_chessboard_dataset_refuses_field_methods(chess_dataset, capsys):
    root, _ = chess_dataset
    assert main(["calibrate", str(root), "--method", "mcco", "--out", str(root / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "chessboard-only" in err and "Traceback" not in err
    assert not (root / "x.json").exists()
