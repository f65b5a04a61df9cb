"""Tests of microcal.camera.distortion: round trips, H/OpenCV forms, conversions, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microcal.camera.distortion import CONVENTIONS, Distortion, convert
from microcal.errors import ConvergenceError, InputError

C_PX = 2600.0                     # a typical principal distance, normalised -> px
W, H = 2048, 2048
K = np.array([[C_PX, 0.0, 1010.0], [0.0, C_PX * 1.001, 1035.0], [0.0, 0.0, 1.0]])
PROP = settings(max_examples=100, deadline=None)

coef = st.floats(-0.5, 0.5, allow_nan=False)
coef4 = st.floats(-0.3, 0.3, allow_nan=False)
tang = st.floats(-2e-3, 2e-3, allow_nan=False)
seeds = st.integers(0, 2**32 - 1)


@st.composite
def distortions(draw, convention=None, n_k=None):
    conv = convention or draw(st.sampled_from(CONVENTIONS))
    n = draw(st.integers(0, 4)) if n_k is None else n_k
    ks = (draw(coef), draw(coef), draw(coef), draw(coef4))[:n]
    return Distortion(k=ks, t=(draw(tang), draw(tang)), convention=conv)


def image_points(seed: int, n: int = 200, c_px: float = C_PX) -> np.ndarray:
    """Normalised coordinates of random pixels inside the 2048 x 2048 image."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [W - 1, H - 1], size=(n, 2))
    return (uv - K[:2, 2]) / (np.array([1.0, 1.001]) * c_px)


def below_10_percent(d: Distortion, xy: np.ndarray) -> np.ndarray:
    """Points where the distortion (the convention's own polynomial) is < 10 % of the radius."""
    disp = np.linalg.norm(d.polynomial(xy) - xy, axis=-1)
    return disp < 0.1 * np.linalg.norm(xy, axis=-1)


def invertible(d: Distortion, xy: np.ndarray) -> np.ndarray:
    """Points where the polynomial can be inverted at all: inside the radius where the
    radial map folds, and with a Jacobian determinant above 0.05 (not next to a fold)."""
    r2 = (xy ** 2).sum(-1)
    jx = d.undistort_jacobian(xy)[1] if d.convention == "undistort" else d.distort_jacobian(xy)[1]
    return (r2 < d.fold_r2(float(r2.max(initial=0.0)))) & (np.linalg.det(jx) > 0.05)


# ---------------------------------------------------------------------------
# round trips
# ---------------------------------------------------------------------------
@PROP
@given(d=distortions(), seed=seeds, c_px=st.sampled_from([800.0, 1500.0, 2600.0, 8000.0]))
def test_round_trip_both_directions_below_1e9_px(d, seed, c_px):
    """Every point of the image where the distortion is below 10 % of the radius
    (and the polynomial does not fold there) survives both round trips to 1e-9 px.

    ``p`` is where the convention's polynomial is evaluated (ideal for "opencv",
    observed for "undistort") and ``q`` its polynomial image, so the iterated
    direction is fed points that have a preimage.
    """
    p = image_points(seed, c_px=c_px)
    p = p[below_10_percent(d, p) & invertible(d, p)]
    if len(p) == 0:
        return
    q = d.polynomial(p)
    if d.convention == "opencv":        # p ideal, q observed
        ideal, obs = p, q
        assert np.abs(d.undistort(d.distort(ideal)) - ideal).max() * c_px <= 1e-9
        assert np.abs(d.distort(d.undistort(obs)) - obs).max() * c_px <= 1e-9
    else:                               # p observed, q ideal
        obs, ideal = p, q
        assert np.abs(d.distort(d.undistort(obs)) - obs).max() * c_px <= 1e-9
        assert np.abs(d.undistort(d.distort(ideal)) - ideal).max() * c_px <= 1e-9


