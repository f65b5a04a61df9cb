"""Thin-lens presets, DOF against H Table 1, blur and PSFs, and the 10 mm
lens's neighbour-angle error (H Sec. 3.2) by an independent computation."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from microcal.errors import InputError
from microcal.simulate import optics

# H Table 1 (Heinemann et al. 2020, SN Appl. Sci. 2:322, Table 1), typed in
# here independently of optics.TABLE1: lens mm -> [(spacer mm, DOF um,
# image scale)].  Row labels repaired as the brief says (the "16 mm" label
# printed beside 10 mm / 5.9 mm belongs to the next row).
H_TABLE1 = {
    10: [(1.4, 235078, 30.303), (1.9, 58770, 15.1515), (2.4, 17485, 8.2645),
         (2.9, 8264, 5.6818), (3.4, 5289, 4.5455), (3.9, 3999, 3.9526),
         (4.4, 2351, 3.0303), (4.9, 1830, 2.6738), (5.4, 1465, 2.3923), (5.9, 749.6, 2.2)],
    16: [(2.4, 59369, 12.987), (2.9, 35915, 10.101), (3.4, 24042, 8.2645),
         (3.9, 17214, 6.993), (4.4, 10066, 5.3476), (4.9, 8058, 4.7847),
         (5.4, 5051, 3.7879), (5.9, 3991, 3.367), (6.9, 3027, 2.9326),
         (8.4, 2245, 2.5253), (10.1, 1263, 1.8939), (12.5, 1036, 1.7153)],
    25: [(1.4, 21157, 9.0909), (1.9, 14692, 7.5758), (6.1, 3385, 3.6364),
         (10.1, 1199, 2.1645), (16.2, 608, 1.5408), (22.3, 444, 1.3175)],
}


def test_every_table1_row_is_a_preset_with_its_magnification():
    n = 0
    for lens, rows in H_TABLE1.items():
        for spacer, _dof, scale in rows:
            p = optics.get_preset(f"{lens}mm-{spacer:g}")
            assert p.focal_mm == lens and p.spacer_mm == spacer
            assert p.magnification == pytest.approx(1.0 / scale, rel=1e-12)
            n += 1
    assert len(optics.PRESETS) == n == 28


def test_10mm_59_numbers_of_the_brief():
    p = optics.get_preset("10mm-5.9")
    assert p.magnification == pytest.approx(0.4545, abs=1e-4)
    assert p.pixel_pitch_um == 5.5 and p.image_size == (2048, 2048)
    assert p.field_of_view_mm[0] == pytest.approx(24.78, abs=0.01)
    # thin lens: 1/a + 1/b = 1/f, b/a = m; principal distance = b / pitch
    a, b = p.object_distance_mm, p.image_distance_mm
    assert 1 / a + 1 / b == pytest.approx(1 / p.focal_mm, rel=1e-12)
    assert b / a == pytest.approx(p.magnification, rel=1e-12)
    assert p.principal_distance_px == pytest.approx(b / 0.0055, rel=1e-12)
    assert optics.get_preset("10mm/5.9", pixel_pitch_um=3.45).principal_distance_px == \
        pytest.approx(b / 0.00345)


def test_dof_10mm_59_reproduces_table1_within_10_percent():
    dof_table = dict((s, d) for s, d, _ in H_TABLE1[10])[5.9]
    p = optics.get_preset("10mm-5.9")
    assert abs(p.dof_um / dof_table - 1) < 0.10, (p.dof_um, dof_table)


@pytest.mark.parametrize("lens", [10, 16, 25])
def test_dof_falls_as_magnification_rises_like_table1(lens):
    rows = sorted(H_TABLE1[lens], key=lambda r: 1 / r[2])  # by magnification
    table = [r[1] for r in rows]
    model = [optics.get_preset(f"{lens}mm-{r[0]:g}").dof_um for r in rows]
    assert all(np.diff(table) < 0), "the typed table itself falls"
    assert all(np.diff(model) < 0), model
    # same order of magnitude as the table on every row (model keeps (1 + m))
    ratio = np.array(model) / np.array(table)
    assert np.all((ratio > 0.9) & (ratio < 1.8)), ratio


def test_blur_equals_coc_at_half_the_dof_and_scales_linearly():
    p = optics.get_preset("16mm-10.1")
    d = p.blur_diameter_px(p.dof_um / 2000.0)
    assert d * p.pixel_pitch_um == pytest.approx(p.coc_um, rel=1e-12)
    assert p.blur_diameter_px(-0.3) == pytest.approx(p.blur_diameter_px(0.3))
    assert p.blur_diameter_px(0.6) == pytest.approx(2 * p.blur_diameter_px(0.3))
    assert p.blur_sigma_px(0.0) == pytest.approx(p.blur_floor_px)


@pytest.mark.parametrize("d", [3.0, 7.5, 12.0])
def test_pillbox_psf_is_a_unit_disc_with_the_right_second_moment(d):
    k = optics.pillbox_psf(d)
    assert k.sum() == pytest.approx(1.0)
    r = (k.shape[0] - 1) / 2
    y, x = np.mgrid[: k.shape[0], : k.shape[1]] - r
    var = (k * x * x).sum()
    # uniform disc of radius R: E[x^2] = R^2 / 4 (up to the pixel sampling)
    assert var == pytest.approx((d / 2) ** 2 / 4, rel=0.05)
    g = optics.gaussian_psf(d / 4)
    assert g.sum() == pytest.approx(1.0)
    rg = (g.shape[0] - 1) / 2
    yg, xg = np.mgrid[: g.shape[0], : g.shape[1]] - rg
    assert (g * xg * xg).sum() == pytest.approx((d / 4) ** 2, rel=0.01)


def test_bad_input_raises_inputerror():
    with pytest.raises(InputError, match="preset"):
        optics.get_preset("11mm-3")
    with pytest.raises(InputError, match="magnification"):
        optics.dof_um(0.0, 8)
    with pytest.raises(InputError, match="focal_mm"):
        optics.lens_distortion(12.5)


def test_10mm_lens_has_the_strongest_distortion():
    def corner_shift(f):
        p = optics.get_preset({10.0: "10mm-5.9", 16.0: "16mm-10.1", 25.0: "25mm-16.2"}[f])
        r = math.hypot(1024, 1024) / p.principal_distance_px
        xy = np.array([[r / math.sqrt(2), r / math.sqrt(2)]])
        return np.hypot(*(p.distortion().distort(xy) - xy)[0]) * p.principal_distance_px

    s10, s16, s25 = corner_shift(10.0), corner_shift(16.0), corner_shift(25.0)
    assert s10 > s16 > s25 > 0


def _mean_neighbour_angle_error_deg(uv):
    """For each dot with 4 nearest neighbours at about the same distance,
    the 4 angles between angularly consecutive neighbour vectors; mean
    |alpha - 90 deg| (H Eq. 9 on the nearest-neighbour pairs)."""
    tree = cKDTree(uv)
    d, idx = tree.query(uv, 5)
    errs = []
    for a in range(len(uv)):
        if d[a, 4] > 1.3 * d[a, 1]:
            continue  # a border dot without its 4 diagonal neighbours
        v = uv[idx[a, 1:]] - uv[a]
        ang = np.sort(np.arctan2(v[:, 1], v[:, 0]))
        gaps = np.degrees(np.diff(np.r_[ang, ang[0] + 2 * np.pi]))
        errs.extend(np.abs(gaps - 90.0))
    return float(np.mean(errs)), len(errs)


def test_10mm_neighbour_angle_error_before_correction_is_about_4_5_deg():
    """H Sec. 3.2: 4.5 deg before correction with the 10 mm lens.  Projected
    with the bench camera (scenes.perspective_camera) -- an independent
    computation of the angles on the projected dot centres."""
    from microcal.simulate.scenes import perspective_camera
    from microcal.targets import stepped_field

    f = stepped_field()
    X = f.xyz[f.kind == "dot"]
    cam = perspective_camera("10mm-5.9")
    uv = cam.project(X)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 2047) & (uv[:, 1] > 0) & (uv[:, 1] < 2047)
    err, n = _mean_neighbour_angle_error_deg(uv[inside])
    assert n > 400
    # measured 4.37 deg (4.14 without distortion: the perspective of the 0.5 mm steps)
    assert 3.8 < err < 5.2, err
    # the lens adds to it: a flat field shows the distortion alone
    Xf = X.copy()
    Xf[:, 2] = 0.5
    uvf = cam.project(Xf)
    ins = (uvf[:, 0] > 0) & (uvf[:, 0] < 2047) & (uvf[:, 1] > 0) & (uvf[:, 1] < 2047)
    flat, _ = _mean_neighbour_angle_error_deg(uvf[ins])
    nodist = cam.with_distortion(type(cam.distortion)())
    flat0, _ = _mean_neighbour_angle_error_deg(nodist.project(Xf)[ins])
    assert flat0 < 0.05 < flat
