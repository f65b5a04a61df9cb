"""The ``microcal correspond`` command: a dataset -> 2D-3D correspondences JSON."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add ``correspond`` to the microcal app."""

    @app.command("correspond")
    def correspond(
        dataset: Path = typer.Argument(..., help="dataset folder (with dataset.json)"),
        out: Path = typer.Option(Path("correspondences.json"), "--out", "-o", help="output JSON file"),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing output files."),
        json_: bool = typer.Option(False, "--json", help="print one JSON summary object on stdout"),
    ) -> None:
        """2D-3D correspondences per image (geometry-based pre-correction, H Eq. 15, and assignment, H Sec. 2.5.2)."""
        import json

        from rich.console import Console

        from microcal.io import check_outputs, write_json
        from microcal.pipeline.correspond import correspond_dataset

        con = Console(stderr=True, soft_wrap=True)
        check_outputs(out, inputs=[dataset], overwrite=overwrite)

        def progress(i, n, name):
            con.print(f"[{i + 1}/{n}] {name}")

        res = correspond_dataset(dataset, progress=progress)
        write_json(out, res)
        summary = {
            "out": str(out),
            "images": [
                {
                    "path": im["path"],
                    "n_markers": im["n_markers"],
                    "n_assigned": im["n_assigned"],
                    "angle_error_deg": (im["precorrection"] or {}).get("angle_error_deg", [])[:1]
                    + (im["precorrection"] or {}).get("angle_error_deg", [])[-1:],
                }
                for im in res["images"]
            ],
            "failed": res["failed"],
            "skipped": res.get("skipped", []),
            "note": res["note"],
        }
        # every image not used is named on stderr, also with --json
        for f in res["failed"]:
            con.print(f"failed: {f['path']}: {f['error']}", highlight=False)
        for f in res.get("skipped", []):
            con.print(f"skipped: {f['path']}: {f['reason']}", highlight=False)
        if json_:
            typer.echo(json.dumps(summary))
        else:
            for im in summary["images"]:
                a = im["angle_error_deg"]
                ang = f", angle error {a[0]:.3f} -> {a[-1]:.3f} deg" if len(a) == 2 else ""
                con.print(f"{im['path']}: {im['n_assigned']} of {im['n_markers']} markers assigned{ang}")
            con.print(res["note"])
            con.print(f"wrote {out}", highlight=False)
