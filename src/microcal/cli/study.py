"""The ``microcal study`` command: a grid of lens x spacer x method x lens model on dask.distributed."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _split(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or []:
        out += [x.strip() for x in str(v).split(",") if x.strip()]
    return out


def register(app: typer.Typer) -> None:
    """Add ``microcal study`` to ``app``."""

    @app.command("study")
    def study(
        out: Path = typer.Option(..., "--out", "-o", help="Folder for study.csv, results.json, report.html and the dataset cache."),
        presets: list[str] = typer.Option(None, "--presets", "-p", help="Lens presets of H Table 1 (comma separated or repeated); "
                                                                       "'all' for every preset. Default: 10mm-5.9."),
        methods: list[str] = typer.Option(None, "--methods", "-m", help="Methods (default sc,mc,mcco,zhang)."),
        lens_models: list[str] = typer.Option(None, "--lens-models", "-l", help="Lens models (default k1-k2)."),
        datasets: list[Path] = typer.Option(None, "--dataset", "-d", help="A real dataset folder to include (repeatable)."),
        seeds: int = typer.Option(1, "--seeds", help="Simulated datasets per preset."),
        workers: int = typer.Option(2, "--workers", "-w", help="LocalCluster worker processes (one thread each)."),
        scheduler: str = typer.Option(None, "--scheduler", help="Address of an existing dask scheduler, e.g. tcp://host:8786."),
        quick: bool = typer.Option(False, "--quick", help="Smaller simulated datasets."),
        work_dir: Path = typer.Option(None, "--work-dir", help="Simulation cache (default OUT/datasets)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace the results of an earlier study in OUT "
                                                                   "(the dataset cache is reused either way)."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    ):
        """Run a setup study and write its CSV and HTML report; failed cells are recorded, not fatal.

        Example: microcal study --presets 10mm-4.4,10mm-5.9 --methods sc,mcco --workers 2 --out study/
        """
        from rich.console import Console
        from rich.table import Table

        from microcal.pipeline.study import DEFAULT_LENS_MODELS, DEFAULT_METHODS, run_study
        from microcal.io import to_jsonable

        pre = _split(presets)
        if pre == ["all"]:
            from microcal.simulate.optics import PRESETS

            pre = list(PRESETS)
        if not pre and not datasets:
            pre = ["10mm-5.9"]
        from microcal.io import check_outputs
        from microcal.schemas import validate

        spec = {"presets": pre, "methods": _split(methods) or list(DEFAULT_METHODS),
                "lens_models": _split(lens_models) or list(DEFAULT_LENS_MODELS), "seeds": seeds,
                "workers": workers, "scheduler": scheduler, "datasets": [str(d) for d in datasets or []]}
        from microcal.calibrate.methods import METHODS
        from microcal.errors import InputError
        from microcal.simulate.optics import PRESETS

        try:
            validate("study", spec, where="study options").check_names(METHODS, tuple(PRESETS))
        except ValueError as exc:
            raise InputError(f"study options: {exc}") from None
        check_outputs([out / "results.json", out / "study.csv", out / "report.html"],
                      inputs=list(datasets or []), overwrite=overwrite)
        res = run_study(out, presets=pre, methods=_split(methods) or list(DEFAULT_METHODS),
                        lens_models=_split(lens_models) or list(DEFAULT_LENS_MODELS), seeds=seeds,
                        datasets=list(datasets or []), n_workers=workers, scheduler=scheduler, quick=quick,
                        work_dir=work_dir, progress=not json_out)
        if json_out:
            typer.echo(json.dumps(to_jsonable(res)))
            return
        con = Console(stderr=True)
        tab = Table(title=f"study: {res['n_cells']} cells, {res['n_failed']} failed, {res['wall_s']:.1f} s "
                          f"on {res['n_workers']} worker(s)")
        for c in ("preset", "method", "lens model", "seed", "repro (px)", "recon (um)", "xy (um)", "z (um)", "status"):
            key = c in ("preset", "method", "lens model", "seed")  # key columns are never cut
            tab.add_column(c, justify="left" if c in ("preset", "method", "lens model", "status") else "right",
                           no_wrap=key or c.endswith(")"))
        for r in res["rows"]:
            f = lambda v: "-" if v is None or v != v else f"{v:.4g}"  # noqa: E731
            tab.add_row(str(r["preset"]), str(r["method"]), str(r["lens_model"]), str(r.get("seed")),
                        f(r.get("repro_px")), f(r.get("recon_um")), f(r.get("recon_xy_um")), f(r.get("recon_z_um")),
                        r["status"] if r["status"] == "ok" else f"[red]{r['error']}[/red]")
        Console().print(tab)
        con.print(f"CSV: {res['csv']}   report: {res.get('report')}")
