"""The ``microcal report`` command: a results folder or JSON -> one self-contained HTML file."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add ``microcal report`` to ``app``."""

    @app.command("report")
    def report(
        results: Path = typer.Argument(..., help="Results folder (with results.json) or results JSON file "
                                                 "written by `microcal demo` or `microcal study`."),
        out: Path = typer.Option(None, "--out", "-o", help="HTML file to write (default: report.html beside the results)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing report file."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    ):
        """Write the HTML report (plots embedded, no network needed) of a demo or study run.

        Example: microcal report microcal-demo-20261215-000000/ --out report.html
        """
        from rich.console import Console

        from microcal.report import load_results, write_report

        from microcal.io import check_outputs

        target = out if out is not None else ((results if results.is_dir() else results.parent) / "report.html")
        ins = [results / "results.json"] if results.is_dir() else [results]
        check_outputs(target, inputs=ins, overwrite=overwrite)
        res = load_results(results)
        path = write_report(res, target)
        sections = [k for k in ("steps", "perspective", "telecentric", "study") if res.get(k)]
        if json_out:
            typer.echo(json.dumps({"report": str(path), "bytes": path.stat().st_size, "sections": sections}))
        else:
            Console(stderr=True, soft_wrap=True).print(f"report written: {path} ({path.stat().st_size / 1e6:.2f} MB, "
                                       f"sections: {', '.join(sections)})")
