"""The per-deposit cap fit (least-squares image matching) against the board
simulator's truth, its cap Jacobian against finite differences, and the
pooled board plane against a known plane."""

import numpy as np
import pytest

from microcal.measure import deposit_fit
from microcal.targets.board import cap_height_mm


def test_cap_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    dx, dy = rng.uniform(-0.2, 0.2, (2, 500))
    a, h = 0.18, 0.09
    z, J = deposit_fit._cap(dx, dy, a, h)
    inside = dx * dx + dy * dy < (a - 1e-3) ** 2
    eps = 1e-7
    # d/dx0 and d/dy0 move the cap: (dx - x0) -> derivative of z(dx - eps)
    num = [(deposit_fit._cap(dx - eps, dy, a, h)[0] - deposit_fit._cap(dx + eps, dy, a, h)[0]) / (2 * eps),
           (deposit_fit._cap(dx, dy - eps, a, h)[0] - deposit_fit._cap(dx, dy + eps, a, h)[0]) / (2 * eps),
           (deposit_fit._cap(dx, dy, a + eps, h)[0] - deposit_fit._cap(dx, dy, a - eps, h)[0]) / (2 * eps),
           (deposit_fit._cap(dx, dy, a, h + eps)[0] - deposit_fit._cap(dx, dy, a, h - eps)[0]) / (2 * eps)]
    for k in range(4):
        np.testing.assert_allclose(J[k][inside], num[k][inside], rtol=1e-5, atol=1e-7)
    # the cap's volume is pi h (3 a^2 + h^2) / 6 (an independent quadrature)
    g = np.linspace(-a, a, 1201)
    X, Y = np.meshgrid(g, g)
    vol = deposit_fit._cap(X, Y, a, h)[0].sum() * (g[1] - g[0]) ** 2
    assert vol == pytest.approx(np.pi * h * (3 * a * a + h * h) / 6, rel=2e-3)


@pytest.mark.parametrize("volume_nl, diameter_mm", [(5.0, 0.33), (50.0, 1.0)])
def test_blurred_cap_is_the_cap_smoothed_by_the_blur(volume_nl, diameter_mm):
    """The cap that the fit matches with ``blur_mm`` is the cap convolved with
    the Gaussian blur (an independent computation: the cap on a 1 um raster
    smoothed by scipy), away from the foot's kink (the fit leaves the band
    around the foot out)."""
    from scipy import ndimage

    a = 0.5 * diameter_mm
    h = float(cap_height_mm(volume_nl * 1e-3, diameter_mm))
    sigma = 0.007
    res = 0.001
    g = np.arange(-a - 0.05, a + 0.05 + 1e-9, res)
    X, Y = np.meshgrid(g, g)
    sharp = deposit_fit._cap(X, Y, a, h)[0]
    smooth = ndimage.gaussian_filter(sharp, sigma / res, mode="constant", truncate=5.0)
    model = deposit_fit._cap(X, Y, a, h, blur_mm=sigma)[0]
    interior = np.hypot(X, Y) < a - 0.025
    drop = (sharp - smooth)[interior]
    # the blur lowers the cap by ~sigma^2 / R at the top (0.26 um for 5 nl)
    R = (a * a + h * h) / (2 * h)
    assert drop[np.argmin(np.hypot(X, Y)[interior])] == pytest.approx(sigma ** 2 / R, rel=0.03)
    # the model follows the smoothed cap to 2 % of the drop
    np.testing.assert_allclose(model[interior], smooth[interior], atol=0.02 * float(drop.max()))
    # and without blur it is the sharp cap
    np.testing.assert_array_equal(deposit_fit._cap(X, Y, a, h, blur_mm=0.0)[0], sharp)


def test_pooled_planes_recover_a_tilted_board_despite_outliers():
    rng = np.random.default_rng(1)
    c = rng.uniform(-5, 5, (120, 2))
    z = 0.45 + 0.002 * c[:, 0] - 0.001 * c[:, 1] + 0.0005 * rng.standard_normal(120)
    z[:6] += 0.02        # six deposits whose own fit went wrong
    z[6] = np.nan        # one without a fit
    out = deposit_fit.pooled_planes(c, z)
    ok = np.all(np.isfinite(out), 1)
    assert ok.sum() >= 110
    true = 0.45 + 0.002 * c[:, 0] - 0.001 * c[:, 1]
    # pooled over ~15 neighbours: well below the 0.5 um scatter of one fit
    assert np.sqrt(np.mean((out[ok, 0] - true[ok]) ** 2)) < 0.0003
    np.testing.assert_allclose(out[ok, 1], 0.002, atol=0.0006)
    np.testing.assert_allclose(out[ok, 2], -0.001, atol=0.0006)


