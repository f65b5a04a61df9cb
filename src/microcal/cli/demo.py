"""The ``microcal demo`` command: both systems end to end on built-in simulated data."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add ``microcal demo`` to ``app``."""

    @app.command("demo")
    def demo(
        quick: bool = typer.Option(False, "--quick", help="Smaller datasets: about 45 s of CPU (35-45 s on an idle 2-core machine)."),
        out: Path = typer.Option(None, "--out", "-o", help="New folder for datasets, results.json and report.html "
                                                           "(default ./microcal-demo-<timestamp>/; never overwritten)."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout (the tables' numbers)."),
        full_telecentric: bool = typer.Option(False, "--full-telecentric",
                                              help="Render full telecentric frames (slow: minutes) instead of "
                                                   "sensor windows around the balls."),
    ):
        """Simulate both systems, calibrate and measure with every method, print tables, write an HTML report.

        Example: microcal demo --quick
        """
        from rich.console import Console

        from microcal.io import to_jsonable
        from microcal.pipeline.demo import h_table_rows, q_table_rows, run_demo

        err = Console(stderr=True)
        res = run_demo(out, quick=quick, progress=True, print_results=not json_out, console=err,
                       full_telecentric=full_telecentric)
        if json_out:
            summary = {"out_dir": res["out_dir"], "report": res.get("report"), "wall_s": res["wall_s"],
                       "steps": res["steps"],
                       "perspective": h_table_rows((res.get("perspective") or {}).get("methods") or []),
                       "telecentric": q_table_rows(res.get("telecentric") or {})}
            typer.echo(json.dumps(to_jsonable(summary)))
        else:
            err.print(f"datasets, results.json and report: [bold]{res['out_dir']}[/bold]")
            if res.get("report"):
                err.print(f"open {res['report']}")
