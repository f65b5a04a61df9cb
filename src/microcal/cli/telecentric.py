"""The ``microcal telecentric`` commands (Q's ball-object calibration and vector measurement) and the telecentric simulator command."""

from __future__ import annotations

import json
from pathlib import Path

import typer

__all__ = ["register", "simulate_command", "tele_app"]

tele_app = typer.Typer(
    name="telecentric",
    help=(
        "Telecentric micro-vision: DOF, intrinsics, offset matrix, rotation, Jacobians, measurement (Q), plate calibration, error budget.\n\n"
        "Example: microcal telecentric calibrate data/tele --out system.json"
    ),
    no_args_is_help=True,
    add_completion=False,
)

_JSON = typer.Option(False, "--json", help="Print one JSON object on stdout.")


def _console():
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


def _progress(con):
    return lambda s: con.print(f"[dim]{s}[/dim]")


def _emit(obj, json_out: bool, title: str, rows=None):
    from microcal.io import to_jsonable

    if json_out:
        typer.echo(json.dumps(to_jsonable(obj)))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if rows:
        tab = Table(title=title)
        for h in rows[0]:  # numbers and names are never cut
            tab.add_column(str(h), no_wrap=True)
        for r in rows[1:]:
            tab.add_row(*[f"{v:.6g}" if isinstance(v, float) else str(v) for v in r])
        con.print(tab)
    else:
        con.print(title)
        con.print_json(json.dumps(to_jsonable(obj)))


def _cal(dataset, steps, con):
    from microcal.pipeline.telecentric import calibrate_system

    return calibrate_system(dataset, progress=_progress(con), steps=steps)


@tele_app.command("dof")
def dof_cmd(dataset: Path = typer.Argument(..., help="Dataset folder."), json_out: bool = _JSON):
    """DOF and best focus per aperture from the focus sweeps (Q Sec. III.A).

    Example: microcal telecentric dof data/tele --json
    """
    con = _console()
    s = _cal(dataset, ["dof"], con)
    d = s.report["dof"]
    from microcal.pipeline.checks import check_telecentric_system

    check_telecentric_system({"dof": d}, where=str(dataset))
    rows = [["sweep", "DOF (Q) um", "DOF fit um", "best focus um", "ESW min px"]]
    rows += [[k, v["dof_um"], v["dof_fit_um"], v["best_focus_um"], v["esw_min_px"]] for k, v in d.items()]
    _emit({"dof": d}, json_out, "Depth of field", rows)


@tele_app.command("intrinsics")
def intrinsics_cmd(dataset: Path = typer.Argument(...), json_out: bool = _JSON):
    """Intrinsics alpha, beta, gamma of each camera from the one-ball ellipse (Q Eq. 16).

    Example: microcal telecentric intrinsics data/tele --json
    """
    con = _console()
    s = _cal(dataset, ["offset", "intrinsics"], con)
    d = s.report["intrinsics"]
    rows = [["camera", "alpha px/um", "beta px/um", "gamma px/um"]] + [[k, v["alpha"], v["beta"], v["gamma"]] for k, v in d.items()]
    _emit({"intrinsics": d}, json_out, "Intrinsics", rows)


@tele_app.command("offset")
def offset_cmd(dataset: Path = typer.Argument(...), json_out: bool = _JSON):
    """Image offset matrix of each camera's focus stage with the residual RMS (Q Eq. 17).

    Example: microcal telecentric offset data/tele --json
    """
    con = _console()
    s = _cal(dataset, ["offset"], con)
    d = s.report["offset"]
    rows = [["camera", "delta1 px/um", "delta2 px/um", "RMS u px", "RMS v px"]]
    rows += [[k, v["offset_px_per_um"][0], v["offset_px_per_um"][1], v["rms_px"][0], v["rms_px"][1]] for k, v in d.items()]
    _emit({"offset": d}, json_out, "Image offset matrices", rows)


@tele_app.command("rotation")
def rotation_cmd(dataset: Path = typer.Argument(...), json_out: bool = _JSON):
    """Rotation between the cameras from the two-ball attitudes (Q Eqs. 18-22).

    Example: microcal telecentric rotation data/tele --json
    """
    con = _console()
    s = _cal(dataset, ["rotation"], con)
    r = s.report.get("rotation")
    if r is None:
        from microcal.errors import CalibrationError

        raise CalibrationError(f"{dataset}: no two-ball images from two cameras; cannot compute the rotation")
    rows = [["quantity", "value"], ["omega deg", r["euler_deg"][0]], ["phi deg", r["euler_deg"][1]], ["kappa deg", r["euler_deg"][2]], ["E (Q Eq. 21)", r["E"]], ["angle 1-sigma deg", r["angle_std_deg"]]]
    _emit({"rotation": r, "two_ball": s.report.get("two_ball")}, json_out, "Rotation camera 1 -> camera 2", rows)