def test_pooled_planes_follow_a_warped_board():
    # a board bowed and twisted (a PCB's warp: corners some 40 um off its
    # middle over the bench's area) with the scatter of the deposits' own fits
    rng = np.random.default_rng(2)
    g = np.arange(-8.0, 8.01, 1.5)
    c = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.uniform(-0.1, 0.1, (len(g) ** 2, 2))
    x, y = c.T
    true = 0.45 + 0.001 * x - 2.6e-4 * (x * x + y * y) + 1e-4 * x * y
    z = true + 0.0005 * rng.standard_normal(len(c))
    out = deposit_fit.pooled_planes(c, z)
    inner = np.all(np.abs(c) < 7, axis=1)
    err = out[inner, 0] - true[inner]
    # a plane through the neighbours of a dome lies below it by the
    # curvature times their mean squared distance (~1 um here): now the
    # error is the scatter's share alone, without a bias
    assert abs(np.mean(err)) < 0.0001
    assert np.sqrt(np.mean(err ** 2)) < 0.0003
    np.testing.assert_allclose(out[inner, 1], (0.001 - 5.2e-4 * x + 1e-4 * y)[inner], atol=0.0006)
    np.testing.assert_allclose(out[inner, 2], (-5.2e-4 * y + 1e-4 * x)[inner], atol=0.0006)
    # the flat board's pooling is the plain local planes' (no curvature to take out)
    flat = 0.45 + 0.0005 * rng.standard_normal(len(c))
    assert np.sqrt(np.mean((deposit_fit.pooled_planes(c, flat)[inner, 0] - 0.45) ** 2)) < 0.0003


def test_cap_fit_recovers_the_deposits_of_a_simulated_board(small_board):
    # true cameras; the fit starts from the print program perturbed by 14 um in
    # position, +10 % in radius and -10 % in height, and sees its own board plane
    tr, cams, imgs = small_board
    deps = tr["deposits"]
    cs = np.array([t["centroid_mm"] for t in deps])
    ev, eh, ec = [], [], []
    for t in deps:
        c = np.array(t["centroid_mm"])
        a0 = 0.5e-3 * t["diameter_um"]
        h0 = float(cap_height_mm(t["volume_nl"] * 1e-3, 2 * a0))
        f = deposit_fit.fit_deposit(imgs, cams, c + [0.01, -0.01], 1.1 * a0, 0.9 * h0, 0.0,
                                    others_mm=cs[np.hypot(*(cs - c).T) > 1e-9])
        assert f.success, f.message
        ev.append(f.volume_nl / t["volume_nl"] - 1)
        eh.append(1000 * f.h_mm - t["height_um"])
        ec.append(1000 * np.hypot(f.x_mm - c[0], f.y_mm - c[1]))
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert len(ev) == 8
    # measured: height 1.6 um, centre 3.4 um, volume 6.7 % RMS (a single
    # deposit's own board plane; the inspection pools it over neighbours)
    assert rms(eh) < 2.5
    assert rms(ec) < 5.0
    assert rms(ev) < 0.09


