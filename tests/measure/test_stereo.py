"""Normal-case multi-view stereo against the board simulator's true height
map (small board, true cameras) and the closed-form triangulation against
the DLT triangulation of the measure layer."""

import numpy as np
import pytest

from microcal.errors import DegenerateGeometryError, InputError
from microcal.measure import stereo
from microcal.simulate.scenes import perspective_camera


def test_parallax_relation_is_the_ray_intersection():
    # a point at height Z seen from two stage positions: the closed form
    # (ortho displacement (x - C) k, k = (Z - z_ref) / (C_z - Z)) equals the
    # DLT triangulation of its two projections
    from microcal.measure.triangulate import triangulate

    c1 = perspective_camera("10mm-5.9", stage_xy_mm=(0.0, 0.0))
    c2 = perspective_camera("10mm-5.9", stage_xy_mm=(6.2, 0.0))
    X = np.array([[3.1, 1.7, 0.112], [2.0, -4.0, -0.03]])
    xy = [c.pixel_to_normalised(c.undistort_points(c.project(X))) for c in (c1, c2)]
    Xt, _ = triangulate(np.stack([c1.R, c2.R]), np.stack([c1.C, c2.C]), np.r_[0, 1, 0, 1],
                        np.r_[0, 0, 1, 1], np.concatenate([xy[0][:1], xy[1][:1], xy[0][1:], xy[1][1:]]), 2)
    np.testing.assert_allclose(Xt, X, atol=1e-9)
    # where each camera's ray meets z_ref, the two points differ by (C2 - C1) k
    z_ref, cz = 0.05, c1.C[2]
    hits = []
    for c in (c1, c2):
        o, d = c.backproject(c.project(X))
        hits.append(o + d * ((z_ref - o[:, 2]) / d[:, 2])[:, None])
    k = (X[:, 2] - z_ref) / (cz - X[:, 2])
    np.testing.assert_allclose(hits[0][:, :2] - hits[1][:, :2], np.outer(k, c2.C[:2] - c1.C[:2]), atol=1e-10)
    np.testing.assert_allclose(stereo.height_to_z(k, z_ref, cz), X[:, 2], atol=1e-12)


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import read_image, read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("board")
    # the point-sampled render these figures were measured on (on the default
    # 3 x 3 supersampled render of the same board: 20.8 um against 23.0 um
    # for SGBM alone, board plane -1.1 um)
    simulate_board(d, grid=(2, 1), image_size=(768, 768), step_mm=4.65, seed=1,
                   volumes_nl=(5.0, 20.0, 50.0), supersample=1)
    tr = read_json(d / "truth.json")
    cams = [PinholeCamera.from_dict(im["camera"]) for im in tr["images"]]
    imgs = [read_image(d / im["path"]) for im in tr["images"]]
    return d, tr, cams, imgs


def _truth_on(hm, d, tr):
    import tifffile
    from scipy.ndimage import map_coordinates

    th = tifffile.imread(d / "truth_height_um.tiff")
    g = tr["height_map"]
    X, Y = hm.grid.xy()
    return map_coordinates(th, [(Y - g["origin_mm"][1]) / g["cell_mm"], (X - g["origin_mm"][0]) / g["cell_mm"]],
                           order=1)


def test_reconstruction_beats_sgbm_on_the_paste(board):
    d, tr, cams, imgs = board
    r = tr["board"]["region_mm"]
    bbox = (r[0] - 0.5, r[1] - 0.5, r[2] + 0.5, r[3] + 0.5)
    ours = stereo.reconstruct(imgs, cams, bbox_mm=bbox)
    peer = stereo.reconstruct(imgs, cams, bbox_mm=bbox, refine=False)
    t = _truth_on(ours, d, tr)
    paste = t > 20
    e_ours = (ours.height_um - t)[paste]
    e_peer = (peer.height_um - t)[paste]
    rms = lambda e: float(np.sqrt(np.nanmean(e * e)))  # noqa: E731
    # the board plane is found to within a micrometre (the board is at Z = 0;
    # the half-resolution pass measured -0.28 um, within a micrometre of the
    # views' own plane, which the map keeps: 0)
    assert abs(ours.z_board_mm) < 0.001
    # per cell on the paste of this small two-image board; measured 8.9 um
    # (ours) against 21.4 um (SGBM alone); 18.8 um before the board-plane
    # test moved the cells below the plane onto it too
    assert rms(e_ours) < 12.0
    assert rms(e_ours) < 0.6 * rms(e_peer)
    assert ours.confidence[paste].mean() > 0.5