@tele_app.command("jacobians")
def jacobians_cmd(dataset: Path = typer.Argument(...), json_out: bool = _JSON):
    """Image Jacobians J1, J2 (Q Eqs. 23-24) and the active-motion J1', J2' (Q IV.E).

    Example: microcal telecentric jacobians data/tele --json
    """
    con = _console()
    s = _saved_system(dataset, con) or _cal(dataset, ["rotation", "active"], con)
    out = {"jacobians": s.report.get("jacobians"), "active_jacobians": s.report.get("active_motion")}
    rows = [["matrix", "image axis", "d/dx px/um", "d/dy px/um", "d/dz px/um"]]
    ball = {k: v for k, v in (getattr(s, "jacobians", None) or out["jacobians"] or {}).items()}
    for label, src in (("ball-calibrated", ball), ("active-motion", getattr(s, "active_jacobians", None) or {})):
        for name, J in sorted((src or {}).items()):
            J = _as_matrix(J)
            if J is None:
                continue
            for i, row in enumerate(J):
                rows.append([f"{name} ({label})", "u" if i % 2 == 0 else "v", *[float(v) for v in row]])
    _emit(out, json_out, "Image Jacobians: image px per um of object motion in camera 1's frame", rows if len(rows) > 1 else None)


def _saved_system(dataset, con):
    """The system of ``DATASET/system.json`` (said on the console), or None."""
    p = Path(dataset) / "system.json"
    if not p.is_file():
        return None
    from microcal.calibrate.telecentric import TelecentricSystem
    from microcal.io import read_json

    con.print(f"using {p} (from 'telecentric calibrate'; remove it to calibrate again)", highlight=False)
    return TelecentricSystem.from_dict(read_json(p))


