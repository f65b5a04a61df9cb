"""Assignment of projected marker lists (no rendering): ids against the simulator camera's truth."""

from __future__ import annotations

import numpy as np
import pytest

from microcal.correspond import assign, grow_lattice
from microcal.errors import CorrespondenceError
from microcal.pipeline.correspond import correspond_markers
from microcal.simulate.optics import get_preset
from microcal.simulate.scenes import perspective_camera
from microcal.targets import circle_grid, glass_field, stepped_field


def marker_list(target, preset, *, seed=0, stage=(0.0, 0.0), noise_px=0.15, drop=0.0, n_artefacts=0,
                image_size=None, xyz=None, edge_px=6, distortion=None):
    """Project a target through the bench camera; return (MarkerSet-like dict, true ids, true uv)."""
    rng = np.random.default_rng(seed)
    cam = perspective_camera(preset, stage_xy_mm=stage, image_size=image_size, distortion=distortion)
    xyz = target.xyz if xyz is None else xyz
    uv = cam.project(xyz)
    w, h = cam.image_size
    inside = np.all((uv > edge_px) & (uv < np.array([w, h]) - 1 - edge_px), axis=1)
    keep = inside & ((rng.random(len(uv)) >= drop) | (target.kind != "dot"))
    uv = uv[keep] + rng.normal(0.0, noise_px, (int(keep.sum()), 2))
    ids = target.ids[keep].copy()
    kind = target.kind[keep].astype("<U8")
    px_per_mm = 1.0 / get_preset(preset).mm_per_px
    area = np.pi * (target.diameter[keep] * px_per_mm / 2) ** 2
    if n_artefacts:
        a = rng.uniform(20, [w - 20, h - 20], (n_artefacts, 2))
        uv = np.vstack([uv, a])
        ids = np.concatenate([ids, -np.ones(n_artefacts, np.int64)])
        kind = np.concatenate([kind, np.full(n_artefacts, "dot", "<U8")])
        area = np.concatenate([area, np.full(n_artefacts, np.median(area))])
    n = len(uv)
    ms = dict(path=f"{preset}-seed{seed}", uv=uv, kind=kind, area_px=area, axes_px=np.full((n, 2), 8.0),
              angle_deg=np.zeros(n), image_size=(w, h))
    return ms, ids


def assigned_truth(ms, ids, corr):
    """True id of every assigned marker (found by its exact observed position)."""
    out = []
    for u in corr.uv:
        k = np.nonzero(np.all(ms["uv"] == u, axis=1))[0]
        assert k.size == 1
        out.append(ids[k[0]])
    return np.array(out)


@pytest.mark.parametrize("preset", ["10mm-5.9", "16mm-10.1", "25mm-16.2", "10mm-3.4"])
@pytest.mark.parametrize("stage", [(0.0, 0.0), (4.0, -5.5)])
def test_stepped_field_ids_right(preset, stage):
    T = stepped_field()
    ms, ids = marker_list(T, preset, seed=3, stage=stage)
    corr, pc = correspond_markers(ms, T)
    truth = assigned_truth(ms, ids, corr)
    assert np.array_equal(truth, corr.ids)
    assert len(corr) >= 0.95 * len(ids)
    # nominal coordinates are the target's for those ids
    np.testing.assert_allclose(corr.xyz, T.xyz[T.index_of(corr.ids)])


