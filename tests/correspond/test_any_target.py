"""One test per target kind a target file can describe (explicit list with
special markers in gaps, a hexagonal 3D plate, a single special marker),
and the refusals: symmetric special markers, a special marker outside the
lattice, the wrong target for the images. Truth from the simulator."""

import json

import numpy as np
import pytest
import yaml

from microcal.correspond import assign
from microcal.detect import detect_markers
from microcal.errors import CorrespondenceError, InputError
from microcal.pipeline.correspond import correspond_markers
from microcal.simulate.scenes import render_scene_image, scene_camera, simulate_scene
from microcal.targets import hex_plate, load_target, two_level_plate
from _cli import run_cli as _cli


def _run(target, tilt_deg=0.0, seed=1, plane_mm=0.0):
    cam = scene_camera(tilt_deg, 500.0, 6400.0)
    img, tr = render_scene_image(cam, target, plane_mm=plane_mm, seed=seed, artefacts=False)
    ms = detect_markers(img, target)
    corr, _ = correspond_markers(ms, target, cam.image_size)
    return ms, corr, tr


def _check(corr, tr, specials, margin_px=2.0):
    """Every fully visible marker assigned, each to its own id (truth within 0.5 px)."""
    tid = {m["id"]: m for m in tr["markers"]}
    w, h = 1024, 1024
    full = set()
    for i, m in tid.items():
        r = 1.25 * np.sqrt(m["area_px"] / np.pi) + margin_px
        if m["visible"] and r <= m["u"] <= w - 1 - r and r <= m["v"] <= h - 1 - r:
            full.add(i)
    got = set(corr.ids.tolist())
    assert full <= got, sorted(full - got)
    e = [np.hypot(u - tid[i]["u"], v - tid[i]["v"]) for i, (u, v) in zip(corr.ids, corr.uv)]
    assert max(e) < 0.5
    assert set(specials) <= set(corr.kind.tolist())


def _explicit(target, path, *, lattice=False):
    """The target as an explicit marker list (no lattice indices, no levels unless asked)."""
    ms = []
    for r in range(len(target)):
        m = {"id": int(target.ids[r]), "xyz_mm": [float(v) for v in target.xyz[r]],
             "diameter_mm": float(target.diameter[r]), "kind": str(target.kind[r])}
        if lattice:
            m["lattice"] = [int(v) for v in target.lattice[r]]
        ms.append(m)
    d = {"model": "dot-target", "name": "my plate", "layout": {"triangle": list(target.layout["triangle"])},
         "markers": ms}
    path.write_text(yaml.safe_dump(d))
    return path


def test_explicit_list_with_special_markers_in_gaps(tmp_path):
    # a 12 mm plate written by hand: coordinates only, lattice and levels derived from them
    tg = load_target(_explicit(two_level_plate(pitch_mm=12.0, dot_diameter_mm=2.6, square_mm=3.6,
                                               triangle=(4.0, 4.8)), tmp_path / "plate.yaml"))
    assert tg.name == "my plate"
    ms, corr, tr = _run(tg, seed=2)
    assert set(ms.rule[ms.kind != "dot"]) == {"target geometry"}
    assert corr.info["lattice"] == "staggered-two-level"
    _check(corr, tr, ["square", "triangle"])


def test_hexagonal_lattice_3d_plate():
    ms, corr, tr = _run(hex_plate(), seed=3)
    assert corr.info["lattice"] == "hexagonal" and len(corr.info["levels_z_mm"]) == 2
    _check(corr, tr, ["triangle"])


def test_hexagonal_lattice_3d_plate_oblique():
    # 35 deg: alternate rows (levels 2 mm apart) shift against each other by the parallax
    ms, corr, tr = _run(hex_plate(), tilt_deg=35.0, seed=3)
    assert corr.info["lattice"] == "hexagonal"
    _check(corr, tr, ["triangle"])


def test_two_level_plate_at_45_degrees():
    # beyond the 35 deg scene: the parallax (3 mm x tan 45) brings dots of the
    # other level nearer than some of a marker's own first shell
    ms, corr, tr = _run(two_level_plate(), tilt_deg=45.0, seed=3)
    assert corr.info["lattice"] == "staggered-two-level"
    _check(corr, tr, ["square", "triangle"])


@pytest.mark.parametrize("tilt_deg", [0.0, 35.0])
def test_plate_with_a_single_special_marker(tilt_deg):
    # the triangle alone fixes origin and orientation (its apex is +Y), the lattice the rest
    ms, corr, tr = _run(two_level_plate(square_mm=None), tilt_deg=tilt_deg, seed=4)
    assert "triangle" in corr.info["orientation_from"] or "apex" in corr.info["orientation_from"]
    _check(corr, tr, ["triangle"])


