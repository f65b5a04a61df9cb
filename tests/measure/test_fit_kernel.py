"""The deposit fit's compiled evaluation (measure.cap_kernel) against the
numpy path it stands in for (deposit_fit's reference implementation,
independent code): the same residuals, cost and normal equations at random
points of random windows, and the same whole fits."""

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from microcal.measure import cap_kernel, deposit_fit
from microcal.measure.spline import spline_coefficients


def _window(rng, nv, n=61, cell=0.01, reach_border=False):
    """A random textured window seen by ``nv`` cameras: coefficients, cameras,
    geometry and the cells used (all of them, border rows included, with
    ``reach_border``; else a disc inside)."""
    g = (np.arange(n) - n // 2) * cell
    X, Y = np.meshgrid(g, g)
    coefs = [spline_coefficients(rng.normal(100, 20, X.shape)) for _ in range(nv)]
    cams = [SimpleNamespace(C=np.array([rng.uniform(-9, 9), rng.uniform(-9, 9), rng.uniform(55, 65)]))
            for _ in range(nv)]
    geo = (X, Y, 0.003, -0.002, (g[0], g[0]), cell)
    keep = np.ones(X.shape, bool) if reach_border else np.hypot(X, Y) < 0.22
    return coefs, cams, geo, np.flatnonzero(keep.ravel())


def _params(rng, nv, a=0.18, h=0.08):
    cap = [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), a * rng.uniform(0.8, 1.2), h * rng.uniform(0.8, 1.2),
           rng.uniform(-0.003, 0.003), rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01)]
    ph = [[rng.uniform(0.9, 1.1), rng.uniform(-3, 3), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)]
          for _ in range(nv - 1)]
    return np.concatenate([cap, np.ravel(ph)])


def _close(A_k, A_np, g_k, g_np, rtol=1e-10):
    # relative to the scale of each row and column (A's diagonal), and for g
    # to its bound sqrt(A_aa) * |W^1/2 r|
    d = np.sqrt(np.maximum(np.diag(A_np), 1e-300))
    assert np.all(np.abs(A_k - A_np) <= rtol * np.outer(d, d))
    assert np.all(np.abs(g_k - g_np) <= rtol * np.max(np.abs(g_np)) + rtol * d * 1e-3)


def test_the_kernel_compiles_without_the_gil():
    k = cap_kernel.kernel()
    assert k is not None
    assert k.evaluate.targetoptions["nogil"] is True and k.gradient_stacks.targetoptions["nogil"] is True


@pytest.mark.parametrize("shape", [(23, 31), (2, 5)])
def test_the_kernels_gradient_stacks_are_the_spline_modules(shape):
    from microcal.measure.spline import gradient_stack

    rng = np.random.default_rng(shape[0])
    coefs = rng.normal(100, 20, (3,) + shape)
    out = np.empty(coefs.shape + (3,))
    cap_kernel.kernel().gradient_stacks(coefs, out)
    want = np.stack([np.moveaxis(gradient_stack(c), 0, -1) for c in coefs])
    np.testing.assert_array_equal(out, want)


