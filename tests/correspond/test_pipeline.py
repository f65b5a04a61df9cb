"""The dataset job and the `microcal correspond` command on a small simulated dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from microcal.simulate.scenes import simulate_perspective

    out = tmp_path_factory.mktemp("corr") / "ds"
    simulate_perspective(out, preset="16mm-10.1", seed=3, quick=True, zhang_views=1)
    return out


def _truth_check(res, dataset):
    truth = json.loads((dataset / "truth.json").read_text())
    tim = {im["path"]: im for im in truth["images"]}
    n_pts = 0
    for im in res["images"]:
        tm = tim[im["path"]]
        t_uv = np.array([[m["u"], m["v"]] for m in tm["markers"]])
        t_id = np.array([m["id"] for m in tm["markers"]])
        for p in im["points"]:
            d = np.linalg.norm(t_uv - [p["u"], p["v"]], axis=1)
            k = int(np.argmin(d))
            assert d[k] < 3.0 and t_id[k] == p["id"], (im["path"], p["id"], t_id[k])
            n_pts += 1
    return n_pts


def test_correspond_dataset_ids_equal_truth(dataset):
    from microcal.pipeline.correspond import correspond_dataset

    seen = []
    res = correspond_dataset(dataset, progress=lambda i, n, name: seen.append(name))
    assert "starting point" in res["note"]
    assert len(res["images"]) >= 4 and not res["failed"]
    assert _truth_check(res, dataset) > 100
    p = res["images"][0]["points"][0]
    for key in ("id", "u", "v", "u_corr", "v_corr", "X", "Y", "Z"):
        assert key in p
    assert res["images"][0]["precorrection"]["note"].count("starting point") == 1
    assert len(seen) == len(json.loads((dataset / "dataset.json").read_text())["images"])


def test_cli_correspond(dataset, tmp_path):
    import typer
    from typer.testing import CliRunner

    from microcal.cli.correspond import register

    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop():  # a second command keeps Typer from collapsing to a single command
        pass

    out = tmp_path / "c.json"
    r = CliRunner().invoke(app, ["correspond", str(dataset), "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["images"] and "starting point" in summary["note"]
    written = json.loads(out.read_text())
    assert _truth_check(written, dataset) > 100


def test_cli_bad_dataset_is_a_user_error(tmp_path):
    import typer
    from typer.testing import CliRunner

    from microcal.cli.correspond import register
    from microcal.errors import InputError

    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop():
        pass

    r = CliRunner().invoke(app, ["correspond", str(tmp_path / "nope"), "--out", str(tmp_path / "x.json")])
    assert r.exit_code != 0
    assert isinstance(r.exception, InputError)
