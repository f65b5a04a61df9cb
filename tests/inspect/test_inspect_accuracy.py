"""The whole inspection chain on one simulated 2 x 2 board against the
simulator's truth: the accuracy figures of docs/inspection.md on a small
scale (the true camera; the bench's nine boards use our MCCo camera)."""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    from microcal.io import read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("acc") / "board"
    # 1536 x 1536 crops, the bench's 6.2 mm stage step (the parallax a height
    # makes grows with the baseline), 1 um stage errors
    simulate_board(d, grid=(2, 2), image_size=(1536, 1536), step_mm=6.2, seed=11, volumes_nl=(5.0, 20.0, 50.0),
                   defect_rate=0.2, defects=("missing", "volume-50", "volume-150"))
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    st0 = tr["images"][0]["stage_xy_mm"]       # the calibration's stage position: the manifest's
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[st0])
    return d, cam, tr


@pytest.fixture(scope="module")
def run(board):
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, tr = board
    return inspect_dataset(d, cam), tr


def _good_volume_errors(res, tr):
    truth = {t["id"]: t for t in tr["deposits"]}
    good = [r for r in res["results"] if truth[r.id]["defect"] == "none" and "not-seen" not in r.flags]
    return np.array([r.volume_nl / truth[r.id]["volume_nl"] - 1 for r in good])


def test_the_blur_correction_takes_out_the_volume_bias(board, run):
    """With ``blur_mm`` the simulator's imaging blur (its PSF and the pixel:
    what a knife-edge image would show), the cap fit undoes the blur's
    lowering of the caps: measured on this board, mean volume error
    -0.33 % -> -0.02 %, RMS 0.70 % -> 0.57 % over 40 good deposits."""
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import render_blur_mm

    d, cam, tr = board
    blur = render_blur_mm(tr)
    assert 0.005 < blur < 0.009          # 7.09 um on the 10mm-5.9 bench
    res = inspect_dataset(d, cam, blur_mm=blur)
    assert res["blur_um"] == pytest.approx(1000 * blur)
    e0, e1 = _good_volume_errors(run[0], tr), _good_volume_errors(res, tr)
    assert e0.size == e1.size >= 15
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert np.mean(e0) < -0.002            # the blur's bias without the correction
    assert abs(np.mean(e1)) < 0.001
    assert rms(e1) < rms(e0)


def test_the_chain_measures_the_deposits(run):
    res, tr = run
    truth = {t["id"]: t for t in tr["deposits"]}
    good = [r for r in res["results"] if truth[r.id]["defect"] == "none" and "not-seen" not in r.flags]
    assert len(good) >= 15
    ve = np.array([r.volume_nl / truth[r.id]["volume_nl"] - 1 for r in good])
    he = np.array([r.height_max_um - truth[r.id]["height_um"] for r in good])
    ce = np.array([1000 * np.hypot(r.centroid_x_mm - truth[r.id]["centroid_mm"][0],
                                   r.centroid_y_mm - truth[r.id]["centroid_mm"][1]) for r in good])
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert all(r.method == "cap-fit" for r in good)
    # measured: 0.69 %, 0.53 um, 1.39 um over 40 good deposits of 5-50 nl
    assert rms(ve) < 0.015
    assert rms(he) < 1.0           # um
    assert rms(ce) < 2.5           # um
    # the stated volume uncertainty is near the truth (measured RMS of error / u: 1.27)
    u = np.array([r.volume_u_pct * r.volume_nominal_nl / 100 / r.volume_nl for r in good])
    assert np.all(np.isfinite(u)) and np.all(u > 0)
    assert 0.5 < rms(ve / u) < 2.0
    assert not any(r.flags for r in good)
    # the stage errors were estimated (1 um sd on this bench) and reported
    sc = np.array(res["stage_correction_um"])
    assert sc.shape == (4, 2) and np.abs(sc).max() < 5.0


