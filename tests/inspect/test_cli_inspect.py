"""`microcal inspect` end to end on a small simulated board (true camera),
its files, and bad input as one line + exit 2."""

import json
import shutil

import numpy as np
import pytest
from _cli import run_cli as run


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    from microcal.io import read_json, write_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("cli_board") / "board"
    simulate_board(d, grid=(2, 1), image_size=(768, 768), step_mm=4.65, seed=8,
                   volumes_nl=(5.0, 20.0, 50.0), defect_rate=0.35,
                   defects=("missing", "volume-50", "volume-150"))
    tr = read_json(d / "truth.json")
    c = tr["images"][0]["camera"]
    cam = d.parent / "camera.json"
    write_json(cam, {"model": "pinhole", "version": 1, "image_size": c["image_size"], "K": c["K"],
                     "distortion": c["distortion"], "poses": [{"path": "true", "R": c["R"], "C": c["C"]}]})
    return d, cam, tr


def test_inspect_writes_its_files(board, tmp_path):
    d, cam, tr = board
    out = tmp_path / "inspection"
    r = run("inspect", d, "--camera", cam, "--program", d / "deposits.csv", "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    for f in ("deposits.csv", "deposits.json", "height_um.tiff", "height.png", "points.ply", "report.html"):
        assert (out / f).is_file(), f
    import tifffile

    h = tifffile.imread(out / "height_um.tiff")
    assert h.dtype == np.float32 and np.nanmax(h) > 80
    doc = json.loads((out / "deposits.json").read_text())
    kinds = {t["defect"] for t in tr["deposits"]}
    assert {"missing", "volume-50", "volume-150"} <= kinds  # the seed draws every kind
    assert [d["id"] for d in doc["deposits"]] == [t["id"] for t in tr["deposits"]]
    # the camera written above carries no blur measurement: not corrected, and said so
    assert doc["blur_um"] == 0.0 and doc["blur_source"] == "none"
    assert any("no blur measurement" in w for w in doc["warnings"]) and "warning: " in r.stderr
    # nor a covariance: the calibration's share is not in the uncertainties, and said so
    assert doc["calibration_uncertainty"] == "none" and any("no covariance" in w for w in doc["warnings"])
    assert all(np.isnan(d["volume_u_cal_pct"]) for d in doc["deposits"] if d["volume_u_cal_pct"] is not None)
    # and the page a user reads says the same
    page = (out / "report.html").read_text()
    assert "blur corrected: 0.00 um (none)" in page and "no covariance" in page and "no blur measurement" in page
    # with what each flag on the board means
    from microcal.inspect import FLAG_MEANINGS

    flagged = {f for d in doc["deposits"] for f in d["flags"]}
    assert "missing" in flagged and all(f"<b>{f}</b>" in page for f in flagged)
    assert FLAG_MEANINGS["missing"].split(",")[0] in page
    assert all({"volume_nl", "height_max_um", "offset_um", "flags"} <= set(d) for d in doc["deposits"])
    assert all(np.isfinite(d["volume_nl"]) for d in doc["deposits"] if d["flags"] != ["not-seen"])
    assert res["deposits"] == len(tr["deposits"])
    # nothing is overwritten
    r2 = run("inspect", d, "--camera", cam, "--out", out)
    assert r2.returncode == 2 and "exists already" in r2.stderr and len(r2.stderr.strip().splitlines()) == 1


def test_a_negative_tile_is_refused(board, tmp_path, one_line_error):
    d, cam, _ = board
    one_line_error(run("inspect", d, "--camera", cam, "--tile-mm", "-2", "--out", tmp_path / "o"),
                    "--tile-mm", "expected a tile side in mm")
    assert not (tmp_path / "o").exists()


def test_program_outside_every_image(board, tmp_path, one_line_error):
    d, cam, _ = board
    p = tmp_path / "far.csv"
    p.write_text("id,x_mm,y_mm,volume_nl,diameter_um\n1,80,80,5,330\n2,81,80,5,330\n")
    one_line_error(run("inspect", d, "--camera", cam, "--program", p, "--out", tmp_path / "o"),
                    "far.csv", "no deposit of the program lies inside any image")


def test_camera_of_another_size(board, tmp_path, one_line_error):
    d, cam, _ = board
    c = json.loads(cam.read_text())
    c["image_size"] = [2048, 2048]
    bad = tmp_path / "camera2048.json"
    bad.write_text(json.dumps(c))
    one_line_error(run("inspect", d, "--camera", bad, "--out", tmp_path / "o"),
                    "board_00.png", "768 x 768 px", "2048 x 2048")


def test_images_that_do_not_overlap(board, tmp_path, one_line_error):
    d, cam, _ = board
    d2 = tmp_path / "apart"
    shutil.copytree(d, d2)
    m = json.loads((d2 / "dataset.json").read_text())
    m["images"][1]["stage_xy_mm"] = [60.0, 0.0]
    (d2 / "dataset.json").write_text(json.dumps(m))
    one_line_error(run("inspect", d2, "--camera", cam, "--out", tmp_path / "o"), "dataset.json", "overlap")


def test_stage_positions_of_a_stage_that_moves_the_board(board, tmp_path, one_line_error):
    # the second image's stage move given the other way round (the board
    # moved under a fixed camera): the images say so, one line, exit 2,
    # before any reconstruction (nothing written)
    d, cam, _ = board
    d2 = tmp_path / "mirrored"
    shutil.copytree(d, d2)
    m = json.loads((d2 / "dataset.json").read_text())
    s0, s1 = (np.asarray(im["stage_xy_mm"], float) for im in m["images"][:2])
    m["images"][1]["stage_xy_mm"] = list(2 * s0 - s1)
    (d2 / "dataset.json").write_text(json.dumps(m))
    one_line_error(run("inspect", d2, "--camera", cam, "--out", tmp_path / "o"), "dataset.json",
                   "x negated", "the camera's moves")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["-1", "nan", "250"])
