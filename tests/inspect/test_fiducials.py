"""The board's placement measured on its fiducials: a simulated board
clamped 120 um and 0.3 deg off the origin its manifest gives, against the
simulator's truth."""

import json

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.targets.board import Fiducials, PrintProgram, fit_placement, read_fiducials, read_program
from _cli import run_cli as _run

PLACEMENT_UM, PLACEMENT_DEG = (120.0, -80.0), 0.3


def test_the_placement_fit_recovers_a_rigid_motion(rng):
    b = rng.uniform(-10, 10, (5, 2))
    t = np.radians(0.7)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    s = np.array([3.0, -2.0]) + b @ R.T
    origin, deg, resid, _ = fit_placement(b, s)
    np.testing.assert_allclose(origin, [3.0, -2.0], atol=1e-12)
    assert deg == pytest.approx(0.7, abs=1e-12) and np.abs(resid).max() < 1e-12
    # one point: the translation alone
    origin, deg, _, _ = fit_placement(b[:1], s[:1])
    assert deg == 0.0 and np.allclose(origin, s[0] - b[0])
    p = PrintProgram([1, 2], b[:2], [5, 5], [330, 330]).placed([3.0, -2.0], 0.7)
    np.testing.assert_allclose(p.stage_xy_mm, s[:2], atol=1e-12)
    np.testing.assert_allclose(p.to_board(p.stage_xy_mm), b[:2], atol=1e-12)


def test_the_placement_fit_recovers_a_similarity(rng):
    # a board 250 ppm larger than its program (a PCB's stretch), rotated and moved
    b = rng.uniform(-10, 10, (4, 2))
    t = np.radians(-0.4)
    k = 1.00025
    R = k * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    s = np.array([0.12, 0.08]) + b @ R.T
    pl = fit_placement(b, s, scale=True)
    np.testing.assert_allclose(pl.origin_mm, [0.12, 0.08], atol=1e-12)
    assert pl.rotation_deg == pytest.approx(-0.4, abs=1e-10) and pl.scale == pytest.approx(k, abs=1e-12)
    assert np.abs(pl.residuals_mm).max() < 1e-12
    # rigid: the scale is left in the residuals (2.5 um at 10 mm)
    rigid = fit_placement(b, s)
    assert rigid.scale == 1.0 and np.abs(rigid.residuals_mm).max() > 1e-3
    # the program placed so maps both ways, and keeps its scale through a JSON round trip
    p = PrintProgram([1, 2, 3, 4], b, [5] * 4, [330] * 4).placed(pl.origin_mm, pl.rotation_deg, pl.scale)
    np.testing.assert_allclose(p.stage_xy_mm, s, atol=1e-12)
    np.testing.assert_allclose(p.to_board(s), b, atol=1e-12)
    q = PrintProgram.from_dict(p.to_dict())
    assert q.scale == p.scale and q.rotation_deg == p.rotation_deg
    with pytest.raises(InputError, match="scale must lie within"):
        PrintProgram([1], b[:1], [5], [330], scale=1.2)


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
    """Measured: the origin 0.76 / 1.73 um and the rotation 0.0016 deg off
    the truth, the board's scale -149 ppm (the three fiducials 1.3-2.8 um
    off their true places: what no registration sees of the stage's 1 um
    errors, their mean and their share in the board's scale, some 350 ppm
    on a 4 mm pair; the deposits share them, and the scale fitted on three
    fiducials takes them out), the deposits' centroids 2.86 um RMS in the
    board frame against 145 um with the origin as given (two good deposits
    then flagged offset)."""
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


def test_a_stretched_board_is_measured_at_its_own_scale(tmp_path):
    """A board 400 ppm larger than its program (the stage exact, so only
    the board's own scale is there to find): three fiducials measure it and
    the deposits are judged against the board as it is.  Measured: +315
    ppm (u 64 ppm: the fiducials' 0.3-1 um detection errors over their 9 mm
    span); the scale left in the deposits' offsets against the truth +66
    ppm, against +384 ppm placed rigidly (centroids 3.0 against 3.4 um RMS:
    on this short pair the fit's own noise is the most of it)."""
    from microcal.io import read_json
    from microcal.pipeline.inspect import inspect_dataset
    from microcal.simulate.board import simulate_board

    d = tmp_path / "board"
    simulate_board(d, grid=(2, 1), image_size=(1024, 1024), step_mm=4.0, seed=21, volumes_nl=(5.0, 20.0, 50.0),
                   defect_rate=0.0, fiducials=True, placement_um=PLACEMENT_UM, placement_deg=PLACEMENT_DEG,
                   placement_ppm=400.0, stage_repeat_um=0.0)
    tr = read_json(d / "truth.json")
    assert tr["board"]["placement"]["scale_ppm"] == 400.0
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
    run = inspect_dataset(d, cam, blur_mm=0.0)
    rigid = inspect_dataset(d, cam, blur_mm=0.0, placement_scale=False)
    pl = run["placement"]
    assert pl["scale_fitted"] and not rigid["placement"]["scale_fitted"] and rigid["placement"]["scale_ppm"] == 0.0
    # within three of its stated standard uncertainties (the fiducials'
    # noise through the fit)
    assert 0.0 < pl["scale_u_ppm"] < 200.0
    assert abs(pl["scale_ppm"] - 400.0) < 3.0 * pl["scale_u_ppm"]
    # the stretch in the deposits' offsets: their errors against the truth
    # grow with the distance from the middle, by the scale left in them
    def scale_left_ppm(res):
        truth = {t["id"]: t for t in tr["deposits"]}
        rs = [r for r in res["results"] if r.method == "cap-fit"]
        X = np.array([truth[r.id]["centroid_mm"] for r in rs])
        e = np.array([[r.centroid_x_mm, r.centroid_y_mm] for r in rs]) - X
        X = X - X.mean(axis=0)
        return 1e6 * float(np.sum(X * e) / np.sum(X * X)), len(rs)

    left, n = scale_left_ppm(run)
    left_rigid, _ = scale_left_ppm(rigid)
    assert n >= 20
    assert abs(left_rigid - 400.0) < 3.0 * pl["scale_u_ppm"]     # rigid: the stretch stays
    assert abs(left) < 3.0 * pl["scale_u_ppm"] and abs(left) < 0.5 * abs(left_rigid)
    assert pl["residual_rms_um"] < rigid["placement"]["residual_rms_um"]


def test_simulate_board_draws_a_clamped_stretched_board(tmp_path, one_line_error):
    r = _run("simulate", "board", "--quick", "--fiducials", "--placement", "120,-80,0.3,300", "--out",
             tmp_path / "b", "--json")
    assert r.returncode == 0, r.stderr
    pl = json.loads((tmp_path / "b" / "truth.json").read_text())["board"]["placement"]
    assert pl == {"offset_um": [120.0, -80.0], "rotation_deg": 0.3, "scale_ppm": 300.0,
                  "origin_stage_xy_mm": [pytest.approx(0.12), pytest.approx(-0.08)]}
    for bad in ("1,2", "1,2,0,99999", "a,b,c"):
        one_line_error(_run("simulate", "board", "--quick", "--placement", bad, "--out", tmp_path / "x"),
                       "--placement", "DX,DY,DEG[,PPM]")
    assert not (tmp_path / "x").exists()
