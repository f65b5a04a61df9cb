"""Stage positions read the wrong way (a stage that moves the board, swapped
axes) and images listed against another's stage position are found from the
images themselves, before any reconstruction."""

import numpy as np
import pytest

from microcal.measure.stage_check import READINGS, motion_scores, neighbour_scores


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
    return ims, cams, d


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
    ims, cams, _ = board
    pairs, sc, _ = motion_scores(ims, cams)
    assert len(pairs) == 2 and set(sc) == set(READINGS)
    assert sc["as given"] > 0.8
    assert all(sc["as given"] - v > 0.2 for k, v in sc.items() if k != "as given" and np.isfinite(v)), sc


@pytest.mark.parametrize("reading", ["x and y negated", "x negated", "y negated", "x and y swapped"])
def test_a_stage_read_the_wrong_way_is_found(board, reading):
    # positions given as a stage read through `reading` would give them: the
    # images agree where that reading puts the board, not where they do
    ims, cams, _ = board
    given = _moved(cams, READINGS[reading])
    sc = motion_scores(ims, given).scores
    best = max((k for k in sc if np.isfinite(sc[k])), key=sc.get)
    assert best == reading and sc[best] > 0.8 and sc[best] - sc["as given"] > 0.2, sc


def test_every_neighbour_pair_agrees_where_its_stage_positions_say(board):
    ims, cams, _ = board
    sc = neighbour_scores(ims, cams)
    assert set(sc) == {(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)}      # a 2 x 2 grid: rows, columns, diagonals
    assert min(sc.values()) > 0.8, sc         # (0.88 to 0.99 measured)
    assert all(max(v for k, v in sc.items() if i in k) > 0.9 for i in range(4)), sc


def _records(names, cams):
    from pathlib import Path
    from types import SimpleNamespace

    return [SimpleNamespace(path=Path(n), stage_xy_mm=np.asarray(c.C, float)[:2]) for n, c in zip(names, cams)]


def test_two_images_swapped_are_named(board):
    # the images of the first and last stage positions listed the other way
    # round: the pairs with either of them disagree, the others agree
    from microcal.errors import InputError
    from microcal.pipeline.inspect import _check_image_order

    ims, cams, _ = board
    swapped = [ims[3], ims[1], ims[2], ims[0]]
    sc = neighbour_scores(swapped, cams)
    assert sc[(1, 2)] > 0.9
    assert all(v < 0.75 for k, v in sc.items() if k != (1, 2)), sc
    names = ["board_03.png", "board_01.png", "board_02.png", "board_00.png"]
    with pytest.raises(InputError, match="images' order") as e:
        _check_image_order(swapped, cams, _records(names, cams), "dataset.json")
    assert "board_03.png" in str(e.value) and "board_00.png" in str(e.value) and "board_01.png" not in str(e.value)
    # in order, nothing to say
    _check_image_order(ims, cams, _records(["a.png", "b.png", "c.png", "d.png"], cams), "dataset.json")


def test_swapped_images_on_the_command_line(board, tmp_path, one_line_error):
    import json
    import shutil

    from _cli import run_cli

    _, cams, d = board
    d2 = tmp_path / "swapped"
    shutil.copytree(d, d2)
    m = json.loads((d2 / "dataset.json").read_text())
    m["images"][0]["path"], m["images"][3]["path"] = m["images"][3]["path"], m["images"][0]["path"]
    (d2 / "dataset.json").write_text(json.dumps(m))
    c = cams[0].to_dict()
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"model": "pinhole", "version": 1, "image_size": c["image_size"], "K": c["K"],
                               "distortion": c["distortion"], "poses": [{"path": "true", "R": c["R"], "C": c["C"]}]}))
    one_line_error(run_cli("inspect", d2, "--camera", cam, "--out", tmp_path / "o"), "dataset.json",
                   m["images"][0]["path"], m["images"][3]["path"], "images' order")
    assert not (tmp_path / "o").exists()


def test_the_textured_scores_are_the_scores_at_the_textured_threshold(board):
    # one pass gives both: each reading's textured score is its score where
    # every pair's patch spreads by MIN_PATCH_SD or more, NaN otherwise; the
    # same as scoring that reading again with patches plainer than that refused
    from microcal.measure.stage_check import MIN_PATCH_SD

    ims, cams, _ = board
    # every image but the first plain grey: each pair's patch (cut from its
    # later image) has no texture
    flat = [np.full_like(im, 128) if k else im for k, im in enumerate(ims)]
    for images in (ims, flat):
        m = motion_scores(images, cams)
        again = motion_scores(images, cams, min_sd=MIN_PATCH_SD).scores
        assert set(m.textured) == set(READINGS)
        for k in READINGS:
            assert np.isnan(m.textured[k]) == np.isnan(again[k]), (k, m.textured[k], again[k])
            if np.isfinite(again[k]):
                assert m.textured[k] == again[k]
    # an image with no texture at all gives no evidence, and no score
    m = motion_scores(flat, cams)
    assert all(np.isnan(v) for v in m.textured.values()), m.textured
