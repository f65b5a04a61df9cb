"""The board inspection's inputs checked by their schemas (microcal.schemas):
the manifest's ``board`` object, the print program's and the fiducials'
JSON forms and a camera.json's ``poses``; each bad value refused in one line
naming the file and the key, each good one read."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from microcal.errors import InputError
from microcal.schemas import validate
from microcal.targets.board import PrintProgram, read_fiducials, read_program

MAN = {"kind": "perspective", "target": "board",
       "images": [{"path": "b0.png", "role": "inspection", "stage_xy_mm": [0.0, 0.0]},
                  {"path": "b1.png", "role": "inspection", "stage_xy_mm": [1.0, 0.0]}]}
DEP = {"id": 1, "x_mm": 0.5, "y_mm": 0.25, "volume_nl": 5.0, "diameter_um": 330.0}
FID = {"id": "F1", "x_mm": 2.0, "y_mm": -1.0, "diameter_um": 1000.0}
CAM = {"model": "pinhole", "version": 1, "image_size": [64, 48],
       "K": [[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]],
       "distortion": {"convention": "opencv", "k": [0.0], "t": [0.0, 0.0]},
       "poses": [{"path": "a.png", "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "C": [0.0, 0.0, 10.0]}]}


def _refused(schema, doc, *needles):
    with pytest.raises(InputError) as exc:
        validate(schema, doc, where="f.json")
    msg = str(exc.value)
    assert msg.startswith("f.json: ") and "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


# ----------------------------------------------------------------- the manifest's board object
@pytest.mark.parametrize("key, value, needles", [
    ("origin_stage_xy_mm", [True, 0.0], ("board.origin_stage_xy_mm[0]", "expected a number", "True")),
    ("origin_stage_xy_mm", [1.0, float("nan")], ("board.origin_stage_xy_mm[1]", "finite")),
    ("origin_stage_xy_mm", ["1", "2"], ("board.origin_stage_xy_mm[0]", "expected a number")),
    ("origin_stage_xy_mm", [1.0, 2.0, 3.0], ("board.origin_stage_xy_mm", "at most 2")),
    ("origin_stage_xy_mm", [1.0], ("board.origin_stage_xy_mm", "expected 2 entries", "[1.0]")),
    ("origin_stage_xy_mm", "0,0", ("board.origin_stage_xy_mm", "expected a list")),
    ("program", 0, ("board.program", "expected a file name", "got 0")),
    ("program", "", ("board.program", "expected a file name")),
    ("program", "   ", ("board.program", "expected a file name")),
    ("fiducials", True, ("board.fiducials", "expected a file name", "True")),
    ("fiducials", ["f.csv"], ("board.fiducials", "expected a file name")),
    ("stage_repeat_um", "fast", ("board.stage_repeat_um", "expected a number", '"fast"')),
    ("stage_repeat_um", True, ("board.stage_repeat_um", "expected a number", "True")),
    ("stage_repeat_um", -1, ("board.stage_repeat_um", "greater than or equal to 0")),
    ("stage_repeat_um", 1000, ("board.stage_repeat_um", "less than 1000")),
    ("stage_repeat_um", float("inf"), ("board.stage_repeat_um", "finite")),
])
def test_a_bad_board_key_is_refused_by_name(key, value, needles):
    _refused("manifest", dict(MAN, board={"program": "p.csv", key: value}), *needles)


def test_the_board_object_itself_must_be_an_object():
    _refused("manifest", dict(MAN, board=["p.csv"]), "board: expected an object")


def test_a_good_board_object_is_read():
    m = validate("manifest", dict(MAN, board={"program": "p.csv", "fiducials": "f.csv", "origin_stage_xy_mm": [1, -2.5],
                                              "stage_repeat_um": 0, "note": "kept"}), where="f.json")
    assert m.board.program == "p.csv" and m.board.fiducials == "f.csv"
    assert m.board.origin_stage_xy_mm == (1.0, -2.5) and m.board.stage_repeat_um == 0.0
    assert m.board.model_extra == {"note": "kept"}
    assert validate("manifest", MAN, where="f.json").board is None


# ----------------------------------------------------------------- the program's and fiducials' JSON
@pytest.mark.parametrize("key, value, needle", [
    ("x_mm", True, "deposits[0].x_mm: expected a number, got True"),
    ("y_mm", "1.5", 'deposits[0].y_mm: expected a number, got "1.5"'),
    ("volume_nl", False, "deposits[0].volume_nl: expected a number, got False"),
    ("diameter_um", "330", "deposits[0].diameter_um: expected a number"),
    ("volume_nl", -5.0, "deposits[0].volume_nl: expected a value greater than 0"),
    ("x_mm", float("inf"), "deposits[0].x_mm: expected a finite number"),
    ("id", 3.5, "deposits[0].id: expected an integer, got 3.5"),
    ("id", 1e300, "deposits[0].id: expected an integer"),
    ("id", float("inf"), "deposits[0].id: expected an integer"),
    ("id", True, "deposits[0].id: expected an integer, got True"),
    ("id", "7", "deposits[0].id: expected an integer"),
])
def test_a_bad_deposit_value_is_refused_by_name(key, value, needle):
    _refused("program", {"deposits": [dict(DEP, **{key: value})]}, needle)


@pytest.mark.parametrize("doc, needle", [
    ({"deposits": []}, "deposits: expected at least 1 entry"),
    ({"deposits": [DEP], "board_origin_mm": [True, 0]}, "board_origin_mm[0]: expected a number"),
    ({"deposits": [DEP], "board_origin_mm": None}, "board_origin_mm: expected a list"),
    ({"deposits": [DEP], "rotation_deg": "0.5"}, "rotation_deg: expected a number"),
    ({"deposits": [DEP], "scale": True}, "scale: expected a number"),
    ({"deposits": [DEP], "scale": 1.2}, "scale: expected a value less than or equal to 1.05"),
    ({"deposits": [DEP], "fiducials": []}, "fiducials: expected at least 1 entry"),
    ({"deposits": [DEP], "fiducials": [dict(FID, x_mm=False)]}, "fiducials[0].x_mm: expected a number"),
    ({"deposits": [DEP], "model": "pinhole"}, "model: expected 'print-program'"),
])
def test_a_bad_program_key_is_refused_by_name(doc, needle):
    _refused("program", doc, needle)


def test_a_program_file_of_json_is_read_through_its_schema(tmp_path):
    p = tmp_path / "prog.json"
    # an integral float id (a JSON writer's 3.0) is the id 3
    p.write_text(json.dumps({"deposits": [dict(DEP, id=3.0), dict(DEP, id=4, x_mm=2.5)], "board_origin_mm": [1, 2],
                             "rotation_deg": 0.5, "fiducials": [FID, dict(FID, id=7, x_mm=-2.0)]}))
    q = read_program(p)
    assert q.ids.tolist() == [3, 4] and q.xy_mm.tolist() == [[0.5, 0.25], [2.5, 0.25]]
    assert q.board_origin_mm.tolist() == [1.0, 2.0] and q.rotation_deg == 0.5
    assert q.fiducials.ids == ("F1", "7")
    p.write_text(json.dumps({"deposits": [dict(DEP, x_mm=True)]}))
    with pytest.raises(InputError, match=r"prog.json: deposits\[0\].x_mm: expected a number, got True$"):
        read_program(p)
    # a deposit id twice is still the program's to refuse, naming the file
    p.write_text(json.dumps({"deposits": [DEP, dict(DEP, x_mm=3.0)]}))
    with pytest.raises(InputError, match=r"prog.json: program: deposit id 1 appears twice"):
        read_program(p)


def test_a_fiducials_file_of_json_is_read_through_its_schema(tmp_path):
    f = tmp_path / "fid.json"
    f.write_text(json.dumps([FID, dict(FID, id=2, x_mm=-2.0)]))        # the bare list
    assert read_fiducials(f).ids == ("F1", "2")
    f.write_text(json.dumps({"deposits": [DEP], "fiducials": [FID]}))  # a program's key
    assert read_fiducials(f).xy_mm.tolist() == [[2.0, -1.0]]
    for doc, needle in (([dict(FID, y_mm="1")], r"fiducials\[0\].y_mm: expected a number"),
                        ([dict(FID, diameter_um=True)], r"fiducials\[0\].diameter_um: expected a number, got True"),
                        ({"deposits": [DEP]}, "fiducials: missing key"), ([], "fiducials: expected at least 1")):
        f.write_text(json.dumps(doc))
        with pytest.raises(InputError, match="fid.json: " + needle):
            read_fiducials(f)


def test_a_program_built_in_python_of_booleans_is_refused():
    with pytest.raises(InputError, match="x_mm, y_mm must be numbers"):
        PrintProgram(ids=[1], xy_mm=np.array([[True, False]]), volume_nl=[5.0], diameter_um=[330.0])
    with pytest.raises(InputError, match="volume_nl must be numbers"):
        PrintProgram(ids=[1], xy_mm=[[0.0, 0.0]], volume_nl=["5"], diameter_um=[330.0])


# ----------------------------------------------------------------- camera.json poses
@pytest.mark.parametrize("version, pose", [(1, {"R": np.eye(3).tolist(), "C": [0, 0, 10]}),
                                           (2, {"R_cam_world": np.eye(3).tolist(), "C_world": [0, 0, 10]})])
def test_a_camera_without_poses_is_refused(version, pose):
    _refused("camera", dict(CAM, version=version, poses=[]), "poses: expected at least 1 entry, got []")
    assert len(validate("camera", dict(CAM, version=version, poses=[pose]), where="f.json").poses) == 1


# ----------------------------------------------------------------- the command: one line, exit 2
@pytest.fixture
def tiny_board(tmp_path):
    """Two 64 x 48 grey images, a one-deposit program and a camera.json:
    enough for ``microcal inspect`` to reach its checks of the inputs."""
    d = tmp_path / "board"
    d.mkdir()
    for name in ("b0.png", "b1.png"):
        cv2.imwrite(str(d / name), np.full((48, 64), 100, np.uint8))
    (d / "deposits.csv").write_text("id,x_mm,y_mm,volume_nl,diameter_um\n1,0.5,0.25,5,330\n")
    (d / "dataset.json").write_text(json.dumps(dict(MAN, board={"program": "deposits.csv"})))
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(CAM))
    return d, cam


def _inspect(capsys, d, cam, out, *extra):
    from microcal.cli import main

    capsys.readouterr()
    code = main(["inspect", str(d), "--camera", str(cam), "--out", str(out), *map(str, extra)])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("board, needles", [
    ({"program": "deposits.csv", "origin_stage_xy_mm": [True, 0]}, ("board.origin_stage_xy_mm[0]", "True")),
    ({"program": 0}, ("board.program", "expected a file name")),
    ({"program": "deposits.csv", "fiducials": " "}, ("board.fiducials", "expected a file name")),
    ({"program": "deposits.csv", "stage_repeat_um": "fast"}, ("board.stage_repeat_um", '"fast"')),
    ({"program": "deposits.csv", "stage_repeat_um": 1e4}, ("board.stage_repeat_um", "less than 1000")),
])
def test_inspect_refuses_a_bad_board_key_in_one_line(tiny_board, tmp_path, capsys, board, needles):
    d, cam = tiny_board
    man = json.loads((d / "dataset.json").read_text())
    (d / "dataset.json").write_text(json.dumps(dict(man, board=board)))
    code, err = _inspect(capsys, d, cam, tmp_path / "out")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "dataset.json: " in err and all(n in err for n in needles), err
    assert not (tmp_path / "out").exists()


def test_inspect_refuses_bad_program_json_and_a_camera_without_poses(tiny_board, tmp_path, capsys):
    d, cam = tiny_board
    prog = tmp_path / "prog.json"
    prog.write_text(json.dumps({"deposits": [dict(DEP, volume_nl="5")]}))
    code, err = _inspect(capsys, d, cam, tmp_path / "out", "--program", prog)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert 'prog.json: deposits[0].volume_nl: expected a number, got "5"' in err, err
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(dict(CAM, poses=[])))
    code, err = _inspect(capsys, d, bare, tmp_path / "out")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "bare.json: poses: expected at least 1 entry, got []" in err, err
    assert not (tmp_path / "out").exists()