def test_leading_axes_are_kept():
    d = Distortion(k=(-0.1, 0.02), t=(1e-4, 2e-4), convention="undistort")
    xy = image_points(3, 24).reshape(2, 3, 4, 2)
    out = d.distort(xy)
    assert out.shape == xy.shape
    np.testing.assert_allclose(out.reshape(-1, 2), d.distort(xy.reshape(-1, 2)), rtol=0, atol=1e-15)


def test_identity_is_identity():
    xy = image_points(4)
    for conv in CONVENTIONS:
        d = Distortion(convention=conv)
        assert d.is_identity
        assert np.array_equal(d.distort(xy), xy)
        assert np.array_equal(d.undistort(xy), xy)
    assert not Distortion(t=(0.0, 1e-6)).is_identity


def test_nonconvergence_raises_or_gives_nan_rows():
    # r (1 - r^2) has its maximum 0.385 at r = 0.577: radius 0.5 has no preimage
    d = Distortion(k=(-1.0,), convention="opencv")
    xy = np.array([[0.1, 0.0], [0.5, 0.0], [0.0, 0.2]])
    with pytest.raises(ConvergenceError, match="did not converge for 1 of 3 point.*index 1"):
        d.undistort(xy)
    out = d.undistort(xy, on_fail="nan")
    assert np.isnan(out[1]).all()
    np.testing.assert_allclose(d.distort(out[[0, 2]]), xy[[0, 2]], rtol=0, atol=1e-15)
    # the same fold under the H convention, iterated in the distort direction
    h = Distortion(k=(-1.0,), convention="undistort")
    with pytest.raises(ConvergenceError):
        h.distort(xy)


# ---------------------------------------------------------------------------
# the forms, checked against independent formulas
# ---------------------------------------------------------------------------
def h_eq6_px(uv_obs, h, k_px, t_px):
    """H Eq. 6 written out in pixel units: corrected offset from the principal point."""
    dx = uv_obs[:, 0] - h[0]
    dy = uv_obs[:, 1] - h[1]
    r2 = dx * dx + dy * dy
    rad = 1 + sum(k * r2 ** (i + 1) for i, k in enumerate(k_px))
    t1, t2 = t_px
    xc = dx * rad + t1 * (3 * dx * dx + dy * dy) + 2 * t2 * dx * dy
    yc = dy * rad + 2 * t1 * dx * dy + t2 * (dx * dx + 3 * dy * dy)
    return np.stack([xc, yc], axis=-1)


@PROP
@given(seed=seeds, n=st.integers(0, 4))
def test_pixel_coefficients_match_h_eq6_in_px(seed, n):
    rng = np.random.default_rng(seed)
    c = float(rng.uniform(500, 20000))
    kn = rng.uniform(-0.3, 0.3, 4)[:n]
    k_px = tuple(v / c ** (2 * (i + 1)) for i, v in enumerate(kn))
    t_px = tuple(rng.uniform(-2e-3, 2e-3, 2) / c)
    d = Distortion.from_pixel_coefficients(k_px, t_px, c)
    assert d.convention == "undistort"
    h = np.array([1000.0, 1030.0])
    uv = rng.uniform(0, 2047, (50, 2))
    ref_px = h_eq6_px(uv, h, k_px, t_px)
    ours_px = d.undistort((uv - h) / c) * c
    assert np.abs(ours_px - ref_px).max() <= 1e-9
    k_back, t_back = d.to_pixel_coefficients(c)
    np.testing.assert_allclose(k_back, k_px, rtol=1e-13, atol=0)
    np.testing.assert_allclose(t_back, t_px, rtol=1e-13, atol=0)


