"""Stage positions read the wrong way (a stage that moves the board, swapped
axes) are found from the images themselves, before any reconstruction."""

import numpy as np
import pytest

from microcal.measure.stage_check import READINGS, motion_scores


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import load_dataset, read_image, read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("stage_check") / "board"
    simulate_board(d, grid=(2, 2), image_size=(768, 768), step_mm=2.3, seed=5, defect_rate=0.0)
    tr = read_json(d / "truth.json")
    ims = [read_image(r.path) for r in load_dataset(d).images]
    # the true cameras (the simulator's), and the stage moves between them
    cams = [PinholeCamera.from_dict(im["camera"]) for im in tr["images"]]
    return ims, cams


def _moved(cams, M):
    """The cameras with their moves from the first one read through ``M``."""
    c0 = np.asarray(cams[0].C, float)
    out = []
    for c in cams:
        C = np.asarray(c.C, float).copy()
        C[:2] = c0[:2] + np.linalg.solve(M, C[:2] - c0[:2])
        out.append(c.with_pose(c.R, C))
    return out


def test_the_true_stage_reading_is_the_one_the_images_agree_with(board):
    ims, cams = board
    pairs, sc = motion_scores(ims, cams)
    assert len(pairs) == 2 and set(sc) == set(READINGS)
    assert sc["as given"] > 0.8
    assert all(sc["as given"] - v > 0.2 for k, v in sc.items() if k != "as given" and np.isfinite(v)), sc


@pytest.mark.parametrize("reading", ["x and y negated", "x negated", "y negated", "x and y swapped"])
def test_a_stage_read_the_wrong_way_is_found(board, reading):
    # positions given as a stage read through `reading` would give them: the
    # images agree where that reading puts the board, not where they do
    ims, cams = board
    given = _moved(cams, READINGS[reading])
    _, sc = motion_scores(ims, given)
    best = max((k for k in sc if np.isfinite(sc[k])), key=sc.get)
    assert best == reading and sc[best] > 0.8 and sc[best] - sc["as given"] > 0.2, sc
