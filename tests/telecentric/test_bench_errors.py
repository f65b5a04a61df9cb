"""The simulated bench's named error sources (defaults on, each rendered as stated) and the error budget's arithmetic."""

import math

import numpy as np
import pytest

from microcal.errors import InputError
from microcal.pipeline.telecentric_budget import FIGURES, budget_from_runs, budget_rows
from microcal.simulate import telecentric as ts

AP3 = ts.APERTURES["3"]


def test_sources_on_by_default_and_ideal_is_the_earlier_bench():
    E = ts.BenchErrors()
    # every named source is on by default
    for name, keys in ts.ERROR_SOURCES.items():
        assert any(getattr(E, k) > 0 for k in keys), name
    assert E.tv_distortion == pytest.approx(1e-4)  # Q IV.A: TV distortion < 0.01 %
    assert E.manipulator_resolution_um == 1.0 and E.focus_repeat_um == 1.0  # Q IV.A: 1 um resolution
    assert E.ball_form_um == 0.25  # ISO 3290-1 grade G10
    I = ts.BenchErrors.ideal()
    assert (I.focus_repeat_um, I.autofocus_um, I.manipulator_repeat_um) == (1.0, 2.0, 1.0)
    for k in ("focus_wobble_um", "glue_gap_um", "tv_distortion", "illumination_gradient", "vibration_um", "ball_diameter_tol_um", "plate_dot_sd_um"):
        assert getattr(I, k) == 0.0
    only = E.only("glue gap")
    assert only.glue_gap_um == E.glue_gap_um and only.tv_distortion == 0 and only.focus_repeat_um == 0
    assert ts.BenchErrors.from_dict(E.to_dict()) == E


def test_bad_error_source_values_are_clear_errors():
    with pytest.raises(InputError, match="'glue_gap_um' expected a finite number >= 0"):
        ts.BenchErrors(glue_gap_um=-1.0)
    with pytest.raises(InputError, match="unknown key"):
        ts.BenchErrors.from_dict({"glue_gap": 3.0})
    with pytest.raises(InputError, match="error source 'lens'"):
        ts.BenchErrors().only("lens")


def _dark_centroid(img, bg_img):
    w = np.clip(bg_img - img, 0, None)
    v, u = np.mgrid[: img.shape[0], : img.shape[1]]
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


def test_distortion_moves_a_corner_ball_by_the_radial_term():
    """A ball near the corner, noiseless, with and without the lens's TV distortion: its silhouette moves by k1 r^3 / r_c^2."""
    cam = ts.default_cameras()[1]
    X = np.array([-3600.0, -2900.0, 0.0])  # images ~1030 px left of and ~830 px above the centre
    tv = 1e-3  # ten times Q's bound, so the shift stands well above the centroid's own error
    plain = ts.render_balls(cam, [(X, 150.0)], 0.0, AP3, noise=False)
    dist = ts.render_balls(cam, [(X, 150.0)], 0.0, AP3, noise=False, tv_distortion=tv)
    empty = ts.render_balls(cam, [], 0.0, AP3, noise=False)
    c0, c1 = _dark_centroid(plain, empty), _dark_centroid(dist, empty)
    centre = np.array([(cam.image_size[0] - 1) / 2, (cam.image_size[1] - 1) / 2])
    d = c0 - centre
    rc2 = centre @ centre
    expected = d * 2 * tv * (d @ d) / rc2  # x_d = x (1 + k1 |x|^2 / r_c^2), k1 = 2 tv
    assert np.linalg.norm(expected) > 0.5
    assert np.allclose(c1 - c0, expected, atol=0.03)


def test_illumination_gradient_is_the_stated_ramp():
    empty0 = ts.render_balls(ts.default_cameras()[1], [], 0.0, AP3, noise=False)
    empty = ts.render_balls(ts.default_cameras()[1], [], 0.0, AP3, noise=False, illumination_gradient=0.05)
    ratio = empty / empty0
    w = empty.shape[1]
    cx = (w - 1) / 2
    assert ratio[1000, 0] == pytest.approx(1 - 0.05 * cx / w, rel=1e-9)
    assert ratio[1000, -1] == pytest.approx(1 + 0.05 * cx / w, rel=1e-9)


def test_ball_form_lobes_stay_within_the_grade():
    """A lobed outline of 0.25 um form (G10) changes the silhouette by < 0.1 px: the area stays."""
    cam = ts.default_cameras()[1]
    ball = (np.zeros(3), 600.0)
    a = ts.render_balls(cam, [ball], 0.0, AP3, noise=False, roi=(1000, 800, 460, 460))
    b = ts.render_balls(cam, [(*ball, (0.0625, 0.3, 0.0625, 1.1))], 0.0, AP3, noise=False, roi=(1000, 800, 460, 460))
    assert 0 < np.abs(a - b).max() < 0.1 * 255


# ----------------------------------------------------------------------
# budget arithmetic on a model with known variances


