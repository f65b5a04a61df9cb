"""`microcal target show | check | new` and the layout derived from a target's own coordinates."""

import json

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.targets import describe, hex_plate, load_target, stepped_field, two_level_plate
from microcal.targets.layout import check_target, native_lattice
from _cli import run_cli as _cli


def test_two_level_plate_geometry():
    t = two_level_plate()
    dots = t.xyz[t.kind == "dot"]
    assert set(np.round(dots[:, 2], 9)) == {0.0, -3.0}
    # every dot's nearest neighbours lie on the other level, pitch / sqrt(2) away, at 45 degrees
    front = dots[(dots[:, 2] == 0) & (np.abs(dots[:, 0]) < 20) & (np.abs(dots[:, 1]) < 20)]
    for p in front:
        d = np.linalg.norm(dots[:, :2] - p[:2], axis=1)
        nn = dots[np.isclose(d, 15 / np.sqrt(2))]
        assert len(nn) == 4 and np.all(nn[:, 2] == -3.0)
    # the special markers sit in gaps, four dots (two per level) around each
    for k in ("square", "triangle"):
        p = t.xyz[t.kind == k][0]
        d = np.linalg.norm(dots[:, :2] - p[:2], axis=1)
        assert np.sum(np.isclose(d, 7.5)) == 4 and d.min() == pytest.approx(7.5)


def test_layout_from_coordinates_alone():
    t = two_level_plate()
    sh = np.random.default_rng(0).permutation(len(t))
    lay = describe(t.subset(sh))
    assert lay.lattice_kind == "staggered-two-level" and lay.n_levels == 2
    assert lay.d_nn_mm == pytest.approx(15 / np.sqrt(2))
    assert describe(hex_plate()).lattice_kind == "hexagonal"
    assert describe(stepped_field()).special_rule == "H Eq. 8"
    with pytest.raises(InputError, match="not on the lattice"):
        native_lattice(np.array([[0, 0], [1, 0], [0, 1], [1, 1], [0.5, 0.37]], float))


def test_target_new_check_show(tmp_path):
    r = _cli("target", "new", "two-level-plate", "--pitch-mm", "12", "--level-gap-mm", "2.5")
    assert r.returncode == 0, r.stderr
    f = tmp_path / "plate.yaml"
    f.write_text(r.stdout)
    t = load_target(f)
    assert t.layout["pitch_mm"] == 12.0 and set(t.xyz[:, 2]) == {0.0, -2.5}
    r = _cli("target", "check", str(f), "--json")
    assert r.returncode == 0, r.stderr
    c = json.loads(r.stdout)
    assert c["lattice"] == "staggered-two-level" and c["special_rule"] == "target geometry"
    assert [s["kind"] for s in c["special_markers"]] == ["square", "triangle"]
    r = _cli("target", "show", str(f), "--out", str(tmp_path / "t.png"))
    assert r.returncode == 0, r.stderr
    import cv2

    img = cv2.imread(str(tmp_path / "t.png"))
    assert img is not None and min(img.shape[:2]) > 500
    for kind in ("stepped-field", "glass-field", "hex-plate"):
        r = _cli("target", "new", kind)
        assert r.returncode == 0 and "target: " + kind in r.stdout, r.stderr


def test_target_bad_input_one_line(tmp_path):
    r = _cli("target", "new", "glass-field", "--pitch-mm", "3")
    assert r.returncode == 2 and "does not apply" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    d = two_level_plate().to_dict()
    d["markers"][-1]["xyz_mm"] = [0.0, 0.0, -3.0]  # on top of a dot
    (tmp_path / "bad.json").write_text(json.dumps(d))
    r = _cli("target", "check", str(tmp_path / "bad.json"))
    assert r.returncode == 2 and "overlaps a dot" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli("target", "show", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x.jpg"))
    assert r.returncode == 2 and ".png" in r.stderr


def test_check_target_keeps_h_fields():
    for t in (stepped_field(), two_level_plate(), two_level_plate(triangle=None), hex_plate()):
        assert check_target(t).specials
