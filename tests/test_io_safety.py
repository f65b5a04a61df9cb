"""Limits read before decoding, outputs that never replace a user's file or an
input, folders that appear whole or not at all, paths kept inside the dataset."""

from __future__ import annotations

import json
import os
import struct
import zlib

import numpy as np
import pytest

from microcal import limits
from microcal.errors import InputError, LimitError, OutputError
from microcal.io import atomic_folder, check_outputs, read_image, read_json, validate_manifest, write_image


def _chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _png_claiming(w, h):
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + _chunk(b"IEND", b""))


def test_header_limit_before_decoding(tmp_path, monkeypatch):
    import cv2

    p = tmp_path / "huge.png"
    p.write_bytes(_png_claiming(100000, 100000))

    def no_decode(*a, **k):
        raise AssertionError("decoded although the header is over the limit")

    monkeypatch.setattr(cv2, "imdecode", no_decode)
    with pytest.raises(LimitError, match=r"huge.png: image side in px \(100000 x 100000\).*max_image_side"):
        read_image(p)
    p.write_bytes(_png_claiming(30000, 30000))
    with pytest.raises(LimitError, match="max_image_pixels"):
        read_image(p)
    monkeypatch.undo()
    with limits.raised(max_image_pixels=10**9):  # raised: the header passes, the broken data do not
        with pytest.raises(InputError, match="cannot decode"):
            read_image(p)


def test_sparse_file_is_not_read(tmp_path):
    p = tmp_path / "big.png"
    with open(p, "wb") as fh:
        fh.truncate(8 << 30)
    with pytest.raises(LimitError, match="max_image_bytes"):
        read_image(p)


def test_json_limits_and_special_files(tmp_path):
    p = tmp_path / "deep.json"
    p.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(LimitError, match="max_json_depth"):
        read_json(p)
    p.write_text("[" * 70 + "]" * 70)
    with pytest.raises(LimitError, match="max_json_depth = 64"):
        read_json(p)
    p.write_text("1" * 5000)
    with pytest.raises(InputError, match="deep.json: not usable JSON"):
        read_json(p)
    f = tmp_path / "fifo.json"
    os.mkfifo(f)
    with pytest.raises(InputError, match="not a regular file"):
        read_json(f)
    with pytest.raises(InputError, match="File name too long|cannot open"):
        read_json(tmp_path / ("x" * 300 + ".json"))


def test_limit_names_and_options(monkeypatch):
    assert limits.get("max_markers") == limits.DEFAULTS["max_markers"]
    monkeypatch.setenv("MICROCAL_LIMIT_MAX_MARKERS", "7")
    assert limits.get("max_markers") == 7
    with limits.raised(max_markers=9):
        assert limits.get("max_markers") == 9
    assert limits.parse_assignment("max_image_pixels=1e9") == ("max_image_pixels", 10**9)
    with pytest.raises(InputError, match="unknown"):
        limits.parse_assignment("nope=1")


def test_check_outputs(tmp_path):
    ds = tmp_path / "ds"
    ds.mkdir()
    write_image(ds / "a.png", np.zeros((8, 8), np.uint8))
    (ds / "dataset.json").write_text(json.dumps({"kind": "perspective", "images": [{"path": "a.png"}]}))
    for out in (ds / "dataset.json", ds / "a.png", ds / "." / "a.png"):
        with pytest.raises(OutputError, match="is one of this command's inputs"):
            check_outputs(out, inputs=[ds], overwrite=True)
    mine = tmp_path / "mine.json"
    mine.write_text("{}")
    with pytest.raises(OutputError, match="exists already; pass --overwrite"):
        check_outputs(mine)
    assert check_outputs(mine, overwrite=True) == [mine]
    os.mkfifo(tmp_path / "fifo")
    for special in (tmp_path / "fifo", tmp_path, "/dev/null"):
        with pytest.raises(OutputError, match="only regular files are written"):
            check_outputs(special, overwrite=True)
    with pytest.raises(OutputError, match="longer than the file system allows"):
        check_outputs(tmp_path / ("n" * 300))
    link = tmp_path / "link.json"
    link.symlink_to(ds / "dataset.json")
    with pytest.raises(OutputError, match="inputs"):
        check_outputs(link, inputs=[ds], overwrite=True)