def test_a_warm_start_reaches_the_cold_start_solution_in_fewer_evaluations(small_board):
    """A later fit of a deposit starts from an earlier fit's solution
    (photometric parameters included); it must land where a cold start does
    (to far below the errors above) and cost fewer evaluations."""
    tr, cams, imgs = small_board
    deps = tr["deposits"]
    cs = np.array([t["centroid_mm"] for t in deps])
    for t in deps[:3]:
        c = np.array(t["centroid_mm"])
        a0 = 0.5e-3 * t["diameter_um"]
        h0 = float(cap_height_mm(t["volume_nl"] * 1e-3, 2 * a0))
        kw = dict(others_mm=cs[np.hypot(*(cs - c).T) > 1e-9], rounds=0)
        # the earlier fit: the views resampled 3 um higher (a plane round)
        first = deposit_fit.fit_deposit(imgs, cams, c + [0.01, -0.01], 1.1 * a0, 0.9 * h0, 0.003, **kw)
        cold = deposit_fit.fit_deposit(imgs, cams, c + [0.01, -0.01], 1.1 * a0, 0.9 * h0, 0.0, **kw)
        warm = deposit_fit.fit_deposit(imgs, cams, c + [0.01, -0.01], 1.1 * a0, 0.9 * h0, 0.0, warm=first, **kw)
        assert cold.success and warm.success
        assert warm.volume_nl == pytest.approx(cold.volume_nl, rel=1e-3)
        # (0.1 um: the solver stops at the nm level; the errors above are 1-3 um)
        assert abs(warm.h_mm - cold.h_mm) < 1e-4 and np.hypot(warm.x_mm - cold.x_mm, warm.y_mm - cold.y_mm) < 1e-4
        its = lambda f: int(f.message.split(" after ")[1].split()[0])  # noqa: E731
        assert its(warm) < its(cold)


def test_a_window_without_usable_cells_is_a_failed_fit_not_an_error(small_board):
    # e.g. a deposit at the height map's edge: the dense figures stand
    _, cams, _ = small_board
    g = np.arange(21) * 0.01
    X, Y = np.meshgrid(g, g)
    o = np.zeros(X.shape, np.float32)
    f = deposit_fit.fit_cap([o, o], cams, (X, Y, 0.1, 0.1, (0.0, 0.0), 0.01), 0.0,
                            [0.0, 0.0, 0.05, 0.03, 0.0, 0.0, 0.0], weight=np.zeros(X.shape, bool))
    assert not f.success and "too few cells" in f.message


