"""The ``microcal detect`` command: markers of a dataset or of images as JSON."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add ``detect`` to the microcal app."""

    @app.command("detect")
    def detect(
        inputs: List[Path] = typer.Argument(..., help="A dataset folder (with dataset.json), an image folder, or image files."),
        target: Optional[str] = typer.Option(None, "--target", "-t",
                                             help="built-in name (microcal info) or target file, a path from the current directory "
                                                                  "(default: the dataset's, or the folder's calibration_target.yaml)."),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write the markers JSON here."),
        overlay: Optional[Path] = typer.Option(None, "--overlay", help="Write PNG overlays with the markers into this folder."),
        method: str = typer.Option("ellipse", "--method", help="Centre estimator: ellipse | centroid."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing output files (never the inputs)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    ) -> None:
        """Find the markers of a dot field (or a chessboard's corners) in each image.

        Example: microcal detect data/sim --target stepped-field --out markers.json --overlay overlays/
        """
        import json

        from rich.console import Console

        from microcal.errors import InputError
        from microcal.io import check_outputs, write_json
        from microcal.pipeline.detect import detect_dataset

        con = Console(stderr=True, soft_wrap=True)
        check_outputs(out, inputs=list(inputs), overwrite=overwrite)
        if method not in ("ellipse", "centroid"):
            raise InputError(f"--method: expected 'ellipse' or 'centroid', got {method!r}")
        src = inputs[0] if len(inputs) == 1 else list(inputs)
        from microcal.pipeline.init import resolve_target_option

        target = resolve_target_option(target)  # a file path is taken from the current directory

        def progress(i, n, p):
            con.print(f"[{i + 1}/{n}] {p}", highlight=False)

        res = detect_dataset(src, target=target, overlay_dir=overlay, progress=progress, method=method,
                             overwrite=overwrite, outputs_not=[out])
        if out is not None:
            write_json(out, res)
        summary = {
            "n_images": res["n_images"], "n_failed": res["n_failed"], "out": None if out is None else str(out),
            "markers_per_image": {d["path"]: len(d.get("markers", [])) for d in res["images"]},
        }
        for d in res["images"]:
            if "error" in d:
                con.print(f"failed: {d['path']}: {d['error']}", highlight=False)
            elif "skipped" in d:
                con.print(f"skipped: {d['path']}: {d['skipped']}", highlight=False)
        bad = sum(1 for d in res["images"] if "error" in d or "skipped" in d)
        if bad:
            con.print(f"{bad} of {res['n_images']} images without markers (named above)", highlight=False)
        if as_json:
            typer.echo(json.dumps(res if out is None else summary))
        else:
            for d in res["images"]:
                if "markers" in d and "error" not in d:
                    kinds = {}
                    for m in d["markers"]:
                        kinds[m["kind"]] = kinds.get(m["kind"], 0) + 1
                    con.print(f"{d['path']}: {len(d['markers'])} markers {kinds} (scale {d['scale']}, "
                              f"{d['timings_s'].get('total_s', 0):.2f} s)", highlight=False)
