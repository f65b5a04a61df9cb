"""The `level` and `lattice` keys of an explicit marker list are used when
given, and checked against the coordinates: a contradiction is a one-line
error (exit 2) naming the file, the marker id and the key."""

import json

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.targets import describe, load_target, two_level_plate
from _cli import run_cli as _cli


def _list(target, *, level=False, lattice=None):
    """The target as a hand-written list (levels 0 = lowest Z; ``lattice`` a
    function of the row giving its indices, or None)."""
    z = np.unique(np.round(target.xyz[target.kind == "dot", 2], 9))
    ms = []
    for r in range(len(target)):
        m = {"id": int(target.ids[r]), "xyz_mm": [float(v) for v in target.xyz[r]],
             "diameter_mm": float(target.diameter[r]), "kind": str(target.kind[r])}
        if level:
            m["level"] = int(np.argmin(np.abs(z - target.xyz[r, 2])))
        if lattice is not None:
            m["lattice"] = lattice(r)
        ms.append(m)
    return {"model": "dot-target", "name": "hand", "layout": {"triangle": list(target.layout["triangle"])},
            "markers": ms}


def _write(tmp_path, d, name="plate.json"):
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


def test_given_levels_are_used_not_rederived(tmp_path):
    # levels 0.2 mm apart: the coordinates alone (15 mm pitch) read them as one level
    t = two_level_plate(level_gap_mm=0.2)
    assert describe(load_target(_write(tmp_path, _list(t), "a.json"))).n_levels == 1
    lay = describe(load_target(_write(tmp_path, _list(t, level=True), "b.json")))
    assert lay.n_levels == 2 and lay.level_z_mm.tolist() == pytest.approx([-0.2, 0.0])


def test_given_lattice_indices_decide_shared_or_per_level(tmp_path):
    t = two_level_plate()  # one staggered lattice: native places (2i, 2j) / (2i + 1, 2j + 1)
    shared = load_target(_write(tmp_path, _list(t, lattice=lambda r: t.lattice[r].tolist()), "s.json"))
    assert describe(shared).lattice_kind == "staggered-two-level"
    # a 15 / 7.5 mm plate, each level numbered in its own frame: the levels have their own lattices
    t2 = two_level_plate(back_pitch_mm=7.5, square_mm=3.5, triangle=(4.0, 4.5))
    per = load_target(_write(tmp_path, _list(t2, lattice=lambda r: t2.lattice[r].tolist()), "p.json"))
    assert per.layout["lattice_given"] and not per.layout["lattice_shared"]
    assert describe(per).lattice_kind == "per-level"
    # a round trip keeps what was given, and a list without indices gets none
    again = load_target(_write(tmp_path, per.to_dict(), "p2.json"))
    assert describe(again).lattice_kind == "per-level"
    plain = load_target(_write(tmp_path, _list(t), "n.json"))
    assert all("lattice" not in m for m in plain.to_dict()["markers"])
    assert describe(load_target(_write(tmp_path, plain.to_dict(), "n2.json"))).lattice_kind == "staggered-two-level"


@pytest.mark.parametrize("case", ["level-z", "level-order", "lattice"])
def test_contradictions_name_file_id_and_key(tmp_path, case):
    t = two_level_plate()
    if case == "lattice":
        d = _list(t, lattice=lambda r: t.lattice[r].tolist())
        bad = 10
        d["markers"][bad]["lattice"] = [d["markers"][bad]["lattice"][0] + 2, d["markers"][bad]["lattice"][1]]
        key = "'lattice'"
    else:
        d = _list(t, level=True)
        bad = 3  # a front dot (Z = 0, level 1)
        if case == "level-z":
            d["markers"][bad]["level"] = 0
        else:
            for m in d["markers"]:
                m["level"] = 1 - m["level"]
        key = "'level'"
    p = _write(tmp_path, d)
    with pytest.raises(InputError) as e:
        load_target(p)
    msg = str(e.value)
    assert str(p) in msg and key in msg and "marker id" in msg
    if case != "level-order":
        assert f"marker id {int(t.ids[bad])}" in msg
    if case != "level-z":
        return  # the command line once (a subprocess is slow): the same error, one line, exit 2
    r = _cli("target", "check", str(p))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in r.stderr, r.stderr
