"""Shiny paste told from matte by the inspection itself (the default
``glare_highpass_mm=None``): a 2 x 1 board of 640 x 640 crops, matte and
with a 20 DN specular lobe, the true camera."""

import numpy as np
import pytest


def _board(tmp_path_factory, specular: float):
    from microcal.io import read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp(f"glare{int(specular)}") / "board"
    simulate_board(d, grid=(2, 1), image_size=(640, 640), step_mm=3.9, seed=5, volumes_nl=(5.0, 50.0),
                   defect_rate=0.0, specular=specular)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    return d, dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]]), tr


@pytest.fixture(scope="module")
def matte(tmp_path_factory):
    return _board(tmp_path_factory, 0.0)


@pytest.fixture(scope="module")
def shiny(tmp_path_factory):
    return _board(tmp_path_factory, 20.0)


def _large_errors(run, tr):
    truth = {t["id"]: t for t in tr["deposits"]}
    return np.array([r.volume_nl / truth[r.id]["volume_nl"] - 1 for r in run["results"]
                     if r.volume_nominal_nl == 50.0 and "not-seen" not in r.flags])


def test_a_matte_board_is_fitted_as_without_the_high_pass(matte):
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, tr = matte
    auto, never = inspect_dataset(d, cam), inspect_dataset(d, cam, glare_highpass_mm=0.0)
    (v,) = auto["glare"]
    assert not v["shiny"] and v["deposits"] >= 3 and v["score"] < 0.6 * v["threshold"]
    assert auto["glare_highpass_um"] == 0.0 and never["glare"] == "given"
    assert [r.volume_nl for r in auto["results"]] == [r.volume_nl for r in never["results"]]
    assert not any("shiny" in w for w in auto["warnings"])


def test_a_shiny_board_gets_the_high_pass_and_says_so(shiny):
    """Measured: the board found shiny (score 7.6 over its five 50 nl
    deposits; the matte board 1.5), their RMS volume error 0.53 % at the
    default against 1.84 % never high-passed (matte: 0.50 % either way)."""
    from microcal.pipeline.inspect import GLARE_HIGHPASS_MM, inspect_dataset

    d, cam, tr = shiny
    auto, never = inspect_dataset(d, cam), inspect_dataset(d, cam, glare_highpass_mm=0.0)
    (v,) = auto["glare"]
    assert v["shiny"] and v["score"] > 1.5 * v["threshold"]
    assert auto["glare_highpass_um"] == pytest.approx(1000 * GLARE_HIGHPASS_MM)
    assert any("the paste looks shiny" in w for w in auto["warnings"])
    rms = lambda e: float(np.sqrt(np.mean(e * e)))  # noqa: E731
    e_auto, e_never = _large_errors(auto, tr), _large_errors(never, tr)
    assert e_auto.size == e_never.size >= 3
    assert rms(e_auto) < 0.5 * rms(e_never)
