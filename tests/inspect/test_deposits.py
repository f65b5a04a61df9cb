"""Deposit measurement and flags on height maps whose truth is known: an
analytic map of spherical caps (the measurement alone) and the stereo
reconstruction of a simulated board (the whole chain)."""

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.inspect import Thresholds, measure_deposits
from microcal.measure.stereo import BoardGrid, HeightMap
from microcal.targets.board import PrintProgram, cap_height_mm, cap_volume_mm3, read_program


def _caps_map(deps, noise_um=0.0, seed=0):
    """A height map (0.01 mm cells) of spherical caps (x, y, V_nl, D_um)."""
    g = BoardGrid((-1.0, -1.0), 0.01, (400, 600))
    X, Y = g.xy()
    z = np.zeros(g.shape)
    for x, y, v, dd in deps:
        a = 0.5e-3 * dd
        h = cap_height_mm(v * 1e-3, 2 * a)
        R = (a * a + h * h) / (2 * h)
        r2 = (X - x) ** 2 + (Y - y) ** 2
        z = np.maximum(z, np.where(r2 < a * a, np.sqrt(np.maximum(R * R - r2, 0)) - (R - h), 0))
    z += noise_um * 1e-3 * np.random.default_rng(seed).standard_normal(z.shape)
    z += 0.45  # the board somewhere in the camera's frame
    return HeightMap(g, z.astype(np.float32), 0.45, np.ones(g.shape, np.float32),
                     np.full(g.shape, 2, np.uint8))


def test_caps_are_measured_and_flagged():
    prog = PrintProgram(ids=[1, 2, 3, 4, 5], xy_mm=[[0.0, 0.0], [1.5, 0.0], [3.0, 0.0], [0.0, 1.5], [1.5, 1.5]],
                        volume_nl=[5.0, 20.0, 50.0, 5.0, 10.0], diameter_um=[330.0, 650.0, 1000.0, 330.0, 470.0])
    printed = [(0.0, 0.0, 5.0, 330.0), (1.5, 0.0, 8.0, 650.0), (3.0, 0.0, 80.0, 1000.0),
               (0.2, 1.5, 5.0, 330.0)]  # deposit 4: 200 um off; deposit 5 missing
    hm = _caps_map(printed)
    res = {r.id: r for r in measure_deposits(hm, prog)}
    assert res[1].flags == [] and abs(res[1].volume_nl - 5.0) < 0.05
    assert abs(res[1].height_max_um - 1000 * cap_height_mm(5e-3, 0.33)) < 1.0
    assert abs(res[1].offset_um) < 1.0
    assert res[2].flags == ["insufficient"] and abs(res[2].volume_nl - 8.0) < 0.08
    assert res[3].flags == ["excess"] and abs(res[3].volume_nl - 80.0) < 0.8
    assert "offset" in res[4].flags and abs(res[4].offset_x_um - 200.0) < 2.0
    assert res[5].flags == ["missing"]
    # a stricter user threshold flags the 20 nl deposit printed at 8 nl as missing
    strict = {r.id: r for r in measure_deposits(hm, prog, Thresholds(missing_pct=45, insufficient_pct=60))}
    assert strict[2].flags == ["missing"]


def test_bridge_is_flagged():
    prog = PrintProgram(ids=[1, 2], xy_mm=[[0.0, 0.0], [1.0, 0.0]], volume_nl=[5.0, 5.0],
                        diameter_um=[330.0, 330.0])
    hm = _caps_map([(0.0, 0.0, 5.0, 330.0), (1.0, 0.0, 5.0, 330.0)])
    X, Y = hm.grid.xy()
    ridge = (np.abs(Y) < 0.06) & (X > 0) & (X < 1.0)
    hm.z_mm[ridge] = np.maximum(hm.z_mm[ridge], 0.45 + 0.04)
    res = measure_deposits(hm, prog)
    assert all("bridged" in r.flags for r in res)


def test_the_neighbour_a_bridge_runs_into_is_bridged_too():
    # a 50 nl deposit bridged to a 5 nl one 1.455 mm away: the small one's
    # disc (radius + 0.35 mm) does not reach the half-way line, yet the
    # ridge joins it to its neighbour (the bench's board 0, ids 34 and 35)
    prog = PrintProgram(ids=[1, 2, 3], xy_mm=[[0.0, 0.0], [1.455, 0.0], [0.0, 1.5]], volume_nl=[50.0, 5.0, 5.0],
                        diameter_um=[1000.0, 330.0, 330.0])
    hm = _caps_map([(0.0, 0.0, 50.0, 1000.0), (1.455, 0.0, 5.0, 330.0), (0.0, 1.5, 5.0, 330.0)])
    X, Y = hm.grid.xy()
    ridge = (np.abs(Y) < 0.08) & (X > 0) & (X < 1.455)
    hm.z_mm[ridge] = np.maximum(hm.z_mm[ridge], 0.45 + 0.04)
    res = {r.id: r for r in measure_deposits(hm, prog)}
    assert "bridged" in res[1].flags and "bridged" in res[2].flags
    assert res[3].flags == []


