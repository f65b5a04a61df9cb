"""Board images taken at different exposures are brought to one before
anything is matched (a camera's auto-exposure, a drifting lamp); images lit
alike are left as they are."""

import numpy as np
import pytest

from microcal.measure.exposure import exposure


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import load_dataset, read_image, read_json, write_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("exposure") / "board"
    simulate_board(d, grid=(2, 2), image_size=(768, 768), step_mm=2.3, seed=5, defect_rate=0.0)
    tr = read_json(d / "truth.json")
    cams = [PinholeCamera.from_dict(im["camera"]) for im in tr["images"]]
    c = tr["images"][0]["camera"]
    cam = d.parent / "camera.json"
    write_json(cam, {"model": "pinhole", "version": 1, "image_size": c["image_size"], "K": c["K"],
                     "distortion": c["distortion"], "poses": [{"path": "true", "R": c["R"], "C": c["C"]}]})
    return d, cam, tr, [read_image(r.path) for r in load_dataset(d).images], cams


GAINS, OFFSETS = np.array([1.0, 1.3, 0.8, 1.1]), np.array([0.0, 8.0, -3.0, 0.0])


def _exposed(ims):
    return [np.clip(im.astype(np.float64) * g + o, 0, 255).astype(np.uint8) for im, g, o in zip(ims, GAINS, OFFSETS)]


def test_images_lit_alike_read_alike(board):
    _, _, _, ims, cams = board
    gain, offset, pairs = exposure(ims, cams)
    assert len(pairs) == 6
    assert np.all(np.abs(gain - 1) < 0.01) and np.all(np.abs(offset) < 1.0), (gain, offset)


def test_the_gains_and_offsets_put_on_the_images_are_found(board):
    # the truth, brought to the estimate's convention (gains' geometric mean
    # 1, offsets' mean 0: the exposure of the board itself is not known)
    _, _, _, ims, cams = board
    gain, offset, _ = exposure(_exposed(ims), cams)
    k = np.exp(np.mean(np.log(GAINS)))
    g_true = GAINS / k
    # I = G T + O with T = k T': the offsets relative to their mean
    o_true = OFFSETS - OFFSETS.mean()
    np.testing.assert_allclose(gain, g_true, rtol=0.02)
    np.testing.assert_allclose(offset, o_true, atol=2.0)


def test_a_board_at_four_exposures_inspects_as_one(board, tmp_path):
    import shutil

    import cv2

    from microcal.io import read_json
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, tr, ims, _ = board
    d2 = tmp_path / "exposed"
    shutil.copytree(d, d2)
    for im, rec in zip(_exposed(ims), read_json(d2 / "dataset.json")["images"]):
        assert cv2.imwrite(str(d2 / rec["path"]), im)
    truth = {t["id"]: t["volume_nl"] for t in tr["deposits"]}
    runs = {k: inspect_dataset(p, cam) for k, p in (("alike", d), ("exposed", d2))}
    assert runs["alike"]["grey_levels"]["exposure"]["equalised"] is False
    assert not any("exposures differ" in w for w in runs["alike"]["warnings"])
    assert runs["exposed"]["grey_levels"]["exposure"]["equalised"] is True
    # the warning names the image farthest from the board's exposure
    g = GAINS / np.exp(np.mean(np.log(GAINS)))
    worst = f"board_{int(np.argmax(np.abs(np.log(g)))):02d}.png"
    assert any("exposures differ" in w and worst in w for w in runs["exposed"]["warnings"]), runs["exposed"]["warnings"]
    # against the simulator's truth (this short-baseline 2 x 2 crop board
    # reads 2.4 % RMS lit alike; unequalised, the four exposures read 99 %,
    # every deposit flagged): none flagged, and the exposures cost < 1 point
    rms = {}
    for k, run in runs.items():
        res = [r for r in run["results"] if "not-seen" not in r.flags]
        err = np.array([100 * (r.volume_nl / truth[r.id] - 1) for r in res])
        rms[k] = float(np.sqrt(np.mean(err ** 2)))
        assert len(res) >= 10 and rms[k] < 4.0, (k, err)
        assert not any(r.flags for r in res), (k, [(r.id, r.flags) for r in res])
    assert abs(rms["exposed"] - rms["alike"]) < 1.0, rms
