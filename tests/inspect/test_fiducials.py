"""The board's placement measured on its fiducials: a simulated board
clamped 120 um and 0.3 deg off the origin its manifest gives, against the
simulator's truth."""

import json
import subprocess
import sys

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.targets.board import Fiducials, PrintProgram, fit_placement, read_fiducials, read_program

PLACEMENT_UM, PLACEMENT_DEG = (120.0, -80.0), 0.3


def test_the_placement_fit_recovers_a_rigid_motion(rng):
    b = rng.uniform(-10, 10, (5, 2))
    t = np.radians(0.7)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    s = np.array([3.0, -2.0]) + b @ R.T
    origin, deg, resid = fit_placement(b, s)
    np.testing.assert_allclose(origin, [3.0, -2.0], atol=1e-12)
    assert deg == pytest.approx(0.7, abs=1e-12) and np.abs(resid).max() < 1e-12
    # one point: the translation alone
    origin, deg, _ = fit_placement(b[:1], s[:1])
    assert deg == 0.0 and np.allclose(origin, s[0] - b[0])
    p = PrintProgram([1, 2], b[:2], [5, 5], [330, 330]).placed([3.0, -2.0], 0.7)
    np.testing.assert_allclose(p.stage_xy_mm, s[:2], atol=1e-12)
    np.testing.assert_allclose(p.to_board(p.stage_xy_mm), b[:2], atol=1e-12)


def test_fiducial_files_are_read_and_checked(tmp_path):
    f = tmp_path / "fid.csv"
    f.write_text("id,x_mm,y_mm,diameter_um\nA,1,2,1000\nB,3,4,1000\n")
    fd = read_fiducials(f)
    assert fd.ids == ("A", "B") and fd.xy_mm.tolist() == [[1, 2], [3, 4]]
    f.write_text("id,x_mm,diameter_um\nA,1,1000\n")
    with pytest.raises(InputError, match=r"fid.csv: expected CSV columns .*missing y_mm"):
        read_fiducials(f)
    f.write_text("id,x_mm,y_mm,diameter_um\nA,1,2,1000\nA,3,4,1000\n")
    with pytest.raises(InputError, match="fid.csv.*'A' appears twice"):
        read_fiducials(f)
    f.write_text("id,x_mm,y_mm,diameter_um\nA,1,two,1000\n")
    with pytest.raises(InputError, match="fid.csv: fiducial 0: key 'y_mm' expected a number"):
        read_fiducials(f)
    with pytest.raises(InputError, match="not found"):
        read_fiducials(tmp_path / "none.csv")
    # a JSON program carries its fiducials and its placement through a round trip
    p = PrintProgram([1], [[0.5, 0.5]], [5], [330], board_origin_mm=[1, 1], rotation_deg=0.2, fiducials=fd)
    j = tmp_path / "prog.json"
    j.write_text(json.dumps(p.to_dict()))
    q = read_program(j)
    assert q.fiducials.ids == ("A", "B") and q.rotation_deg == 0.2
    np.testing.assert_allclose(q.stage_xy_mm, p.stage_xy_mm)
    with pytest.raises(InputError, match="diameter_um must be positive"):
        Fiducials(("A",), [[0, 0]], [0])


@pytest.fixture(scope="module")
def placed_board(tmp_path_factory):
    """A 2 x 1 board of 1024 x 1024 crops with three fiducials, clamped off
    where its manifest says, the true camera; inspected with and without
    the fiducials."""
    from microcal.io import read_json
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("fid") / "board"
    simulate_board(d, grid=(2, 1), image_size=(1024, 1024), step_mm=4.0, seed=21, volumes_nl=(5.0, 20.0, 50.0),
                   defect_rate=0.0, fiducials=True, placement_um=PLACEMENT_UM, placement_deg=PLACEMENT_DEG)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
    return d, cam, tr, inspect_dataset(d, cam, blur_mm=0.0), inspect_dataset(d, cam, blur_mm=0.0, fiducials=False)


def _centroid_errors_um(run, tr):
    truth = {t["id"]: t for t in tr["deposits"]}
    return np.array([1000 * np.hypot(r.centroid_x_mm - truth[r.id]["centroid_mm"][0],
                                     r.centroid_y_mm - truth[r.id]["centroid_mm"][1])
                     for r in run["results"] if "not-seen" not in r.flags])


