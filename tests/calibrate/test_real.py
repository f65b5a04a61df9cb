"""Real photographs (tests/data/real): our solver against OpenCV on the same
chessboard corners, and the Zhang baseline against OpenCV's own calibration
file.  Skips when the data folder is absent."""

import os
from pathlib import Path

import numpy as np
import pytest
import cv2

from microcal.calibrate.methods import calibrate, detect_chessboard

# the real photographs of tests/data/real (MICROCAL_REAL_DATA: another folder of the same layout)
REAL = Path(os.environ.get("MICROCAL_REAL_DATA") or Path(__file__).resolve().parents[1] / "data" / "real")
CHESS = REAL / "opencv-chessboard"


@pytest.fixture(scope="module")
def chess_views():
    files = sorted(CHESS.glob("left*.jpg"))
    if len(files) < 13:
        pytest.skip(f"real chessboard images not found in {CHESS}")
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    views = detect_chessboard(imgs, (9, 6), 1.0, paths=[f.name for f in files])
    assert len(views) == 13
    return views


def test_mc_reproduces_opencv_on_real_chessboard(chess_views):
    objp = [v.xyz.astype(np.float32) for v in chess_views]
    imgp = [v.uv.astype(np.float32) for v in chess_views]
    rms, K, dist, _, _ = cv2.calibrateCamera(objp, imgp, (640, 480), None, None)
    res = calibrate(chess_views, "mc", "opencv", (640, 480))
    for a, b in [(res.K[0, 0], K[0, 0]), (res.K[1, 1], K[1, 1]), (res.K[0, 2], K[0, 2]),
                 (res.K[1, 2], K[1, 2])]:
        assert abs(a / b - 1) < 5e-4  # 0.05 %
    assert abs(res.repro_error_px["rms"] - rms) < 1e-3
    assert res.std["fx"] > 0 and res.bundle.success


def test_zhang_reproduces_opencv_reference_file(chess_views):
    fs = cv2.FileStorage(str(CHESS / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    Kref = fs.getNode("camera_matrix").mat()
    fs.release()
    sq = 0.025  # the file's square size (m); intrinsics do not depend on it
    views = [type(v)(v.path, v.ids, v.uv, v.xyz * sq) for v in chess_views]
    z = calibrate(views, "zhang", "opencv", (640, 480), zhang_flags=cv2.CALIB_FIX_ASPECT_RATIO)
    assert abs(z.K[0, 0] - Kref[0, 0]) < 0.5
    assert abs(z.K[0, 2] - Kref[0, 2]) < 0.5
    assert abs(z.K[1, 2] - Kref[1, 2]) < 0.5


def test_zhang_covariance_is_opencvs_with_the_focal_lengths_tied(chess_views):
    """OpenCV gives standard deviations, not correlations: the covariance is
    their squares on the diagonal, fx and fy one parameter (aspect ratio
    held), so fully correlated."""
    res = calibrate(chess_views, "zhang", "k1-k2", (640, 480))
    cov = res.to_dict()["covariance"]
    names, M = cov["names"], np.array(cov["matrix"])
    assert names[:4] == ["fx", "fy", "cx", "cy"]
    np.testing.assert_allclose(np.sqrt(np.diag(M)), [res.std[n] for n in names], rtol=1e-12)
    assert M[0, 1] == pytest.approx(M[0, 0]) and M[0, 1] == pytest.approx(M[1, 1])
    off = M - np.diag(np.diag(M))
    off[0, 1] = off[1, 0] = 0.0
    assert not off.any()
