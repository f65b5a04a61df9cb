"""A two-level plate with a different pitch per level (15 mm front, 7.5 mm
back): the levels share no usable lattice, so each level gets its own; the
plate through detect -> correspond over two planes 4 mm apart (the 7 planes are in bench/bench_correspond.py),
frontal and oblique.
Truth from the simulator (truth.json), nothing from the code under test."""

import json

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.pipeline.correspond import correspond_dataset
from microcal.simulate.scenes import SCENE_CAMERA, simulate_scene
from microcal.targets import load_target, two_level_plate
from microcal.targets.layout import check_target


def _fully_visible(m, size, margin_px=2.0):
    r = 1.25 * np.sqrt(m["area_px"] / np.pi) + margin_px
    return m["visible"] and r <= m["u"] <= size[0] - 1 - r and r <= m["v"] <= size[1] - 1 - r


def test_a_lattice_per_level_from_the_coordinates():
    tg = two_level_plate(back_pitch_mm=7.5, square_mm=3.5, triangle=(4.0, 4.5))
    lay = check_target(tg)
    assert lay.lattice_kind == "per-level"
    pitches = {int(ll.level): round(ll.d_nn_mm, 6) for ll in lay.level_lattices}
    assert pitches == {0: 7.5, 1: 15.0}  # level 0 = the back (lowest Z)
    assert [len(ll.dot_rows) for ll in lay.level_lattices] == [144, 49]
    # the classic plate keeps its one staggered lattice
    assert check_target(two_level_plate()).lattice_kind == "staggered-two-level"


def test_levels_of_one_pitch_without_a_shared_lattice_are_refused():
    # back level at the front's pitch, offset so that no lattice holds both
    ms = [{"id": n, "xyz_mm": [10.0 * i, 10.0 * j, 0.0], "diameter_mm": 2.0}
          for n, (i, j) in enumerate((i, j) for i in range(5) for j in range(5))]
    ms += [{"id": 100 + n, "xyz_mm": [10.5 * i + 5.2, 10.5 * j + 5.2, -3.0], "diameter_mm": 2.0}
           for n, (i, j) in enumerate((i, j) for i in range(4) for j in range(4))]
    with pytest.raises(InputError, match="nearly the same pitch"):
        check_target(load_target({"model": "dot-target", "markers": ms}))


def test_back_dots_on_front_dots_are_refused():
    with pytest.raises(InputError, match="back_offset_mm"):
        two_level_plate(back_pitch_mm=10.0)  # offset 5 mm puts back dots onto front dots


@pytest.fixture(scope="module", params=["pitches-frontal", "pitches-oblique"])
def run(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param)
    simulate_scene(out, request.param, seed=5, artefacts=False, n_planes=2, plane_step_mm=4.0)
    return request.param, correspond_dataset(out), json.loads((out / "truth.json").read_text())


def test_every_dot_both_special_markers_no_wrong_id(run):
    scene, corr, truth = run
    size = SCENE_CAMERA["image_size"]
    assert corr["failed"] == [] and len(corr["images"]) == 2
    for im, tim in zip(corr["images"], truth["images"]):
        tid = {m["id"]: m for m in tim["markers"]}
        got = {p["id"]: p for p in im["points"]}
        want = {i for i, m in tid.items() if _fully_visible(m, size)}
        assert len(want) > 120
        assert want <= set(got), f"{scene} {im['path']}: missed {sorted(want - set(got))}"
        assert {"square", "triangle"} <= {p["kind"] for p in im["points"]}
        # both levels present (back ids 2000000 + ..., front ids below)
        assert min(got) < 2000000 < max(got)
        # a wrong id would sit a lattice step (> 70 px) from its truth
        e = [np.hypot(p["u"] - tid[i]["u"], p["v"] - tid[i]["v"]) for i, p in got.items()]
        assert max(e) < 1.0, f"{scene} {im['path']}: an assigned id is {max(e):.2f} px from its truth"


def test_target_file_with_back_pitch(tmp_path):
    f = tmp_path / "plate.yaml"
    f.write_text("target: two-level-plate\nparams: {back_pitch_mm: 7.5, square_mm: 3.5, triangle: [4.0, 4.5]}\n")
    tg = load_target(f)
    assert tg.layout["back_pitch_mm"] == 7.5 and np.sum(tg.xyz[:, 2] < 0) == 145
