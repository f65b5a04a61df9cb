"""The ``microcal init`` command: start a ``dataset.json`` for a folder of
images, or check one and say what each command will do with each image."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

__all__ = ["register"]


def _print_check(rep: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(soft_wrap=False)
    tab = Table(title=f"{rep['dataset']} ({rep['kind']}): images")
    for name in ("image", "role", "size px", "target", "problems"):
        tab.add_column(name, overflow="fold", no_wrap=name in ("image", "role", "size px"))
    for r in rep["images"]:
        tab.add_row(r["path"], r["role"], r["size"] or "-", r["target"], "; ".join(r["problems"]) or "-")
    con.print(tab)
    roles: dict = {}
    for r in rep["images"]:
        roles.setdefault(r["role"], [0, r["used_by"]])[0] += 1
    tab = Table(title="what each command does with them")
    tab.add_column("role", no_wrap=True)
    tab.add_column("images", justify="right", no_wrap=True)
    tab.add_column("used by", overflow="fold")
    for role, (n, used) in roles.items():
        tab.add_row(role, str(n), used)
    con.print(tab)
    err = Console(stderr=True, soft_wrap=True)
    for n in rep["notes"]:
        err.print(f"note: {n}", highlight=False)
    for p in rep["problems"]:
        err.print(f"problem: {p}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``init`` to the microcal app."""

    @app.command("init")
    def init_cmd(
        folder: Path = typer.Argument(..., help="folder of images (dataset.json is written there)"),
        kind: str = typer.Option("perspective", "--kind", help="perspective | telecentric"),
        target: Optional[str] = typer.Option(
            None, "--target", "-t",
            help="built-in target name or target file (a path from the current directory); "
                 "default: the folder's calibration_target.yaml or other target file"),
        role: Optional[str] = typer.Option(
            None, "--role", help="every image's role [default: calibration (perspective), other (telecentric)]"),
        stage_csv: Optional[Path] = typer.Option(
            None, "--stage-csv", help="CSV with columns path,x_mm,y_mm and/or path,focus_um"),
        check: bool = typer.Option(False, "--check", help="validate FOLDER/dataset.json and list what each "
                                                          "command does with each image"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing dataset.json"),
        json_out: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    ) -> None:
        """Start a dataset: write a commented dataset.json for a folder of images.

        Example: microcal init my_images --target calibration_target.yaml && microcal init --check my_images
        """
        import json

        from rich.console import Console

        from microcal.errors import InputError
        from microcal.io import to_jsonable
        from microcal.pipeline.init import check_dataset, init_dataset

        con = Console(stderr=True, soft_wrap=True)
        if check:
            rep = check_dataset(folder)
            if json_out:
                typer.echo(json.dumps(to_jsonable(rep)))
            else:
                _print_check(rep)
            if not rep["ok"]:
                raise InputError(f"{folder / 'dataset.json'}: {len(rep['problems'])} problem(s), the first: "
                                 f"{rep['problems'][0]}")
            if not json_out:
                con.print(f"{folder / 'dataset.json'}: ok", highlight=False)
            return
        path, man = init_dataset(folder, kind, target=target, role=role, stage_csv=stage_csv, overwrite=overwrite)
        if json_out:
            typer.echo(json.dumps(to_jsonable(man)))
            return
        imgs = man["images"]
        w, h = man["camera"]["image_size"]
        con.print(f"wrote {path}: {len(imgs)} images ({w}x{h} px, {man['camera']['bit_depth']}-bit), "
                  f"role {imgs[0]['role']}, target "
                  f"{man.get('target') or ('none (board images)' if imgs[0]['role'] == 'inspection' else 'NOT SET')}",
                  highlight=False)
        for c in man["_comments"]:
            if c.isupper() or c.startswith(("NO ", "THE ")):
                con.print(f"warning: {c}", highlight=False)
        con.print(f"edit it, then: microcal init --check {folder}", highlight=False)
