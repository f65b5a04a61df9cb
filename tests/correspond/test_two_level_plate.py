"""A two-level staggered plate through detect -> correspond -> mc, frontal
and oblique, 7 planes 1 mm apart, 16-bit images with realistic noise: truth
from the simulator (truth.json), nothing from the code under test."""

import json

import numpy as np
import pytest

from microcal.pipeline.correspond import correspond_dataset
from microcal.pipeline.perspective import calibrate_dataset
from microcal.simulate.scenes import SCENE_CAMERA, SCENES, simulate_scene

FIELD_SD_UM = 2.0


def _fully_visible(m, size, margin_px=2.0):
    """Outline at least ``margin_px`` inside the image (the blur reaches ~2 px beyond it)."""
    r = 1.25 * np.sqrt(m["area_px"] / np.pi) + margin_px
    return m["visible"] and r <= m["u"] <= size[0] - 1 - r and r <= m["v"] <= size[1] - 1 - r


@pytest.fixture(scope="module", params=["plate-frontal", "plate-oblique"])
def plate_run(request, tmp_path_factory):
    scene = request.param
    out = tmp_path_factory.mktemp(scene)
    simulate_scene(out, scene, seed=3, artefacts=False, field_sd_um=FIELD_SD_UM)
    corr = correspond_dataset(out)
    truth = json.loads((out / "truth.json").read_text())
    return scene, out, corr, truth


def test_every_dot_and_both_special_markers_no_wrong_id(plate_run):
    scene, out, corr, truth = plate_run
    size = SCENE_CAMERA["image_size"]
    assert corr["failed"] == [] and len(corr["images"]) == 7
    errs = []
    for im, tim in zip(corr["images"], truth["images"]):
        assert im["path"] == tim["path"]
        tid = {m["id"]: m for m in tim["markers"]}
        got = {p["id"]: p for p in im["points"]}
        want = {i for i, m in tid.items() if _fully_visible(m, size)}
        assert want <= set(got), f"{scene} {im['path']}: missed {sorted(want - set(got))}"
        kinds = {p["kind"] for p in im["points"]}
        assert {"square", "triangle"} <= kinds, f"{scene} {im['path']}: special markers {kinds}"
        # a wrong id would sit a lattice step (> 90 px) from its truth
        e = [np.hypot(p["u"] - tid[i]["u"], p["v"] - tid[i]["v"]) for i, p in got.items()]
        assert max(e) < 1.0, f"{scene} {im['path']}: an assigned id is {max(e):.2f} px from its truth"
        errs += [x for i, x in zip(got, e) if tid[i]["kind"] == "dot"]
    # measured: dot centres 0.016-0.018 px RMS from the truth
    assert np.sqrt(np.mean(np.square(errs))) < 0.05


def test_mc_over_seven_planes_recovers_the_camera(plate_run):
    scene, out, corr, truth = plate_run
    cam = calibrate_dataset(out, "mc", "k1-k2", correspondences=corr)
    K, K0 = np.array(cam["K"]), np.array(truth["camera"]["K"])
    sd = cam["std"]
    z = {"fx": (K[0, 0] - K0[0, 0]) / sd["fx"], "fy": (K[1, 1] - K0[1, 1]) / sd["fy"],
         "cx": (K[0, 2] - K0[0, 2]) / sd["cx"], "cy": (K[1, 2] - K0[1, 2]) / sd["cy"],
         "k1": (cam["distortion"]["k"][0] - truth["camera"]["distortion"]["k"][0]) / sd["k1"]}
    # measured: |z| <= 0.6 (frontal), <= 0.95 (oblique)
    assert all(abs(v) < 3.0 for v in z.values()), z
    # reprojection RMS against the image noise: the detected centres' error
    # against the truth, with the plate's deviations (2 um) seen at f / D
    tid = {(t["path"], m["id"]): m for t in truth["images"] for m in t["markers"]}
    e = [np.hypot(p["u"] - tid[(im["path"], p["id"])]["u"], p["v"] - tid[(im["path"], p["id"])]["v"])
         for im in corr["images"] for p in im["points"]]
    noise = float(np.sqrt(np.mean(np.square(e))))
    sc = SCENES[scene]
    field_px = FIELD_SD_UM / 1000.0 * sc["f_px"] / sc["distance_mm"] * np.sqrt(2)
    expect = float(np.hypot(noise, field_px))
    rms = cam["repro_error_px"]["rms"]
    # measured: 0.036 px against 0.031 px expected (ratio 1.17 frontal, 1.19 oblique)
    assert rms < 1.5 * expect, (rms, noise, field_px)


def test_mc_over_stepped_oblique_planes(tmp_path):
    # H's stepped field seen obliquely (30 deg, 0.42 m), 2 planes 1 mm apart
    # (the 7 planes are in bench/bench_correspond.py), 2 x 2 supersampling to keep it fast
    out = tmp_path / "so"
    simulate_scene(out, "stepped-oblique", seed=3, artefacts=False, n_planes=2, field_sd_um=FIELD_SD_UM,
                   supersample=2)
    corr = correspond_dataset(out)
    truth = json.loads((out / "truth.json").read_text())
    assert corr["failed"] == []
    tid = {(t["path"], m["id"]): m for t in truth["images"] for m in t["markers"]}
    e = [np.hypot(p["u"] - tid[(im["path"], p["id"])]["u"], p["v"] - tid[(im["path"], p["id"])]["v"])
         for im in corr["images"] for p in im["points"]]
    assert max(e) < 1.0 and min(len(im["points"]) for im in corr["images"]) > 600
    cam = calibrate_dataset(out, "mc", "k1-k2", correspondences=corr)
    K, K0, sd = np.array(cam["K"]), np.array(truth["camera"]["K"]), cam["std"]
    z = [(K[0, 0] - K0[0, 0]) / sd["fx"], (K[1, 1] - K0[1, 1]) / sd["fy"], (K[0, 2] - K0[0, 2]) / sd["cx"],
         (K[1, 2] - K0[1, 2]) / sd["cy"],
         (cam["distortion"]["k"][0] - truth["camera"]["distortion"]["k"][0]) / sd["k1"]]
    assert max(abs(v) for v in z) < 3.0, z
    sc = SCENES["stepped-oblique"]
    noise = float(np.sqrt(np.mean(np.square(e))))
    expect = float(np.hypot(noise, FIELD_SD_UM / 1000.0 * sc["f_px"] / sc["distance_mm"] * np.sqrt(2)))
    assert cam["repro_error_px"]["rms"] < 1.5 * expect, (cam["repro_error_px"]["rms"], expect)
