"""A board out of the camera's focus: warned about from 1.3 x the best blur
of the camera's dot-rim table, refused from 2 x (one line, exit 2, nothing
written).  Boards raised by the simulator (``z_mm``: the camera and its
focus stay), a blur table like the bench camera's around the simulator's
focus plane (0.55 px there, 1.14 px 0.5 mm either side)."""

import json

import numpy as np
import pytest
from _cli import run_cli as run


def _board(tmp_path_factory, z_mm: float):
    from microcal.io import read_json
    from microcal.simulate.board import simulate_board

    d = tmp_path_factory.mktemp(f"focus{z_mm:g}") / "board"
    simulate_board(d, grid=(2, 1), image_size=(512, 512), step_mm=3.1, seed=3, volumes_nl=(5.0, 20.0),
                   defect_rate=0.0, supersample=1, z_mm=z_mm)
    tr = read_json(d / "truth.json")
    c = dict(tr["images"][0]["camera"])
    R, C = np.array(c.pop("R"), float), np.array(c.pop("C"), float)
    focus = float((R @ (np.r_[C[:2], tr["board"]["focus_z_mm"]] - C))[2])
    blur = {"method": "dot-rim edge spread", "depth_mm": [focus - 0.5, focus, focus + 0.5],
            "sigma_px": [1.14, 0.546, 1.14], "u_sigma_px": [0.002, 0.0003, 0.002], "n_dots": [360, 740, 407]}
    cam = dict(c, poses=[{"path": "true", "R": R.tolist(), "C": C.tolist()}], blur=blur)
    p = d.parent / "camera.json"
    p.write_text(json.dumps(cam))
    return d, p


@pytest.mark.parametrize("z_mm, warned", [(0.0, False), (0.3, True)])
def test_a_board_near_focus_is_inspected_and_one_farther_warned(tmp_path_factory, z_mm, warned):
    from microcal.pipeline.inspect import inspect_dataset

    d, cam = _board(tmp_path_factory, z_mm)
    run_ = inspect_dataset(d, cam)
    focus = run_["hmap"].info["focus"]
    # measured: 1.02 x (0.06 mm off the focus plane), 1.39 x raised 0.3 mm (1.58 x lowered 0.3 mm)
    assert (focus["ratio"] >= 1.3) == warned and focus["ratio"] < 2.0
    assert any("the camera's best focus" in w for w in run_["warnings"]) == warned


def test_a_board_far_out_of_focus_is_refused(tmp_path_factory, tmp_path, one_line_error):
    d, cam = _board(tmp_path_factory, 0.6)
    out = tmp_path / "o"
    one_line_error(run("inspect", d, "--camera", cam, "--out", out), "nearer the camera than the camera's best focus",
                   "expected within 2 x")
    assert not out.exists()