def test_blur_out_of_range(board, tmp_path, value, one_line_error):
    d, cam, _ = board
    one_line_error(run("inspect", d, "--camera", cam, "--out", tmp_path / "o", f"--blur-um={value}"),
                    "--blur-um", "0 to 100")
    assert not (tmp_path / "o").exists()


def test_glare_highpass_out_of_range(board, tmp_path, one_line_error):
    d, cam, _ = board
    one_line_error(run("inspect", d, "--camera", cam, "--out", tmp_path / "o", "--glare-highpass-um=5000"),
                   "--glare-highpass-um", "auto, or a high-pass sigma in um, 0 (never) to 1000")
    assert not (tmp_path / "o").exists()


def test_the_camera_blur_is_used_at_the_board_depth(board, tmp_path):
    """A camera.json with a blur table (one level): the blur corrected is
    that level's sigma times the pixel's footprint at the board's depth."""
    d, cam, _ = board
    c = json.loads(cam.read_text())
    C = np.array(c["poses"][0]["C"], float)
    c["blur"] = {"method": "dot-rim edge spread", "depth_mm": [float(C[2])], "sigma_px": [0.55],
                 "u_sigma_px": [0.001], "n_dots": [100]}
    cb = tmp_path / "camera_blur.json"
    cb.write_text(json.dumps(c))
    out = tmp_path / "o"
    r = run("inspect", d, "--camera", cb, "--out", out)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "deposits.json").read_text())
    R = np.array(c["poses"][0]["R"], float)
    depth = (R @ (np.r_[C[:2], doc["z_board_mm"]] - C))[2]
    assert doc["blur_um"] == pytest.approx(1000 * 0.55 * depth / c["K"][0][0], rel=1e-6)
    assert doc["blur_source"].startswith("camera: 0.550 px") and not any("no blur measurement" in w for w in doc["warnings"])
    # --blur-um overrides it; 0 turns the correction off
    r = run("inspect", d, "--camera", cb, "--out", tmp_path / "o0", "--blur-um", "0")
    assert r.returncode == 0, r.stderr
    doc0 = json.loads((tmp_path / "o0" / "deposits.json").read_text())
    assert doc0["blur_um"] == 0.0 and doc0["blur_source"] == "off"


def test_a_broken_blur_table(board, tmp_path, one_line_error):
    d, cam, _ = board
    c = json.loads(cam.read_text())
    c["blur"] = {"depth_mm": [32.0, 31.0], "sigma_px": [0.5, 0.6]}
    bad = tmp_path / "camera_badblur.json"
    bad.write_text(json.dumps(c))
    one_line_error(run("inspect", d, "--camera", bad, "--out", tmp_path / "o"), "camera_badblur.json",
                    "blur", "depth_mm")
    assert not (tmp_path / "o").exists()