def test_image_size_must_match_the_camera(board):
    _, _, cams, imgs = board
    with pytest.raises(InputError, match="768 x 768 px but the camera is calibrated for 1024 x 768"):
        stereo.reconstruct(imgs, [c._replace(image_size=(1024, 768)) for c in cams])


def test_images_that_are_not_grey_levels_are_refused(board):
    # a NaN image once came out as "no two images overlap" (the NaN cells
    # read as unseen), a colour one as numpy's broadcasting error
    _, _, cams, imgs = board
    bad = imgs[1].astype(np.float32)
    bad[10, 20:23] = np.nan
    with pytest.raises(InputError, match=r"image 1: 3 grey levels are NaN or infinite"):
        stereo.reconstruct([imgs[0], bad], cams)
    rgb = np.dstack([imgs[0]] * 3)
    with pytest.raises(InputError, match=r"image 0: expected a 2-D array of grey levels, got shape \(768, 768, 3\)"):
        stereo.reconstruct([rgb, imgs[1]], cams)


def test_no_overlap_is_an_error(board):
    _, _, cams, imgs = board
    far = cams[1].moved(40.0, 0.0)
    with pytest.raises(DegenerateGeometryError, match="overlap"):
        stereo.reconstruct(imgs, [cams[0], far], bbox_mm=(-20, -5, 60, 5))


def test_a_view_that_misses_the_area_changes_nothing(board):
    # a third image whose footprint lies off the area inspected: its view
    # is empty (a one-cell box, nothing seen), it forms no pair, and the map
    # is the two images' own, to the bit
    d, tr, cams, imgs = board
    r = tr["board"]["region_mm"]
    bbox = (r[0] - 0.2, r[1] - 0.2, r[2] + 0.2, r[3] + 0.2)
    far = cams[0].moved(40.0, 0.0)
    v = stereo.view_ortho(imgs[0], far, stereo.grid_for(cams, 0.0, 0.01, bbox), 0.0)
    assert v.image.shape == (1, 1) and not v.mask.any()
    a = stereo.reconstruct(imgs, cams, bbox_mm=bbox)
    b = stereo.reconstruct(imgs + [imgs[0]], cams + [far], bbox_mm=bbox)
    assert a.grid == b.grid
    np.testing.assert_array_equal(a.z_mm, b.z_mm)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    np.testing.assert_array_equal(a.n_views, b.n_views)


def _registration_case(d, grid, step_mm, area="common"):
    """A board whose stage positions are off by 3 um (sd) from the
    manifest's: its images, the cameras where the manifest's positions put
    them, the programmed discs, and the shifts the registration should find
    at the board's true plane (Z = 0): the truth's errors relative to their
    mean, sign reversed, less the part a board plane off z_ref would make
    (shifts in proportion to the camera centres, which the registration
    leaves to the planes)."""
    from microcal.camera.pinhole import PinholeCamera
    from microcal.io import read_image, read_json
    from microcal.simulate.board import simulate_board

    simulate_board(d, grid=grid, image_size=(768, 768), step_mm=step_mm, seed=4, stage_repeat_um=3.0,
                   volumes_nl=(5.0, 20.0), area=area)
    tr = read_json(d / "truth.json")
    imgs = [read_image(d / im["path"]) for im in tr["images"]]
    c0 = PinholeCamera.from_dict(tr["images"][0]["camera"])
    s = np.array([im["stage_xy_mm"] for im in tr["images"]])
    st = np.array([im["stage_xy_true_mm"] for im in tr["images"]])
    cams = [c0.with_pose(c0.R, np.r_[np.asarray(c0.C[:2]) - st[0] + p, c0.C[2]]) for p in s]
    discs = [(t["centroid_mm"][0], t["centroid_mm"][1], 0.55e-3 * max(t["diameter_um"], 330.0) + 0.005)
             for t in tr["deposits"]]
    err = st - s                                   # true minus believed stage position (mm)
    want = -(err - err.mean(axis=0))
    dc = s - s.mean(axis=0)
    want = want - np.sum(dc * want) / np.sum(dc * dc) * dc
    return imgs, cams, discs, err, want


