"""The ``microcal simulate`` sub-command: write simulated datasets
(perspective bench here; the telecentric bench from
:mod:`microcal.cli.telecentric`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from microcal.errors import InputError


def _parse_grid(grid: str) -> tuple[int, int]:
    try:
        a, b = grid.lower().replace("*", "x").split("x")
        nx, ny = int(a), int(b)
    except ValueError:
        raise InputError(f"--grid: expected NXxNY such as 3x3, got {grid!r}") from None
    if nx < 1 or ny < 1:
        raise InputError(f"--grid: expected positive counts, got {grid!r}")
    return nx, ny


def _parse_warp(warp: str) -> tuple[float, float, float]:
    """``--warp S,AMP,WAVELENGTH``: um within +-500, um within +-200, mm
    within 2-500 (a wavelength under 2 mm is no board warp: the deposit
    pitch is 1.5 mm)."""
    import math

    try:
        s_um, amp, wl = (float(v) for v in warp.split(","))
        assert all(math.isfinite(v) for v in (s_um, amp, wl))
        assert abs(s_um) <= 500 and abs(amp) <= 200 and 2 <= wl <= 500
    except (ValueError, AssertionError):
        raise InputError(f"--warp: expected S,AMP,WAVELENGTH (um within +-500, um within +-200, mm within 2-500) "
                         f"such as 40,20,10, got {warp!r}") from None
    return s_um, amp, wl


def perspective(
    out: Path = typer.Option(..., "--out", help="Folder to write (dataset.json, truth.json, PNGs)."),
    preset: str = typer.Option("10mm-5.9", "--preset", help="Lens preset of H Table 1, e.g. 10mm-5.9, 16mm-10.1, 25mm-16.2."),
    grid: str = typer.Option("", "--grid", help="Stage positions NXxNY (default 3x3; 2x2 with --quick)."),
    seed: int = typer.Option(0, "--seed", help="Seed: the same seed writes identical files."),
    step_mm: float = typer.Option(None, "--step-mm", help="Stage step in mm (default 25 % of the field of view)."),
    zhang_views: int = typer.Option(None, "--zhang-views", help="Number of chessboard images (default 10; 4 with --quick)."),
    no_artefacts: bool = typer.Option(False, "--no-artefacts", help="No dust, scratches or reflections."),
    quick: bool = typer.Option(False, "--quick", help="Small, fast variant (1024 x 1024 crop, 2x2 grid)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing, non-empty --out folder."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
):
    """Simulate H's normal-case bench: stepped field, glass field, chessboard.

    Calibration images of the 3D field and evaluation images of the glass
    field from a grid of x-y stage positions, chessboard images for the
    Zhang baseline (H Sec. 2.1), with truth.json.

    Example: microcal simulate perspective --preset 10mm-5.9 --grid 3x3 --out data/
    """
    import time

    from rich.console import Console

    from microcal import limits
    from microcal.io import atomic_folder
    from microcal.simulate.scenes import simulate_perspective

    con = Console(stderr=True, soft_wrap=True)
    g = _parse_grid(grid) if grid else None
    n_images = 2 * (g[0] * g[1] if g else 9) + (zhang_views or 10)
    if zhang_views is not None and zhang_views < 0:
        raise InputError(f"--zhang-views: expected a count >= 0, got {zhang_views}")
    limits.check("max_simulated_images", n_images, what="--grid and --zhang-views: images to simulate")
    from microcal.simulate.optics import get_preset

    get_preset(preset)  # an unknown preset is refused before the output folder is started
    t0 = time.perf_counter()
    with con.status(f"simulating {preset} into {out}"), atomic_folder(out, overwrite=overwrite) as tmp:
        simulate_perspective(tmp, preset=preset, grid=g, seed=seed, step_mm=step_mm,
                             artefacts=not no_artefacts, zhang_views=zhang_views, quick=quick)
    path = Path(out) / "dataset.json"
    manifest = json.loads(Path(path).read_text())
    roles: dict[str, int] = {}
    for im in manifest["images"]:
        roles[im["role"]] = roles.get(im["role"], 0) + 1
    res = {"dataset": str(path), "truth": str(Path(path).parent / "truth.json"),
           "preset": preset, "seed": seed, "images": roles,
           "elapsed_s": round(time.perf_counter() - t0, 2)}
    if json_out:
        typer.echo(json.dumps(res))
    else:
        con.print(f"wrote {path} ({', '.join(f'{v} {k}' for k, v in roles.items())}) "
                  f"in {res['elapsed_s']} s")


def board(
    out: Path = typer.Option(..., "--out", help="Folder to write (dataset.json, deposits.csv, truth.json, PNGs)."),
    preset: str = typer.Option("10mm-5.9", "--preset", help="Lens preset of H Table 1."),
    grid: str = typer.Option("2x2", "--grid", help="Stage positions NXxNY (at least two images)."),
    seed: int = typer.Option(0, "--seed", help="Seed: the same seed writes identical files."),
    step_mm: float = typer.Option(None, "--step-mm", help="Stage step in mm (default 25 % of the field of view)."),
    pitch_mm: float = typer.Option(1.5, "--pitch-mm", help="Deposit grid pitch, mm."),
    volumes: str = typer.Option("5,10,20,35,50", "--volumes", help="Programmed volumes to draw from, nl."),
    defect_rate: float = typer.Option(0.15, "--defect-rate", help="Fraction of deposits with a defect."),
    specular: float = typer.Option(0.0, "--specular", help="Specular lobe of the paste, DN (0: none)."),
    quick: bool = typer.Option(False, "--quick", help="Small, fast variant (512 x 512 crop)."),
    area: str = typer.Option("common", "--area", help="Deposits where every image sees ('common') or where two "
                             "images or more see ('union': the board grows with the grid)."),
    supersample: int = typer.Option(3, "--supersample", min=1, max=8,
                                    help="Rays per pixel along each axis (1: the pixel centre only)."),
    fiducials: bool = typer.Option(False, "--fiducials", help="Three fiducials (1 mm copper discs) at the "
                                   "deposit grid's corners instead of deposits: fiducials.csv."),
    noise_seed: int = typer.Option(None, "--noise-seed", help="The sensor noise and the stage's errors from this "
                                   "seed, the board from --seed: the same board imaged again."),
    placement: str = typer.Option("0,0,0", "--placement", help="DX,DY,DEG[,PPM]: the board clamped DX, DY um and "
                                  "DEG degrees off the origin the manifest gives, and PPM parts per million "
                                  "larger than its program (a PCB's stretch; truth.json board.placement)."),
    surface: str = typer.Option("0,0,0", "--surface", help="TX,TY,BOW: the bare board tilted TX, TY mrad about "
                                "x and y and bowed, the deposit area's corners BOW um below its centre (a board "
                                "not level in its clamp, a warped PCB; truth.json board.surface)."),
    warp: str = typer.Option("0,0,10", "--warp", help="S,AMP,WAVELENGTH: warps no quadratic describes, an "
                             "S-shape along x (the deposit area's left and right edges S um below and above its "
                             "middle) and a sinusoid of AMP um and WAVELENGTH mm along the diagonal (truth.json "
                             "board.surface)."),
    board_z_mm: float = typer.Option(0.0, "--board-z-mm", help="The board this far above the plane the bench "
                                     "focuses on and is calibrated for (mm; negative: below; truth.json "
                                     "board.z_mm)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
):
    """Simulate a PCB patch with jet-printed solder-paste deposits and defects.

    Images from the bench's stage grid (ray cast into the height field),
    the print program deposits.csv, truth.json and the true height map.

    Example: microcal simulate board --grid 2x2 --out board/
    """
    import time

    from rich.console import Console

    import numpy as np

    from microcal.simulate.board import simulate_board

    try:
        vols = [float(v) for v in volumes.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"--volumes: expected numbers in nl such as 5,10,50, got {volumes!r}") from None
    try:
        vals = [float(v) for v in placement.split(",")]
        assert len(vals) in (3, 4)
        dx, dy, deg, ppm = (vals + [0.0])[:4]
        assert all(np.isfinite(vals)) and abs(deg) <= 10 and abs(ppm) <= 10000
    except (ValueError, AssertionError):
        raise InputError(f"--placement: expected DX,DY,DEG[,PPM] (um, um, degrees within +-10, parts per million "
                         f"within +-10000) such as 120,-80,0.3,150, got {placement!r}") from None
    try:
        tx, ty, bow = (float(v) for v in surface.split(","))
        assert all(np.isfinite([tx, ty, bow])) and max(abs(tx), abs(ty)) <= 50 and abs(bow) <= 500
    except (ValueError, AssertionError):
        raise InputError(f"--surface: expected TX,TY,BOW (mrad within +-50, mrad, um within +-500) such as "
                         f"2,-1,20, got {surface!r}") from None
    s_um, wave_um, wave_mm = _parse_warp(warp)
    if not (np.isfinite(board_z_mm) and abs(board_z_mm) <= 3.0):
        raise InputError(f"--board-z-mm: expected a height in mm within +-3 such as 0.6, got {board_z_mm!r}")
    con = Console(stderr=True)
    t0 = time.perf_counter()
    with con.status(f"simulating a board into {out}"):
        path = simulate_board(out, preset=preset, grid=_parse_grid(grid), seed=seed, step_mm=step_mm,
                              pitch_mm=pitch_mm, volumes_nl=vols, defect_rate=defect_rate, specular=specular, quick=quick,
                              supersample=supersample, area=area, fiducials=fiducials, placement_um=(dx, dy),
                              placement_deg=deg, placement_ppm=ppm, noise_seed=noise_seed,
                              tilt_mrad=(tx, ty), bow_um=bow, s_um=s_um, wave_um=wave_um, wave_mm=wave_mm,
                              z_mm=board_z_mm)
    truth = json.loads((Path(path).parent / "truth.json").read_text())
    res = {"dataset": str(path), "truth": str(Path(path).parent / "truth.json"),
           "program": str(Path(path).parent / "deposits.csv"), "deposits": len(truth["deposits"]),
           "images": len(truth["images"]), "elapsed_s": round(time.perf_counter() - t0, 2)}
    if json_out:
        typer.echo(json.dumps(res))
    else:
        con.print(f"wrote {path} ({res['images']} images, {res['deposits']} deposits) in {res['elapsed_s']} s")


def telecentric(
    out: Path = typer.Option(..., "--out", help="Folder to write."),
    seed: int = typer.Option(0, "--seed", help="Seed: the same seed writes identical files."),
    quick: bool = typer.Option(False, "--quick", help="Small, fast variant."),
    ideal: bool = typer.Option(False, "--ideal", help="The earlier bench without the named error sources."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing, non-empty --out folder."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
):
    """Simulate the telecentric micro-vision bench (Q Sec. IV), its error sources on.

    Example: microcal simulate telecentric --out tele/ [--ideal]
    """
    from microcal.cli.telecentric import simulate_command

    res = simulate_command(out, seed, quick, ideal=ideal, overwrite=overwrite)
    if json_out:
        from microcal.io import to_jsonable

        if not isinstance(res, dict):
            res = {"dataset": str(res if res is not None else out)}
        typer.echo(json.dumps(to_jsonable(res)))


def scene(
    out: Path = typer.Option(..., "--out", help="Folder to write (dataset.json, truth.json, target.json, TIFFs)."),
    name: str = typer.Option("plate-frontal", "--scene", help="plate-frontal | plate-oblique | stepped-oblique | pitches-frontal | pitches-oblique."),
    target: str = typer.Option(None, "--target", help="Any dot target (built-in name or target file) instead of the scene's."),
    planes: int = typer.Option(7, "--planes", help="Number of planes along the target's normal."),
    seed: int = typer.Option(0, "--seed", help="Seed: the same seed writes identical files."),
    no_artefacts: bool = typer.Option(False, "--no-artefacts", help="No dust, scratches or reflections."),
    evaluation: int = typer.Option(0, "--evaluation", help="Evaluation images (0-5) of a second plate, the camera moved by a stage (for microcal evaluate)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
):
    """Simulate a fixed 16-bit camera looking at any dot target moved along its normal.

    Example: microcal simulate scene --scene plate-oblique --target plate.yaml --out plate/
    """
    from microcal.simulate.scenes import simulate_scene

    path = simulate_scene(out, name, target=target, seed=seed, n_planes=planes, artefacts=not no_artefacts,
                          n_evaluation=evaluation)
    if json_out:
        typer.echo(json.dumps({"dataset": str(path), "scene": name, "planes": planes}))
    else:
        typer.echo(f"wrote {path} ({planes} planes of scene {name})", err=True)


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` sub-app (``perspective``, ``board``, ``telecentric``) to ``app``."""
    sim = typer.Typer(help="Write simulated datasets with ground truth (truth.json).\n\n"
                           "Example: microcal simulate perspective --preset 10mm-5.9 "
                           "--grid 3x3 --out data/",
                      no_args_is_help=True)
    sim.command("perspective")(perspective)
    sim.command("board")(board)
    sim.command("telecentric")(telecentric)
    sim.command("scene")(scene)
    app.add_typer(sim, name="simulate")