def test_every_missing_deposit_is_flagged(run):
    res, tr = run
    kind = {t["id"]: t["defect"] for t in tr["deposits"]}
    miss = [r for r in res["results"] if kind[r.id] == "missing" and "not-seen" not in r.flags]
    assert miss and all(r.flags == ["missing"] for r in miss)


def test_every_50_and_150_percent_deposit_is_flagged_at_the_default_window(run):
    # the defects sit exactly on the 50-150 % window: the guard bands flag them
    res, tr = run
    kind = {t["id"]: t["defect"] for t in tr["deposits"]}
    want = {"volume-50": "insufficient", "volume-150": "excess"}
    bad = [r for r in res["results"] if kind[r.id] in want and "not-seen" not in r.flags]
    assert len(bad) >= 6
    assert all(want[kind[r.id]] in r.flags for r in bad), [(kind[r.id], r.volume_pct, r.flags) for r in bad]


@pytest.fixture(scope="module")
def union_board(tmp_path_factory):
    """A 3 x 3 stage grid over a board larger than the views' common area,
    the true camera, and its inspection in one area."""
    from microcal.io import read_json
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("union") / "board"
    simulate_board(d, grid=(3, 3), image_size=(768, 768), step_mm=2.6, seed=12, volumes_nl=(5.0, 20.0, 50.0),
                   area="union", defect_rate=0.0)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
    return d, cam, tr, inspect_dataset(d, cam, blur_mm=0.0, tile_mm=0)


def _volume_rms(run, tr):
    truth = {t["id"]: t for t in tr["deposits"]}
    seen = [r for r in run["results"] if "not-seen" not in r.flags]
    e = np.array([r.volume_nl / truth[r.id]["volume_nl"] - 1 for r in seen])
    return seen, float(np.sqrt(np.mean(e * e)))


def test_a_board_larger_than_what_every_view_sees(union_board):
    """Most cells are seen by two to four of the nine views.  Measured:
    1.35 % RMS volume error over 25 good deposits, none flagged (before the
    texture was averaged over the views that see a cell, 38 % and five
    good deposits flagged missing or insufficient)."""
    d, cam, tr, run = union_board
    seen, rms = _volume_rms(run, tr)
    assert len(seen) >= 20
    assert rms < 0.025
    assert not any(r.flags for r in seen)
    assert run["stage_correction_um"] is not None      # every view registered over the pairs