def test_registration_recovers_the_stage_errors(tmp_path):
    # a 2 x 2 board, every view seeing the middle
    imgs, cams, discs, err, want = _registration_case(tmp_path, (2, 2), 2.3)
    grid = stereo.grid_for(cams, 0.0, 0.01)
    fixed, shifts = stereo.register_views(imgs, cams, grid, 0.0, discs)[:2]
    assert np.abs(err).max() > 2e-3                # the errors are there to find
    # measured: within 0.19 um of the truth's 1.1-6.2 um (a small board: 16 pads)
    np.testing.assert_allclose(shifts, want, atol=4e-4)
    # the corrected centres move by the stage errors so found
    for c, e, cam in zip(fixed, -want, cams):
        np.testing.assert_allclose(np.asarray(c.C[:2]) - np.asarray(cam.C[:2]), e, atol=4e-4)


def test_registration_needs_no_area_that_every_view_sees(tmp_path):
    # a 3 x 3 board whose views share no area to speak of (16 cells): the
    # pairs of views that overlap tie every view into one frame
    imgs, cams, discs, err, want = _registration_case(tmp_path, (3, 3), 4.6, area="union")
    grid = stereo.grid_for(cams, 0.0, 0.01)
    full = [stereo.ortho_image(im, cam, grid, 0.0) for im, cam in zip(imgs, cams)]
    masks = [m for _, m in full]
    assert np.logical_and.reduce(masks).sum() < 2000      # what registering on the common area needed
    # each view is resampled over its footprint's box only: the cells and
    # mask of the whole grid's resampling there (the camera map's nodes
    # start at the box: inside the image the grey levels agree to 0.01 DN,
    # 0.003 measured)
    views = stereo._orthos(imgs, cams, grid, 0.0)
    for (o, m), v in zip(full, views):
        assert v.box == stereo._box(m)
        assert v.image.size < 0.6 * o.size
        assert np.array_equal(v.mask, m[v.box]) and not m.sum() - v.mask.sum()
        np.testing.assert_allclose(v.image[v.mask], o[v.box][v.mask], rtol=0, atol=0.01)
    shifts = stereo.register_views(imgs, cams, grid, 0.0, discs).shifts_mm
    assert np.abs(want).max() > 3e-3
    # measured: within 0.22 um of the truth's up to 6.4 um
    np.testing.assert_allclose(shifts, want, atol=4e-4)
    # views that no pair ties to the rest: not corrected (NaN), not guessed
    far = cams[:2] + [cams[2].moved(60.0, 0.0)]
    sh = stereo.register_views(imgs[:3], far, stereo.grid_for(far, 0.0, 0.01), 0.0, discs).shifts_mm
    assert np.all(np.isnan(sh))


