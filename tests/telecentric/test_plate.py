"""Telecentric calibration from a planar dot plate against the simulator's truth, and its bad-input errors."""

import json

import numpy as np
import pytest

from microcal.calibrate.telecentric_plate import MIN_DOTS, distort_plate, fit_plate, undistort_plate
from microcal.pipeline.telecentric_plate import plate_view
from microcal.errors import CalibrationError, DegenerateGeometryError, DetectionError, InputError, MicrocalError
from microcal.geometry import euler_to_matrix
from microcal.simulate import telecentric as ts
from microcal.targets.dots import circle_grid

FACING = np.diag([1.0, -1.0, -1.0])  # plate Z towards the camera
TILTS = ts.PLATE_TILTS_DEG[:4]
FOCUS = ts.PLATE_FOCUS_OFFSETS_UM
TV = 1e-4  # the lens's TV distortion, Q IV.A's bound, to be recovered


def _shoot(cam, tg, R_cp, shift, dl, rng, E, aperture="3"):
    R_wp = cam.R.T @ R_cp
    ctr = tg.xyz.mean(axis=0) * 1000.0
    t = cam.R.T @ shift - R_wp @ ctr
    l0 = cam.focus_for(R_wp @ ctr + t)
    cmd = float(np.rint(l0 + dl))
    actual = cmd + E.focus_repeat_um * rng.standard_normal()
    img = ts.render_plate(cam, tg, R_wp, t, actual, ts.APERTURES[aperture], rng=rng, tv_distortion=E.tv_distortion)
    return img, cmd


@pytest.fixture(scope="module")
def ideal_views():
    """Camera 1 of Q's bench on the ideal bench plus the lens's distortion: 4 tilts x 2 focus positions."""
    cam = ts.default_cameras()[1]
    tg = ts.plate_target()
    E = ts.BenchErrors.ideal().with_(tv_distortion=TV)
    rng = np.random.default_rng(5)
    views, truth = [], {}
    for a, ang in enumerate(TILTS):
        R_cp = euler_to_matrix(np.radians(ang), "xyz") @ FACING
        truth[a] = R_cp
        shift = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), 0.0])
        for j, dl in enumerate(FOCUS):
            img, cmd = _shoot(cam, tg, R_cp, shift, dl, rng, E)
            views.append(plate_view(img, tg, name=f"plate_att{a}_{j}.png", attitude=a, focus_um=cmd))
    return cam, views, truth


@pytest.fixture(scope="module")
def ideal_fit(ideal_views):
    cam, views, truth = ideal_views
    return cam, fit_plate(views), truth


def test_plate_intrinsics_within_1e_4(ideal_fit):
    cam, res, _ = ideal_fit
    assert res.success
    assert abs(res.alpha - cam.alpha) / cam.alpha <= 1e-4
    assert abs(res.beta - cam.beta) / cam.beta <= 1e-4
    # gamma is ~0.2 % of alpha: its error is stated relative to alpha (the scale it skews)
    assert abs(res.gamma - cam.gamma) / cam.alpha <= 1e-4
    assert res.rms_px < 0.05


def test_plate_distortion_within_3_sd(ideal_fit):
    _, res, _ = ideal_fit
    k1_true = 2.0 * TV  # the simulator's radial term for a TV distortion (BenchErrors.tv_distortion)
    assert res.std["k1"] > 0
    assert abs(res.k1 - k1_true) <= 3.0 * res.std["k1"]
    assert res.std["k1"] < 0.2 * k1_true  # the plate measures the term, not just bounds it


def test_plate_offset_matrix_within_1_percent(ideal_fit):
    cam, res, _ = ideal_fit
    assert np.linalg.norm(res.offset - cam.offset) / np.linalg.norm(cam.offset) <= 0.01


def test_tangential_terms_optional_and_near_zero(ideal_views):
    cam, views, _ = ideal_views
    res = fit_plate(views, tangential=True)
    assert set(res.std) >= {"p1", "p2"}
    for i, k in enumerate(("p1", "p2")):
        assert abs(res.p[i]) <= 3.0 * res.std[k]  # the simulated lens is radial only
    assert abs(res.k1 - 2.0 * TV) <= 3.0 * res.std["k1"]
    assert abs(res.alpha - cam.alpha) / cam.alpha <= 1e-4


def test_tilt_signs_resolved_and_poses_right(ideal_fit):
    _, res, truth = ideal_fit
    assert len(res.poses) == len(TILTS)
    for q in res.poses:
        assert q.sign_resolved and q.sign_fit_ratio >= 2.0
        Rt = truth[q.attitude]
        ang = np.degrees(np.arccos(np.clip((np.trace(q.R_cam_plate @ Rt.T) - 1) / 2, -1, 1)))
        assert ang < 0.05, (q.attitude, ang)
        # the mirror tilt (what the orthographic image alone allows) is far off
        mirror = np.diag([-1.0, -1.0, 1.0]) @ Rt @ np.diag([-1.0, -1.0, 1.0])
        assert np.degrees(np.arccos(np.clip((np.trace(q.R_cam_plate @ mirror.T) - 1) / 2, -1, 1))) > 1.0