def test_the_calibration_share_follows_the_principal_distance(board, tmp_path):
    """A camera.json whose covariance holds only the principal distance
    (sd 0.2 %): every cap-fit deposit's calibration share is what normal-case
    stereo gives analytically (heights scale with f, the base does not), and
    the stated u holds it in quadrature.  The law ignores the lens
    distortion (k1 = -0.12 here): with another f the undistorted points move
    by a position-dependent ~0.004 px, against ~1.2 px of disparity per
    0.1 mm of height, which across a 1 mm base adds up to ~10 % of the
    share; small deposits follow the law to 3 %."""
    d, cam, _ = board
    c = json.loads(cam.read_text())
    f = c["K"][0][0]
    e = 0.002
    c["covariance"] = {"names": ["fx", "fy"], "matrix": [[(f * e) ** 2] * 2] * 2}   # fx, fy fully correlated
    cc = tmp_path / "camera_cov.json"
    cc.write_text(json.dumps(c))
    out = tmp_path / "o"
    r = run("inspect", d, "--camera", cc, "--out", out, "--blur-um", "0")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "deposits.json").read_text())
    assert doc["calibration_uncertainty"].startswith("camera covariance (2 parameters: fx, fy)")
    fitted = [x for x in doc["deposits"] if x["method"] == "cap-fit"]
    assert len(fitted) >= 5 and sum(x["area_mm2"] < np.pi * 0.25 ** 2 for x in fitted) >= 3
    for x in fitted:
        a2 = x["area_mm2"] / np.pi
        h = x["height_max_um"] * 1e-3
        want = x["volume_pct"] * e * (3 * a2 + 3 * h * h) / (3 * a2 + h * h)
        tol = 0.03 if a2 < 0.25 ** 2 else 0.12
        assert x["volume_u_cal_pct"] == pytest.approx(want, rel=tol), x["id"]
        assert x["height_u_cal_um"] == pytest.approx(x["height_max_um"] * e, rel=tol), x["id"]
        assert x["volume_u_pct"] > x["volume_u_cal_pct"]


def test_an_uncorrected_stage_is_said_so(board, monkeypatch):
    # when the images cannot be registered on the bare board (too few pad
    # edges where they overlap) the stage positions are used as given, with
    # a warning, not silently
    from microcal.measure import stereo
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, _ = board
    ok = inspect_dataset(d, cam, blur_mm=0.0)
    assert ok["stage_correction_um"] is not None and not any("not corrected" in w for w in ok["warnings"])
    monkeypatch.setattr(stereo, "register_views",
                        lambda imgs, cams, *a, **k: stereo.Registration(
                            list(cams), np.full((len(cams), 2), np.nan), np.full((2 * len(cams),) * 2, np.nan),
                            np.array([c.C[:2] for c in cams])))
    bad = inspect_dataset(d, cam, blur_mm=0.0)
    assert bad["stage_correction_um"] is None
    assert any("stage's repeatability error was not corrected" in w and "dataset.json" in w for w in bad["warnings"])
    # and the centres' u cannot hold a repeatability nobody measured or gave
    assert any("do not hold the stage's repeatability" in w for w in bad["warnings"])
    assert all(np.isnan(r.offset_u_stage_um) for r in bad["results"])