def test_project_map_is_the_camera_model_to_a_thousandth_of_a_pixel():
    # the factored upsampling (prefilter on the nodes, four-tap evaluation)
    # is scipy's map_coordinates(order=3, mode="nearest") of the node map,
    # nodes beyond the grid included; and the camera model itself at every
    # cell, to its edges (with the nodes ending at the grid's edge the
    # spline rang there: 0.5 px off within 5 cells of it)
    from scipy.ndimage import map_coordinates

    cam = perspective_camera("10mm-5.9", stage_xy_mm=(0.4, -0.3))
    grid = stereo.BoardGrid((-1.3, -0.9), 0.01, (203, 157))
    u, v = stereo._project_map(cam, grid, 0.2, step=8)
    L = stereo.MAP_LEAD_NODES
    rs, cs = np.arange(-8 * L, 203 + 8 + 8 * L, 8), np.arange(-8 * L, 157 + 8 + 8 * L, 8)
    XX, YY = np.meshgrid(-1.3 + cs * 0.01, -0.9 + rs * 0.01)
    uv = cam.project(np.stack([XX.ravel(), YY.ravel(), np.full(XX.size, 0.2)], 1)).reshape(len(rs), len(cs), 2)
    ii, jj = np.mgrid[0:203, 0:157] / 8.0 + L
    X, Y = grid.xy()
    exact = cam.project(np.stack([X.ravel(), Y.ravel(), np.full(X.size, 0.2)], 1)).reshape(*grid.shape, 2)
    for got, c in ((u, 0), (v, 1)):
        want = map_coordinates(uv[..., c], [ii, jj], order=3, mode="nearest")
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-3)
        np.testing.assert_allclose(got, exact[..., c], rtol=0, atol=1e-3)


def test_nanmedian_of_the_starts():
    rng = np.random.default_rng(2)
    for n in (2, 3, 4, 5):
        a = [np.where(rng.random((40, 30)) < 0.4, np.nan, rng.normal(0.45, 0.01, (40, 30))) for _ in range(n)]
        with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
            want = np.nanmedian(np.stack(a), axis=0)
        np.testing.assert_array_equal(stereo._nanmedian0(a), want)


def test_pairs_starts_fused_tile_by_tile_are_the_median_of_the_full_maps():
    # each pair's start over its own box (NaN outside), fused in tiles of 64
    # cells: numpy's nanmedian of the pairs' full-grid maps, cell by cell
    rng = np.random.default_rng(5)
    shape = (300, 230)
    parts, full = [], []
    for _ in range(9):
        r0, c0 = rng.integers(0, 200), rng.integers(0, 150)
        box = (slice(r0, min(shape[0], r0 + rng.integers(20, 160))), slice(c0, min(shape[1], c0 + rng.integers(20, 160))))
        z = rng.normal(0.45, 0.01, (box[0].stop - box[0].start, box[1].stop - box[1].start))
        z[rng.random(z.shape) < 0.3] = np.nan
        parts.append((box, z))
        f = np.full(shape, np.nan)
        f[box] = z
        full.append(f)
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        want = np.nanmedian(np.stack(full), axis=0)
    np.testing.assert_array_equal(stereo._fuse_starts(parts + [None], shape, tile=64), want)


def test_refinement_is_the_same_threaded_or_not(board, monkeypatch):
    # the views' work in threads changes nothing (each view's arithmetic is its own)
    d, tr, cams, imgs = board
    r = tr["board"]["region_mm"]
    bbox = (r[0] - 0.2, r[1] - 0.2, r[2] + 0.2, r[3] + 0.2)
    a = stereo.reconstruct(imgs, cams, bbox_mm=bbox)
    monkeypatch.setattr(stereo, "worker_threads", lambda: 1)
    b = stereo.reconstruct(imgs, cams, bbox_mm=bbox)
    np.testing.assert_array_equal(a.z_mm, b.z_mm)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    np.testing.assert_array_equal(a.n_views, b.n_views)
    # and the texture map handed in is the one computed inside
    grid = a.grid
    views = stereo._orthos(imgs, cams, grid, a.z_board_mm)
    z0 = np.full(grid.shape, a.z_board_mm, np.float32)
    tex = stereo.texture_map(views, grid.shape)
    p = stereo.refine_heights(views, cams, grid, a.z_board_mm, z0, texture=tex)
    q = stereo.refine_heights(views, cams, grid, a.z_board_mm, z0)
    for x, y in zip(p, q):
        np.testing.assert_array_equal(x, y)


