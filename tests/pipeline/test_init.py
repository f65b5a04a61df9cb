"""`microcal init`: a folder of images -> a commented manifest with their
sizes, bit depth and the folder's own target; `init --check` validates it
and says what each command does with each image; target paths resolve from
the current directory."""

import csv
import json
import shutil

import numpy as np
import pytest

from microcal.cli import main
from microcal.errors import InputError
from microcal.io import load_dataset, write_image
from microcal.pipeline.dataset import open_dataset
from microcal.pipeline.init import (build_manifest, check_dataset, find_target, resolve_target,
                                    resolve_target_option)


@pytest.fixture
def hex_folder(real_data, tmp_path):
    d = tmp_path / "hex"
    shutil.copytree(real_data / "boofcv-circle-hexagonal", d)
    return d


def test_init_writes_manifest_with_sizes_and_folder_target(hex_folder, capsys):
    assert main(["init", str(hex_folder)]) == 0
    m = json.loads((hex_folder / "dataset.json").read_text())
    # sizes and bit depth read from the JPEG files themselves (640 x 480, 8 bit)
    assert m["camera"]["image_size"] == [640, 480] and m["camera"]["bit_depth"] == 8
    assert m["target"] == "calibration_target.yaml"
    assert [im["path"] for im in m["images"]] == [f"image0{i}.jpg" for i in range(1, 8)]
    assert {im["role"] for im in m["images"]} == {"calibration"}
    assert m["_comments"] and all(isinstance(c, str) for c in m["_comments"])
    ds = open_dataset(hex_folder)
    assert len(ds.target_of(ds.images[0])) == 336  # the BoofCV 24 x 28 hexagonal grid
    err = capsys.readouterr().err
    assert "7 images (640x480 px, 8-bit)" in err
    # nothing a user has is overwritten
    assert main(["init", str(hex_folder)]) == 2
    assert "exists already" in capsys.readouterr().err
    assert main(["init", str(hex_folder), "--role", "other", "--overwrite"]) == 0
    assert {im["role"] for im in json.loads((hex_folder / "dataset.json").read_text())["images"]} == {"other"}


def test_init_check_lists_every_image_and_its_commands(hex_folder, capsys):
    assert main(["init", str(hex_folder)]) == 0
    capsys.readouterr()
    assert main(["init", "--check", str(hex_folder), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and len(rep["images"]) == 7
    assert all(r["size"] == "640x480" and "calibrate" in r["used_by"] for r in rep["images"])
    assert any("evaluation" in n for n in rep["notes"])
    # a manifest with a problem exits 2 with it on one line
    m = json.loads((hex_folder / "dataset.json").read_text())
    m["camera"]["image_size"] = [1024, 768]
    m["images"][2]["role"] = "evaluation"
    m["images"][2]["target"] = "no-such-target"
    (hex_folder / "dataset.json").write_text(json.dumps(m))
    assert main(["init", "--check", str(hex_folder)]) == 2
    err = capsys.readouterr().err
    assert "image03.jpg" in err and "1024x768" in err and "no-such-target" in err


def test_init_target_path_from_current_directory(hex_folder, tmp_path, monkeypatch, capsys):
    (hex_folder / "calibration_target.yaml").rename(tmp_path / "mytarget.yaml")
    assert find_target(hex_folder) is None
    monkeypatch.chdir(tmp_path)
    # typed from the current directory: "mytarget.yaml", written relative to the dataset
    assert resolve_target("mytarget.yaml", hex_folder) == "../mytarget.yaml"
    assert main(["init", "hex", "--target", "mytarget.yaml"]) == 0
    ds = open_dataset(hex_folder)
    assert len(ds.target_of(ds.images[0])) == 336
    # a path relative to the cwd that also names the folder does not double it
    (tmp_path / "mytarget.yaml").rename(hex_folder / "t.yaml")
    assert resolve_target("hex/t.yaml", hex_folder) == "t.yaml"
    assert resolve_target_option("hex/t.yaml") == str((hex_folder / "t.yaml").resolve())
    assert resolve_target_option("stepped-field") == "stepped-field"
    with pytest.raises(InputError, match="boofcv-circle-hexagonal.*chessboard-9x6.*stepped-field"):
        resolve_target("nope.yaml", hex_folder)


def test_init_without_target_says_so_and_lists_builtins(tmp_path, capsys):
    for i in range(2):
        write_image(tmp_path / f"a{i}.png", np.zeros((30, 40), np.uint16))
    m = build_manifest(tmp_path, "perspective")
    assert m["target"] is None and m["camera"] == {"image_size": [40, 30], "bit_depth": 16}
    assert any("NO TARGET" in c and "stepped-field" in c and "glass-field" in c for c in m["_comments"])
    assert main(["init", str(tmp_path)]) == 0
    assert "warning: NO TARGET FOUND" in capsys.readouterr().err
    rep = check_dataset(tmp_path)
    assert not rep["ok"] and "no target" in rep["problems"][0]


def test_init_stage_csv_and_roles(tmp_path):
    for name in ("c0.png", "c1.png"):
        write_image(tmp_path / name, np.zeros((20, 20), np.uint8))
    st = tmp_path / "stage.csv"
    with st.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["path", "x_mm", "y_mm"])
        w.writerow(["c0.png", "0", "0"])
        w.writerow(["c1.png", "6.25", "-1.5"])
    m = build_manifest(tmp_path, "perspective", target="glass-field", role="evaluation", stage_csv=st)
    assert [im["stage_xy_mm"] for im in m["images"]] == [[0.0, 0.0], [6.25, -1.5]]
    assert {im["role"] for im in m["images"]} == {"evaluation"}
    with pytest.raises(InputError, match="--role"):
        build_manifest(tmp_path, "perspective", role="focus-sweep")
    with pytest.raises(InputError, match="--kind"):
        build_manifest(tmp_path, "stereo")
    st.write_text("path,x_mm,y_mm\nmissing.png,0,0\n")
    with pytest.raises(InputError, match="line 2.*missing.png"):
        build_manifest(tmp_path, "perspective", stage_csv=st)
    st.write_text("path,x_mm,y_mm\nc0.png,zero,0\n")
    with pytest.raises(InputError, match="line 2: expected numbers"):
        build_manifest(tmp_path, "perspective", stage_csv=st)


def test_init_telecentric_leaves_balls_to_fill_in(tmp_path):
    write_image(tmp_path / "s.png", np.zeros((20, 20), np.uint8))
    m = build_manifest(tmp_path, "telecentric")
    assert m["images"][0]["role"] == "other" and m["images"][0]["camera_id"] == 1
    (tmp_path / "dataset.json").write_text(json.dumps(m))
    rep = check_dataset(tmp_path)
    assert not rep["ok"] and "balls.one_ball.radius_um" in rep["problems"][0]
