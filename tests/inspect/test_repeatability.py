"""Repeatability of inspections of one board: the statistics on rows made up
here, and `microcal repeatability` on one simulated board imaged three
times (new sensor noise and stage errors each time)."""

import json

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.inspect.repeatability import repeatability
from _cli import run_cli as run


def _row(i, v, h, x, y, u=1.0, uc=0.0, flags=(), nl=10.0):
    return {"id": i, "volume_nominal_nl": nl, "flags": list(flags), "volume_pct": v, "height_max_um": h,
            "centroid_x_mm": x, "centroid_y_mm": y, "volume_u_pct": u, "volume_u_cal_pct": uc,
            "height_u_um": 0.5, "height_u_cal_um": 0.0, "offset_u_um": 1.0, "offset_u_cal_um": 0.0}


def test_the_spread_pooled_over_the_deposits(rng):
    n_dep, n_run = 40, 4
    v = 100 + 2.0 * rng.standard_normal((n_run, n_dep))
    h = 90 + 0.5 * rng.standard_normal((n_run, n_dep))
    shift = 1e-3 * rng.standard_normal((n_run, 2))                 # the board's shift per run, 1 um
    xy = 1e-3 * 1.5 * rng.standard_normal((n_run, n_dep, 2)) + shift[:, None]
    runs = [[_row(i + 1, v[k, i], h[k, i], *xy[k, i], u=2.5, uc=1.5) for i in range(n_dep)] for k in range(n_run)]
    res = repeatability(runs)
    p = res["pooled"]
    sd = lambda a: np.sqrt(np.mean(np.var(a, axis=0, ddof=1)))      # noqa: E731 (pooled over the deposits)
    assert p["sd_volume_pct"] == pytest.approx(sd(v), rel=1e-12)
    assert p["sd_height_um"] == pytest.approx(sd(h), rel=1e-12)
    assert p["sd_centroid_um"] == pytest.approx(1000 * np.hypot(sd(xy[..., 0]), sd(xy[..., 1])), rel=1e-12)
    # the stated u less the calibration's share: sqrt(2.5^2 - 1.5^2) = 2
    assert p["u_volume_random_pct"] == pytest.approx(2.0)
    assert p["sd_over_u_volume"] == pytest.approx(np.sqrt(np.mean(np.var(v, axis=0, ddof=1) / 4.0)), rel=1e-12)
    assert p["p_to_t_volume"] == pytest.approx(6 * sd(v) / 100.0)
    # the board's shift and each deposit's own scatter, apart
    d = xy - xy.mean(axis=0)
    s = d.mean(axis=1)
    assert p["sd_board_shift_um"] == pytest.approx(1000 * np.sqrt(np.sum(s ** 2) / (n_run - 1)), rel=1e-12)
    # (drawn: 1.5 um per axis each deposit, 1 um per axis the board; ~230 and 3 degrees of freedom)
    assert p["sd_centroid_local_um"] == pytest.approx(1.5 * np.sqrt(2), rel=0.15)
    assert 0.3 < p["sd_board_shift_um"] / np.sqrt(2) < 2.5
    assert res["left_out"] == 0 and res["flag_changes"] == [] and list(res["by_volume_nl"]) == ["10"]


def test_missing_runs_are_left_out_and_changed_flags_listed():
    a = [_row(1, 100, 90, 0, 0), _row(2, 100, 90, 1, 0)]
    b = [_row(1, 101, 91, 0, 0, flags=["excess"]), _row(2, 0, 0, 1, 0, flags=["missing"])]
    res = repeatability([a, b])
    assert res["left_out"] == 1 and res["flag_changes"] == [1, 2] and len(res["deposits"]) == 1
    with pytest.raises(InputError, match="run 2: its deposits .* not those of run 1"):
        repeatability([a, [a[0]]])
    with pytest.raises(InputError, match="two or more"):
        repeatability([a])


@pytest.fixture(scope="module")
def three_runs(tmp_path_factory):
    from microcal.io import read_json, write_json
    from microcal.pipeline.inspect import inspect_dataset, write_outputs
    from microcal.simulate.board import simulate_board

    root = tmp_path_factory.mktemp("repeat")
    outs = []
    for k in (1, 2, 3):
        d = root / f"board{k}"
        simulate_board(d, grid=(2, 1), image_size=(1024, 1024), step_mm=4.0, seed=21, volumes_nl=(5.0, 20.0, 50.0),
                       defect_rate=0.0, noise_seed=k)
        tr = read_json(d / "truth.json")
        c = dict(tr["images"][0]["camera"])
        R, C = c.pop("R"), c.pop("C")
        cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
        o = root / f"inspection{k}"
        write_outputs(o, inspect_dataset(d, cam, blur_mm=0.0), {"thresholds": {"insufficient_pct": 50.0,
                                                                              "excess_pct": 150.0}})
        outs.append(o)
    write_json(root / "camera.json", dict(cam, model="pinhole", version=1))
    return root, outs