def test_two_small_deposits_far_apart_are_bridged_by_a_ridge_neither_disc_reaches():
    # two 10 nl deposits (450 um) 1.5 mm apart: each one's disc (radius +
    # 0.35 mm = 0.58 mm) stops short of the half-way line (0.75 mm), yet a
    # 180 um ridge 44 um high joins them (the bench's board 1, ids 61 and
    # 62, neither flagged before); the unbridged pair beside them is not
    xy = [[0.0, 0.0], [1.5, 0.0], [0.0, 1.5], [1.5, 1.5]]
    prog = PrintProgram(ids=[1, 2, 3, 4], xy_mm=xy, volume_nl=[10.0] * 4, diameter_um=[455.0] * 4)
    hm = _caps_map([(x, y, 10.0, 455.0) for x, y in xy], noise_um=1.0)
    X, Y = hm.grid.xy()
    ridge = (np.abs(Y) < 0.09) & (X > 0) & (X < 1.5)
    hm.z_mm[ridge] = np.maximum(hm.z_mm[ridge], 0.45 + 0.044)
    res = {r.id: r for r in measure_deposits(hm, prog)}
    assert "bridged" in res[1].flags and "bridged" in res[2].flags
    assert res[3].flags == [] and res[4].flags == []
    # their volumes are read as before (the wider look is the bridge test's alone)
    assert abs(res[3].volume_nl - 10.0) < 0.2


def test_a_footprint_without_paste_texture_is_missing():
    # the matching reads a phantom cap on a bare pad (no texture: any height
    # fits it); the texture of the footprint says there is no paste
    prog = PrintProgram(ids=[1, 2], xy_mm=[[0.0, 0.0], [1.5, 0.0]], volume_nl=[5.0, 5.0],
                        diameter_um=[330.0, 330.0])
    hm = _caps_map([(0.0, 0.0, 5.0, 330.0), (1.5, 0.0, 4.5, 330.0)])
    X, Y = hm.grid.xy()
    tex = np.full(hm.grid.shape, 1.5, np.float32)          # mask and pads: 1-2 DN
    tex[np.hypot(X, Y) < 0.165] = 13.0                      # the paste's grains: 11-15 DN
    hm.texture_dn = tex
    res = {r.id: r for r in measure_deposits(hm, prog)}
    assert res[1].flags == [] and abs(res[1].volume_pct - 100) < 1.0
    assert res[2].flags == ["missing"] and res[2].volume_nl == 0.0
    # the test switched off: the phantom is measured as the map has it
    off = {r.id: r for r in measure_deposits(hm, prog, Thresholds(missing_texture_dn=0))}
    assert off[2].flags == [] and abs(off[2].volume_pct - 90) < 1.0


def test_noise_averages_out_of_the_volume():
    # 5 um of white noise per cell: the 5 nl volume stays within 2 %
    prog = PrintProgram(ids=[1], xy_mm=[[0.5, 0.5]], volume_nl=[5.0], diameter_um=[330.0])
    hm = _caps_map([(0.5, 0.5, 5.0, 330.0)], noise_um=5.0, seed=3)
    r = measure_deposits(hm, prog)[0]
    assert abs(r.volume_pct - 100) < 2.0, r.volume_pct


def test_program_outside_the_map_is_an_error():
    prog = PrintProgram(ids=[1], xy_mm=[[40.0, 0.0]], volume_nl=[5.0], diameter_um=[330.0])
    with pytest.raises(InputError, match="no deposit lies inside"):
        measure_deposits(_caps_map([]), prog)


def test_thresholds_are_checked():
    with pytest.raises(InputError, match="insufficient_pct"):
        Thresholds(insufficient_pct=200)


