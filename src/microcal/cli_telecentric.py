"""The ``microcal telecentric`` commands (Q's ball-object calibration and vector measurement) and the telecentric simulator command."""

from __future__ import annotations

import json
from pathlib import Path

import typer

__all__ = ["register", "simulate_command", "tele_app"]

tele_app = typer.Typer(
    name="telecentric",
    help=(
        "Telecentric micro-vision: DOF, intrinsics, offset matrix, rotation, Jacobians, measurement (Q).\n\n"
        "Example: microcal telecentric calibrate data/tele --out system.json"
    ),
    no_args_is_help=True,
    add_completion=False,
)

_JSON = typer.Option(False, "--json", help="Print one JSON object on stdout.")


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _progress(con):
    return lambda s: con.print(f"[dim]{s}[/dim]")


def _emit(obj, json_out: bool, title: str, rows=None):
    from .io import to_jsonable

    if json_out:
        typer.echo(json.dumps(to_jsonable(obj)))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if rows:
        tab = Table(title=title)
        for h in rows[0]:
            tab.add_column(str(h))
        for r in rows[1:]:
            tab.add_row(*[f"{v:.6g}" if isinstance(v, float) else str(v) for v in r])
        con.print(tab)
    else:
        con.print(title)
        con.print_json(json.dumps(to_jsonable(obj)))


def _cal(dataset, steps, con):
    from .calibrate.telecentric import calibrate_system

    return calibrate_system(dataset, progress=_progress(con), steps=steps)


@tele_app.command("dof")
def dof_cmd(dataset: Path = typer.Argument(..., help="Dataset folder."), json_out: bool = _JSON):
    """DOF and best focus per aperture from the focus sweeps (Q Sec. III.A).

    Example: microcal telecentric dof data/tele --json
    """
    con = _console()
    s = _cal(dataset, ["dof"], con)
    d = s.report["dof"]
    from .pipeline.checks import check_telecentric_system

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
        from .errors import CalibrationError

        raise CalibrationError(f"{dataset}: no two-ball images from two cameras; cannot compute the rotation")
    rows = [["quantity", "value"], ["omega deg", r["euler_deg"][0]], ["phi deg", r["euler_deg"][1]], ["kappa deg", r["euler_deg"][2]], ["E (Q Eq. 21)", r["E"]], ["angle 1-sigma deg", r["angle_std_deg"]]]
    _emit({"rotation": r, "two_ball": s.report.get("two_ball")}, json_out, "Rotation camera 1 -> camera 2", rows)


@tele_app.command("jacobians")
def jacobians_cmd(dataset: Path = typer.Argument(...), json_out: bool = _JSON):
    """Image Jacobians J1, J2 (Q Eqs. 23-24) and the active-motion J1', J2' (Q IV.E).

    Example: microcal telecentric jacobians data/tele --json
    """
    con = _console()
    s = _cal(dataset, ["rotation", "active"], con)
    out = {"jacobians": s.report.get("jacobians"), "active_jacobians": s.report.get("active_motion")}
    _emit(out, json_out, "Image Jacobians (px/um)")


@tele_app.command("measure")
def measure_cmd(
    dataset: Path = typer.Argument(...),
    system: Path = typer.Option(None, "--system", help="system.json from 'telecentric calibrate' (default: calibrate now)."),
    move_set: str = typer.Option("table1", "--move-set", help="Which manipulator moves to measure."),
    json_out: bool = _JSON,
):
    """3D relative vectors of the manipulator moves (Q Eqs. 7-8) with e_l and e_psi (Q Table I).

    Example: microcal telecentric measure data/tele --json
    """
    from .calibrate.telecentric import TelecentricSystem
    from .io import load_dataset, read_json
    from .pipeline.telecentric import load_truth, measure_table

    con = _console()
    ds = load_dataset(dataset)
    sysm = TelecentricSystem.from_dict(read_json(system, schema="system")) if system else _cal(ds, None, con)
    m = measure_table(ds, sysm, move_set=move_set, truth=load_truth(ds), progress=_progress(con))
    if json_out:
        keys = ("measured_um", "true_um", "e_l_um", "e_psi_deg")
        obj = {"vectors": [{k: v[k] for k in keys} for v in m["vectors"]], "details": m}
        typer.echo(json.dumps(obj))
        return
    rows = [["measured um", "true um", "e_l um", "e_psi deg", "baseline e_l um", "baseline e_psi deg"]]
    for v in m["vectors"]:
        rows.append(
            [
                "[" + ", ".join(f"{x:.1f}" for x in v["measured_um"]) + "]",
                "-" if v["true_um"] is None else "[" + ", ".join(f"{x:.1f}" for x in v["true_um"]) + "]",
                v["e_l_um"],
                "-" if v["e_psi_deg"] is None else v["e_psi_deg"],
                v.get("baseline_e_l_um", "-"),
                "-" if v.get("baseline_e_psi_deg") is None else v["baseline_e_psi_deg"],
            ]
        )
    _emit(m, False, f"3D vectors ({m['reference']})", rows)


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
    from .io import load_dataset
    from .pipeline.telecentric import replay_autofocus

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
    from .io import check_outputs, write_json
    from .pipeline.checks import check_telecentric_system

    check_outputs(out, inputs=[dataset], overwrite=overwrite)
    con = _console()
    s = _cal(dataset, None, con)
    d = check_telecentric_system(s.to_dict(), force=force, where=str(dataset))
    write_json(out, d)
    con.print(f"wrote {out}")
    summary = {"out": str(out), "cameras": d["cameras"], "rotation": d["rotation"], "jacobians": d["jacobians"]}
    if json_out:
        typer.echo(json.dumps(summary))


def simulate_command(out: Path, seed: int = 0, quick: bool = False, *, overwrite: bool = False) -> Path:
    """Body of ``microcal simulate telecentric --out DIR [--seed N] [--quick]``;
    the folder appears whole or not at all."""
    from .io import atomic_folder
    from .simulate.telecentric import simulate_telecentric

    con = _console()
    with atomic_folder(out, overwrite=overwrite) as tmp:
        simulate_telecentric(tmp, seed=seed, quick=quick, progress=_progress(con))
    p = Path(out)
    con.print(f"wrote telecentric dataset to {p}")
    return p


def register(app: typer.Typer) -> None:
    """Add ``microcal telecentric ...`` to the app."""
    app.add_typer(tele_app, name="telecentric")
