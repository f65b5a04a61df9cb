"""Property tests over every file schema: whatever JSON a user hands over, the
validator either accepts it or raises one InputError that names the file,
never another exception; valid documents survive validation unchanged."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from microcal.errors import InputError, MicrocalError
from microcal.schemas import SCHEMAS, validate

#: keys the schemas know, so generated objects reach the interesting checks
KEYS = sorted({k for m in SCHEMAS.values() for k in m.model_fields} | {
    "path", "role", "u", "v", "X", "Y", "Z", "id", "R", "C", "K", "names", "matrix", "alpha", "R_c2_c1", "1",
    "numRows", "numCols", "shapeSize", "shapeDistance", "xyz_mm", "diameter_mm", "params", "i_range", "kind"})

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.integers(-2**70, 2**70),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                    st.sampled_from(["perspective", "telecentric", "pinhole", "telecentric-system",
                                     "stepped-field", "calibration", "opencv", "dot", "a.png"]))
json_values = st.recursive(scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=5), st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=5), kids, max_size=6)),
    max_leaves=12)
objects = st.dictionaries(st.sampled_from(KEYS), json_values, max_size=8)

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _one_error(name: str, data) -> None:
    try:
        validate(name, data, where="f.json")
    except MicrocalError as exc:
        msg = str(exc)
        assert isinstance(exc, InputError)
        assert msg.startswith("f.json"), msg
        assert "\n" not in msg, msg


@pytest.mark.parametrize("name", sorted(SCHEMAS))
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.one_of(objects, json_values))
def test_any_json_gives_a_model_or_one_named_error(name, data):
    _one_error(name, data)


# ----------------------------------------------------------------- valid documents, mutated
def _manifest(xy):
    return {"kind": "perspective", "target": "stepped-field", "camera": {"pixel_pitch_um": 5.5, "image_size": [64, 48]},
            "images": [{"path": f"c{i}.png", "role": "calibration", "stage_xy_mm": list(p)} for i, p in enumerate(xy)]}


VALID = {
    "manifest": _manifest([(0.0, 0.0), (1.5, -2.0)]),
    "target": {"target": "stepped-field", "params": {"pitch_mm": 2.0, "heights_mm": [0.0, 0.5], "i_range": [-2, 2]}},
    "markers": {"images": [{"path": "a.png", "scale": 1.0, "markers": [{"u": 1.0, "v": 2.0, "kind": "dot",
                                                                        "area_px": 3.0, "axes_px": [1.0, 1.0],
                                                                        "angle_deg": 0.0}]}]},
    "correspondences": {"images": [{"path": "a.png", "points": [{"id": 1, "u": 1.0, "v": 2.0, "X": 0.0, "Y": 0.0,
                                                                  "Z": 0.5}]}]},
    "camera": {"model": "pinhole", "version": 1, "image_size": [64, 48],
               "K": [[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]],
               "distortion": {"convention": "opencv", "k": [0.0], "t": [0.0, 0.0]},
               "poses": [{"path": "a.png", "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "C": [0.0, 0.0, -10.0]}]},
    "telecentric-camera": {"model": "telecentric", "version": 1, "alpha": 1.0, "beta": 1.0, "gamma": 0.0,
                           "u0": 10.0, "v0": 10.0, "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "offset": [0.0, 0.0]},
    "study": {"presets": ["10mm-5.9"], "methods": ["sc"], "lens_models": ["k1-k2"], "seeds": 1, "workers": 1},
    "program": {"model": "print-program", "version": 1, "board_origin_mm": [1.0, -2.0], "rotation_deg": 0.5,
                "scale": 1.001, "deposits": [{"id": 1, "x_mm": 0.5, "y_mm": 1.5, "volume_nl": 5.0, "diameter_um": 330.0}],
                "fiducials": [{"id": "F1", "x_mm": -1.0, "y_mm": 2.0, "diameter_um": 1000.0}]},
    "fiducials": {"fiducials": [{"id": "F1", "x_mm": -1.0, "y_mm": 2.0, "diameter_um": 1000.0},
                                {"id": 2, "x_mm": 3.0, "y_mm": 2.0, "diameter_um": 1000.0}]},
}
VALID["system"] = {"model": "telecentric-system", "version": 1, "cameras": {"1": VALID["telecentric-camera"]},
                   "rotation": {"R_c2_c1": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "jacobians": {"J1": [[1.0, 0.0]]}}


def test_every_schema_has_a_valid_example():
    assert set(VALID) == set(SCHEMAS)
    for name, doc in VALID.items():
        validate(name, doc, where="f.json")


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    else:
        yield path


def _set(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


BAD = st.sampled_from(["1.5", True, None, float("nan"), float("inf"), [], {}, [[1], [2, 3]], "x" * 300])


@pytest.mark.parametrize("name", sorted(VALID))
@FAST
@given(data=st.data(), bad=BAD)
def test_a_bad_leaf_is_refused_by_name(name, data, bad):
    doc = json.loads(json.dumps(VALID[name]))
    leaves = list(_leaves(doc))
    path = data.draw(st.sampled_from(leaves))
    old = doc
    for k in path:
        old = old[k]
    if name == "markers" and path[-1] == "scale" and isinstance(bad, str) and bad.strip():
        return  # a scale may be a label
    if isinstance(old, str) and isinstance(bad, str) and path[-1] in ("path", "target", "role") and len(bad) < 300:
        return  # another string may be a valid name
    _set(doc, path, bad)
    if bad is None and path[-1] in ("stage_xy_mm", "target", "pixel_pitch_um", "image_size", "scale", "kind",
                                    "area_px", "axes_px", "angle_deg", "t", "role", "seeds", "workers"):
        return  # optional keys
    try:
        validate(name, doc, where="f.json")
    except InputError as exc:
        # the key of the bad leaf (or its parent's, for a list element) is named
        names = [str(k) for k in path if not isinstance(k, int)]
        assert any(n in str(exc) for n in names[-2:]) or "expected" in str(exc), str(exc)
        return
    # accepted: only where the bad value is acceptable to a strict reader
    assert not (isinstance(bad, float) and not math.isfinite(bad)), (path, bad)
    assert not isinstance(bad, bool) or isinstance(old, bool), (path, bad)


@FAST
@given(xy=st.lists(st.tuples(st.floats(-1e5, 1e5), st.floats(-1e5, 1e5)), min_size=1, max_size=5))
def test_valid_manifest_round_trip(xy):
    man = validate("manifest", _manifest(xy), where="f.json")
    assert [tuple(im.stage_xy_mm) for im in man.images] == [tuple(p) for p in xy]
    assert man.camera.image_size == (64, 48)


def test_named_errors_for_the_reported_cases():
    bad = _manifest([(0.0, 0.0)])
    bad["images"][0]["stage_xy_mm"] = [True, False]
    with pytest.raises(InputError, match=r"f.json: images\[0\].stage_xy_mm\[0\]: expected a number, got True"):
        validate("manifest", bad, where="f.json")
    bad = _manifest([(0.0, 0.0)])
    bad["camera"]["image_size"] = [0, 0]
    with pytest.raises(InputError, match=r"camera.image_size\[0\]: expected a value greater than 0"):
        validate("manifest", bad, where="f.json")
    cam = json.loads(json.dumps(VALID["camera"]))
    cam["covariance"] = {"names": ["a", "b", "c"], "matrix": [[1.0, 0.0], [0.0, 1.0]]}
    with pytest.raises(InputError, match=r"covariance: matrix: expected 3 x 3"):
        validate("camera", cam, where="f.json")


def test_docs_publish_the_current_schemas():
    from pathlib import Path

    from microcal.schemas import markdown

    page = Path(__file__).resolve().parents[2] / "docs" / "schemas.md"
    assert page.read_text() == markdown(), "docs/schemas.md is stale: python -m microcal.schemas > docs/schemas.md"
