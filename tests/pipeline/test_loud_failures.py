"""Silent failures made loud: a chessboard target is detected (or the reason
given), every image not used is named on the console, a wrong target is
said as such, options a method would ignore exit 2, the predicted error
names its terms and is flagged whenever it cannot be trusted."""

import json
import shutil

import numpy as np
import pytest

from microcal.cli import main
from microcal.io import write_image


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    from microcal.pipeline.correspond import correspond_dataset
    from microcal.simulate.scenes import simulate_perspective

    d = tmp_path_factory.mktemp("loud")
    simulate_perspective(d, "10mm-5.9", seed=3, quick=True)
    cj = d / "corr.json"
    cj.write_text(json.dumps(correspond_dataset(d)))
    return d, cj


def _hex(real_data, tmp_path):
    d = tmp_path / "hex"
    shutil.copytree(real_data / "boofcv-circle-hexagonal", d)
    return d


def test_detect_chessboard_target_finds_corners(real_data, tmp_path, capsys):
    src = real_data / "opencv-chessboard"
    imgs = sorted(src.glob("left0*.jpg"))[:3]
    for p in imgs:
        shutil.copy(p, tmp_path / p.name)
    write_image(tmp_path / "zz_blank.png", np.full((480, 640), 128, np.uint8))
    out = tmp_path / "m.json"
    assert main(["detect", str(tmp_path), "--target", "chessboard-9x6", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    ok = [d for d in res["images"] if "error" not in d]
    assert len(ok) == 3 and all(len(d["markers"]) == 54 and d["markers"][0]["kind"] == "corner" for d in ok)
    assert not any("skipped" in d for d in res["images"])
    err = capsys.readouterr().err
    # the image without a board is named, with the reason
    assert "failed: zz_blank.png" in err and "no 9x6 inner-corner chessboard found" in err
    assert "1 of 4 images without markers" in err
    # no board anywhere: exit 2 with the reason, not 0 with every image skipped
    (tmp_path / "only").mkdir()
    shutil.copy(tmp_path / "zz_blank.png", tmp_path / "only" / "a.png")
    assert main(["detect", str(tmp_path / "only"), "--target", "chessboard-9x6"]) == 2
    assert "no 9x6 inner-corner chessboard found" in capsys.readouterr().err


def test_wrong_target_is_said_as_such(real_data, tmp_path, capsys):
    d = _hex(real_data, tmp_path)
    assert main(["detect", str(d / "image01.jpg"), "--target", "stepped-field"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # the error is one line
    assert err.startswith("microcal: error: wrong target?") and "stepped-field" in err
    assert "poor image quality" not in err
    assert main(["detect", str(d / "image01.jpg"), "--target", "boofcv-circle-regular"]) == 2
    assert "wrong target?" in capsys.readouterr().err
    # the folder's own calibration_target.yaml is used when no target is given
    assert main(["detect", str(d / "image01.jpg"), str(d / "image02.jpg")]) == 2  # plain files: no folder
    assert main(["detect", str(d), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n_failed"] == 0 and len(res["images"]) == 7


def test_calibrate_names_images_it_could_not_use(real_data, tmp_path, capsys):
    d = _hex(real_data, tmp_path)
    write_image(d / "image08.png", np.full((480, 640), 200, np.uint8))
    assert main(["init", str(d)]) == 0
    out, yml = tmp_path / "cam.json", tmp_path / "cam.yml"
    assert main(["calibrate", str(d), "--method", "mc", "--out", str(out), "--opencv-yaml", str(yml)]) == 0
    err = capsys.readouterr().err
    assert "not used: image08.png: poor image quality" in err
    assert f"wrote {yml} (OpenCV FileStorage YAML)" in err and yml.is_file()
    cam = json.loads(out.read_text())
    assert [im["path"] for im in cam["images_not_used"]] == ["image08.png"]
    # six significant digits for the distortion coefficients
    k1 = cam["distortion"]["k"][0]
    assert f"{k1:.6g}" in err
    # correspond names it too, also with --json (stderr)
    assert main(["correspond", str(d), "--out", str(tmp_path / "corr.json"), "--json"]) == 0
    assert "failed: image08.png: poor image quality" in capsys.readouterr().err


@pytest.mark.parametrize("args, why", [
    (["--method", "dlt", "--lens", "k1-k2"], "method dlt is a linear DLT per image and fits no lens model"),
    (["--method", "zhang", "--lens", "k1-k4"], "method zhang (cv2.calibrateCamera) fits only"),
    (["--method", "dlt", "--use-stage"], "--use-stage: method dlt does not use the stage positions"),
    (["--method", "zhang", "--conic"], "--conic: method zhang has no circle model"),
    (["--method", "mc", "--lens", "k9"], "unknown lens model"),
])
def test_options_a_method_would_ignore_exit_2(quick, tmp_path, capsys, args, why):
    d, cj = quick
    assert main(["calibrate", str(d), *args, "--correspondences", str(cj), "--out", str(tmp_path / "c.json")]) == 2
    assert why in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()


def test_lens_names_in_help_match_the_registry(capsys):
    from microcal.calibrate.params import LENS_MODELS

    assert main(["calibrate", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in LENS_MODELS:
        assert name in text, name


def test_dlt_default_lens_is_none_and_mcco_on_one_view_warns(quick, tmp_path, capsys):
    d, cj = quick
    # a DLT without a lens model leaves the distortion in its residuals (12.7 px
    # RMS here): the result check refuses it, so --force writes it marked failed
    assert main(["calibrate", str(d), "--method", "dlt", "--correspondences", str(cj),
                 "--out", str(tmp_path / "dlt.json")]) == 2
    assert "sanity checks" in capsys.readouterr().err
    assert main(["calibrate", str(d), "--method", "dlt", "--correspondences", str(cj), "--force",
                 "--out", str(tmp_path / "dlt.json")]) == 0
    dlt = json.loads((tmp_path / "dlt.json").read_text())
    assert dlt["lens"] == "none" and dlt["status"] == "failed"
    capsys.readouterr()
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(d / "cal_00.png", one / "cal_00.png")
    (one / "dataset.json").write_text(json.dumps({"kind": "perspective", "target": "stepped-field",
                                                  "images": [{"path": "cal_00.png"}]}))
    corr = json.loads(cj.read_text())
    corr["images"] = [im for im in corr["images"] if im["path"] == "cal_00.png"]
    (one / "corr.json").write_text(json.dumps(corr))
    assert main(["calibrate", str(one), "--method", "mcco", "--correspondences", str(one / "corr.json"),
                 "--out", str(one / "c.json")]) == 0
    assert "warning: method mcco on 1 calibration view" in capsys.readouterr().err
    # and a dataset without evaluation images says there are none
    assert main(["evaluate", str(one), "--camera", str(one / "c.json"),
                 "--correspondences", str(one / "corr.json")]) == 2
    assert "the dataset has no evaluation images" in capsys.readouterr().err


def test_prediction_names_terms_and_flags_missing_calibration_term(quick, tmp_path, capsys):
    d, cj = quick
    for m in ("sc", "mc"):
        assert main(["calibrate", str(d), "--method", m, "--correspondences", str(cj),
                     "--out", str(tmp_path / f"{m}.json")]) == 0
    capsys.readouterr()
    res = {}
    for m in ("sc", "mc"):
        assert main(["evaluate", str(d), "--camera", str(tmp_path / f"{m}.json"),
                     "--correspondences", str(cj), "--json"]) == 0
        res[m] = json.loads(capsys.readouterr().out)["predicted_um"]
    # sc keeps no covariance: no calibration term, so never "reliable"
    assert res["sc"]["terms"] == ["image noise", "glass field"]
    assert res["sc"]["reliable"] is False
    assert "no calibration term" in res["sc"]["unreliable_because"][0]
    assert res["mc"]["terms"][0] == "calibration"
    assert main(["evaluate", str(d), "--camera", str(tmp_path / "sc.json"), "--correspondences", str(cj)]) == 0
    err = capsys.readouterr().err
    assert "nan" not in err and "prediction not reliable: no calibration term" in err
    assert "terms, rms um: image noise" in err


def test_judge_prediction_flags_implausible_noise():
    from microcal.pipeline.perspective import judge_prediction

    p = judge_prediction({"calibration_rms_um": 1.0, "noise_rms_um": 450.0, "sigma_px": 2.29,
                          "principal_distance_rel_sd": 0.002, "rms_um": 450.0}, "sc2d")
    assert p["reliable"] is False and "triangulation residuals of 2.29 px" in p["unreliable_because"][0]
    p = judge_prediction({"calibration_rms_um": 1.0, "noise_rms_um": 1.0, "sigma_px": 0.05,
                          "principal_distance_rel_sd": 0.002, "rms_um": 1.4}, "mc")
    assert p["reliable"] is True and p["terms"] == ["calibration", "image noise"]
