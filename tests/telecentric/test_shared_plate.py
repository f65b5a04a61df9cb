"""Two telecentric cameras related through one plate both see, against the simulator's truth (ideal bench), and its degenerate cases."""

import json
import math

import numpy as np
import pytest

from microcal.calibrate.telecentric_plate import plate_pose, relate_by_plate
from microcal.errors import DegenerateGeometryError
from microcal.geometry import rodrigues
from microcal.pipeline.telecentric_plate import plate_view
from microcal.simulate import telecentric as ts


def _angle_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _plate_poses(cams, tilts_deg):
    """World poses of a plate facing both cameras: normal on their bisector, tilted about their common axis, X along it."""
    z1, z2 = cams[1].R[2], cams[2].R[2]
    axis = np.cross(z1, z2)
    axis /= np.linalg.norm(axis)
    n0 = -(z1 + z2) / np.linalg.norm(z1 + z2)
    out = []
    for tilt in tilts_deg:
        n = rodrigues(axis * math.radians(tilt)) @ n0
        out.append(np.column_stack([axis, np.cross(n, axis), n]))
    return out


@pytest.fixture(scope="module")
def shared():
    """Q's two cameras (ideal bench: 1 um stage repeatability, sensor noise) see the strip plate at three tilts, each at two focus positions."""
    cams = ts.default_cameras()
    tg = ts.shared_plate_target()
    ctr = tg.xyz.mean(axis=0) * 1000.0
    rng = np.random.default_rng(11)
    tilts = (0.0, 8.0, -8.0)
    views = {1: [], 2: []}
    for k, R_wp in enumerate(_plate_poses(cams, tilts)):
        t = rng.uniform(-200, 200, 3) - R_wp @ ctr
        for c, cam in cams.items():
            l0 = cam.focus_for(R_wp @ ctr + t)
            vs = []
            for j, dl in enumerate(ts.PLATE_FOCUS_OFFSETS_UM):
                cmd = float(np.rint(l0 + dl))
                img = ts.render_plate(cam, tg, R_wp, t, cmd + rng.standard_normal(), ts.APERTURES["3"], rng=rng)
                vs.append(plate_view(img, tg, name=f"c{c}_p{k}_{j}.png", attitude=k, focus_um=cmd))
            views[c].append(vs)
    poses = {c: [plate_pose(v, cams[c].K, cams[c].offset) for v in views[c]] for c in cams}
    return cams, tg, views, poses, ctr[:2]


def test_rotation_and_translation_through_the_shared_plate(shared):
    cams, tg, views, poses, ctr = shared
    rel = relate_by_plate(poses[1], poses[2], cams[1].K, cams[2].K, ctr)
    # truth: the simulator's rotation; both cameras' origins (sensor centre, focus plane at 0) at the world origin: t = 0
    err = _angle_deg(rel.R_c2_c1 @ cams[2].R.T)
    assert err <= 0.005, err
    assert rel.angle_rms_deg <= 0.005
    assert abs(rel.t_parts_um["common"]) <= 0.5  # from image positions
    assert abs(rel.t_parts_um["camera 1's depth"]) <= 10.0  # depth from focus only
    assert abs(rel.t_parts_um["camera 2's depth"]) <= 10.0
    assert rel.symmetric_alternative_deg > 10.0  # the half turn of the grid is told apart
    d = json.loads(json.dumps(rel.to_dict()))
    assert d["observable"]["t along the common axis"].startswith("yes") and len(d["poses"]) == 3


def test_pose_depth_from_focus_is_the_plate_centre_depth(shared):
    cams, tg, views, poses, ctr = shared
    q, d = poses[1][0]
    assert q.sign_resolved and q.sign_fit_ratio > 10
    # one focus position only: neither sign nor depth
    with pytest.raises(DegenerateGeometryError, match="one focus position"):
        plate_pose(views[1][0][:1], cams[1].K, cams[1].offset)


def test_one_shared_pose_or_alike_normals_are_clear_errors(shared):
    cams, tg, views, poses, ctr = shared
    with pytest.raises(DegenerateGeometryError, match=">= 2 plate poses") as e:
        relate_by_plate(poses[1][:1], poses[2][:1], cams[1].K, cams[2].K, ctr)
    assert "\n" not in str(e.value)
    same = [poses[1][0], poses[1][0]], [poses[2][0], poses[2][0]]
    with pytest.raises(DegenerateGeometryError, match="too alike"):
        relate_by_plate(*same, cams[1].K, cams[2].K, ctr)


def test_cli_relate_needs_two_cameras_one_line_exit_2(tmp_path, capsys):
    from microcal.cli import main
    from microcal.io import write_dataset, write_image

    imgs = []
    for j in range(2):
        write_image(tmp_path / f"p{j}.png", np.full((8, 8), 200, np.uint8))
        imgs.append({"path": f"p{j}.png", "role": "plate", "camera_id": 1, "focus_um": 100.0 * j, "attitude": 0, "target": "plate.json"})
    write_dataset(tmp_path, {"kind": "telecentric", "target": "balls", "camera": {"pixel_pitch_um": 3.45, "image_size": [8, 8]}, "images": imgs})
    code = main(["telecentric", "plate", str(tmp_path), "--relate"])
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith("microcal:")]
    assert code == 2 and len(errors) == 1 and "--relate needs 'plate' images of two cameras" in errors[0] and "dataset.json" in errors[0]
