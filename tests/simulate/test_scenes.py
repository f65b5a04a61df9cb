"""Capture plans: manifest and truth.json contents, manufacturing
deviations, stage errors, bit-for-bit reproducibility, and the CLI."""

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from microcal.errors import InputError
from microcal.io import load_dataset, read_image
from microcal.simulate.scenes import perspective_camera, simulate_perspective


@pytest.fixture(scope="module")
def quick_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    path = simulate_perspective(out, quick=True, grid=(2, 1), zhang_views=1, seed=7)
    return out, path


def test_manifest_follows_design_and_loads(quick_set):
    out, path = quick_set
    ds = load_dataset(out)
    assert ds.kind == "perspective" and ds.target == "stepped-field"
    roles = [im.role for im in ds.images]
    assert roles.count("calibration") == 2 and roles.count("evaluation") == 2
    assert roles.count("zhang") == 1
    ev = [im for im in ds.images if im.role == "evaluation"]
    assert all(im.target == "glass-field" for im in ev)
    z = [im for im in ds.images if im.role == "zhang"][0]
    assert z.target.startswith("chessboard:")
    cal = [im for im in ds.images if im.role == "calibration"]
    assert [im.stage_xy_mm for im in cal] == [im.stage_xy_mm for im in ev]
    assert cal[0].stage_xy_mm[0] != cal[1].stage_xy_mm[0]
    img = read_image(cal[0].path)
    assert img.dtype == np.uint8 and img.shape == (1024, 1024)


def test_truth_has_deviations_stage_errors_and_markers(quick_set):
    out, _ = quick_set
    tr = json.loads((out / "truth.json").read_text())
    true = np.array(tr["field_true"]["xyz"])
    nom = np.array(tr["field_nominal"]["xyz"])
    assert tr["field_true"]["ids"] == tr["field_nominal"]["ids"]
    dev_um = (true - nom) * 1000.0
    assert np.allclose(dev_um.std(axis=0), 5.0, rtol=0.15)  # ~5 um in x, y, z
    g = np.array(tr["glass_true"]["xyz_target"]) - np.array(tr["glass_nominal"]["xyz"])
    assert 0.3 < g.std() * 1000 < 0.7
    for im in tr["images"]:
        if im["role"] == "zhang":
            assert im["tilt_deg"] <= tr["bench"]["chessboard_max_tilt_deg"] + 1e-9
            continue
        d_um = (np.array(im["stage_xy_true_mm"]) - np.array(im["stage_xy_mm"])) * 1000
        assert np.all(np.abs(d_um) < 5.0) and np.any(d_um != 0)
        cam = im["camera"]
        assert np.allclose(cam["C"][:2], im["stage_xy_true_mm"])
        vis = [m for m in im["markers"] if m["visible"]]
        assert len(vis) > 20
        for key in ("id", "kind", "u", "v", "u_proj", "v_proj", "visible"):
            assert key in vis[0]
    # R is the same for every image (normal case), z never moves
    Rs = {json.dumps(im["camera"]["R"]) for im in tr["images"]}
    Cz = {im["camera"]["C"][2] for im in tr["images"]}
    assert len(Rs) == 1 and len(Cz) == 1


def test_truth_positions_match_the_pixels(quick_set):
    """The intensity centroid of isolated visible dots in a noisy, blurred
    calibration image lies near the truth (a sanity check, not a detector)."""
    out, _ = quick_set
    tr = json.loads((out / "truth.json").read_text())
    im = tr["images"][0]
    img = read_image(out / im["path"]).astype(np.float64)
    errs = []
    for m in im["markers"]:
        if not m["visible"] or m["kind"] != "dot":
            continue
        u, v = int(round(m["u"])), int(round(m["v"]))
        r = 40
        if u < r or v < r or u > img.shape[1] - r - 1 or v > img.shape[0] - r - 1:
            continue
        patch = img[v - r: v + r + 1, u - r: u + r + 1]
        w = np.clip(patch - 60.0, 0, None)  # threshold between ground and mark
        yy, xx = np.mgrid[-r: r + 1, -r: r + 1]
        errs.append(np.hypot((w * xx).sum() / w.sum() + u - m["u"], (w * yy).sum() / w.sum() + v - m["v"]))
    assert len(errs) > 10
    assert np.median(errs) < 0.1, np.median(errs)


def test_same_seed_same_files_different_seed_different(tmp_path):
    a = simulate_perspective(tmp_path / "a", quick=True, grid=(1, 1), zhang_views=1, seed=3,
                             image_size=(384, 384))
    b = simulate_perspective(tmp_path / "b", quick=True, grid=(1, 1), zhang_views=1, seed=3,
                             image_size=(384, 384))
    c = simulate_perspective(tmp_path / "c", quick=True, grid=(1, 1), zhang_views=1, seed=4,
                             image_size=(384, 384))
    names = sorted(p.name for p in a.parent.iterdir())
    assert names == sorted(p.name for p in b.parent.iterdir())
    for n in names:
        assert (a.parent / n).read_bytes() == (b.parent / n).read_bytes(), n
    assert (a.parent / "cal_00.png").read_bytes() != (c.parent / "cal_00.png").read_bytes()


def test_bad_options_raise_inputerror(tmp_path):
    with pytest.raises(InputError, match="unknown option"):
        simulate_perspective(tmp_path, quick=True, colour=True)
    with pytest.raises(InputError, match="grid"):
        simulate_perspective(tmp_path, quick=True, grid=(0, 2))
    with pytest.raises(InputError, match="preset"):
        simulate_perspective(tmp_path, preset="9mm-1")


def test_bench_camera_is_the_normal_case_with_a_small_tilt():
    cam = perspective_camera("10mm-5.9", stage_xy_mm=(1.0, 2.0))
    axis = cam.R[2]  # world direction of the optical axis
    tilt = np.degrees(np.arccos(-axis[2]))
    assert 0.15 < tilt < 0.25
    assert cam.C[0] == 1.0 and cam.C[1] == 2.0


def test_cli_simulate_perspective_and_telecentric_command(tmp_path):
    from microcal.cli.simulate import register

    app = typer.Typer()
    register(app)

    @app.callback()
    def _root():
        pass

    r = CliRunner().invoke(app, ["simulate", "perspective", "--quick", "--grid", "1x1",
                                 "--zhang-views", "0", "--out", str(tmp_path / "d"), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["images"] == {"calibration": 1, "evaluation": 1}
    assert (tmp_path / "d" / "truth.json").is_file()
    h = CliRunner().invoke(app, ["simulate", "--help"])
    assert "telecentric" in h.output and "perspective" in h.output
    bad = CliRunner().invoke(app, ["simulate", "perspective", "--grid", "3by3", "--out", str(tmp_path / "e")])
    assert bad.exit_code != 0