def _synthetic_runs(var, seeds, systematic=()):
    """Error quantities of a bench whose sources add errors of the given variances, paired per seed.

    Each source draws from its own stream of the seed (as the simulator's do);
    a source in ``systematic`` adds the same pattern on every seed instead
    (a fixed bias pattern such as a lens distortion's), of the same variance.
    """
    runs = {}
    floor = 0.01
    n = 400  # values per run
    pattern = np.sin(np.arange(n))  # one fixed error pattern, rms 1/sqrt(2)
    for cfg in ["none", "all", *var]:
        runs[cfg] = {}
        on = list(var) if cfg == "all" else ([] if cfg == "none" else [cfg])
        for s in seeds:
            figs = {}
            for fi, f in enumerate(FIGURES):
                e = math.sqrt(floor) * np.random.default_rng([s, fi, 7]).standard_normal(n)
                for j, k in enumerate(var):
                    if k in on:
                        draw = math.sqrt(2.0) * pattern if k in systematic else np.random.default_rng([s, fi, 100 + j]).standard_normal(n)
                        e = e + math.sqrt(var[k]) * draw
                figs[f] = e.tolist()
            runs[cfg][s] = figs
    return runs


def test_budget_shares_add_up_on_a_known_model():
    var = {"a": 4.0, "b": 1.0, "c": 0.25}
    b = budget_from_runs(_synthetic_runs(var, range(6)), list(var))
    tot = sum(var.values())
    for f in FIGURES:
        assert sum(b.share[f].values()) == pytest.approx(1.0)
        assert b.share[f]["a"] == pytest.approx(var["a"] / tot, abs=0.06)
        assert b.dominant(f) == "a"
        assert b.adds_up(f) == {"quadrature": True, "covariance": True}  # sum of parts = whole within the MC scatter
        assert b.cov_sum[f] == pytest.approx(1.0, abs=1e-9) and b.nonadditive[f] < 1e-9  # the model superposes exactly
        assert b.u_all[f] == pytest.approx(math.sqrt(tot), rel=0.1)
    rows = budget_rows(b)
    assert rows[0][0] == "source" and [r[0] for r in rows[1:4]] == ["a", "b", "c"]


def test_correlated_systematic_sources_are_a_covariance_term():
    """Two sources with one fixed pattern: their variances do not add (2 cov), their covariance shares do."""
    var = {"gap": 1.0, "lens": 1.0, "noise": 0.5}
    b = budget_from_runs(_synthetic_runs(var, range(4), systematic=("gap", "lens")), list(var))
    f = "e_l_um"
    # independent computation: u_all^2 = (1 + 1)^2 * mean(2 sin^2) + 0.5 = 4 + 0.5; quadrature sum 2.5
    assert b.u_all[f] ** 2 == pytest.approx(4.5, rel=0.1)
    assert b.diff[f] == pytest.approx(2.5 - 4.5, abs=0.3)  # -2 cov(gap, lens)
    assert b.adds_up(f) == {"quadrature": False, "covariance": True}
    assert b.cov_share[f]["gap"] == pytest.approx(2.0 / 4.5, abs=0.05)


def test_budget_needs_paired_seeds():
    runs = _synthetic_runs({"a": 1.0}, range(3))
    del runs["a"][2]
    with pytest.raises(InputError, match="configuration 'a' has seeds"):
        budget_from_runs(runs, ["a"])
    with pytest.raises(InputError, match=">= 2 seeds"):
        budget_from_runs(_synthetic_runs({"a": 1.0}, [0]), ["a"])


def test_budget_table_and_bar_plot_in_the_report(tmp_path):
    from microcal.report.html import write_report

    b = budget_from_runs(_synthetic_runs({"glue gap": 2.0, "vibration": 0.5}, range(3)), ["glue gap", "vibration"])
    out = write_report({"telecentric": {"budget": b.to_dict()}}, tmp_path / "r.html")
    html = out.read_text()
    sec = html[html.index("Error budget") :]
    assert "glue gap" in sec and "<img" in sec and "not drawn" not in sec


def test_budget_cli_bad_input_is_one_line(tmp_path, capsys):
    from microcal.cli import main

    code = main(["telecentric", "budget", str(tmp_path), "--seeds", "1"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("microcal: error:") == 1 and "--seeds: expected >= 2" in err
    (tmp_path / "b.json").write_text("{}")
    code = main(["telecentric", "budget", str(tmp_path), "--out", str(tmp_path / "b.json")])
    err = capsys.readouterr().err
    assert code == 2 and "exists" in err and (tmp_path / "b.json").read_text() == "{}"


def test_sources_draw_paired_whatever_their_magnitude(tmp_path):
    """Switching a source off changes no other source's draws; the sensor noise is tied to the pixel."""
    plan = ts._plan(True)
    on = ts._Bench(tmp_path, 3, ts.BenchErrors(), plan, ts.SENSOR, print)
    off = ts._Bench(tmp_path, 3, ts.BenchErrors().with_(focus_wobble_um=0.0, ball_form_um=0.0, manipulator_resolution_um=0.0), plan, ts.SENSOR, print)
    for B in (on, off):
        B.true_ball(600.0)
        B.moves = [B.stage_move(100.0 * i) for i in range(5)]
        B.man = B.manipulator(np.zeros((4, 3)))
    for (a1, l1, v1), (a2, l2, v2) in zip(on.moves, off.moves):
        assert a1 == a2 and np.array_equal(v1, v2)  # focus repeatability and vibration: the same draws
        assert l2[1] == 0.0 and l2[0] == pytest.approx(2.0 * (2 * a2 / 1e5) ** 2)  # wobble off: the straightness bow only
    # manipulator: the resolution's part is off, the repeatability's draws stay
    d = on.man - off.man
    assert np.all(np.abs(d) <= 0.5 + 1e-12) and np.any(d != 0)
    n = ts.PixelNoise(1, 2, 3)
    a, b = n.normal(100, 50, 300, 200), n.normal(131, 77, 250, 100)
    assert np.array_equal(a[:, 27:127, 31:281], b)