def test_program_file_errors(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("id,x_mm,y_mm,volume_nl\n1,0,0,5\n")
    with pytest.raises(InputError, match=r"p.csv: expected CSV columns .* missing diameter_um"):
        read_program(p)
    p.write_text("id,x_mm,y_mm,volume_nl,diameter_um\n1,0,0,five,330\n")
    with pytest.raises(InputError, match=r"deposit 0: key 'volume_nl' expected a number"):
        read_program(p)
    prog = PrintProgram(ids=[3], xy_mm=[[1, 2]], volume_nl=[5], diameter_um=[330])
    p.write_text(prog.to_csv())
    q = read_program(p)
    assert q.ids.tolist() == [3] and q.volume_nl.tolist() == [5.0]


def test_cap_formulas_round_trip():
    h = cap_height_mm(np.array([5e-3, 50e-3]), np.array([0.33, 1.0]))
    np.testing.assert_allclose(cap_volume_mm3(h, np.array([0.33, 1.0])), [5e-3, 50e-3], rtol=1e-12)


def test_guard_bands_flag_what_the_reading_cannot_prove_inside_the_window():
    # a deposit read at 51 % with a standard uncertainty of 1 % of the
    # programmed volume cannot be shown to hold 50 % or more at k = 2
    from microcal.inspect import DepositResult, apply_cap_fit

    def dep(pct, u_pct):
        r = DepositResult(id=1, x_mm=0.0, y_mm=0.0, volume_nominal_nl=10.0, diameter_nominal_um=500.0)
        return apply_cap_fit(r, (0.0, 0.0), 0.25, 0.1, pct / 10.0, (0.0, 0.0), Thresholds(guard=g),
                             u_volume_nl=u_pct / 10.0, u_height_um=0.5, u_centre_um=1.0)

    for g, want in ((2.0, (["insufficient"], [], ["excess"], [])), (0.0, ([], [], [], []))):
        got = (dep(51.0, 1.0).flags, dep(53.0, 1.0).flags, dep(149.0, 1.0).flags, dep(100.0, 1.0).flags)
        assert tuple(got) == want, (g, got)
    # no uncertainty (NaN): the plain window
    g = 2.0
    assert dep(51.0, float("nan")).flags == []
    r = dep(51.0, 1.0)
    assert r.volume_u_pct == pytest.approx(1.0) and r.height_u_um == 0.5 and r.offset_u_um == 1.0


def test_a_reading_too_uncertain_to_judge_is_uncertain_not_a_defect():
    # a deposit read at 109 % with u = 17 % (the edge of a single short stage
    # pair) is within k u of both limits: neither good nor excess can be
    # shown, and calling it "excess" would send a good deposit to rework
    from microcal.inspect import DepositResult, apply_cap_fit

    def dep(pct, u_pct, **th):
        r = DepositResult(id=1, x_mm=0.0, y_mm=0.0, volume_nominal_nl=10.0, diameter_nominal_um=500.0)
        return apply_cap_fit(r, (0.0, 0.0), 0.25, 0.1, pct / 10.0, (0.0, 0.0), Thresholds(**th),
                             u_volume_nl=u_pct / 10.0, u_height_um=0.5, u_centre_um=1.0).flags

    assert dep(109.0, 17.0) == ["uncertain"]
    assert dep(60.0, 6.0) == ["uncertain"]                  # 60 - 3 x 6 < 50
    assert dep(100.0, 6.0) == []                            # 82-118 %: proven inside, large u or not
    assert dep(160.0, 17.0) == ["excess"]                   # the reading itself is outside the window
    assert dep(45.0, 17.0) == ["insufficient"]
    assert dep(20.0, 17.0) == ["missing"]
    assert dep(149.0, 1.0) == ["excess"]                    # a capable reading at the limit
    assert dep(149.0, 5.0) == ["excess"]                    # u at the limit itself is still judged
    assert dep(109.0, 17.0, max_u_pct=0.0) == ["excess"]    # off: against the nearer limit
    assert dep(109.0, 17.0, max_u_pct=20.0) == ["excess"]
    assert dep(109.0, 17.0, guard=0.0) == []                # the plain window
    assert dep(109.0, float("nan")) == []                   # no uncertainty: the plain window
    with pytest.raises(InputError, match="max_u_pct"):
        Thresholds(max_u_pct=-1.0)


def test_every_flag_has_a_meaning_for_the_report():
    from microcal.inspect import FLAG_MEANINGS, FLAGS

    assert set(FLAG_MEANINGS) == set(FLAGS) and all(FLAG_MEANINGS[f] for f in FLAGS)


def test_a_deposit_judged_again_under_other_thresholds():
    # the inspection's own rule with another guard factor, the bridged and
    # not-seen flags kept (the bench judges its readings at k = 3 this way)
    from microcal.inspect import DepositResult, apply_cap_fit, flags_under

    r = DepositResult(id=1, x_mm=0.0, y_mm=0.0, volume_nominal_nl=10.0, diameter_nominal_um=500.0)
    r = apply_cap_fit(r, (0.0, 0.0), 0.25, 0.1, 14.75, (0.0, 0.0), Thresholds(guard=2.0),
                      u_volume_nl=0.1, u_height_um=0.5, u_centre_um=1.0)
    assert r.flags == []                                  # 147.5 % + 2 x 1 % < 150 %
    assert flags_under(r, Thresholds(guard=3.0)) == ["excess"]
    r.flags = ["bridged"]
    assert flags_under(r, Thresholds(guard=3.0)) == ["excess", "bridged"]
    r.flags = ["not-seen"]
    assert flags_under(r, Thresholds(guard=3.0)) == ["not-seen"]