def test_tangential_forms_swap_coefficients():
    """H's t1 acts like OpenCV's p2 on x (and t2 like p1)."""
    xy = image_points(5)
    a, b = 1.3e-3, -0.7e-3
    h = Distortion(k=(0.1, -0.05), t=(a, b), convention="undistort")
    o = Distortion(k=(0.1, -0.05), t=(b, a), convention="opencv")
    np.testing.assert_array_equal(h.polynomial(xy), o.polynomial(xy))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    g = 1 + 0.1 * r2 - 0.05 * r2 ** 2
    p1, p2 = b, a       # OpenCV form, written out
    ref = np.stack([x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=-1)
    np.testing.assert_allclose(o.distort(xy), ref, rtol=0, atol=1e-15)


def test_opencv_undistort_agrees_with_cv2():
    d = Distortion(k=(-0.18, 0.07, -0.01), t=(4e-4, -3e-4), convention="opencv")
    xy = image_points(6)
    obs = d.distort(xy)
    ref = cv2.undistortPoints(obs.reshape(-1, 1, 2), np.eye(3), np.array(d.to_opencv()),
                                  None, np.eye(3), np.eye(3),
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16))
    # cv2's fixed-point iteration is the independent reference; it stops earlier than ours
    assert np.abs(ref.reshape(-1, 2) - d.undistort(obs)).max() * C_PX < 1e-6
    assert np.abs(d.undistort(obs) - xy).max() * C_PX < 1e-9


# ---------------------------------------------------------------------------
# Jacobians of the distortion itself
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("conv", CONVENTIONS)
def test_distortion_jacobians_central_differences(conv):
    d = Distortion(k=(-0.2, 0.08, -0.02, 0.01), t=(6e-4, -9e-4), convention=conv)
    xy = image_points(7, 30)
    for fun, jac in ((d.distort, d.distort_jacobian), (d.undistort, d.undistort_jacobian)):
        _, jx, jp = jac(xy)
        h = 1e-6
        num_x = np.stack([(fun(xy + h * e) - fun(xy - h * e)) / (2 * h) for e in np.eye(2)], -1)
        assert np.linalg.norm(num_x - jx) / np.linalg.norm(jx) < 1e-6
        num_p = []
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            fp = Distortion.from_params(d.params + e, conv)
            fm = Distortion.from_params(d.params - e, conv)
            name = fun.__name__
            num_p.append((getattr(fp, name)(xy) - getattr(fm, name)(xy)) / 2e-6)
        num_p = np.stack(num_p, -1)
        assert np.linalg.norm(num_p - jp) / np.linalg.norm(jp) < 1e-6


# ---------------------------------------------------------------------------
# conversions
# ---------------------------------------------------------------------------
@PROP
@given(k=st.tuples(coef, coef, coef), p=st.tuples(tang, tang))
def test_opencv_coefficients_exact_round_trip(k, p):
    d = Distortion(k=k, t=p, convention="opencv")
    cv = d.to_opencv()
    assert cv == (k[0], k[1], p[0], p[1], k[2])
    assert Distortion.from_opencv(cv) == d
    assert Distortion.from_opencv(cv + (0.0, 0.0, 0.0)) == d
    same, res = convert(d, "opencv", K=K, image_size=(W, H))
    assert res == 0.0 and same.to_opencv() == cv


def grid_residual_px(src: Distortion, out: Distortion, grid: int = 41) -> float:
    """Independent recomputation of convert()'s residual: max px distance over the lattice."""
    uu, vv = np.meshgrid(np.linspace(0, W - 1, grid), np.linspace(0, H - 1, grid))
    obs_px = np.stack([uu.ravel(), vv.ravel()], -1)
    obs = (obs_px - K[:2, 2]) / np.diag(K)[:2]
    ideal = src.undistort(obs, on_fail="nan")
    ok = np.isfinite(ideal).all(-1)
    obs, ideal = obs[ok], ideal[ok]
    if out.convention == "opencv":
        pred, ref = out.distort(ideal), obs
    else:
        pred, ref = out.undistort(obs), ideal
    return float(np.linalg.norm((pred - ref) * np.diag(K)[:2], axis=-1).max())


