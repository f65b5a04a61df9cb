"""Board images of more than 8 bits: every grey-level threshold of the
inspection is in 8-bit levels, so 16-bit images (full range, or 12-bit data
in 16-bit files as machine-vision cameras write it) are scaled to them, and
a board inspects the same whichever way its images were stored.  (Before,
a 16-bit board read 100 % off at every deposit, every one flagged.)"""

from types import SimpleNamespace

import numpy as np
import pytest
from _cli import run_cli

from microcal.errors import InputError
from microcal.pipeline.inspect import _grey_levels


def _recs(n):
    from pathlib import Path

    return [SimpleNamespace(path=Path(f"/data/board_{k:02d}.png")) for k in range(n)]


def _ds(camera=None):
    return SimpleNamespace(manifest={} if camera is None else {"camera": camera})


def test_8_bit_images_are_used_as_they_are():
    ims = [np.arange(16, dtype=np.uint8).reshape(4, 4), np.arange(100, 116, dtype=np.uint8).reshape(4, 4)]
    out, rec, warns = _grey_levels(ims, _recs(2), _ds(), "ds")
    assert all(a is b for a, b in zip(out, ims))
    assert rec["bits"] == 8 and rec["source"] == "8-bit images"


@pytest.mark.parametrize("data_bits, shift, bits", [
    (16, 0, 16),     # full 16-bit range
    (12, 0, 12),     # 12-bit data in the low bits (most machine-vision cameras)
    (12, 4, 16),     # 12-bit data shifted to the top bits: read as 16-bit, the same levels
    (10, 0, 10),
])
def test_16_bit_images_are_scaled_to_8_bit_levels(data_bits, shift, bits):
    # one scene of 8-bit levels v stored at data_bits bits (the full scale reached)
    rng = np.random.default_rng(3)
    v = rng.integers(0, 256, (2, 8, 8)).astype(np.int64)
    v[0, 0, 0] = 255
    full = 2 ** data_bits - 1
    ims = [np.asarray(((vv * full + 127) // 255) << shift, np.uint16) for vv in v]
    out, rec, warns = _grey_levels(ims, _recs(2), _ds(), "ds")
    assert rec["bits"] == bits and rec["dtype"] == "uint16" and "largest grey level" in rec["source"]
    # a depth below the files' 16 bits is an assumption, and said so
    assert len(warns) == (bits < 16) and all(f"read as {bits}-bit" in w for w in warns)
    assert all(o.dtype == np.float32 for o in out)
    # back on the 8-bit scale to within the rounding of the stored levels
    # (data in the top bits: also 255 x 15 / 65535 = 0.06 DN at full scale,
    # the 16-bit full scale against the 12-bit one shifted)
    np.testing.assert_allclose(np.stack(out), v, atol=0.5 * 255.0 / full + 0.06)


def test_a_dark_image_reads_as_the_next_sensor_depth():
    # 12-bit data that reaches only 600: read as 10-bit (brighter, never
    # darker than it is), with the warning that names the option
    ims = [np.linspace(300, 600, 16).astype(np.uint16).reshape(4, 4),
           np.linspace(20, 100, 16).astype(np.uint16).reshape(4, 4)]
    out, rec, warns = _grey_levels(ims, _recs(2), _ds(), "ds/dataset.json")
    assert rec["bits"] == 10 and "--bit-depth" in warns[0] and "600" in warns[0]
    np.testing.assert_allclose(out[0], ims[0].astype(float) * 255 / 1023, rtol=1e-6)


def test_the_bit_depth_given_or_in_the_manifest_wins():
    ims = [np.linspace(0, 1000, 16).astype(np.uint16).reshape(4, 4),
           np.linspace(0, 3000, 16).astype(np.uint16).reshape(4, 4)]   # 12 bits would hold them
    out, rec, warns = _grey_levels(ims, _recs(2), _ds({"bit_depth": 14}), "ds")
    assert rec["bits"] == 14 and "camera.bit_depth" in rec["source"] and not warns
    np.testing.assert_allclose(out[1], ims[1].astype(float) * 255 / 16383, rtol=1e-6)
    out, rec, warns = _grey_levels(ims, _recs(2), _ds({"bit_depth": 14}), "ds", bit_depth=16)
    assert rec["bits"] == 16 and rec["source"] == "given"


@pytest.mark.parametrize("ims, kw, needles", [
    # a grey level the stated depth cannot hold: that image, the key
    ([np.arange(100, 109, dtype=np.uint16).reshape(3, 3), np.arange(5000, 9500, 500, dtype=np.uint16).reshape(3, 3)],
     {"camera": {"bit_depth": 12}},
     ["board_01.png", "9000", "12-bit", "camera.bit_depth"]),
    # 8- and 16-bit images mixed: the odd one named
    ([np.arange(9, dtype=np.uint8).reshape(3, 3), np.arange(9, dtype=np.uint16).reshape(3, 3)], {},
     ["board_01.png", "same bit depth"]),
    # a black image, a saturated one among good ones: that image named
    ([np.zeros((3, 3), np.uint8)] * 2, {}, ["board_00.png", "blank", "every grey level 0)"]),
    ([np.arange(9, dtype=np.uint8).reshape(3, 3), np.full((3, 3), 255, np.uint8)], {},
     ["board_01.png", "blank", "255"]),
    ([np.arange(0, 9000, 1000, dtype=np.uint16).reshape(3, 3), np.full((3, 3), 4095, np.uint16)], {},
     ["board_01.png", "blank", "4095"]),
    # 8-bit images said to be 12-bit
    ([np.arange(9, dtype=np.uint8).reshape(3, 3)] * 2, {"camera": {"bit_depth": 12}}, ["12 bits", "8-bit"]),
])
def test_grey_levels_that_do_not_fit_are_one_line(ims, kw, needles):
    with pytest.raises(InputError) as e:
        _grey_levels(ims, _recs(len(ims)), _ds(kw.get("camera")), "ds/dataset.json")
    msg = str(e.value)
    assert "\n" not in msg and all(n in msg for n in needles), msg


def test_an_argument_out_of_range_is_refused():
    ims = [np.arange(0, 900, 100, dtype=np.uint16).reshape(3, 3)] * 2
    for bad in (7, 17, 12.0, True):
        with pytest.raises(InputError, match="bit_depth: expected the sensor's bits per grey level"):
            _grey_levels(ims, _recs(2), _ds(), "ds", bit_depth=bad)


@pytest.fixture(scope="module")
def boards(tmp_path_factory):
    """One simulated board stored three ways: 8-bit, 16-bit full range,
    12-bit data in 16-bit files."""
    import shutil

    import cv2

    from microcal.io import read_json, write_json
    from microcal.simulate.board import simulate_board

    root = tmp_path_factory.mktemp("grey")
    d8 = root / "b8"
    simulate_board(d8, grid=(2, 1), image_size=(768, 768), step_mm=4.65, seed=8, volumes_nl=(5.0, 20.0, 50.0),
                   defect_rate=0.0)
    tr = read_json(d8 / "truth.json")
    c = tr["images"][0]["camera"]
    cam = root / "camera.json"
    write_json(cam, {"model": "pinhole", "version": 1, "image_size": c["image_size"], "K": c["K"],
                     "distortion": c["distortion"], "poses": [{"path": "true", "R": c["R"], "C": c["C"]}]})
    out = {"8": d8}
    for name, conv in (("16", lambda a: a.astype(np.uint16) * 257),
                       ("12", lambda a: ((a.astype(np.int64) * 4095 + 127) // 255).astype(np.uint16))):
        d = root / f"b{name}"
        shutil.copytree(d8, d)
        for im in read_json(d / "dataset.json")["images"]:
            p = d / im["path"]
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            assert a.dtype == np.uint8
            assert cv2.imwrite(str(p), conv(a))
        out[name] = d
    return out, cam, tr


def test_a_board_inspects_the_same_at_8_12_and_16_bits(boards):
    from microcal.pipeline.inspect import inspect_dataset

    dirs, cam, tr = boards
    truth = {t["id"]: t["volume_nl"] for t in tr["deposits"]}
    runs = {k: inspect_dataset(d, cam) for k, d in dirs.items()}
    assert runs["16"]["grey_levels"]["bits"] == 16 and runs["12"]["grey_levels"]["bits"] == 12
    assert any("read as 12-bit data" in w for w in runs["12"]["warnings"])
    assert not any("bit" in w for w in runs["16"]["warnings"] + runs["8"]["warnings"])
    for k, run in runs.items():
        res = [r for r in run["results"] if "not-seen" not in r.flags]
        err = np.array([100 * (r.volume_nl / truth[r.id] - 1) for r in res])
        # against the simulator's truth: as the 8-bit board reads (the
        # accuracy tests' bound for the true camera), none flagged
        assert len(res) >= 10 and np.sqrt(np.mean(err ** 2)) < 2.0, (k, err)
        assert not any(r.flags for r in res), (k, [r.flags for r in res])
    # the 16-bit images are the 8-bit ones times 257: the same numbers
    a = np.array([r.volume_nl for r in runs["8"]["results"]], float)
    b = np.array([r.volume_nl for r in runs["16"]["results"]], float)
    np.testing.assert_allclose(b, a, rtol=1e-4)


def test_the_command_line_says_how_it_read_the_grey_levels(boards, tmp_path, one_line_error):
    import json

    dirs, cam, _ = boards
    out = tmp_path / "insp"
    r = run_cli("inspect", dirs["12"], "--camera", cam, "--program", dirs["12"] / "deposits.csv", "--out", out)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "deposits.json").read_text())
    assert doc["grey_levels"]["bits"] == 12 and doc["grey_levels"]["largest_dn"] <= 4095
    assert "12-bit in uint16 images" in (out / "report.html").read_text()
    # a depth too small for the images: one line naming an image, exit 2, nothing written
    r = run_cli("inspect", dirs["12"], "--camera", cam, "--program", dirs["12"] / "deposits.csv",
                "--out", tmp_path / "bad", "--bit-depth", "10")
    one_line_error(r, "10-bit", "bit_depth")
    assert not (tmp_path / "bad").exists()
    r = run_cli("inspect", dirs["12"], "--camera", cam, "--out", tmp_path / "bad2", "--bit-depth", "20")
    one_line_error(r, "--bit-depth", "8 to 16")