def test_the_stage_share_of_the_centre_uncertainty(board, tmp_path, one_line_error):
    # two images side by side: the registration measures the stage's
    # repeatability on one degree of freedom, and says it may be far off
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, tr = board
    own = inspect_dataset(d, cam, blur_mm=0.0)
    st = own["stage"]
    assert st["source"].startswith("measured") and st["dof"] == 1
    assert any("1 degree(s) of freedom" in w and "--stage-repeat-um" in w for w in own["warnings"])
    # the stage's 1 um stated (the simulator's): every centre's u holds at
    # least the stage errors' mean over the two views, sigma sqrt(2 / 2)
    # radial, which no registration can see
    given = inspect_dataset(d, cam, blur_mm=0.0, stage_repeat_um=1.0)
    assert given["stage"]["source"] == "given" and 0.0 < given["stage"]["p_consistent"] <= 1.0
    assert not any("degree(s) of freedom" in w for w in given["warnings"])
    fitted = [r for r in given["results"] if r.method == "cap-fit"]
    assert len(fitted) >= 5
    for r in fitted:
        assert r.offset_u_stage_um >= 1.0 - 1e-9
        assert r.offset_u_um >= r.offset_u_stage_um
    # a stage stated far better than the images show: said so
    tight = inspect_dataset(d, cam, blur_mm=0.0, stage_repeat_um=0.01)
    moved = np.max(np.abs(np.diff(np.array(tight["stage_correction_um"]), axis=0)))
    assert moved > 0.2                     # the 1 um stage errors are there
    assert any("more than a stage repeatable to 0.01 um" in w for w in tight["warnings"])
    # in the files a user reads
    out = tmp_path / "insp"
    r = run("inspect", d, "--camera", cam, "--out", out, "--stage-repeat-um", "1", "--blur-um", "0")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "deposits.json").read_text())
    assert doc["stage"]["repeatability_um"] == 1.0 and doc["stage"]["source"] == "given"
    assert "repeatability 1.00 um per axis (given)" in (out / "report.html").read_text()
    assert all(row["offset_u_stage_um"] >= 1.0 - 1e-9 for row in doc["deposits"] if row["method"] == "cap-fit")
    # bad figures: one line, exit 2, naming what
    one_line_error(run("inspect", d, "--camera", cam, "--out", tmp_path / "x", "--stage-repeat-um", "-1"),
                   "--stage-repeat-um", "0 to 1000")
    man = json.loads((d / "dataset.json").read_text())
    d2 = tmp_path / "board2"
    shutil.copytree(d, d2)
    man["board"] = dict(man.get("board") or {}, stage_repeat_um="fast")
    (d2 / "dataset.json").write_text(json.dumps(man))
    one_line_error(run("inspect", d2, "--camera", cam, "--out", tmp_path / "y"),
                   "dataset.json", "board.stage_repeat_um", '"fast"')
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_a_program_that_does_not_match_the_board_is_said_so(board, tmp_path):
    # the program's y mirrored (a CAD frame with y up): most deposits land
    # off their paste and read as defects; the run says what to check
    import csv

    d, cam, _ = board
    rows = list(csv.DictReader((d / "deposits.csv").open()))
    ys = [float(r["y_mm"]) for r in rows]
    xs = [float(r["x_mm"]) for r in rows]
    for r in rows:
        # mirrored in x too, about the program's middle: a 2 x 1 board's
        # rows are few, so both axes keep the deposits inside the images
        r["x_mm"] = str(min(xs) + max(xs) - float(r["x_mm"]))
        r["y_mm"] = str(min(ys) + max(ys) - float(r["y_mm"]))
    p = tmp_path / "mirrored.csv"
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    out = tmp_path / "o"
    r = run("inspect", d, "--camera", cam, "--program", p, "--out", out, "--dense-only", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "deposits.json").read_text())
    seen = [x for x in doc["deposits"] if "not-seen" not in x["flags"]]
    bad = sum(1 for x in seen if x["flags"])
    assert 2 * bad > len(seen) >= 10
    assert any(f"{bad} of the {len(seen)} deposits" in w and "mirrored.csv" in w and "mirrored axis" in w
               for w in doc["warnings"]), doc["warnings"]
    # the program as printed draws no such warning
    out2 = tmp_path / "o2"
    assert run("inspect", d, "--camera", cam, "--out", out2, "--dense-only").returncode == 0
    assert not any("deposits the images see are flagged" in w
                   for w in json.loads((out2 / "deposits.json").read_text())["warnings"])


@pytest.mark.parametrize("value", ["-5", "nan", "5000", "shiny", ""])
def test_glare_highpass_values_checked_before_any_work(value):
    from microcal.cli.inspect import _checked_options
    from microcal.errors import InputError

    with pytest.raises(InputError, match="--glare-highpass-um: expected auto, or a high-pass sigma in um, "
                                         "0 .never. to 1000"):
        _checked_options("", None, None, 0.5, None, False, None, value)
    assert _checked_options("", None, None, 0.5, None, False, None, "120") == (None, 120.0)
    assert _checked_options("", None, None, 0.5, None, False, None, "Auto") == (None, None)