@pytest.mark.parametrize("nv", [2, 3, 4])
@pytest.mark.parametrize("blur_mm", [0.0, 0.007])
@pytest.mark.parametrize("reach_border", [False, True])
def test_residuals_cost_and_normal_equations_equal_the_numpy_path(nv, blur_mm, reach_border):
    rng = np.random.default_rng(100 * nv + 10 * int(reach_border) + int(blur_mm > 0))
    coefs, cams, geo, sel = _window(rng, nv, reach_border=reach_border)
    npm, km = deposit_fit._models(coefs, cams, geo, 0.0, sel, "soft_l1", blur_mm)
    assert km is not None
    if reach_border:
        # the border cells are used: their taps reach past the window's edge (mirrored)
        n = geo[0].shape[1]
        assert np.any(sel % n == 0) and np.any(sel // n == n - 1)
    P = 7 + deposit_fit._NS * (nv - 1)
    scale = np.concatenate([np.full(7, 1e-3), np.tile([1e-2, 1.0, 1e-2, 1e-2], nv - 1)])
    for trial in range(4):
        q = _params(rng, nv)
        f = float(rng.uniform(2.0, 8.0))
        ref = npm.point(q)
        A0, g0 = npm.normal(ref, f, scale)
        c0 = npm.cost(ref, f)
        # the fused pass (f known) and the two-step one (residuals, then the rest)
        fused = km.point(q, f)
        two = km.point(q, keep=fused)
        for pt in (fused, two):
            assert pt.J is None and pt.buf is not None   # evaluated by the kernel, not the fallback
            np.testing.assert_allclose(pt.r, ref.r, rtol=0, atol=1e-10 * np.max(np.abs(ref.r)))
            A1, g1 = km.normal(pt, f, scale)
            assert A1.shape == (P, P) and np.array_equal(A1, A1.T)
            _close(A1, A0, g1, g0)
            assert km.cost(pt, f) == pytest.approx(c0, rel=1e-12)
        # the dense Jacobian (the covariance's) from the kernel's buffers
        np.testing.assert_allclose(km.jacobian(fused).dense(), ref.J.dense(), rtol=1e-10, atol=1e-10)
        # with the plane held: its rows and columns zero, as the numpy path's
        fixed = np.array([4, 5, 6])
        A0f, g0f = npm.normal(ref, f, scale, fixed)
        A1f, g1f = km.normal(fused, f, scale, fixed)
        assert np.all(A1f[fixed] == 0) and np.all(A1f[:, fixed] == 0) and np.all(g1f[fixed] == 0)
        free = np.setdiff1d(np.arange(P), fixed)
        _close(A1f[np.ix_(free, free)], A0f[np.ix_(free, free)], g1f[free], g0f[free])


def test_plain_least_squares_normal_equations_equal_the_numpy_path():
    rng = np.random.default_rng(5)
    coefs, cams, geo, sel = _window(rng, 3)
    npm, km = deposit_fit._models(coefs, cams, geo, 0.0, sel, "linear", 0.0)
    q = _params(rng, 3)
    scale = np.ones(q.size)
    ref, pt = npm.point(q), km.point(q, 4.0)
    assert pt.J is None
    A0, g0 = npm.normal(ref, 4.0, scale)
    A1, g1 = km.normal(pt, 4.0, scale)
    _close(A1, A0, g1, g0)
    assert km.cost(pt, 4.0) == pytest.approx(float(np.sum(ref.r ** 2)), rel=1e-12)


def test_a_sample_beyond_one_reflection_is_evaluated_by_the_numpy_path():
    """Taps more than one node outside the window (the numpy path's
    map_coordinates fallback): the kernel reports it and the model's point is
    the numpy path's own."""
    rng = np.random.default_rng(9)
    coefs, cams, geo, sel = _window(rng, 2, n=31, reach_border=True)
    npm, km = deposit_fit._models(coefs, cams, geo, 0.0, sel, "soft_l1", 0.0)
    q = _params(rng, 2)
    q[4] = 3.0   # the plane 3 mm up: the views' points land ~15 cells off
    buf = km.bufs[0]
    ok, _ = km.kern(q, 5.0, 1, cap_kernel.MODE_FUSED, *km.args, *buf)
    assert not ok
    pt, ref = km.point(q, 5.0), npm.point(q)
    assert pt.J is not None
    np.testing.assert_array_equal(pt.r, ref.r)
    A0, g0 = npm.normal(ref, 5.0, np.ones(q.size))
    A1, g1 = km.normal(pt, 5.0, np.ones(q.size))
    np.testing.assert_array_equal(A1, A0)
    np.testing.assert_array_equal(g1, g0)
    # and a point that is not finite
    q[0] = np.nan
    assert not km.kern(q, 5.0, 1, cap_kernel.MODE_SAMPLE, *km.args, *buf)[0]


def _figures(f):
    return np.array([f.x_mm, f.y_mm, f.a_mm, f.h_mm, *f.plane, f.volume_nl, f.rms_dn, f.u_volume_nl, f.u_xy_mm,
                     f.u_h_mm, *f.photometric])


@pytest.mark.parametrize("held_plane, blur_mm", [(False, 0.0), (True, 0.007)])
def test_a_whole_fit_gives_the_numpy_paths_solution(small_board, held_plane, blur_mm):
    tr, cams, imgs = small_board
    deps = tr["deposits"]
    cs = np.array([t["centroid_mm"] for t in deps])
    for t in deps[:4]:
        c = np.array(t["centroid_mm"])
        a0 = 0.5e-3 * t["diameter_um"]
        h0 = 1e-3 * t["height_um"]
        kw = dict(others_mm=cs[np.hypot(*(cs - c).T) > 1e-9], blur_mm=blur_mm,
                  plane=(0.0005, 0.0, 0.0) if held_plane else None)
        fits = [deposit_fit.fit_deposit(imgs, cams, c + [0.01, -0.01], 1.1 * a0, 0.9 * h0, 0.0, kernel=k, **kw)
                for k in (True, False)]
        assert fits[0].success and fits[1].success
        assert fits[0].message == fits[1].message   # the same iterations
        np.testing.assert_allclose(_figures(fits[0]), _figures(fits[1]), rtol=1e-9, atol=1e-12)


def test_nan_in_a_view_gives_what_the_numpy_path_gives(small_board):
    """A view with NaN in it (a corrupted image): the kernel's path ends as
    the numpy path does (the points it cannot sample are the numpy path's),
    with the same fit or the same error."""
    tr, cams, imgs = small_board
    t = tr["deposits"][0]
    c = np.array(t["centroid_mm"])
    bad = [np.array(imgs[0], np.float64), imgs[1]]
    bad[0][::7, ::5] = np.nan

    def outcome(kernel):
        try:
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                f = deposit_fit.fit_deposit(bad, cams, c, 0.5e-3 * t["diameter_um"], 1e-3 * t["height_um"], 0.0,
                                            kernel=kernel)
        except Exception as e:   # noqa: BLE001 (whatever it is, it must be the same)
            return type(e), str(e)
        return f.message, f.success, tuple(_figures(f))

    got, want = outcome(True), outcome(False)
    assert len(got) in (2, 3)
    np.testing.assert_equal(got, want)


def test_without_a_writable_cache_the_kernel_is_compiled_in_the_process_without_a_warning(tmp_path):
    """numba's cache beside the source cannot be written (here: __pycache__
    is a file), nor its user-wide or given folders: the kernel is compiled
    without the cache, and no warning reaches the caller (-W error)."""
    shutil.copy(Path(cap_kernel.__file__), tmp_path / "cap_kernel.py")
    (tmp_path / "__pycache__").write_text("")
    env = dict(os.environ, NUMBA_CACHE_DIR="/dev/null/numba", XDG_CACHE_HOME="/dev/null/cache", HOME="/dev/null")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import numpy as np, cap_kernel\n"
            "k = cap_kernel.kernel().evaluate\n"
            "st = np.zeros((2, 8, 8, 3)); x = np.full(4, 0.035); ex = np.zeros((2, 4))\n"
            "r, W, e = (np.empty((2, 4)) for _ in range(3))\n"
            "ok, cost = k(np.array([0, 0, .02, .01, 0, 0, 0, 1., 0, 0, 0]), 3.0, 1, 1, st, x, x, x * 0, x * 0, ex, ex,"
            " 0., 0., .01, 0., 50., 0., r, W, e, np.empty((4, 7)), np.empty((11, 11)), np.empty(11))\n"
            "assert ok and cost == 0.0\n"
            "print(type(k._cache).__name__)\n")
    out = subprocess.run([sys.executable, "-W", "error", "-c", code, str(tmp_path)], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "NullCache"
    assert out.stderr == ""


def test_the_kernel_lets_other_threads_run_while_it_works():
    """The kernel releases the GIL: while a thread is inside it, the main
    thread's Python loop goes on (it stops only for the scheduler's slices,
    not for a whole call), which is what lets the deposits fitted in
    threads run side by side."""
    import threading
    import time

    k = cap_kernel.kernel().evaluate
    rng = np.random.default_rng(0)
    nv, N = 2, 150_000
    st = rng.normal(100, 20, (nv, 61, 61, 3))
    Xs, Ys = rng.uniform(0.15, 0.45, (2, N))
    ex, ey = np.stack([Xs + 5, Xs - 5]), np.stack([Ys - 1, Ys + 1])
    bufs = [np.empty((nv, N)), np.empty((nv, N)), np.empty((nv, N)), np.empty((N, 7)), np.empty((11, 11)),
            np.empty(11)]
    args = (np.array([0, 0, 0.1, 0.05, 0, 0, 0, 1.0, 0, 0, 0]), 5.0, 1, cap_kernel.MODE_FUSED, st, Xs, Ys,
            Xs - 0.3, Ys - 0.3, ex, ey, 0.0, 0.0, 0.01, 0.0, 60.0, 0.0, *bufs)
    assert k(*args)[0]
    durations = []

    def work():
        for _ in range(4):
            t = time.perf_counter()
            k(*args)
            durations.append(time.perf_counter() - t)

    th = threading.Thread(target=work)
    th.start()
    last, pause, loops = time.perf_counter(), 0.0, 0
    while th.is_alive():
        now = time.perf_counter()
        pause, last, loops = max(pause, now - last), now, loops + 1
    th.join()
    assert loops > 100
    assert pause < 0.5 * min(durations), (pause, durations)