def test_cluster_robust_covariance_matches_the_spread_of_correlated_fits():
    # a straight-line fit to residuals correlated within blocks of 4 samples:
    # the sandwich covariance must match the Monte-Carlo spread of the fits
    # (the plain s^2 (J^T J)^-1 would be too small by about 2)
    from microcal.measure.deposit_fit import _sandwich

    rng = np.random.default_rng(0)
    n = 400
    x = np.linspace(-1, 1, n)
    J = np.stack([np.ones(n), x], 1)
    block = np.arange(n) // 4
    est, covs = [], []
    for _ in range(400):
        e = rng.normal(0, 1, n // 4)[block] + 0.3 * rng.normal(0, 1, n)
        y = 0.5 + 2.0 * x + e
        p = np.linalg.lstsq(J, y, rcond=None)[0]
        est.append(p)
        covs.append(_sandwich(J, y - J @ p, np.ones(n), block))
    sd_mc = np.std(est, axis=0)
    sd_sw = np.sqrt(np.mean([np.diag(c) for c in covs], axis=0))
    np.testing.assert_allclose(sd_sw, sd_mc, rtol=0.15)


def test_pooled_plane_uncertainty_matches_its_spread():
    rng = np.random.default_rng(1)
    gx, gy = np.meshgrid(np.arange(12) * 1.5, np.arange(12) * 1.5)
    c = np.stack([gx.ravel(), gy.ravel()], 1)
    errs, us = [], []
    for _ in range(60):
        z = 0.45 + 0.0005 * rng.normal(size=len(c))
        out, u = deposit_fit.pooled_planes(c, z, with_uncertainty=True)
        errs.append(out[70, 0] - 0.45)
        us.append(u[70])
    assert np.sqrt(np.mean(np.square(errs))) == pytest.approx(np.sqrt(np.mean(np.square(us))), rel=0.3)


@pytest.mark.parametrize("nv", [2, 4])
def test_block_normal_equations_equal_the_dense_ones(nv):
    """The solver's normal equations summed from the Jacobian's blocks are
    those of the dense matrix (numpy's products on the full matrix, an
    independent computation), and the dense matrix is the view-major
    layout: surface columns times each view's derivative less the mean,
    photometric columns through the mean."""
    rng = np.random.default_rng(nv)
    N = 3000
    JZ = rng.normal(size=(N, 7))
    e = rng.normal(size=(nv, N))
    W = [rng.uniform(50, 150, N) for _ in range(nv - 1)]
    dX, dY = rng.uniform(-0.5, 0.5, (2, N))
    J = deposit_fit._CapJacobian(JZ, e, W, dX, dY)
    D = J.dense()
    assert D.shape == (nv * N, 7 + deposit_fit._NS * (nv - 1))
    np.testing.assert_allclose(D[N:2 * N, :7], JZ * e[1][:, None])
    # view 0's rows: each other view's gain column is -W_k / nv (through the mean)
    np.testing.assert_allclose(D[:N, 7], -W[0] / nv)
    np.testing.assert_allclose(D[N:2 * N, 7], W[0] * (1 - 1 / nv))
    np.testing.assert_allclose(D[N:2 * N, 10], W[0] * dY * (1 - 1 / nv))
    w = rng.uniform(0.2, 1.0, nv * N)
    r = rng.normal(size=nv * N)
    A, g = J.normal(w, r)
    np.testing.assert_allclose(A, D.T @ (D * w[:, None]), rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(g, D.T @ (w * r), rtol=1e-10, atol=1e-8)


def test_the_residual_of_the_views_together_is_that_of_each_view_on_its_own():
    """fit_cap evaluates every view in one pass (one spline product, the
    photometric terms as arrays); its RMS residual at the solution equals
    the model written per view: each view's spline at the point the surface
    projects to, times its gain plus its offset, less the mean of the views
    (three views: gains and offsets of two)."""
    from types import SimpleNamespace

    from microcal.measure.spline import gradient_stack, spline_coefficients, stack_points

    rng = np.random.default_rng(11)
    n, cell, z_ref = 41, 0.01, 0.0
    g = (np.arange(n) - n // 2) * cell
    X, Y = np.meshgrid(g, g)
    coefs = [spline_coefficients(rng.normal(100, 20, X.shape)) for _ in range(3)]
    cams = [SimpleNamespace(C=np.array([cx, cy, 60.0])) for cx, cy in ((-5.0, 0.0), (5.0, 1.0), (0.0, -6.0))]
    geo = (X, Y, 0.0, 0.0, (g[0], g[0]), cell)
    keep = np.hypot(X, Y) < 0.15
    f = deposit_fit.fit_cap(coefs, cams, geo, z_ref, [0.01, -0.01, 0.1, 0.04, 0.001, 0.0, 0.0], keep,
                            max_nfev=3, uncertainty=False)
    assert np.isfinite(f.rms_dn) and f.cells == keep.sum()
    ph = np.reshape(f.photometric, (2, deposit_fit._NS))
    assert np.all(ph[:, 0] != 1.0)   # the gains moved: the photometric terms are exercised
    dX, dY = X[keep], Y[keep]
    cap = deposit_fit._cap(dX - (f.x_mm - 0.0), dY - (f.y_mm - 0.0), f.a_mm, f.h_mm)[0]
    Z = f.plane[0] + f.plane[1] * dX + f.plane[2] * dY + cap
    cz = np.mean([c.C[2] for c in cams])
    k = (Z - z_ref) / (cz - Z)
    samples = []
    for i, (co, cam) in enumerate(zip(coefs, cams)):
        u = (dX + (dX - cam.C[0]) * k - g[0]) / cell
        v = (dY + (dY - cam.C[1]) * k - g[0]) / cell
        s = stack_points(gradient_stack(co), u, v)[:, 0]
        if i:
            gain, off, gx, gy = ph[i - 1]
            s = s * (gain + gx * dX + gy * dY) + off
        samples.append(s)
    r = np.concatenate([s - np.mean(samples, axis=0) for s in samples])
    assert f.rms_dn == pytest.approx(float(np.sqrt(np.mean(r * r))), rel=1e-12)


def test_a_neighbour_beyond_the_window_takes_no_cells_and_a_near_one_does(small_board):
    """fit_deposit skips the nearer-neighbour test for a neighbour more than
    the window's width away (no kept cell can be nearer to it): the same fit
    as without it, while a neighbour inside that distance still takes the
    cells nearer to it."""
    tr, cams, imgs = small_board
    t = tr["deposits"][0]
    c = np.array(t["centroid_mm"])
    a0 = 0.5e-3 * t["diameter_um"]
    h0 = float(cap_height_mm(t["volume_nl"] * 1e-3, 2 * a0))
    hw = 1.35 * a0 + 0.12
    kw = dict(rounds=0, max_nfev=2, uncertainty=False)
    alone = deposit_fit.fit_deposit(imgs, cams, c, a0, h0, 0.0, **kw)
    far = deposit_fit.fit_deposit(imgs, cams, c, a0, h0, 0.0, others_mm=[c + [2 * hw + 0.011, 0.0]], **kw)
    near = deposit_fit.fit_deposit(imgs, cams, c, a0, h0, 0.0, others_mm=[c + [1.5 * hw, 0.0]], **kw)
    from dataclasses import astuple

    np.testing.assert_equal(astuple(far), astuple(alone))   # (NaN u_*: left out here)
    assert 0 < near.cells < alone.cells


def test_flatten_takes_out_a_glow_and_keeps_the_grains():
    # a view of fine paste-like grains (20-40 um, at 10 um cells) under a
    # broad glow (sigma 0.3 mm, 40 DN): the high-pass leaves the grains and
    # takes out most of the glow (a Gaussian high-pass of sigma s keeps
    # 1 - g^2 / (g^2 + s^2) of a Gaussian glow's peak of sigma g: 14 % here)
    import cv2

    rng = np.random.default_rng(4)
    grains = cv2.GaussianBlur(rng.normal(0, 1, (300, 300)).astype(np.float32), (0, 0), 1.5)
    grains *= 20.0 / grains.std()
    yy, xx = np.mgrid[0:300, 0:300]
    glow = 40.0 * np.exp(-0.5 * ((xx - 150) ** 2 + (yy - 150) ** 2) / 30.0 ** 2)
    img = (115.0 + grains + glow).astype(np.float32)
    out = deposit_fit._flatten(img, np.ones(img.shape, bool), 12.0)
    inner = (slice(40, 260), slice(40, 260))
    resid = out[inner] - 100.0 - grains[inner]
    assert np.abs(cv2.GaussianBlur(resid, (0, 0), 5.0)).max() < 0.3 * 40.0
    assert np.corrcoef(out[inner].ravel(), grains[inner].ravel())[0, 1] > 0.97
    # over a mask the low-pass is the masked cells' own: a view seen over
    # its left half only is flattened there as if it ended there
    half = np.zeros(img.shape, bool)
    half[:, :150] = True
    cut = deposit_fit._flatten(np.where(half, img, 0.0), half, 12.0)
    assert np.abs(np.mean(cut[40:260, 40:140]) - 100.0) < 1.0


def test_only_the_larger_deposits_are_fitted_high_passed(monkeypatch):
    # with glare_highpass_mm, fit_caps fits deposits of 0.6 mm or more on
    # views high-passed at it and the smaller ones on the views as resampled
    from microcal.inspect import DepositResult
    from microcal.measure import deposit_fit as dfm
    from microcal.measure.stereo import BoardGrid, View
    from microcal.pipeline import inspect as pi
    from microcal.targets.board import PrintProgram

    calls = []

    def fake_fit(images, cameras, c, a0, h0, z_ref, highpass_mm=0.0, **k):
        calls.append((a0, highpass_mm))
        return dfm.CapFit(float(c[0]), float(c[1]), a0, h0, (z_ref, 0.0, 0.0), float("nan"), float("nan"),
                          0, False, "spy")
    monkeypatch.setattr(dfm, "fit_deposit", fake_fit)
    prog = PrintProgram(ids=np.array([1, 2]), xy_mm=np.array([[0.5, 0.5], [2.0, 0.5]]), volume_nl=np.array([5.0, 50.0]),
                        diameter_um=np.array([330.0, 1000.0]), board_origin_mm=np.zeros(2))
    res = [DepositResult(id=i, x_mm=x, y_mm=y, volume_nominal_nl=v, diameter_nominal_um=d, area_mm2=np.pi * (5e-4 * d) ** 2,
                         height_max_um=100.0, centroid_x_mm=x, centroid_y_mm=y)
           for i, (x, y), v, d in zip((1, 2), prog.xy_mm, prog.volume_nl, prog.diameter_um)]
    g = BoardGrid((0.0, 0.0), 0.01, (100, 300))
    v = View(np.full((100, 300), 100.0, np.float32), np.ones((100, 300), bool), (slice(0, 100), slice(0, 300)))
    pi.fit_caps(res, [None, None], [None, None], prog, 0.0, grid=g, ortho=dfm.MapOrthos([v, v], g, 0.0),
                glare_highpass_mm=0.12)
    assert sorted(set((round(a, 3), hp) for a, hp in calls)) == [(0.165, 0.0), (0.5, 0.12)]
    # off by default
    calls.clear()
    pi.fit_caps(res, [None, None], [None, None], prog, 0.0, grid=g, ortho=dfm.MapOrthos([v, v], g, 0.0))
    assert {hp for _, hp in calls} == {0.0}


def _local_surface_one_by_one(c, z, nb, n, sigma, order, min_points):
    """One centre's local surface as the plain loop fits it (robust_lstsq),
    the reference for the vectorised fits: (z, dz/dx, dz/dy), u, leave-one-out error."""
    from microcal.geometry import robust_lstsq

    npar = 3 if order == 1 else 6
    if nb.size < (min_points if order == 1 else max(min_points, npar + 1)):
        return np.full(3, np.nan), np.nan, np.nan
    d = c[nb] - c[n]
    w = np.exp(-0.5 * np.sum(d * d, 1) / sigma ** 2)
    A = np.concatenate([np.ones((nb.size, 1)), d], 1)
    if order == 2:
        A = np.concatenate([A, d * d, d[:, :1] * d[:, 1:]], 1)
    coef, _, s = robust_lstsq(A, z[nb], weights=w, min_points=min_points, start=[np.median(z[nb])] + [0.0] * (npar - 1))
    k = np.abs(z[nb] - A @ coef) < 3 * s
    u = e = np.nan
    if k.sum() > npar:
        Aw = A[k] * w[k, None]
        M = np.linalg.inv(A[k].T @ Aw)
        s2 = float(np.sum((z[nb][k] - A[k] @ coef) ** 2)) / (k.sum() - npar)
        u = float(np.sqrt(max((M @ (Aw.T @ Aw) @ M)[0, 0] * s2, 0.0)))
        own = np.flatnonzero(nb == n)
        if own.size:
            i = int(own[0])
            h = float(w[i] * A[i] @ M @ A[i]) if k[i] else 0.0
            e = (z[n] - A[i] @ coef) / max(1.0 - h, 1e-3)
    return coef[:3], u, e


@pytest.mark.parametrize("order", [1, 2])
def test_the_local_surfaces_fitted_at_once_are_those_fitted_one_by_one(order):
    # a board with a sinusoidal warp, noise, outliers and deposits with no
    # fit, on a jittered 1.5 mm grid (its edge deposits have few neighbours)
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(11)
    gx, gy = np.meshgrid(np.arange(11) * 1.5, np.arange(9) * 1.5)
    c = np.c_[gx.ravel(), gy.ravel()] + rng.normal(0, 0.02, (99, 2))
    z = 0.45 + 0.003 * c[:, 0] + 0.02 * np.sin(c[:, 0] / 10 * 2 * np.pi) + rng.normal(0, 0.0007, 99)
    z[rng.choice(99, 6, replace=False)] += 0.03
    z[rng.choice(99, 5, replace=False)] = np.nan
    idx = np.flatnonzero(np.isfinite(z))
    tree = cKDTree(c[idx])
    nbs = [idx[tree.query_ball_point(p, 4.0)] for p in c]
    nbs[0] = nbs[0][:3]                      # too few for any surface
    out, u, loo = deposit_fit._local_surfaces(c, z, nbs, 1.5, order, 4, True)
    for n in range(len(c)):
        p, un, en = _local_surface_one_by_one(c, z, nbs[n], n, 1.5, order, 4)
        np.testing.assert_allclose(out[n], p, rtol=0, atol=1e-12, equal_nan=True)
        np.testing.assert_allclose([u[n], loo[n]], [un, en], rtol=0, atol=1e-12, equal_nan=True)
    assert np.isnan(out[0]).all() and np.isfinite(out[1:, 0]).all()
    assert np.isnan(loo[np.isnan(z)]).all() and np.isfinite(loo).sum() > 80