def test_texture_is_the_mean_over_the_views_that_see_the_cell():
    # two views, the second seeing the left half only: on the right half the
    # texture is the first view's own local standard deviation, not half of it
    import cv2

    rng = np.random.default_rng(3)
    grid = stereo.BoardGrid((0.0, 0.0), 0.01, (120, 160))
    o = [rng.normal(100.0, 20.0, grid.shape).astype(np.float32) for _ in range(2)]
    m = [np.ones(grid.shape, bool), np.zeros(grid.shape, bool)]
    m[1][:, :80] = True
    whole = (slice(0, 120), slice(0, 160))
    t = stereo.texture_map([stereo.View(a, k, whole) for a, k in zip(o, m)], grid.shape)

    def sd(a):
        mu = cv2.GaussianBlur(a, (0, 0), 1.0)
        return np.sqrt(np.maximum(cv2.GaussianBlur(a * a, (0, 0), 1.0) - mu * mu, 0.0))

    np.testing.assert_allclose(t[:, 100:], sd(o[0])[:, 100:], rtol=1e-5)
    np.testing.assert_allclose(t[:, :60], 0.5 * (sd(o[0]) + sd(o[1]))[:, :60], rtol=1e-5)
    # and no view: 0
    none = np.zeros(grid.shape, bool)
    assert np.all(stereo.texture_map([stereo.View(a, none, whole) for a in o], grid.shape) == 0)


def test_half_resolution_grid_sits_on_the_blocks_centres():
    # each cell of the 2 x 2-cell grid the half-resolution pass resamples
    # onto is the centre of its block of full cells (the mean of their world
    # x and y), and its surface back on the full grid keeps a plane a plane
    grid = stereo.BoardGrid((-1.234, 0.567), 0.01, (41, 37))
    X, Y = grid.xy()
    hg = stereo._coarse_grid(grid, 2)
    hX, hY = hg.xy()
    assert hg.shape == (20, 18)
    for full, half in ((X, hX), (Y, hY)):
        blocks = full[:40, :36].reshape(20, 2, 18, 2).mean(axis=(1, 3))
        np.testing.assert_allclose(half, blocks, atol=1e-9)
    zh = 0.1 + 0.02 * hX + 0.01 * hY
    up = stereo._full_from_half(zh.astype(np.float32), 0.0, grid.shape)
    inner = (slice(1, -2), slice(1, -2))
    np.testing.assert_allclose(up[inner], (0.1 + 0.02 * X + 0.01 * Y)[inner], atol=1e-6)


def test_the_board_residual_on_the_views_own_plane_needs_no_resampling(board):
    # at Z = z_ref the warp is the identity: the views as they are give the
    # resampled views' residual (to the cubic kernel's rounding)
    d, tr, cams, imgs = board
    grid = stereo.grid_for(cams, 0.0, 0.01)
    views = stereo._orthos(imgs, cams, grid, 0.0)
    fast = stereo._residual(views, cams, grid, 0.0, np.float32(0.0), 1.0)
    slow = stereo._residual(views, cams, grid, 0.0, np.zeros(grid.shape, np.float32), 1.0)
    assert fast.shape == slow.shape == grid.shape and float(np.max(slow)) > 10.0
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-3 * float(np.max(slow)))


def test_registration_on_views_already_resampled_is_the_same(tmp_path):
    imgs, cams, discs, err, want = _registration_case(tmp_path, (2, 2), 2.3)
    grid = stereo.grid_for(cams, 0.0, 0.01)
    a = stereo.register_views(imgs, cams, grid, 0.0, discs)[1]
    b = stereo.register_views(imgs, cams, grid, 0.0, discs, views=stereo._orthos(imgs, cams, grid, 0.0))[1]
    assert np.array_equal(a, b) and np.all(np.isfinite(a))
