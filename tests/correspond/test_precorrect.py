"""Geometry-based pre-correction (H Eq. 15) against the simulator camera's distortion-free projection."""

from __future__ import annotations

import numpy as np
import pytest

from microcal.camera.distortion import Distortion
from microcal.correspond import (
    angle_errors_deg,
    apply_radial,
    grow_lattice,
    lattice_lines,
    lattice_right_angle_triples,
    precorrect,
    precorrect_lines,
    right_angle_triples_knn,
)
from microcal.errors import DegenerateGeometryError, InputError
from microcal.pipeline.correspond import precorrect_markers
from microcal.simulate.scenes import perspective_camera
from microcal.targets import circle_grid, glass_field, stepped_field

STEPS_5MM = [((2, 2), (2, -2)), ((2, -2), (-2, -2)), ((-2, -2), (-2, 2)), ((-2, 2), (2, 2))]


def _views(target, preset, seed=0, noise_px=0.1, stage=(0.0, 0.0)):
    """Observed (distorted, noisy) and ideal (distortion-free) projections of the visible markers."""
    rng = np.random.default_rng(seed)
    cam = perspective_camera(preset, stage_xy_mm=stage)
    ideal_cam = perspective_camera(preset, stage_xy_mm=stage, distortion=Distortion())
    uv = cam.project(target.xyz)
    w, h = cam.image_size
    vis = np.all((uv > 5) & (uv < np.array([w, h]) - 6), axis=1) & (target.kind == "dot")
    obs = uv[vis] + rng.normal(0, noise_px, (int(vis.sum()), 2))
    return obs, ideal_cam.project(target.xyz[vis]), (w, h)


def _similarity_residual(a, b):
    """RMS residual (px) of the best similarity a -> b (scale, rotation, shift)."""
    ac, bc = a - a.mean(0), b - b.mean(0)
    za, zb = ac[:, 0] + 1j * ac[:, 1], bc[:, 0] + 1j * bc[:, 1]
    s = np.vdot(za, zb) / np.vdot(za, za)
    return float(np.sqrt(np.mean(np.abs(s * za - zb) ** 2)))


def test_angle_precorrection_10mm_below_0p2_deg():
    """H Fig. 6: 10 mm lens; target < 0.2 deg mean angle error after the pre-correction."""
    T = stepped_field()
    obs, ideal, size = _views(T, "10mm-5.9", seed=11)
    lat = grow_lattice(obs)
    tri = lattice_right_angle_triples(lat.pq, lat.mask, STEPS_5MM)
    pc = precorrect(obs, size, n_k=4, neighbours=tri)
    before, after = pc.angle_error_deg[0], pc.angle_error_deg[-1]
    print(f"10mm-5.9: angle error {before:.3f} -> {after:.3f} deg in {pc.iterations} iterations")
    assert after < 0.2
    assert after < 0.2 * before
    assert np.all(np.diff(pc.angle_error_deg) <= 1e-12)  # best-so-far per iteration
    assert pc.iterations <= 12 + 4  # H: converged within 12 iterations (+ LM's own trial steps)
    # independent check: corrected positions are (up to a similarity) the distortion-free projection
    r_raw = _similarity_residual(obs, ideal)
    r_cor = _similarity_residual(pc.uv_corrected, ideal)
    print(f"similarity residual to the ideal projection: {r_raw:.2f} px raw, {r_cor:.2f} px corrected")
    assert r_cor < 0.1 * r_raw
    assert "starting point" in pc.note


@pytest.mark.parametrize("preset", ["16mm-10.1", "25mm-16.2"])
def test_angle_precorrection_other_lenses(preset):
    T = stepped_field()
    obs, ideal, size = _views(T, preset, seed=2)
    pc = precorrect_markers({"uv": obs, "kind": np.full(len(obs), "dot")}, T, size)
    assert pc.angle_error_deg[-1] < 0.2
    assert _similarity_residual(pc.uv_corrected, ideal) <= _similarity_residual(obs, ideal) + 0.05


def test_knn_pairs_on_planar_glass_field():
    G = glass_field()
    obs, ideal, size = _views(G, "10mm-5.9", seed=4, stage=(2.0, -2.0))
    pc = precorrect(obs, size)  # H Eq. 13 neighbour selection
    assert pc.angle_error_deg[-1] < pc.angle_error_deg[0]
    assert _similarity_residual(pc.uv_corrected, ideal) < 0.5 * _similarity_residual(obs, ideal)


def test_straightness_variant_on_regular_grid():
    g = circle_grid(20, 20, diameter=0.5, spacing=1.0)
    xyz = g.xyz - g.xyz.mean(0)
    cam = perspective_camera("10mm-5.9")
    ideal_cam = perspective_camera("10mm-5.9", distortion=Distortion())
    obs = cam.project(xyz) + np.random.default_rng(0).normal(0, 0.05, (len(xyz), 2))
    lat = grow_lattice(obs)
    lines = lattice_lines(lat.pq, lat.mask, (1, 0)) + lattice_lines(lat.pq, lat.mask, (0, 1))
    pc = precorrect_lines(obs, lines, cam.image_size, n_k=3)
    assert pc.criterion == "straightness"
    assert pc.straightness_px[1] < 0.1 * pc.straightness_px[0]
    assert _similarity_residual(pc.uv_corrected, ideal_cam.project(xyz)) < 0.1 * _similarity_residual(obs, ideal_cam.project(xyz))


def test_as_distortion_is_a_starting_point_for_the_camera_model():
    """Converted to normalised 'undistort' coefficients, the pre-correction maps observed
    normalised points near the ideal ones (up to the scale a radial model cannot see)."""
    T = stepped_field()
    obs, ideal, size = _views(T, "10mm-5.9", seed=1, noise_px=0.0)
    lat = grow_lattice(obs)
    pc = precorrect(obs, size, neighbours=lattice_right_angle_triples(lat.pq, lat.mask, STEPS_5MM))
    cam = perspective_camera("10mm-5.9")
    d = pc.as_distortion(cam.fx)
    xn = (obs - pc.centre_px) / cam.fx
    assert d.convention == "undistort"
    und = d.undistort(xn)
    ideal_n = (ideal - np.array([cam.cx, cam.cy])) / cam.fx
    # up to a similarity (the centre is only the image centre, the scale is free)
    err = _similarity_residual(und, ideal_n)
    raw = _similarity_residual(xn, ideal_n)
    assert err < 0.1 * raw


def test_angle_errors_of_exact_square_lattice_are_zero():
    p, q = np.meshgrid(np.arange(5.0), np.arange(5.0))
    uv = np.column_stack([p.ravel(), q.ravel()]) * 20 + 100
    tri = right_angle_triples_knn(uv)
    assert len(tri) > 0
    np.testing.assert_allclose(angle_errors_deg(uv, tri), 0.0, atol=1e-9)
    np.testing.assert_allclose(apply_radial(uv, (0.1,), (0, 0), 1e9), uv, atol=1e-9)


def test_bad_input():
    with pytest.raises(InputError, match="n_k"):
        precorrect(np.zeros((10, 2)), (100, 100), n_k=5)
    with pytest.raises(InputError, match="uv"):
        precorrect(np.zeros((10, 3)), (100, 100))
    with pytest.raises(DegenerateGeometryError):
        precorrect(np.array([[0.0, 0.0], [1, 0], [0, 1], [5, 5], [9, 1]]), (100, 100))