def test_a_board_inspected_in_tiles(union_board, monkeypatch, tmp_path):
    """The same board in four tiles of 3.5 mm (each with the images that
    reach it, the stage registered over the whole board at once): every
    deposit measured once, by the tile its centre lies in, as well as in
    one area (measured: 1.25 % against 1.35 % RMS, volumes within 0.35 nl,
    0.7 %, of the one-area run's), and one height map on one grid."""
    from microcal.pipeline import inspect as pi

    d, cam, tr, one = union_board
    run = pi.inspect_dataset(d, cam, blur_mm=0.0, tile_mm=3.5)
    assert len(run["tiles"]) == 4
    assert sum(t["deposits"] for t in run["tiles"]) == len(run["results"]) == len(one["results"])
    assert [r.id for r in run["results"]] == [r.id for r in one["results"]]
    seen, rms = _volume_rms(run, tr)
    assert len(seen) >= 20 and rms < 0.025
    assert not any(r.flags for r in seen)
    a = np.array([r.volume_nl for r in one["results"]])
    b = np.array([r.volume_nl for r in run["results"]])
    np.testing.assert_allclose(b, a, rtol=0.01)
    assert run["stage_correction_um"] is not None
    assert run["hmap"].grid == one["hmap"].grid
    assert np.isfinite(run["hmap"].z_mm).mean() > 0.99
    # its files as one area's, with each tile's square, images and plane
    import json

    pi.write_outputs(tmp_path / "out", run)
    doc = json.loads((tmp_path / "out" / "deposits.json").read_text())
    assert len(doc["tiles"]) == 4 and all(t["images"] and np.isfinite(t["z_board_mm"]) for t in doc["tiles"])
    assert (tmp_path / "out" / "height_um.tiff").is_file() and (tmp_path / "out" / "report.html").is_file()
    # and on its own when the whole board would not fit in the memory available
    from microcal.io import load_dataset
    from microcal.pipeline.perspective import load_camera
    from microcal.targets.board import read_program

    prog = read_program(d / "deposits.csv")
    cams = pi.board_cameras(load_camera(cam), pi._board_records(load_dataset(d)), "test")
    assert pi.plan_tiles(prog, cams, np.ones(len(prog), bool), None, 9 * 768 * 768) is None
    monkeypatch.setattr(pi, "_available_bytes", lambda: 2 * 9 * 768 * 768 * pi.BYTES_PER_IMAGE_PIXEL // 3)
    tiles = pi.plan_tiles(prog, cams, np.ones(len(prog), bool), None, 9 * 768 * 768)
    assert tiles is not None and len(tiles) > 1
    # every deposit in the core of one tile
    assert sorted(j for t in tiles for j, core in t["core"].items() if core) == list(range(len(prog)))


def test_a_warped_board_not_level_in_its_clamp(tmp_path):
    """A board tilted 8 and -6 mrad (its corners 60 um above and below its
    middle) and bowed 30 um: measured as a flat one.  Before the board's
    tilt was fitted, the tilted corner read as paste and the deposits there
    tens of per cent off; before its curvature was taken out of the pooled
    planes, a bow biased every volume high."""
    from microcal.io import read_json
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    d = tmp_path / "warped"
    simulate_board(d, grid=(2, 1), image_size=(1024, 1024), step_mm=4.0, seed=31, volumes_nl=(5.0, 20.0, 50.0),
                   defect_rate=0.2, defects=("missing", "volume-50", "volume-150"), tilt_mrad=(8.0, -6.0),
                   bow_um=30.0)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
    res = inspect_dataset(d, cam)
    # the tilt the map fitted (from the pad edges, the only bare board with
    # texture, refined towards the level: 7.7 and -5.1 measured)
    np.testing.assert_allclose(res["hmap"].info["board_tilt_mrad"], [8.0, -6.0], atol=1.5)
    # and deposits.json says which plane the heights stand on
    from microcal.pipeline.inspect import write_outputs

    write_outputs(tmp_path / "o", res)
    bp = read_json(tmp_path / "o" / "deposits.json")["board_plane"]
    assert bp["fitted"] and np.allclose(bp["tilt_mrad"], res["hmap"].info["board_tilt_mrad"])
    assert "board tilt" in (tmp_path / "o" / "report.html").read_text()
    truth = {t["id"]: t for t in tr["deposits"]}
    good = [r for r in res["results"] if truth[r.id]["defect"] == "none" and "not-seen" not in r.flags]
    assert len(good) >= 15
    ve = np.array([r.volume_nl / truth[r.id]["volume_nl"] - 1 for r in good])
    # (this 2 x 1 pair of 1024 x 1024 crops reads 2.6 % RMS, mean -0.7 %,
    # level and flat; warped 3.1 %, -0.5 %; before, the tilted corner's
    # deposits read tens of per cent off)
    assert float(np.sqrt(np.mean(ve ** 2))) < 0.045 and abs(float(np.mean(ve))) < 0.015
    assert not any(r.flags for r in good), [(r.id, r.flags, r.volume_pct) for r in good if r.flags]
    kind = {t["id"]: t["defect"] for t in tr["deposits"]}
    want = {"missing": "missing", "volume-50": "insufficient", "volume-150": "excess"}
    bad = [r for r in res["results"] if kind[r.id] in want and "not-seen" not in r.flags]
    # none passed: each its flag, or "uncertain" (measure again: one 50 %
    # deposit of this pair reads 50.2 % warped, 54.2 % level, where the
    # guard band cannot tell it from a good one)
    assert len(bad) >= 10
    assert all(want[kind[r.id]] in r.flags or r.flags == ["uncertain"] for r in bad)
    assert sum(want[kind[r.id]] in r.flags for r in bad) >= len(bad) - 1