def test_atomic_folder_whole_or_nothing(tmp_path):
    out = tmp_path / "sim"
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(out) as tmp:
            (tmp / "a.txt").write_text("half")
            raise KeyboardInterrupt
    assert not out.exists() and os.listdir(tmp_path) == []
    with atomic_folder(out) as tmp:
        (tmp / "a.txt").write_text("whole")
    assert (out / "a.txt").read_text() == "whole" and os.listdir(tmp_path) == ["sim"]
    with pytest.raises(OutputError, match="not empty; pass --overwrite"):
        with atomic_folder(out):
            pass
    with atomic_folder(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("new")
    assert sorted(os.listdir(out)) == ["b.txt"] and os.listdir(tmp_path) == ["sim"]


def test_manifest_paths_stay_inside(tmp_path):
    outside = tmp_path / "elsewhere.png"
    write_image(outside, np.zeros((8, 8), np.uint8))
    ds = tmp_path / "ds"
    ds.mkdir()
    write_image(ds / "a.png", np.zeros((8, 8), np.uint8))
    (ds / "b.png").symlink_to(outside)
    for name in (str(outside), "../elsewhere.png", "b.png"):
        (ds / "dataset.json").write_text(json.dumps({"kind": "perspective", "images": [{"path": name}]}))
        with pytest.raises(InputError, match=r"images\[0\].path: .* lies outside the dataset folder"):
            validate_manifest(ds)
        validate_manifest(ds, allow_outside=True)
    (ds / "dataset.json").write_text(json.dumps({"kind": "perspective", "allow_outside": True,
                                                 "images": [{"path": "../elsewhere.png"}]}))
    assert validate_manifest(ds).images[0].path == "../elsewhere.png"
    (ds / "dataset.json").write_text(json.dumps({"kind": "perspective", "camera": {"image_size": [16, 8]},
                                                 "images": [{"path": "a.png"}]}))
    with pytest.raises(InputError, match=r"camera.image_size: \[16, 8\] contradicts 'a.png', which is 8 x 8 px"):
        validate_manifest(ds)


def test_within_time_bounds_a_call_that_cannot_be_interrupted():
    import time

    assert limits.within_time("chessboard_timeout_s", lambda a, b: a + b, 2, 3, what="sum") == 5
    with pytest.raises(ZeroDivisionError):
        limits.within_time("chessboard_timeout_s", lambda: 1 / 0, what="div")
    t0 = time.perf_counter()
    with limits.raised(chessboard_timeout_s=0.2):
        with pytest.raises(LimitError, match=r"board: gave up after 0.2 s \(limit chessboard_timeout_s"):
            limits.within_time("chessboard_timeout_s", time.sleep, 5.0, what="board")
    assert time.perf_counter() - t0 < 2.0


def test_chessboard_search_is_bounded(tmp_path, capsys):
    """A texture that passes cv2.checkChessboard keeps cv2.findChessboardCorners
    searching (a tiled glass field: minutes, bench/bench_fuzz.py); the search
    gives up at the limit with exit 2 and the limit named."""
    import time

    import cv2

    from microcal.cli import main

    rng = np.random.default_rng(0)
    checks = (rng.random((64, 64)) > 0.5).astype(np.uint8) * 255  # random black and white squares
    img = cv2.resize(checks, (1536, 1536), interpolation=cv2.INTER_NEAREST)
    assert cv2.checkChessboard(img, (15, 15))  # the screen alone would let it through
    write_image(tmp_path / "checks.png", img)
    t0 = time.perf_counter()
    code = main(["--limit", "chessboard_timeout_s=0.05", "detect", str(tmp_path / "checks.png"), "--target",
                 "chessboard:15x15:0.6"])
    assert code == 2 and time.perf_counter() - t0 < 10.0
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "gave up after 0.05 s (limit chessboard_timeout_s" in err and "checks.png" in err


def test_remove_created_takes_back_only_what_the_run_created(tmp_path):
    from microcal.io import begin_run, remove_created, write_json

    old = tmp_path / "old.json"
    old.write_text("{}")
    begin_run()
    write_json(tmp_path / "new.json", {"a": 1})
    write_json(old, {"b": 2})  # replaced, not created: stays
    with atomic_folder(tmp_path / "ds") as d:
        (d / "x.txt").write_text("x")
    gone = remove_created()
    assert sorted(p.name for p in gone) == ["ds", "new.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json"]
    assert json.loads(old.read_text()) == {"b": 2}


def test_an_output_folder_made_by_the_run_goes_with_it(tmp_path):
    # the outermost folder the run made is taken back with what it holds;
    # one that was there before stays, with what the user had in it
    from microcal.io import begin_run, output_folder, remove_created, write_json

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("the user's")
    begin_run()
    a = output_folder(tmp_path / "a" / "b" / "c")
    write_json(a / "deposits.json", {"n": 1})
    output_folder(mine)
    write_json(mine / "deposits.json", {"n": 2})
    gone = remove_created()
    assert sorted(p.name for p in gone) == ["a", "deposits.json", "deposits.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_an_inspection_interrupted_while_writing_leaves_no_folder(tmp_path, monkeypatch, capsys):
    # interrupted after its first files are written: exit 143, "interrupted",
    # and neither the files nor the folder the run made are left
    import signal

    import microcal.cli as cli
    import microcal.report.inspection as rep
    from microcal.cli import main
    from microcal.simulate.board import simulate_board

    d = tmp_path / "board"
    simulate_board(d, grid=(2, 1), image_size=(512, 512), step_mm=3.1, seed=3, volumes_nl=(20.0,), defect_rate=0.0)
    tr = json.loads((d / "truth.json").read_text())
    c = tr["images"][0]["camera"]
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"model": "pinhole", "version": 1, "image_size": c["image_size"], "K": c["K"],
                               "distortion": c["distortion"], "poses": [{"path": "true", "R": c["R"], "C": c["C"]}]}))

    def stop(*a, **k):
        # what the command's SIGTERM handler does
        cli._raise_interrupted(signal.SIGTERM, None)

    monkeypatch.setattr(rep, "inspection_html", stop)      # the last file, after the others are written
    out = tmp_path / "out" / "inspection"
    code = main(["inspect", str(d), "--camera", str(cam), "--program", str(d / "deposits.csv"), "--out", str(out)])
    assert code == 143
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("microcal: interrupted (removed ")
    assert not (tmp_path / "out").exists()
