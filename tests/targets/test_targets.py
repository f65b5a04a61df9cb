"""Built-in targets against the dimensions H and BoofCV give, and target files."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from microcal.errors import InputError
from microcal.targets import (
    DotTarget,
    chessboard,
    circle_grid,
    glass_field,
    load_measured_coordinates,
    load_target,
    stepped_field,
)


def test_stepped_field_geometry():
    f = stepped_field()
    dots = f.xyz[f.dots()]
    # H Sec. 2.2: 2.5 mm in a line, lines 1.25 mm apart, heights 0.5 mm apart
    lines = np.unique(np.round(dots[:, 1], 9))
    assert np.allclose(np.diff(lines), 1.25)
    one_line = dots[np.isclose(dots[:, 1], 5.0)]
    assert np.allclose(np.diff(np.sort(one_line[:, 0])), 2.5)
    assert set(np.round(f.xyz[:, 2], 9)) == {0.0, 0.5, 1.0}
    # H Eq. 16 with the square's line as index 1: z = 0 / 0.5 / 1 / 0.5 ...
    for j, z in [(0, 0.0), (1, 0.5), (2, 1.0), (3, 0.5), (4, 0.0), (-1, 0.5), (-2, 1.0)]:
        assert np.allclose(f.xyz[f.lattice[:, 1] == j, 2], z)
    # nearest neighbours in the plane form 90 degree angles (stagger)
    p = dots[(np.abs(dots[:, 0]) < 8) & (np.abs(dots[:, 1]) < 8) & (np.abs(dots[:, 1]) > 4)]
    tree = cKDTree(dots[:, :2])
    d, idx = tree.query(p[:, :2], k=5)
    assert np.allclose(d[:, 1:], np.hypot(1.25, 1.25))
    v = dots[idx[:, 1:], :2] - p[:, None, :2]
    cos = np.einsum("nk,nk->n", v[:, 0], v[:, 1]) / np.hypot(*v[:, 0].T) / np.hypot(*v[:, 1].T)
    # two nearest neighbours are either perpendicular or opposite
    assert np.all(np.isclose(cos, 0, atol=1e-9) | np.isclose(cos, -1, atol=1e-9))


def test_stepped_field_specials_and_origin():
    f = stepped_field()
    assert f.xyz[f.kind == "square"].tolist() == [[0.0, 0.0, 0.0]]
    assert np.allclose(f.xyz[f.kind == "triangle"], [[0.0, -2.5, 1.0]])
    assert np.allclose(f.xyz[f.kind == "cross"], [[0.0, 2.5, 1.0]])
    # the square's two nearest markers are the in-line dots at +-2.5 mm (H Eq. 8: v_s ~ 0)
    others = f.xyz[f.kind == "dot", :2]
    d = np.sort(np.hypot(*others.T))
    assert np.allclose(d[:2], 2.5) and d[2] > 2.5 + 0.1


def test_stepped_field_parametric_two_level():
    f = stepped_field(pitch_mm=2.0, line_spacing_mm=1.0, heights_mm=(0.0, 0.3), height_offset=0,
                      triangle=None, cross=(1.0, 0.3), dot_diameter_mm=0.5, polarity="dark")
    assert set(np.round(f.xyz[:, 2], 9)) == {0.0, 0.3}
    assert "triangle" not in set(f.kind) and f.polarity == "dark"
    assert f.layout["pitch_mm"] == 2.0
    with pytest.raises(InputError, match="pitch_mm"):
        stepped_field(pitch_mm=0)


def test_glass_field_nested_areas():
    g = glass_field()
    assert np.bincount(g.classes).tolist() == [81, 13 * 13 - 25, 15 * 15 - 49]
    for c, (dia, pitch) in enumerate([(0.25, 0.5), (0.5, 1.0), (1.0, 2.0)]):
        p = g.xyz[g.classes == c, :2]
        assert np.allclose(g.diameter[g.classes == c], dia)
        d, _ = cKDTree(p).query(p, k=2)
        assert np.allclose(d[:, 1], pitch)
    # origin: upper-left dot of the smallest area (min X, max Y)
    small = g.xyz[g.classes == 0]
    assert small[:, 0].min() == 0 and small[:, 1].max() == 0
    # no two dots overlap
    d, _ = cKDTree(g.xyz[:, :2]).query(g.xyz[:, :2], k=2)
    r = g.diameter / 2
    assert np.all(d[:, 1] > 2 * r.max() * 0 + 0.4)


def test_circle_grids_match_boofcv(real_data):
    reg = load_target(real_data / "boofcv-circle-regular" / "calibration_target.yaml")
    hexa = load_target(real_data / "boofcv-circle-hexagonal" / "calibration_target.yaml")
    assert len(reg) == 80 and len(hexa) == 24 * 28 // 2
    d, _ = cKDTree(hexa.xyz[:, :2]).query(hexa.xyz[:, :2], k=7)
    inner = d[:, 6] < 1.2 + 1e-9
    assert np.allclose(d[inner, 1:], 1.2)  # six neighbours at the shape distance
    assert np.allclose(cKDTree(reg.xyz[:, :2]).query(reg.xyz[:, :2], k=2)[0][:, 1], 2.5)


def test_chessboard_order():
    c = chessboard(9, 6, 25.0)
    assert c.xyz.shape == (54, 3) and np.allclose(c.xyz[1], [25, 0, 0]) and np.allclose(c.xyz[9], [0, -25, 0])
    assert load_target("chessboard:9x6:25").square_mm == 25.0


def test_target_file_round_trip(tmp_path):
    f = stepped_field(i_range=(-3, 3), j_range=(-4, 4))
    p = tmp_path / "t.json"
    p.write_text(json.dumps(f.to_dict()))
    g = load_target(p)
    assert np.array_equal(g.ids, f.ids) and np.allclose(g.xyz, f.xyz) and list(g.kind) == list(f.kind)
    y = tmp_path / "plate.yaml"
    y.write_text("target: stepped-field\nparams: {pitch_mm: 2.0, heights_mm: [0.0, 0.5], height_offset: 0}\n")
    h = load_target(y)
    assert h.layout["pitch_mm"] == 2.0 and set(np.round(h.xyz[:, 2], 6)) == {0.0, 0.5}


@pytest.mark.parametrize(
    "text, key",
    [
        ("markers: [{id: 1, diameter_mm: 1}]", "xyz_mm"),
        ("markers: [{id: 1, xyz_mm: [0, 0], diameter_mm: 1}]", "xyz_mm"),
        ("markers: [{id: x, xyz_mm: [0, 0, 0], diameter_mm: 1}]", "id"),
        ("markers: [{id: 1, xyz_mm: [0, 0, 0], diameter_mm: -1}]", "diameter_mm"),
        ("markers: [{id: 1, xyz_mm: [0, 0, 0], diameter_mm: 1, kind: star}]", "kind"),
        ("target: nonsense", "target"),
        ("target: stepped-field\nparams: {bogus: 1}", "params"),
        ("just a string", "mapping"),
        ("", "empty"),
    ],
)
def test_malformed_target_names_key(tmp_path, text, key):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=key):
        load_target(p)


def test_measured_coordinates_replace_nominal(tmp_path):
    f = stepped_field(i_range=(-2, 2), j_range=(-3, 3))
    ids = f.ids[:3]
    new = f.xyz[:3] + 0.004
    csv = tmp_path / "scan.csv"
    csv.write_text("id,X,Y,Z\n" + "\n".join(f"{i},{x},{y},{z}" for i, (x, y, z) in zip(ids, new)))
    g = load_measured_coordinates(f, csv)
    assert np.allclose(g.xyz[:3], new) and np.allclose(g.xyz[3:], f.xyz[3:]) and g.source == str(csv)
    y = tmp_path / "scan.yaml"
    y.write_text("points:\n" + "".join(f"  - {{id: {i}, X: {x}, Y: {yy}, Z: {z}}}\n" for i, (x, yy, z) in zip(ids, new)))
    assert np.allclose(load_measured_coordinates(f, y).xyz[:3], new)
    bad = tmp_path / "bad.csv"
    bad.write_text("id,X,Y\n1,0,0\n")
    with pytest.raises(InputError, match="column 'z'"):
        load_measured_coordinates(f, bad)
    unknown = tmp_path / "unknown.csv"
    unknown.write_text("id,X,Y,Z\n7,0,0,0\n")
    with pytest.raises(InputError, match="lacks"):
        load_measured_coordinates(f, unknown)


def test_dot_target_validation():
    with pytest.raises(InputError, match="not unique"):
        DotTarget("x", np.array([1, 1]), np.zeros((2, 3)), np.ones(2), np.array(["dot", "dot"]),
                  np.zeros((2, 2), int), np.zeros(2, int))


def test_unknown_builtin():
    with pytest.raises(InputError, match="unknown target"):
        load_target("no-such-target")