@settings(max_examples=40, deadline=None)
@given(d=distortions(n_k=4))
def test_convert_reports_its_residual(d):
    target = "opencv" if d.convention == "undistort" else "undistort"
    for conv in (target, "opencv"):
        out, res = convert(d, conv, K=K, image_size=(W, H))
        assert out.convention == conv
        assert res >= 0.0
        # atol: the independent check iterates (Newton) to ~1e-11 px
        np.testing.assert_allclose(res, grid_residual_px(d, out), rtol=1e-9, atol=1e-9)
    # the other direction of an exact conversion
    back, res0 = convert(d, d.convention, K=K, image_size=(W, H), n_k=4)
    assert res0 == 0.0 and back == Distortion(k=d.k4, t=d.t, convention=d.convention)


def test_convert_is_exact_when_the_target_can_represent_the_source():
    """An undistort-convention polynomial of a pure forward map is fitted to round-off."""
    d = Distortion(k=(-0.12, 0.03), t=(2e-4, 1e-4), convention="opencv")
    out, res = convert(d, "opencv", K=K, image_size=(W, H), n_k=4)
    assert res == 0.0 and out.k == (-0.12, 0.03, 0.0, 0.0)
    # dropping a zero k4 is also exact
    out, res = convert(Distortion(k=(0.1, 0.0, 0.0, 0.0)), "opencv", K=K, image_size=(W, H))
    assert res == 0.0 and out.k == (0.1, 0.0, 0.0)
    # opencv with k4 != 0 has no exact OpenCV form: a fit with a residual
    d4 = Distortion(k=(-0.1, 0.05, 0.0, 0.2))
    with pytest.raises(InputError, match="pass K and image_size"):
        d4.to_opencv()
    out, res = convert(d4, "opencv", K=K, image_size=(W, H))
    assert 0.0 < res == pytest.approx(grid_residual_px(d4, out), rel=1e-9)
    assert d4.to_opencv(K=K, image_size=(W, H)) == out.to_opencv()


def test_mild_distortion_converts_across_conventions_to_subpixel():
    """A mild lens (k1 = -0.05): the inverse of the polynomial is nearly polynomial."""
    d = Distortion(k=(-0.05, 0.01), t=(1e-4, -1e-4), convention="undistort")
    out, res = convert(d, "opencv", K=K, image_size=(W, H))
    assert res < 0.05
    # tangential terms swap places between the forms (t1 ~ -p2, t2 ~ -p1 to first order)
    assert out.t[1] == pytest.approx(-1e-4, rel=0.2)
    assert out.t[0] == pytest.approx(1e-4, rel=0.2)
    xy = image_points(8)
    ideal = d.undistort(xy)
    assert np.abs(out.distort(ideal) - xy).max() * C_PX <= res * 1.5 + 1e-9


# ---------------------------------------------------------------------------
# serialisation and bad input
# ---------------------------------------------------------------------------
def test_dict_round_trip_is_json():
    d = Distortion(k=(-0.1, 0.2, 0.3), t=(1e-3, 2e-3), convention="undistort")
    dd = json.loads(json.dumps(d.to_dict()))
    assert dd == {"convention": "undistort", "k": [-0.1, 0.2, 0.3], "t": [1e-3, 2e-3]}
    assert Distortion.from_dict(dd) == d


@pytest.mark.parametrize(
    "bad, key",
    [
        ({"k": [], "t": [0, 0]}, r"distortion\.convention"),
        ({"convention": "opencv", "t": [0, 0]}, r"distortion\.k"),
        ({"convention": "opencv", "k": []}, r"distortion\.t"),
        ({"convention": "brown", "k": [], "t": [0, 0]}, r"distortion\.convention"),
        ({"convention": "opencv", "k": [1, 2, 3, 4, 5], "t": [0, 0]}, r"distortion\.k"),
        ({"convention": "opencv", "k": ["a"], "t": [0, 0]}, r"distortion\.k"),
        ({"convention": "opencv", "k": [], "t": [0]}, r"distortion\.t"),
        ({"convention": "opencv", "k": [float("nan")], "t": [0, 0]}, r"distortion\.k"),
        ([1, 2], r"distortion"),
    ],
)
def test_from_dict_names_the_bad_key(bad, key):
    with pytest.raises(InputError, match=key):
        Distortion.from_dict(bad)