def test_one_board_imaged_three_times(three_runs, tmp_path):
    """Measured: volume sd 2.54 % of the programmed volume over 35 deposits
    of 5-50 nl (one 4 mm stage pair of 1024 x 1024 crops), sd / stated u
    1.09 for the volume, 1.25 for the height, 1.17 for the centroid (1.28
    before its u held the stage errors the registration cannot correct;
    1.04 with the stage's 1 um stated instead of measured on the pair's one
    degree of freedom) (the images' noise and the stage's 1 um errors are
    new each time; the board and the camera the same)."""
    root, outs = three_runs
    # the same board (its truth), imaged anew (other images)
    t1, t2 = (json.loads((root / f"board{k}" / "truth.json").read_text()) for k in (1, 2))
    assert t1["deposits"] == t2["deposits"] and t1["noise_seed"] == 1 and t2["noise_seed"] == 2
    assert (root / "board1" / "board_00.png").read_bytes() != (root / "board2" / "board_00.png").read_bytes()
    r = run("repeatability", *outs, "--out", tmp_path / "rep", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    doc = json.loads((tmp_path / "rep" / "repeatability.json").read_text())
    assert (tmp_path / "rep" / "repeatability.csv").is_file()
    # against the runs' own figures, computed here
    v = np.array([[d["volume_pct"] for d in json.loads((o / "deposits.json").read_text())["deposits"]]
                  for o in outs])
    assert res["deposits"] == v.shape[1] >= 20 and res["left_out"] == 0
    assert res["pooled"]["sd_volume_pct"] == pytest.approx(np.sqrt(np.mean(np.var(v, axis=0, ddof=1))), rel=1e-9)
    assert doc["pooled"] == res["pooled"]
    assert 0.1 < res["pooled"]["sd_volume_pct"] < 4.0
    # the stated uncertainty is of the order of the spread
    assert 0.5 < res["pooled"]["sd_over_u_volume"] < 2.5
    # the centroid's too, now that it holds the stage's share
    assert 0.6 < res["pooled"]["sd_over_u_centroid"] < 1.6
    # nothing overwritten; bad input is one line
    r2 = run("repeatability", *outs, "--out", tmp_path / "rep")
    assert r2.returncode == 2 and "exists already" in r2.stderr and len(r2.stderr.strip().splitlines()) == 1
    r3 = run("repeatability", outs[0], root / "board1")
    assert r3.returncode == 2 and "deposits.json" in r3.stderr and "Traceback" not in r3.stderr
    r4 = run("repeatability", outs[0])
    assert r4.returncode == 2 and "two or more" in r4.stderr


def test_the_placement_over_the_runs():
    from microcal.inspect.repeatability import placement_spread

    rng = np.random.default_rng(5)
    o = rng.normal(0.0, 0.1, (4, 2))
    rot = rng.normal(0.0, 0.2, 4)
    ppm = 300.0 + rng.normal(0.0, 50.0, 4)
    pl = [{"origin_stage_xy_mm": list(a), "rotation_deg": float(r), "scale_ppm": float(p), "scale_fitted": True,
           "scale_u_ppm": u} for a, r, p, u in zip(o, rot, ppm, (40.0, 50.0, 60.0, 50.0))]
    q = placement_spread(pl)
    np.testing.assert_allclose(q["sd_origin_um"], 1000.0 * np.std(o, axis=0, ddof=1), rtol=1e-12)
    assert q["sd_rotation_deg"] == pytest.approx(np.std(rot, ddof=1), rel=1e-12)
    assert q["sd_scale_ppm"] == pytest.approx(np.std(ppm, ddof=1), rel=1e-12)
    assert q["u_scale_ppm"] == pytest.approx(np.sqrt(np.mean(np.square([40.0, 50.0, 60.0, 50.0]))), rel=1e-12)
    assert q["sd_over_u_scale"] == pytest.approx(q["sd_scale_ppm"] / q["u_scale_ppm"], rel=1e-12)
    # a run without fiducials: no placement to compare; a rigid placement: no scale u
    assert placement_spread(pl[:3] + [None]) is None
    rigid = [dict(p, scale_fitted=False, scale_ppm=0.0, scale_u_ppm=None) for p in pl]
    assert "u_scale_ppm" not in placement_spread(rigid) and placement_spread(rigid)["sd_scale_ppm"] == 0.0
