"""The stage checks on a board far from the depth the bench focuses on and
is calibrated for (``simulate_board(z_mm=...)``: the camera where it was,
the board raised or lowered 1 mm, beyond the 743 um depth of field, its
blur ~2 px on these 768 x 768 images, which are not reduced): the
positions as given still agree, each wrong reading of the stage and two
swapped images are still found (the checks search +-2 mm of depth)."""

import numpy as np
import pytest

from microcal.measure.stage_check import READINGS, motion_scores, neighbour_scores


@pytest.fixture(scope="module", params=[-1.0, 1.0])
def board(request, tmp_path_factory):
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import load_dataset, read_image, read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("stage_depth") / "board"
    # (one ray per pixel: the scores below are the same to the printed digit
    # as with 3 x 3, in a sixth of the time)
    simulate_board(d, grid=(2, 2), image_size=(768, 768), step_mm=2.3, seed=5, defect_rate=0.0,
                   z_mm=request.param, supersample=1)
    tr = read_json(d / "truth.json")
    assert tr["board"]["z_mm"] == request.param
    ims = [read_image(r.path) for r in load_dataset(d).images]
    # the cameras as the calibration places them: the simulator's, which
    # focus on Z = 0.05 mm (the board is at Z = z_mm)
    cams = [PinholeCamera.from_dict(im["camera"]) for im in tr["images"]]
    return ims, cams


def test_the_positions_as_given_agree_at_a_far_depth(board):
    ims, cams = board
    sc = motion_scores(ims, cams).scores
    assert sc["as given"] > 0.8
    assert all(sc["as given"] - v > 0.2 for k, v in sc.items() if k != "as given" and np.isfinite(v)), sc
    assert min(neighbour_scores(ims, cams).values()) > 0.8


@pytest.mark.parametrize("reading", ["x and y negated", "x negated", "y negated", "x and y swapped"])
def test_a_stage_read_the_wrong_way_is_found_at_a_far_depth(board, reading):
    # the positions a stage read through `reading` would give: the images
    # agree where that reading puts the board, by 0.2 or more over as given
    # (what the inspection stops on; with a patch of 48 px on these
    # unreduced images, one deposit, y negated scored 0.71-0.76 against
    # 0.86-0.90 here, stage_check.HALF_PX)
    ims, cams = board
    c0 = np.asarray(cams[0].C, float)
    M = READINGS[reading]
    given = [c.with_pose(c.R, np.r_[c0[:2] + np.linalg.solve(M, np.asarray(c.C, float)[:2] - c0[:2]), c.C[2]])
             for c in cams]
    sc = motion_scores(ims, given).scores
    best = max((k for k in sc if np.isfinite(sc[k])), key=sc.get)
    assert set(sc) == set(READINGS)
    assert best == reading and sc[best] > 0.8 and sc[best] - sc["as given"] > 0.2, sc


def test_two_swapped_images_are_found_at_a_far_depth(board):
    from pathlib import Path
    from types import SimpleNamespace

    from microcal.errors import InputError
    from microcal.pipeline.inspect import _check_image_order

    ims, cams = board
    recs = [SimpleNamespace(path=Path(n), stage_xy_mm=np.asarray(c.C, float)[:2])
            for n, c in zip(["board_03.png", "board_01.png", "board_02.png", "board_00.png"], cams)]
    with pytest.raises(InputError, match="images' order"):
        _check_image_order([ims[3], ims[1], ims[2], ims[0]], cams, recs, "dataset.json")