def test_bad_arguments_name_the_argument():
    d = Distortion(k=(0.1,))
    with pytest.raises(InputError, match="xy_ideal"):
        d.distort(np.zeros((4, 3)))
    with pytest.raises(InputError, match="xy_obs.*NaN"):
        d.undistort([[0.1, np.nan]])
    with pytest.raises(InputError, match="on_fail"):
        Distortion(convention="undistort").distort([[0.1, 0.1]], on_fail="ignore")
    with pytest.raises(InputError, match="distortion t"):
        Distortion(t=(1.0,))
    with pytest.raises(InputError, match="distortion convention"):
        Distortion(convention="forward")
    with pytest.raises(InputError, match="opencv coefficients"):
        Distortion.from_opencv((0, 0, 0, 0, 0, 0.1, 0, 0))
    with pytest.raises(InputError, match="opencv coefficients"):
        Distortion.from_opencv((0, 0, 0))
    with pytest.raises(InputError, match="^c:"):
        Distortion.from_pixel_coefficients((1e-8,), (0, 0), c=0.0)
    with pytest.raises(InputError, match="^K:"):
        convert(d, "undistort", K=np.eye(2), image_size=(W, H))
    with pytest.raises(InputError, match="image_size"):
        convert(d, "undistort", K=K, image_size=(W,))
    with pytest.raises(InputError, match="^convention"):
        convert(d, "zhang", K=K, image_size=(W, H))


def test_large_batches_are_processed_in_blocks_consistently():
    """More points than one cache block (2**15): same numbers, global indices in errors."""
    rng = np.random.default_rng(9)
    xy = rng.uniform(-0.4, 0.4, (100_003, 2))
    for conv in CONVENTIONS:
        d = Distortion(k=(-0.25, 0.05), t=(3e-4, 1e-4), convention=conv)
        big_fwd, big_inv = d.distort(xy), d.undistort(xy)
        part = slice(70_000, 70_050)
        np.testing.assert_array_equal(big_fwd[part], d.distort(xy[part]))
        np.testing.assert_allclose(big_inv[part], d.undistort(xy[part]), rtol=0, atol=1e-15)
    fold = Distortion(k=(-1.0,), convention="opencv")
    pts = np.full((70_000, 2), 0.1)
    pts[66_000] = (0.5, 0.0)
    with pytest.raises(ConvergenceError, match="1 of 70000 point.*index 66000"):
        fold.undistort(pts)


def test_module_docstring_examples_run():
    import doctest

    import microcal.camera.distortion as mod

    res = doctest.testmod(mod)
    assert res.attempted >= 5 and res.failed == 0


def test_target_near_the_fold_is_restarted_inside_the_monotone_region():
    """r g(r^2) peaks at r ~ 0.89 here; the default start (beyond the peak) would
    converge to the second root behind the fold, the restart finds the right one."""
    d = Distortion(k=(0.4071, -0.1187, -0.3308, -0.1523), convention="opencv")
    r_fold = np.sqrt(d.fold_r2(1.0))
    assert 0.87 < r_fold < 0.89
    u = np.array([-0.963, -0.269]) / np.hypot(-0.963, -0.269)
    ideal = np.array([0.98 * r_fold * u, 0.5 * u])
    obs = d.distort(ideal)
    np.testing.assert_allclose(d.undistort(obs), ideal, rtol=0, atol=1e-14)
    # a target beyond the peak of the radial map has no preimage at all
    with pytest.raises(ConvergenceError, match="index 0"):
        d.undistort([1.01 * np.linalg.norm(obs[0]) * u])


def test_convert_accepts_the_api_md_positional_order():
    d = Distortion(k=(-0.1, 0.02), convention="undistort")
    a = convert(d, "opencv", (W, H), K)
    b = convert(d, "opencv", K=K, image_size=(W, H))
    assert a == b
    with pytest.raises(InputError, match="K and image_size"):
        convert(d, "opencv")