def test_the_fiducials_give_the_board_placement(placed_board):
    """Measured: the origin 0.9 / 1.95 um and the rotation 0.0016 deg off
    the truth (the three fiducials 0.9-2.6 um off their true places: what
    no registration sees of the stage's 1 um errors, their mean and their
    share in the board's scale, which the deposits share), the
    deposits' centroids 2.9 um RMS in the board frame against 145 um with
    the origin as given (two good deposits then flagged offset)."""
    d, cam, tr, run, plain = placed_board
    pl = run["placement"]
    true = tr["board"]["placement"]
    assert true["offset_um"] == list(PLACEMENT_UM) and true["rotation_deg"] == PLACEMENT_DEG
    err = 1000 * (np.array(pl["origin_stage_xy_mm"]) - true["origin_stage_xy_mm"])
    assert np.hypot(*err) < 5.0                                     # um
    assert abs(pl["rotation_deg"] - PLACEMENT_DEG) < 0.01           # deg: 1.6 um over 9 mm
    assert pl["given_origin_stage_xy_mm"] == [0.0, 0.0] and len(pl["fiducials"]) == 3
    assert all(len(f["views"]) == 2 and f["rms_px"] < 0.1 for f in pl["fiducials"])
    # each fiducial against its true stage position
    t = np.radians(PLACEMENT_DEG)
    Rp = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    for f, ft in zip(pl["fiducials"], tr["fiducials"]):
        want = np.array(true["origin_stage_xy_mm"]) + Rp @ [ft["x_mm"], ft["y_mm"]]
        assert 1000 * np.hypot(*(np.array(f["stage_xy_mm"]) - want)) < 5.0, f
    ce, ce0 = _centroid_errors_um(run, tr), _centroid_errors_um(plain, tr)
    assert ce.size >= 20
    assert np.sqrt(np.mean(ce ** 2)) < 5.0
    assert np.sqrt(np.mean(ce0 ** 2)) > 100.0                       # what the fiducials are for
    assert not any(r.flags for r in run["results"])
    assert "placement" not in plain


def _run(*args):
    return subprocess.run([sys.executable, "-m", "microcal.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_the_placement_is_written_and_reported(placed_board, tmp_path):
    d, cam, tr, run, _ = placed_board
    cj = tmp_path / "camera.json"
    cj.write_text(json.dumps(dict(cam, model="pinhole", version=1)))
    out = tmp_path / "out"
    r = _run("inspect", d, "--camera", cj, "--out", out, "--blur-um", "0", "--dense-only")
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "deposits.json").read_text())
    assert doc["placement"]["origin_stage_xy_mm"] == pytest.approx(run["placement"]["origin_stage_xy_mm"])
    page = (out / "report.html").read_text()
    assert "board placement: origin (" in page and "from 3 fiducial(s) (F1, F2, F3" in page


def test_wrong_fiducials_are_one_line_errors(placed_board, tmp_path, one_line_error):
    d, cam, tr, _, _ = placed_board
    cj = tmp_path / "camera.json"
    cj.write_text(json.dumps(dict(cam, model="pinhole", version=1)))
    fid = read_fiducials(d / "fiducials.csv")
    # F2 listed 2 mm from where it is: nothing there
    far = tmp_path / "far.csv"
    far.write_text(Fiducials(fid.ids, fid.xy_mm + [[0, 0], [0, 2.0], [0, 0]], fid.diameter_um).to_csv())
    one_line_error(_run("inspect", d, "--camera", cj, "--out", tmp_path / "o1", "--fiducials", far),
                    "fiducial 'F2'", "not found within 0.5 mm", "board_0")
    # F3 listed 0.2 mm off: found, but 0.2 mm from where the other two place the board
    off = tmp_path / "off.csv"
    off.write_text(Fiducials(fid.ids, fid.xy_mm + [[0, 0], [0, 0], [0.2, 0]], fid.diameter_um).to_csv())
    one_line_error(_run("inspect", d, "--camera", cj, "--out", tmp_path / "o2", "--fiducials", off),
                    "from where the other fiducials place the board")
    one_line_error(_run("inspect", d, "--camera", cj, "--out", tmp_path / "o3", "--fiducial-search-mm", "-1"),
                    "--fiducial-search-mm")
    for o in ("o1", "o2", "o3"):
        assert not (tmp_path / o).exists()


def test_one_fiducial_places_the_origin_and_says_the_rotation_is_not_measured(placed_board):
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, tr, _, _ = placed_board
    fid = read_fiducials(d / "fiducials.csv")
    one = Fiducials(fid.ids[:1], fid.xy_mm[:1], fid.diameter_um[:1])
    run = inspect_dataset(d, cam, blur_mm=0.0, fiducials=one, fit=False)
    assert run["placement"]["rotation_deg"] == 0.0 and len(run["placement"]["fiducials"]) == 1
    assert any("rotation is not" in w for w in run["warnings"])


