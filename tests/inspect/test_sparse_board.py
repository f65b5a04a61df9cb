"""A board with too few deposits to pool a board plane over: a 2 x 1 pair of
512 x 512 crops seeing three deposits (5 and 20 nl), the true camera.

Before the fits' board slopes were bounded and held at the height map's
for a deposit without neighbours, deposit 3 (5 nl, 4.93 nl true) read
11.9 nl (240 %), flagged ``excess`` with no uncertainty: its own plane had
taken slopes of -0.20 / -0.13 and part of the cap with them."""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    from microcal.io import read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp("sparse") / "board"
    simulate_board(d, grid=(2, 1), image_size=(512, 512), step_mm=3.1, seed=3, volumes_nl=(5.0, 20.0),
                   defect_rate=0.0)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = c.pop("R"), c.pop("C")
    cam = dict(c, poses=[{"path": "true", "R": R, "C": C}], stage_xy_mm=[tr["images"][0]["stage_xy_mm"]])
    return d, cam, tr


def test_a_sparse_board_reads_within_its_uncertainty(sparse, monkeypatch):
    import microcal.measure.deposit_fit as df
    from microcal.pipeline.inspect import inspect_dataset

    d, cam, tr = sparse
    slopes = []
    fit = df.fit_deposit

    def spy(*a, **k):
        f = fit(*a, **k)
        if f.success:
            slopes.append(f.plane[1:])
        return f

    monkeypatch.setattr(df, "fit_deposit", spy)
    run = inspect_dataset(d, cam)
    truth = {t["id"]: t for t in tr["deposits"]}
    seen = [r for r in run["results"] if "not-seen" not in r.flags]
    assert len(seen) == 3 and all(truth[r.id]["defect"] == "none" for r in seen)
    for r in seen:
        assert r.method == "cap-fit" and not r.flags, (r.id, r.volume_pct, r.flags)
        u = r.volume_u_pct * r.volume_nominal_nl / 100.0       # nl
        assert np.isfinite(u) and u > 0
        # measured: -4.2 % (u 3.2 %), -8.5 % (u 5.3 %), +22.5 % (u 8.9 %) of the true volumes
        assert abs(r.volume_nl - truth[r.id]["volume_nl"]) < 3.0 * u, (r.id, r.volume_nl, u)
    assert not any("without an uncertainty" in w for w in run["warnings"])
    assert slopes and np.max(np.abs(slopes)) <= df.MAX_SLOPE + 1e-12


def test_a_slopes_held_fit_keeps_them_and_fits_the_offset(sparse):
    """``fit_deposit(slopes=...)``: the slopes come back as given, the offset
    moves off its start to the board (the simulator's board at Z = 0)."""
    from microcal.io import load_dataset, read_image
    from microcal.measure.deposit_fit import fit_deposit
    from microcal.pipeline.inspect import board_cameras
    from microcal.pipeline.perspective import load_camera

    d, cam, tr = sparse
    ds = load_dataset(d)
    recs = [r for r in ds.images if r.role == "inspection"]
    cams = board_cameras(load_camera(cam), recs, "test")
    ims = [read_image(r.path).astype(np.float64) for r in recs]
    t = tr["deposits"][0]              # the 20 nl deposit
    a = 0.5e-3 * t["diameter_um"]
    f = fit_deposit(ims, cams, np.array(t["centroid_mm"]) + tr["board"]["origin_stage_xy_mm"], a, 0.1, 0.008,
                    slopes=(0.001, -0.002), rounds=0)
    assert f.success
    assert f.plane[1:] == (0.001, -0.002)
    assert abs(f.plane[0]) < 0.004 < abs(f.plane[0] - 0.008)
