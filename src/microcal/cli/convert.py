"""The ``microcal convert`` command: a camera model from one tool's format
to another's (microcal JSON, OpenCV YAML, mrcal .cameramodel, ROS
CameraInfo YAML), with the residual when a lens model must be fitted."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add ``convert`` to the microcal app."""

    @app.command("convert")
    def convert_cmd(
        src: Path = typer.Argument(..., help="camera model file to read"),
        dst: Path = typer.Argument(..., help="camera model file to write (not overwritten unless --overwrite)"),
        from_: Optional[str] = typer.Option(None, "--from", help="microcal | opencv | mrcal | ros "
                                                                 "[default: from the file name and content]"),
        to: Optional[str] = typer.Option(None, "--to", help="microcal | opencv | mrcal | ros "
                                                            "[default: from the name: .json, .yml, .cameramodel, "
                                                            "*ros*.yaml]"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace DST if it exists"),
        json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    ) -> None:
        """Convert a camera model between microcal, OpenCV, mrcal and ROS formats.

        Example: microcal convert camera.json camera.cameramodel
        """
        import json

        from rich.console import Console

        from microcal.export import FORMATS, format_of, read_model, write_model

        con = Console(stderr=True, soft_wrap=True)
        fin = format_of(src, from_)
        fout = format_of(dst, to)
        cam = read_model(src, fin)
        res = write_model(dst, cam, fout, overwrite=overwrite)
        out = {"from": fin, "to": fout, "src": str(src), "out": str(dst), "conversion_residual_px": res}
        if json_out:
            typer.echo(json.dumps(out))
            return
        how = (f"lens fitted to the OpenCV form: max residual {res:.3g} px over the image" if res
               else "exact")
        con.print(f"wrote {dst} ({FORMATS[fout]}) from {src} ({fin}); {how}", highlight=False)