def _as_matrix(J):
    """A Jacobian as a 2-D array (rows u, v per camera), or None if it is not one."""
    import numpy as np

    try:
        a = np.asarray(J, float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == 2 and a.shape[1] == 3 else None


@tele_app.command("measure")
def measure_cmd(
    dataset: Path = typer.Argument(...),
    system: Path = typer.Option(None, "--system", help="system.json from 'telecentric calibrate' (default: DATASET/system.json if there, else calibrate now)."),
    move_set: str = typer.Option("table1", "--move-set", help="Which manipulator moves to measure."),
    json_out: bool = _JSON,
):
    """3D relative vectors of the manipulator moves (Q Eqs. 7-8) with e_l and e_psi (Q Table I).

    Example: microcal telecentric measure data/tele --json
    """
    from microcal.calibrate.telecentric import TelecentricSystem
    from microcal.io import load_dataset, read_json
    from microcal.pipeline.telecentric import load_truth, measure_table

    con = _console()
    ds = load_dataset(dataset)
    if system is None and (ds.root / "system.json").is_file():
        system = ds.root / "system.json"
        con.print(f"using {system} (from 'telecentric calibrate'; --system FILE for another)", highlight=False)
    elif system is None:
        con.print(f"no --system and no system.json in {ds.root}: calibrating from the images first "
                  "(minutes; 'microcal telecentric calibrate DATASET --out DATASET/system.json' saves it)",
                  highlight=False)
    sysm = TelecentricSystem.from_dict(read_json(system, schema="system")) if system else _cal(ds, None, con)
    m = measure_table(ds, sysm, move_set=move_set, truth=load_truth(ds), progress=_progress(con))
    if json_out:
        keys = ("measured_um", "true_um", "e_l_um", "e_psi_deg")
        obj = {"vectors": [{k: v[k] for k in keys} for v in m["vectors"]], "details": m}
        typer.echo(json.dumps(obj))
        return
    rows = [["i", "measured um", "true um", "e_l um", "e_psi deg"]]
    base = [["i", "e_l um", "e_psi deg"]]
    g = lambda v: "-" if v is None or v == "-" else f"{v:.3g}"  # noqa: E731
    vec = lambda v: "-" if v is None else "[" + ", ".join(f"{x:.0f}" for x in v) + "]"  # noqa: E731
    for k, v in enumerate(m["vectors"], 1):
        rows.append([str(k), vec(v["measured_um"]), vec(v["true_um"]), g(v["e_l_um"]), g(v["e_psi_deg"])])
        if "baseline_e_l_um" in v:
            base.append([str(k), g(v["baseline_e_l_um"]), g(v.get("baseline_e_psi_deg"))])
    _emit(m, False, "3D relative vectors (x, y, z) in um: measured in camera 1's frame, true in the "
                    f"manipulator's; e_l, e_psi against the {m['reference']} (Q Eqs. 33-34)", rows)
    if len(base) > 1:
        _emit(None, False, "the same vectors measured with the active-motion Jacobians (Q Sec. IV.E)", base)


@tele_app.command("autofocus")
def autofocus_cmd(
    dataset: Path = typer.Argument(...),
    camera: int = typer.Option(1, "--camera", help="Camera id."),
    aperture: str = typer.Option(None, "--aperture", help="Aperture of the sweep to replay (default: the last)."),
    json_out: bool = _JSON,
):
    """Coarse-to-fine autofocus on the ball outline, replayed on a recorded focus sweep.

    Example: microcal telecentric autofocus data/tele --camera 1 --json
    """
    from microcal.io import load_dataset
    from microcal.pipeline.telecentric import replay_autofocus

    d = replay_autofocus(load_dataset(dataset), camera, aperture)
    rows = [["quantity", "value"], ["best focus um", d["best_focus_um"]], ["ESW px", d["esw_px"]], ["images used", d["images_read"]]]
    _emit(d, json_out, "Autofocus", rows)


@tele_app.command("calibrate")
def calibrate_cmd(
    dataset: Path = typer.Argument(...),
    out: Path = typer.Option(..., "--out", help="Where to write system.json."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
    force: bool = typer.Option(False, "--force", help="Write a result that fails its sanity checks, marked as failed."),
    json_out: bool = _JSON,
):
    """Run the whole calibration and write both cameras, offsets, rotation and Jacobians.

    Example: microcal telecentric calibrate data/tele --out system.json
    """
    from microcal.io import check_outputs, write_json
    from microcal.pipeline.checks import check_telecentric_system

    check_outputs(out, inputs=[dataset], overwrite=overwrite)
    con = _console()
    s = _cal(dataset, None, con)
    d = check_telecentric_system(s.to_dict(), force=force, where=str(dataset))
    write_json(out, d)
    con.print(f"wrote {out}")
    summary = {"out": str(out), "cameras": d["cameras"], "rotation": d["rotation"], "jacobians": d["jacobians"]}
    if json_out:
        typer.echo(json.dumps(summary))


@tele_app.command("plate")
def plate_cmd(
    dataset: Path = typer.Argument(..., help="Dataset folder with 'plate' images."),
    camera: int = typer.Option(1, "--camera", help="Camera id."),
    tangential: bool = typer.Option(False, "--tangential", help="Also fit the tangential distortion p1, p2."),
    relate: bool = typer.Option(False, "--relate", help="Calibrate both cameras and relate them through the plate images both saw (key 'shared_pose')."),
    out: Path = typer.Option(None, "--out", help="Write the calibration JSON here (refuses to overwrite)."),
    json_out: bool = _JSON,
):
    """Intrinsics, distortion, offset matrix and resolved plate tilts from a glass dot plate.

    Example: microcal telecentric plate data/tele --camera 1 --out plate_c1.json
    """
    from microcal.pipeline.telecentric_plate import calibrate_plate
    from microcal.io import write_json

    con = _console()
    if out is not None and Path(out).exists():
        from microcal.errors import InputError

        raise InputError(f"{out}: exists; choose a new file for --out (nothing a user gave is overwritten)")
    if relate:
        return _plate_relate(dataset, tangential, out, json_out, con)
    d = calibrate_plate(dataset, camera, tangential=tangential, progress=_progress(con)).to_dict()
    if out is not None:
        write_json(out, d, overwrite=False)
        con.print(f"wrote {out}")
    rows = [["quantity", "value", "1-sigma"]]
    rows += [[k, d[k], d["std"][k]] for k in ("alpha", "beta", "gamma")]
    rows += [["k1", d["distortion"]["k"][0], d["std"]["k1"]], ["offset delta1 px/um", d["offset_px_per_um"][0], d["std"]["offset_1"]], ["offset delta2 px/um", d["offset_px_per_um"][1], d["std"]["offset_2"]]]
    rows += [[f"attitude {q['attitude']} tilt deg", q["tilt_deg"], "sign " + ("resolved" if q["tilt_sign_resolved"] else "NOT resolved") + f" (fit ratio {q['tilt_sign_fit_ratio']:.3g})"] for q in d["poses"]]
    _emit(d, json_out, "Plate calibration", rows)


def _plate_relate(dataset, tangential, out, json_out, con):
    """``plate --relate``: every camera from its own plate images, then the relation through the shared plate."""
    from microcal.errors import InputError
    from microcal.io import load_dataset, write_json
    from microcal.pipeline.telecentric_plate import calibrate_plate, relate_through_shared_plate

    ds = load_dataset(dataset)
    ids = sorted({int(r.extra["camera_id"]) for r in ds.by_role("plate") if "shared_pose" not in r.extra})
    if len(ids) < 2:
        raise InputError(f"{ds.root / 'dataset.json'}: --relate needs 'plate' images of two cameras, found camera(s) {ids}")
    plates = {c: calibrate_plate(ds, c, tangential=tangential, progress=_progress(con)) for c in ids[:2]}
    rel = relate_through_shared_plate(ds, plates, progress=_progress(con))
    if rel is None:
        raise InputError(f"{ds.root / 'dataset.json'}: --relate: no 'plate' image carries the key 'shared_pose' (a plate pose both cameras saw)")
    d = {"cameras": {str(c): p.to_dict() for c, p in plates.items()}, "relation": rel.to_dict()}
    if out is not None:
        write_json(out, d, overwrite=False)
        con.print(f"wrote {out}")
    r = d["relation"]
    rows = [["quantity", "value", "note"], ["R_c2_c1", r["R_c2_c1"], f"pose scatter {r['angle_rms_deg']:.4g} deg over {r['n_poses']} poses"]]
    rows += [[f"t along {k} um", v, r["observable"]["t along the common axis" if k == "common" else f"t along {k[:-len(' depth')]} axis"]] for k, v in r["t_parts_um"].items()]
    _emit(d, json_out, "Cameras related through one plate", rows)


@tele_app.command("budget")
def budget_cmd(
    dataset: Path = typer.Argument(..., help="Dataset folder (its truth.json, if simulated, names the bench's error sources)."),
    seeds: int = typer.Option(3, "--seeds", help="Monte Carlo seeds per configuration (>= 2)."),
    errors: Path = typer.Option(None, "--errors", help="JSON of the bench's error sources (keys of BenchErrors); overrides truth.json."),
    out: Path = typer.Option(None, "--out", help="Write the budget JSON here (refuses to overwrite)."),
    report: Path = typer.Option(None, "--report", help="Write an HTML report with the table and the bar plot (refuses to overwrite)."),
    json_out: bool = _JSON,
):
    """Error budget: each bench error source alone and all together, Monte Carlo over seeds (GUM-style table).

    The bench is Q's (cameras and the quick capture plan without DOF
    sweeps) with the error sources of DATASET's truth.json, of --errors, or
    the documented defaults; each run simulates and calibrates it in full.

    Example: microcal telecentric budget data/tele --seeds 3 --json
    """
    from microcal.errors import InputError
    from microcal.io import load_dataset, read_json, write_json
    from microcal.pipeline.telecentric import load_truth
    from microcal.pipeline.telecentric_budget import budget_rows, run_budget
    from microcal.simulate.telecentric import BenchErrors

    con = _console()
    if out is not None and Path(out).exists():
        raise InputError(f"{out}: exists; choose a new file for --out (nothing a user gave is overwritten)")
    if report is not None and Path(report).exists():
        raise InputError(f"{report}: exists; choose a new file for --report (nothing a user gave is overwritten)")
    if seeds < 2:
        raise InputError(f"--seeds: expected >= 2 (a Monte Carlo scatter needs two runs), got {seeds}")
    ds = load_dataset(dataset)
    if errors is not None:
        E = BenchErrors.from_dict(read_json(errors))
        src = str(errors)
    else:
        t = load_truth(ds) or {}
        E = BenchErrors.from_dict(t["bench_errors"]) if "bench_errors" in t else BenchErrors()
        src = "truth.json" if "bench_errors" in t else "the documented defaults"
    con.print(f"[dim]budget of the bench from {src}: {seeds} seeds x (no source, each source, all)[/dim]")
    b = run_budget(E, seeds=range(seeds), quick=True, progress=_progress(con))
    d = b.to_dict()
    d["bench_errors"] = E.to_dict()
    if out is not None:
        write_json(out, d, overwrite=False)
        con.print(f"wrote {out}")
    if report is not None:
        from microcal.report.html import write_report

        write_report({"telecentric": {"dataset": str(ds.root), "budget": d}}, report, overwrite=False)
        con.print(f"wrote {report}")
    _emit(d, json_out, "Error budget (standard uncertainties and shares)", budget_rows(b))


def simulate_command(out: Path, seed: int = 0, quick: bool = False, ideal: bool = False, *,
                     overwrite: bool = False) -> Path:
    """Body of ``microcal simulate telecentric --out DIR [--seed N] [--quick] [--ideal]``;
    the folder appears whole or not at all."""
    from microcal.io import atomic_folder
    from microcal.simulate.telecentric import simulate_telecentric

    con = _console()
    with atomic_folder(out, overwrite=overwrite) as tmp:
        simulate_telecentric(tmp, seed=seed, quick=quick, ideal=ideal, progress=_progress(con))
    p = Path(out)
    con.print(f"wrote telecentric dataset to {p}")
    return p


def register(app: typer.Typer) -> None:
    """Add ``microcal telecentric ...`` to the app."""
    app.add_typer(tele_app, name="telecentric")