def test_stepped_field_z_from_line_index():
    """H Eq. 16 as the target states it: Z = 0 on the square's line, 0.5 on +-1, 1.0 on +-2."""
    T = stepped_field()
    ms, ids = marker_list(T, "16mm-10.1", seed=1)
    corr, _ = correspond_markers(ms, T)
    j = (corr.ids // 1000) - 1000
    want = np.where(j % 4 == 0, 0.0, np.where(j % 2 == 1, 0.5, 1.0))
    np.testing.assert_allclose(corr.xyz[:, 2], want)


def test_stepped_field_artefacts_and_dropouts_never_wrong():
    T = stepped_field()
    for seed in range(6):
        ms, ids = marker_list(T, "10mm-5.9", seed=seed, drop=0.08, n_artefacts=15)
        corr, _ = correspond_markers(ms, T)
        truth = assigned_truth(ms, ids, corr)
        assert np.array_equal(truth, corr.ids), f"seed {seed}"
        assert len(corr) >= 0.8 * np.sum(ids >= 0)


def test_stepped_field_without_square_raises():
    T = stepped_field()
    ms, ids = marker_list(T, "16mm-10.1", seed=0)
    keep = ms["kind"] != "square"
    ms = {k: (v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else v) for k, v in ms.items()}
    with pytest.raises(CorrespondenceError, match="16mm-10.1-seed0.*square"):
        assign(ms, T)


def test_stepped_field_edge_view_square_only():
    """Outer stage position: triangle and cross cut off, square visible -> assigned with the
    orientation borrowed from the other images (or an error naming the image without it)."""
    T = stepped_field()
    ms, ids = marker_list(T, "16mm-10.1", seed=2, stage=(0.0, -10.0))
    keep = ~np.isin(ms["kind"], ["triangle", "cross"])
    ms = {k: (v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else v) for k, v in ms.items()}
    ids = ids[keep]
    with pytest.raises(CorrespondenceError, match="16mm-10.1-seed2.*orientation"):
        assign(ms, T)
    corr, _ = correspond_markers(ms, T, up_direction=(0.0, -1.0))
    assert np.array_equal(assigned_truth(ms, ids, corr), corr.ids)


@pytest.mark.parametrize("shift_mm", [0.0, 0.6, 1.25, 2.5])
def test_broken_field_shifted_row(shift_mm):
    """A row of dots moved along X: either the right ids (of the markers as they were) or a
    clear error, never a marker given another marker's id."""
    T = stepped_field()
    xyz = T.xyz.copy()
    row = (T.lattice[:, 1] == 3) & (T.kind == "dot")
    xyz[row, 0] += shift_mm
    ms, ids = marker_list(T, "16mm-10.1", seed=4, xyz=xyz)
    try:
        corr, _ = correspond_markers(ms, T)
    except CorrespondenceError:
        return
    truth = assigned_truth(ms, ids, corr)
    if shift_mm in (0.0,):
        assert np.array_equal(truth, corr.ids)
    else:
        # a dot shifted by a whole pitch sits exactly on its neighbour's place: geometry
        # cannot tell them apart, but its residual in the line must not pass either, so
        # the shifted row must not be assigned wrongly except at most where it is
        # indistinguishable; here we demand strictly: no marker with a foreign id
        wrong = truth != corr.ids
        moved = np.isin(corr.ids, T.ids[row])
        if shift_mm == 2.5:
            # whole-pitch shift: every shifted dot lands on a real lattice place of its own
            # line; wrong ids there are undetectable by geometry alone -> must be flagged by
            # the line end (one dot beyond the field) or be the neighbour's id: we only
            # accept that wrong ids are confined to the shifted row
            assert not np.any(wrong & ~moved)
            pytest.xfail("a row shifted by exactly one pitch is geometrically indistinguishable from the true field")
        assert not np.any(wrong), f"{wrong.sum()} wrong ids"


def test_broken_field_missing_row():
    T = stepped_field()
    for line in (1, 3, -4):
        ms, ids = marker_list(T, "10mm-5.9", seed=5)
        j = (ids // 1000) - 1000
        keep = ~((j == line) & (ms["kind"] == "dot"))
        ms = {k: (v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else v) for k, v in ms.items()}
        ids = ids[keep]
        try:
            corr, _ = correspond_markers(ms, T)
        except CorrespondenceError:
            continue
        assert np.array_equal(assigned_truth(ms, ids, corr), corr.ids)
        assert len(corr) > 0.9 * len(ids)


@pytest.mark.parametrize("preset", ["10mm-5.9", "16mm-10.1", "25mm-16.2", "10mm-3.4"])
def test_glass_field_ids_right(preset):
    G = glass_field()
    ms, ids = marker_list(G, preset, seed=7, stage=(2.0, -2.0))
    corr, _ = correspond_markers(ms, G)
    assert np.array_equal(assigned_truth(ms, ids, corr), corr.ids)
    assert np.sum(np.isin(ids, corr.ids) & (G.classes[G.index_of(ids)] == 0)) == 81


def test_glass_field_corner_not_visible_raises():
    G = glass_field()
    ms, ids = marker_list(G, "25mm-16.2", seed=1, stage=(9.5, -2.0))
    with pytest.raises(CorrespondenceError, match="25mm-16.2-seed1.*corner"):
        assign(ms, G)


def test_glass_field_off_edge_but_corner_visible():
    G = glass_field()
    ms, ids = marker_list(G, "16mm-10.1", seed=2, stage=(-6.0, 4.0))
    corr, _ = correspond_markers(ms, G)
    assert np.array_equal(assigned_truth(ms, ids, corr), corr.ids)
    assert np.all(np.isin(G.ids[(G.classes == 0)], corr.ids))


@pytest.mark.parametrize("hexagonal", [False, True])
@pytest.mark.parametrize("tilt_deg", [0.0, 35.0, 55.0])
def test_circle_grid_strong_perspective(hexagonal, tilt_deg):
    """Planar grids seen under strong perspective: every dot gets its place; the labelling
    is checked against the truth up to the grid's own symmetry (a homography fit < 1 px)."""
    from microcal.correspond import homography_residual_px

    T = circle_grid(24, 28, diameter=1.0, spacing=1.2, hexagonal=True) if hexagonal else \
        circle_grid(8, 10, diameter=1.5, spacing=2.5)
    ctr = T.xyz.mean(axis=0)
    a = np.radians(tilt_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    th = np.radians(25.0)
    Rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    xyz = (T.xyz - ctr) @ (Rx @ Rz).T
    from microcal.camera.distortion import Distortion

    ms, ids = marker_list(T, "25mm-1.4", seed=1, xyz=xyz, noise_px=0.05, distortion=Distortion())
    corr = assign(ms, T)
    assert len(corr) == len(T.ids)
    truth = assigned_truth(ms, ids, corr)
    # the true labelling, or the one of the grid's 180-degree symmetry
    t_xy = T.xyz[T.index_of(truth), :2]
    c_xy = corr.xyz[:, :2]
    flip = T.xyz[:, :2].max(0) + T.xyz[:, :2].min(0) - t_xy
    assert np.allclose(c_xy, t_xy) or np.allclose(c_xy, flip)
    # distortion-free projection with 0.05 px noise: the homography fits far below 1 px
    assert homography_residual_px(corr.xyz[:, :2], corr.uv).max() < 0.3


def test_lattice_growth_under_distortion_is_one_to_one():
    T = stepped_field()
    ms, ids = marker_list(T, "10mm-5.9", seed=9)
    dots = ms["kind"] == "dot"
    lat = grow_lattice(ms["uv"][dots])
    pq = lat.pq[lat.mask]
    assert len({tuple(p) for p in pq}) == len(pq)
    assert lat.mask.sum() == dots.sum()
