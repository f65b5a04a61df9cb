"""Fixtures shared by the measurement tests."""

import pytest


@pytest.fixture(scope="session")
def small_board(tmp_path_factory):
    """A simulated 2 x 1 board of 640 x 640 images (5 and 50 nl deposits, no
    defects) with its truth, true cameras and images: the deposit fit's and
    its compiled kernel's tests fit the same windows."""
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import read_image, read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("capfit")
    simulate_board(d, grid=(2, 1), image_size=(640, 640), step_mm=3.9, seed=5, volumes_nl=(5.0, 50.0),
                   defect_rate=0.0)
    tr = read_json(d / "truth.json")
    cams = [PinholeCamera.from_dict(im["camera"]) for im in tr["images"]]
    imgs = [read_image(d / im["path"]) for im in tr["images"]]
    return tr, cams, imgs
