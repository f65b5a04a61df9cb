"""The ``microcal inspect`` command: solder-paste deposits of a board dataset
measured with a calibrated camera against the print program."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _checked_options(origin: str, blur_um, tile_mm, fiducial_search_mm: float, stage_repeat_um,
                     both_fiducial_options: bool, bit_depth=None, glare_highpass_um: str = "auto",
                     cell_um: float = 10.0):
    """The inspect command's options checked before minutes of work (one
    line naming the option and what was expected), and the board origin."""
    from microcal.errors import InputError
    from microcal.schemas import STAGE_REPEAT_MAX_UM

    org = None
    if origin:
        try:
            org = [float(v) for v in origin.split(",")]
            assert len(org) == 2
        except (ValueError, AssertionError):
            raise InputError(f"--board-origin: expected X,Y in mm, got {origin!r}") from None
    if blur_um is not None and not (0.0 <= blur_um < 100.0):
        raise InputError(f"--blur-um: expected the blur's standard deviation in um, 0 to 100, got {blur_um!r}")
    if tile_mm is not None and not (0.0 <= tile_mm < float("inf")):
        raise InputError(f"--tile-mm: expected a tile side in mm (0: one area), got {tile_mm!r}")
    if not (0.0 < fiducial_search_mm < float("inf")):
        raise InputError(f"--fiducial-search-mm: expected a radius in mm > 0, got {fiducial_search_mm!r}")
    if stage_repeat_um is not None and not (0.0 <= stage_repeat_um < STAGE_REPEAT_MAX_UM):
        raise InputError(f"--stage-repeat-um: expected the stage's repeatability in um, 0 to "
                         f"{STAGE_REPEAT_MAX_UM:g}, got {stage_repeat_um!r}")
    if both_fiducial_options:
        raise InputError("--fiducials and --no-fiducials: give one or the other")
    glare = None
    if str(glare_highpass_um).strip().lower() != "auto":
        try:
            glare = float(glare_highpass_um)
            assert 0.0 <= glare <= 1000.0
        except (ValueError, AssertionError):
            raise InputError(f"--glare-highpass-um: expected auto, or a high-pass sigma in um, 0 (never) to "
                             f"1000, got {glare_highpass_um!r}") from None
    if not (1.0 <= cell_um <= 100.0):
        raise InputError(f"--cell-um: expected the height map's cell in um, 1 to 100, got {cell_um!r}")
    if bit_depth is not None and not 8 <= bit_depth <= 16:
        raise InputError(f"--bit-depth: expected the sensor's bits per grey level, 8 to 16, got {bit_depth!r}")
    return org, glare


def register(app: typer.Typer) -> None:
    """Add ``microcal inspect`` to ``app``."""

    @app.command("inspect")
    def inspect(
        data: Path = typer.Argument(..., help="Board dataset folder (dataset.json + images with stage_xy_mm)."),
        camera: Path = typer.Option(..., "--camera", help="Camera model JSON from `microcal calibrate`."),
        program: Path = typer.Option(None, "--program", help="Print program CSV or JSON (id,x_mm,y_mm,volume_nl,"
                                                              "diameter_um); default: the dataset's board.program."),
        out: Path = typer.Option(..., "--out", help="New output folder (existing files are never overwritten)."),
        origin: str = typer.Option("", "--board-origin", help="X,Y: the board frame's origin in the stage "
                                                               "frame, mm (default: the dataset's)."),
        fiducials: Path = typer.Option(None, "--fiducials", help="The board's fiducials, CSV id,x_mm,y_mm,"
                                       "diameter_um or JSON (board frame); the board's origin, rotation and (three "
                                       "or more) scale are measured on them. Default: the program's, else the dataset's "
                                       "board.fiducials."),
        no_fiducials: bool = typer.Option(False, "--no-fiducials", help="Use no fiducials: the board origin "
                                          "as given."),
        fiducial_search_mm: float = typer.Option(0.5, "--fiducial-search-mm", help="How far from where the "
                                                 "given origin puts it a fiducial is looked for, mm."),
        rigid_placement: bool = typer.Option(False, "--rigid-placement", help="Place the board on its fiducials "
                                             "by origin and rotation only (default: with three or more "
                                             "fiducials its scale, a PCB's shrink or stretch, too)."),
        stage_repeat_um: float = typer.Option(None, "--stage-repeat-um", help="The stage's repeatability, um "
                                              "(standard deviation per axis, from its specification): the share "
                                              "of its errors the image registration cannot correct goes into "
                                              "each centre's uncertainty. Default: the dataset's "
                                              "board.stage_repeat_um, else what the registration measures."),
        missing_pct: float = typer.Option(25.0, "--missing-pct", help="Below this volume (%): missing."),
        insufficient_pct: float = typer.Option(50.0, "--insufficient-pct", help="Below this volume (%): insufficient."),
        excess_pct: float = typer.Option(150.0, "--excess-pct", help="Above this volume (%): excess."),
        offset_fraction: float = typer.Option(0.5, "--offset-fraction", help="Centroid offset beyond this "
                                                                             "fraction of the diameter: offset."),
        missing_texture_dn: float = typer.Option(5.0, "--missing-texture-dn", help="A footprint whose median "
                                                 "grey-level sd (DN) is below this has no paste: missing (0: off)."),
        guard: float = typer.Option(3.0, "--guard", help="Coverage factor k of the guard bands: a deposit "
                                    "passes only when its reading +- k standard uncertainties lies inside the "
                                    "window (0: the plain window)."),
        max_u_pct: float = typer.Option(5.0, "--max-u-pct", help="A reading inside the volume window but within "
                                        "the guard band whose standard uncertainty (% of the programmed volume) "
                                        "exceeds this is flagged 'uncertain' (measure it again), not judged "
                                        "against the nearer limit (0: off)."),
        blur_um: float = typer.Option(None, "--blur-um", help="The blur's standard deviation on the board, um "
                                      "(optics and pixel together); the cap fit undoes the low reading it causes "
                                      "on curved deposits. Default: the camera's own measurement on the "
                                      "calibration plate's dot rims (camera.json 'blur'); 0: not corrected."),
        bit_depth: int = typer.Option(None, "--bit-depth", help="Bits per grey level of 16-bit images (e.g. 12 "
                                      "for 12-bit data in 16-bit files). Default: the dataset's "
                                      "camera.bit_depth, else the fewest that hold the largest grey level."),
        glare_highpass_um: str = typer.Option("auto", "--glare-highpass-um", help="Shiny paste: fit the "
                                              "deposits of 0.6 mm or more on the images high-passed at this "
                                              "sigma, um (against a specular glow; it costs some accuracy on "
                                              "matte paste). auto: at 120 um where the first fits find the "
                                              "paste shiny (the views' smooth disagreement over the caps), "
                                              "else not; 0: never."),
        cell_um: float = typer.Option(10.0, "--cell-um", help="Height map cell, um."),
        tile_mm: float = typer.Option(None, "--tile-mm", help="Inspect the board in square tiles of this side, "
                                      "mm, each with the images that reach it (memory stays at a tile's). "
                                      "Default: tiles only when the whole board would not fit in half the "
                                      "memory available; 0: never."),
        sgbm_only: bool = typer.Option(False, "--sgbm-only", help="StereoSGBM alone, no refinement (the peer)."),
        dense_only: bool = typer.Option(False, "--dense-only", help="The dense height map's figures, no "
                                                                   "per-deposit cap fit."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    ):
        """Measure every deposit's volume, height, area and offset; flag the bad ones.

        Example: microcal inspect board/ --camera camera.json --program board/deposits.csv --out inspection/
        """
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from microcal.inspect import Thresholds
        from microcal.io import to_jsonable
        from microcal.pipeline.inspect import check_output_folder, inspect_dataset, write_outputs

        org, glare = _checked_options(origin, blur_um, tile_mm, fiducial_search_mm, stage_repeat_um,
                               no_fiducials and fiducials is not None, bit_depth, glare_highpass_um, cell_um)
        check_output_folder(out)          # before minutes of work, not after
        th = Thresholds(missing_pct=missing_pct, insufficient_pct=insufficient_pct, excess_pct=excess_pct,
                        offset_fraction=offset_fraction, missing_texture_dn=missing_texture_dn, guard=guard,
                        max_u_pct=max_u_pct)
        con = Console(stderr=True)
        with Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                      console=con, transient=True) as bar:
            task = bar.add_task("inspect", total=1.0)
            run = inspect_dataset(data, camera, program, thresholds=th, cell_mm=cell_um * 1e-3,
                                  refine=not sgbm_only, fit=not dense_only, board_origin_mm=org,
                                  blur_mm=None if blur_um is None else blur_um * 1e-3, tile_mm=tile_mm,
                                  fiducials=False if no_fiducials else fiducials,
                                  fiducial_search_mm=fiducial_search_mm, stage_repeat_um=stage_repeat_um,
                                  placement_scale=False if rigid_placement else None, bit_depth=bit_depth,
                                  glare_highpass_mm=None if glare is None else 1e-3 * glare,
                                  progress=lambda step, f: bar.update(task, description=step,
                                                                      completed=f))
        for w in run.get("warnings", []):
            typer.echo(f"warning: {w}", err=True)
        files = write_outputs(out, run, {"camera": str(camera), "thresholds": th.__dict__})
        res = {"out": str(out), "files": files, **run["summary"], "timing_s": run["timing_s"]}
        if json_out:
            typer.echo(json.dumps(to_jsonable(res)))
        else:
            s = run["summary"]
            con.print(f"{s['deposits']} deposits, {s['flagged']} flagged "
                      f"({', '.join(f'{k} {v}' for k, v in s['flags'].items() if v)}); wrote {out}/")

    app.command("repeatability")(repeatability)


def repeatability(
    inspections: list[Path] = typer.Argument(..., help="Two or more folders written by `microcal inspect` "
                                             "of one board (or their deposits.json)."),
    out: Path = typer.Option(None, "--out", help="New folder for repeatability.json and .csv (default: "
                             "print only)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
):
    """The repeatability of inspections of one board: each deposit's spread over the runs, pooled, against
    the uncertainty the runs stated.

    Example: microcal repeatability run1/ run2/ run3/ --out repeatability/
    """
    from microcal.io import to_jsonable
    from microcal.pipeline.repeatability import repeatability_study

    res = repeatability_study(inspections, out)
    p = res["pooled"]
    summary = {"runs": len(res["runs"]), "deposits": p["deposits"], "left_out": res["left_out"],
               "pooled": p, "by_volume_nl": res["by_volume_nl"], "flag_changes": res["flag_changes"],
               **({"placement": res["placement"]} if "placement" in res else {}),
               **({"out": str(out)} if out is not None else {})}
    if json_out:
        typer.echo(json.dumps(to_jsonable(summary)))
        return
    typer.echo(f"{len(res['runs'])} runs, {p['deposits']} deposits measured alike in every run "
               f"({res['left_out']} left out, missing or not seen; {p['not_pooled']} bridged): volume sd {p['sd_volume_pct']:.2f} % of the programmed volume "
               f"(P/T {p['p_to_t_volume']:.3f}), height sd {p['sd_height_um']:.2f} um, centroid sd "
               f"{p['sd_centroid_um']:.2f} um; sd / stated u (less the calibration's share) "
               f"{p['sd_over_u_volume']:.2f} (1: honest), centroid {p['sd_over_u_centroid']:.2f}")
    for nl, q in res["by_volume_nl"].items():
        typer.echo(f"  {nl} nl ({q['deposits']}): volume sd {q['sd_volume_pct']:.2f} %, stated u "
                   f"{q['u_volume_random_pct']:.2f} %, height sd {q['sd_height_um']:.2f} um, centroid sd "
                   f"{q['sd_centroid_um']:.2f} um")
    if "placement" in res:
        q = res["placement"]
        typer.echo(f"placement on the fiducials over the runs: origin sd {q['sd_origin_um'][0]:.2f} / "
                   f"{q['sd_origin_um'][1]:.2f} um, rotation sd {q['sd_rotation_deg']:.4f} deg (the clamp's, when "
                   f"re-clamped), scale sd {q['sd_scale_ppm']:.1f} ppm"
                   + (f" (stated u {q['u_scale_ppm']:.1f} ppm, sd / u {q['sd_over_u_scale']:.2f})"
                      if "u_scale_ppm" in q else ""))
    if res["flag_changes"]:
        typer.echo(f"flags differ between runs on {len(res['flag_changes'])} deposit(s): ids "
                   f"{', '.join(map(str, res['flag_changes'][:20]))}")
    if out is not None:
        typer.echo(f"wrote {out}/")