def test_your_own_board_from_a_folder_of_images(placed_board, tmp_path):
    """A user's walk: board images and their stage positions (no manifest),
    `microcal init --role inspection --stage-csv`, `init --check`, then
    `microcal inspect` with the program, the fiducials and the origin as
    options: the same placement as from the simulator's own manifest."""
    import shutil

    d, cam, tr, run0, _ = placed_board
    own = tmp_path / "own"
    own.mkdir()
    man = json.loads((d / "dataset.json").read_text())
    with open(tmp_path / "stage.csv", "w") as fh:
        fh.write("path,x_mm,y_mm\n")
        for im in man["images"]:
            shutil.copy(d / im["path"], own / im["path"])
            fh.write(f"{im['path']},{im['stage_xy_mm'][0]},{im['stage_xy_mm'][1]}\n")
    r = _run("init", own, "--role", "inspection", "--stage-csv", tmp_path / "stage.csv")
    assert r.returncode == 0 and "none (board images)" in r.stdout + r.stderr, r.stdout + r.stderr
    r = _run("init", "--check", own)
    assert r.returncode == 0, r.stdout + r.stderr
    cj = tmp_path / "camera.json"
    cj.write_text(json.dumps(dict(cam, model="pinhole", version=1)))
    out = tmp_path / "out"
    r = _run("inspect", own, "--camera", cj, "--program", d / "deposits.csv", "--fiducials", d / "fiducials.csv",
             "--board-origin", "0,0", "--blur-um", "0", "--dense-only", "--out", out)
    assert r.returncode == 0, r.stderr
    pl = json.loads((out / "deposits.json").read_text())["placement"]
    assert pl["origin_stage_xy_mm"] == pytest.approx(run0["placement"]["origin_stage_xy_mm"], abs=1e-9)
    # a board object naming a file that is not there is a problem the check names
    m = json.loads((own / "dataset.json").read_text())
    m["board"] = {"program": "deposits.csv"}
    (own / "dataset.json").write_text(json.dumps(m))
    r = _run("init", "--check", own)
    assert r.returncode == 2 and "board.program" in r.stdout + r.stderr


def test_fiducials_seen_by_some_views_are_moved_into_the_registered_frame(tmp_path):
    """A 3 x 3 board of 768 x 768 crops: each corner fiducial is seen by
    four of the nine views only, so it carries their stage errors; the stage
    registration's shifts move it into the frame the deposits are measured
    in (each fiducial by minus the mean shift of its views) and the board
    is placed again there.  Measured: corrections of 0.4-0.6 um, the origin
    0.32 um from the truth (0.52 um on the fiducials as measured), the
    centroids 2.0 um RMS over 21 deposits."""
    from microcal.io import read_json
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    d = tmp_path / "board"
    simulate_board(d, grid=(3, 3), image_size=(768, 768), step_mm=4.65, seed=23, area="union",
                   volumes_nl=(5.0, 20.0, 50.0), defect_rate=0.0, fiducials=True, placement_um=PLACEMENT_UM, placement_deg=PLACEMENT_DEG)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
    run = inspect_dataset(d, cam, blur_mm=0.0, stage_repeat_um=1.0)
    pl = run["placement"]
    assert pl["frame"] == "registered"
    names = [im["path"] for im in tr["images"]]
    shifts = np.array(run["stage_correction_um"])
    partial = 0
    for f in pl["fiducials"]:
        views = [names.index(v) for v in f["views"]]
        np.testing.assert_allclose(f["registration_um"], -shifts[views].mean(axis=0), atol=1e-3)
        partial += len(views) < len(names)
    assert partial >= 1 and max(np.hypot(*f["registration_um"]) for f in pl["fiducials"]) > 0.1
    err = 1000 * (np.array(pl["origin_stage_xy_mm"]) - tr["board"]["placement"]["origin_stage_xy_mm"])
    assert np.hypot(*err) < 5.0
    ce = _centroid_errors_um(run, tr)
    assert ce.size >= 10 and np.sqrt(np.mean(ce ** 2)) < 5.0
    # the centres' u holds the placement's share: the fiducials' noise
    # through the fit, at least sigma_f sqrt(2 / n_f) radial
    fitted = [r for r in run["results"] if r.method == "cap-fit"]
    floor = 1e-3 * pl["fiducial_sigma_um"] * np.sqrt(2.0 / len(pl["fiducials"]))
    assert fitted and all(1e-3 * r.offset_u_stage_um >= floor - 1e-9 for r in fitted)