def test_json_roundtrip_of_the_result(ideal_fit):
    _, res, _ = ideal_fit
    d = json.loads(json.dumps(res.to_dict()))
    assert d["model"] == "telecentric-plate-calibration" and d["tilt_signs_resolved"] == len(TILTS)
    assert d["distortion"]["k"][0] == pytest.approx(res.k1)


def test_distortion_round_trip():
    uv = np.array([[10.0, 20.0], [2000.0, 1900.0], [1227.5, 1028.5]])
    for k1, p in ((2e-4, (0.0, 0.0)), (-5e-4, (1e-4, -2e-4))):
        assert np.allclose(undistort_plate(distort_plate(uv, k1, p), k1, p), uv, atol=1e-9)


# ----------------------------------------------------------------------
# bad input


def test_one_tilt_only_is_a_clear_error(ideal_views):
    _, views, _ = ideal_views
    one = [v for v in views if v.attitude == 0]
    with pytest.raises(DegenerateGeometryError, match="tilt sign cannot be resolved"):
        fit_plate(one)
    # the same tilt given under several attitude numbers is still one tilt
    relabelled = [type(v)(v.name, k, v.focus_um, v.uv, v.xy_um, v.blur_px) for k, v in enumerate(one)]
    with pytest.raises(DegenerateGeometryError, match="1 distinct tilt"):
        fit_plate(relabelled)


def test_one_focus_position_per_tilt_is_a_clear_error(ideal_views):
    _, views, _ = ideal_views
    firsts = [v for v in views if v.name.endswith("_0.png")]
    with pytest.raises(DegenerateGeometryError, match=">= 2 focus positions"):
        fit_plate(firsts)


def test_plate_out_of_focus_is_a_clear_error():
    cam = ts.default_cameras()[1]
    tg = ts.plate_target()
    img, cmd = _shoot(cam, tg, FACING, np.zeros(3), 1500.0, np.random.default_rng(1), ts.BenchErrors.ideal())
    with pytest.raises(DetectionError, match=r"plate_far\.png: the plate is out of focus \(edge spread width") as e:
        plate_view(img, tg, name="plate_far.png", attitude=0, focus_um=cmd)
    assert "\n" not in str(e.value)


def test_too_few_dots_is_a_clear_error():
    cam = ts.default_cameras()[1]
    small = circle_grid(3, 3, diameter=0.25, spacing=0.5, polarity="dark")
    assert len(small) < MIN_DOTS
    img, cmd = _shoot(cam, small, FACING, np.zeros(3), 0.0, np.random.default_rng(2), ts.BenchErrors.ideal())
    with pytest.raises(InputError, match=r"plate_small\.png: the plate target has 9 dots; need >= 12"):
        plate_view(img, small, name="plate_small.png", attitude=0, focus_um=cmd)


def test_cli_one_tilt_dataset_is_one_line_exit_2(ideal_views, tmp_path, capsys, monkeypatch):
    """A dataset whose plate images all show one tilt: one line on stderr, exit 2."""
    from microcal.cli import main
    from microcal.io import write_dataset, write_image
    from microcal.targets import save_target

    cam = ts.default_cameras()[1]
    tg = ts.plate_target()
    save_target(tg, tmp_path / "plate.json")
    rng = np.random.default_rng(3)
    imgs = []
    for j, dl in enumerate(FOCUS):
        img, cmd = _shoot(cam, tg, euler_to_matrix(np.radians(TILTS[0]), "xyz") @ FACING, np.zeros(3), dl, rng, ts.BenchErrors.ideal())
        write_image(tmp_path / f"p{j}.png", img)
        imgs.append({"path": f"p{j}.png", "role": "plate", "camera_id": 1, "focus_um": cmd, "attitude": j, "target": "plate.json"})
    write_dataset(tmp_path, {"kind": "telecentric", "target": "balls", "camera": {"pixel_pitch_um": 3.45, "image_size": [2456, 2058]}, "images": imgs})
    code = main(["telecentric", "plate", str(tmp_path), "--camera", "1"])
    err = capsys.readouterr().err
    assert code == 2, err
    errors = [ln for ln in err.splitlines() if ln.startswith("microcal:")]  # the rest is progress
    assert len(errors) == 1 and "tilt sign cannot be resolved" in errors[0] and "Traceback" not in err


def test_errors_are_of_the_family():
    assert issubclass(DegenerateGeometryError, MicrocalError) and issubclass(CalibrationError, MicrocalError)