def test_single_square_takes_the_image_axes_rule():
    ms, corr, tr = _run(two_level_plate(triangle=None), seed=5)
    assert "+X nearest image +u" in corr.info["orientation_from"]
    _check(corr, tr, ["square"])


def test_missing_triangle_with_a_square_left_is_refused_not_guessed():
    tg = two_level_plate()
    cam = scene_camera(0.0, 500.0, 6400.0)
    img, _ = render_scene_image(cam, tg, seed=6, artefacts=False)
    ms = detect_markers(img, tg)
    ms = ms.take(ms.kind != "triangle")
    ms.up_direction = None  # as when the triangle is not seen
    with pytest.raises(CorrespondenceError, match="refusing to guess"):
        assign(ms, tg)


def _symmetric_file(path):
    t = two_level_plate(triangle=None)
    d = t.to_dict()
    d["markers"].append({"id": 1, "xyz_mm": [-7.5, 0.0, 0.0], "diameter_mm": 4.5, "kind": "square"})
    path.write_text(json.dumps(d))
    return path


def test_symmetric_special_markers_are_refused(tmp_path):
    with pytest.raises(InputError, match="placed symmetrically"):
        load_target(_symmetric_file(tmp_path / "sym.json"))


def test_special_marker_outside_the_lattice(tmp_path):
    d = two_level_plate().to_dict()
    d["markers"][-1]["xyz_mm"] = [200.0, 7.5, -3.0]
    p = tmp_path / "out.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="outside the dot lattice"):
        load_target(p)


@pytest.fixture(scope="module")
def plate_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("plate2")
    simulate_scene(out, "plate-frontal", n_planes=2, seed=1, artefacts=False)
    return out


@pytest.mark.parametrize("case", ["symmetric", "outside", "wrong"])
def test_bad_targets_give_one_line_and_exit_2(plate_data, tmp_path, case):
    if case == "symmetric":
        target = str(_symmetric_file(tmp_path / "sym.json"))
        want = "placed symmetrically"
    elif case == "outside":
        d = two_level_plate().to_dict()
        d["markers"][-2]["xyz_mm"] = [7.5, -300.0, 0.0]
        (tmp_path / "o.json").write_text(json.dumps(d))
        target, want = str(tmp_path / "o.json"), "outside the dot lattice"
    else:
        target, want = "stepped-field", "is target 'stepped-field' the one in the image?"
    r = _cli("detect", str(plate_data), "--target", target, "--json", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    # progress lines ("[1/2] image") may precede it; the error is one line
    lines = [ln for ln in r.stderr.strip().splitlines() if "error" in ln]
    assert len(lines) == 1 and want in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("microcal: error:")


def test_detect_then_correspond_a_plate_dataset_from_the_cli(plate_data, tmp_path):
    r = _cli("correspond", str(plate_data), "--out", str(tmp_path / "corr.json"), "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert len(out["images"]) == 2 and not out["failed"]
    r = _cli("detect", str(plate_data), "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rules = {m.get("rule") for im in json.loads(r.stdout)["images"] for m in im["markers"] if m["kind"] != "dot"}
    assert rules == {"target geometry"}


def test_h_stepped_field_seen_obliquely():
    # the stepped-oblique scene (30 deg, 0.42 m): H's own rules still find and assign every marker
    from microcal.simulate.scenes import SCENES
    from microcal.targets import stepped_field

    sc = SCENES["stepped-oblique"]
    tg = stepped_field()
    cam = scene_camera(sc["tilt_deg"], sc["distance_mm"], sc["f_px"])
    img, tr = render_scene_image(cam, tg, seed=7, artefacts=False)
    ms = detect_markers(img, tg)
    assert set(ms.rule[ms.kind == "square"]) == {"H Eq. 8"}
    corr, _ = correspond_markers(ms, tg, cam.image_size)
    _check(corr, tr, ["square", "triangle", "cross"])


def test_explicit_list_without_special_markers_needs_the_whole_grid():
    from microcal.targets import circle_grid

    d = circle_grid(7, 9, diameter=3.0, spacing=8.0).to_dict()
    d.pop("layout")
    d.update(name="my grid", polarity="bright")
    for m in d["markers"]:
        m.pop("lattice")
    tg = load_target(d)
    cam = scene_camera(0.0, 500.0, 6400.0)
    img, tr = render_scene_image(cam, tg, seed=1, artefacts=False, xyz=tg.xyz - [32.0, -24.0, 0.0])
    corr, _ = correspond_markers(detect_markers(img, tg), tg, cam.image_size)
    assert len(corr) == len(tg)
    _check(corr, tr, [])
