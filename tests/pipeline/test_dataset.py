"""A dataset opened once per job: manifest read once, each target built once."""

import numpy as np
import pytest

from microcal import io
from microcal.errors import InputError
from microcal.pipeline import dataset as pds


def _manifest(tmp_path, n=3, **over):
    imgs = []
    for i in range(n):
        io.write_image(tmp_path / f"cal_{i:02d}.png", np.zeros((8, 8), np.uint8))
        imgs.append({"path": f"cal_{i:02d}.png", "role": "calibration", "stage_xy_mm": [1.0, 2.0]})
    m = {"kind": "perspective", "target": "stepped-field",
         "camera": {"pixel_pitch_um": 5.5, "image_size": [8, 8]}, "images": imgs}
    m.update(over)
    io.write_dataset(tmp_path, m)
    return m


def test_target_of_resolves_each_target_once(tmp_path, monkeypatch):
    _manifest(tmp_path)
    calls = []
    real = pds.load_target
    monkeypatch.setattr(pds, "load_target", lambda spec, base=None: calls.append(spec) or real(spec, base=base))
    job = pds.open_dataset(tmp_path)
    targets = [job.target_of(r) for r in job.by_role("calibration")]
    assert len(targets[0]) == 633  # the stepped field's markers
    assert all(t is targets[0] for t in targets)
    assert calls == ["stepped-field"]
    assert pds.open_dataset(job) is job


def test_target_of_without_a_target_names_the_image(tmp_path):
    _manifest(tmp_path, n=1, target=None)
    job = pds.open_dataset(tmp_path)
    with pytest.raises(InputError, match="cal_00.png.*no target"):
        job.target_of(job.images[0])
