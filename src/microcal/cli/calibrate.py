"""The ``microcal calibrate`` and ``microcal evaluate`` commands: a dataset ->
camera model JSON (+ OpenCV YAML), and a camera model -> glass-field errors."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def _opencv_yaml(path: Path, cam: dict) -> None:
    from microcal.camera.rig import CalibrationResult
    from microcal.io import write_opencv_yaml

    res = CalibrationResult.from_dict(cam)
    write_opencv_yaml(path, res.camera(0))


def calibrate_cmd(
    dataset: Path = typer.Argument(..., help="dataset folder (with dataset.json)"),
    method: str = typer.Option("mcco", "--method", "-m",
                               help="dlt | sc | mc | mcco | mcco-joint | zhang | sc2d"),
    lens: Optional[str] = typer.Option(
        None, "--lens", "-k",
        help="none | k1 | k1-k2 | k1-k3 | k1-k4 | k1-k2-t1-t2 | k1-k4-t1-t2 | opencv "
             "[default: none for dlt, k1-k2 otherwise]"),
    out: Path = typer.Option(Path("camera.json"), "--out", "-o", help="camera model JSON"),
    opencv_yaml: Optional[Path] = typer.Option(None, "--opencv-yaml",
                                               help="also write OpenCV FileStorage YAML"),
    use_stage: bool = typer.Option(False, "--use-stage",
                                   help="cameras differ only by the recorded stage moves"),
    conic: bool = typer.Option(False, "--conic", help="fit projected circle outlines' centres"),
    field_sd_um: float = typer.Option(
        5.0, "--field-sd-um", min=0.0,
        help="calibration field's manufacturing tolerance (um per coordinate): the "
             "standard deviations count it, mcco-joint weighs its prior by it"),
    correspondences: Optional[Path] = typer.Option(
        None, "--correspondences", help="reuse a `microcal correspond` JSON"),
    force: bool = typer.Option(False, "--force",
                               help="write a result that fails its sanity checks, marked as failed"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing output files."),
    json_: bool = typer.Option(False, "--json", help="print the camera model JSON on stdout"),
) -> None:
    """Calibrate a normal-case camera (H Sec. 2.5).

    Example: microcal calibrate data/sim10 --method mcco --lens k1-k2 --out camera.json
    """
    import json

    from rich.console import Console

    from microcal.io import check_outputs, read_json, to_jsonable, write_json
    from microcal.pipeline.perspective import calibrate_dataset

    from microcal.pipeline.perspective import check_options

    con = Console(stderr=True, soft_wrap=True)
    lens = check_options(method, lens, use_stage=use_stage, conic=conic)
    check_outputs(out, inputs=[dataset, correspondences], overwrite=overwrite)
    check_outputs(opencv_yaml, inputs=[dataset, correspondences, out], overwrite=overwrite,
                  option="--opencv-yaml")
    corr = read_json(correspondences, schema="correspondences") if correspondences else None
    con.print(f"calibrating {dataset} with {method}, lens {lens}", highlight=False)
    cam = calibrate_dataset(dataset, method, lens, use_stage=use_stage, conic=conic,
                            correspondences=corr, field_sd_um=field_sd_um, force=force)
    for w in cam.get("warnings", []):
        con.print(f"warning: {w}", highlight=False)
    for im in cam.get("images_not_used", []):
        con.print(f"not used: {im['path']}: {im['reason']}", highlight=False)
    write_json(out, cam)
    if cam.get("status") == "failed":
        con.print(f"[red]written marked as failed[/red] (--force): {'; '.join(cam['failed_checks'])}")
    if opencv_yaml is not None:
        _opencv_yaml(opencv_yaml, cam)
        # said on stderr even with --json, so a script's log shows it
        con.print(f"wrote {opencv_yaml} (OpenCV FileStorage YAML)", highlight=False)
    if json_:
        typer.echo(json.dumps(to_jsonable(cam)))
        return
    K = cam["K"]
    r = cam["repro_error_px"]
    con.print(f"K px: fx {K[0][0]:.3f}  fy {K[1][1]:.3f}  cx {K[0][2]:.3f}  cy {K[1][2]:.3f} "
              "(principal distance fx, fy; principal point cx, cy)", highlight=False)
    std = cam.get("std", {}) or {}
    # 1-sigma in the ecosystem's names (older files name them as H does: cx, cy, hx, hy)
    names = (("fx", "fx"), ("fy", "fy"), ("cx", "cx"), ("cy", "cy")) if "fx" in std else \
        (("fx", "cx"), ("fy", "cy"), ("cx", "hx"), ("cy", "hy"))
    if any(k in std for _, k in names):
        con.print("1-sigma px: " + "  ".join(f"{n} {std[k]:.3g}" for n, k in names if k in std), highlight=False)
    d = cam["distortion"]
    con.print(f"distortion ({d['convention']}, on normalised coordinates): k "
              f"[{', '.join(f'{v:.6g}' for v in d['k'])}]  t [{', '.join(f'{v:.6g}' for v in d['t'])}]",
              highlight=False)
    for p in cam["poses"]:
        con.print(f"  {p['path']}: reprojection rms {p.get('rms_px', float('nan')):.4f} px", highlight=False)
    con.print(f"reprojection error: mean {r['mean']:.4f} px, rms {r['rms']:.4f} px; "
              f"solver: {cam['solver']['message']}", highlight=False)
    b = cam.get("blur")
    if b:
        con.print("imaging blur on the dot rims (sigma, pixel area included): " + ", ".join(
            f"{s:.3f} px at depth {z:.3f} mm ({n} dots)" for z, s, n in
            zip(b["depth_mm"], b["sigma_px"], b.get("n_dots") or [0] * len(b["depth_mm"]))), highlight=False)
    con.print(f"wrote {out} (camera model JSON)", highlight=False)


def evaluate_cmd(
    dataset: Path = typer.Argument(..., help="dataset folder with glass-field images"),
    camera: Path = typer.Option(..., "--camera", "-c", help="camera model JSON"),
    correspondences: Optional[Path] = typer.Option(
        None, "--correspondences", help="reuse a `microcal correspond` JSON"),
    field_sd_um: Optional[float] = typer.Option(
        None, "--field-sd-um", min=0.0,
        help="glass field's tolerance (um per axis) for the predicted error "
             "[default: the manifest's evaluation_field_sd_um]"),
    json_: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
) -> None:
    """Reconstruction error of the glass field (H Sec. 2.6).

    Example: microcal evaluate data/sim10 --camera camera.json --json
    """
    import json

    from rich.console import Console

    from microcal.io import read_json, to_jsonable
    from microcal.pipeline.perspective import evaluate_dataset

    con = Console(stderr=True, soft_wrap=True)
    corr = read_json(correspondences, schema="correspondences") if correspondences else None
    res = evaluate_dataset(dataset, camera, correspondences=corr,
                           field_sd_um=field_sd_um)
    for im in res.get("images_not_used", []):
        con.print(f"not used: {im['path']}: {im['reason']}", highlight=False)
    if json_:
        typer.echo(json.dumps(to_jsonable(res)))
        return
    e = res["recon_error_um"]
    r = res["repro_error_px"]
    con.print(f"recon error (evaluation field, aligned): mean {e['mean']:.3f} um, rms {e['rms']:.3f} um, "
              f"rms xy {e['xy']:.3f} um, rms z {e['z']:.3f} um ({e['n_points']} points)", highlight=False)
    con.print(f"reprojection error: mean {r['mean']:.4f} px, rms {r['rms']:.4f} px", highlight=False)
    p = res.get("predicted_um")
    if p:
        parts = []
        if "calibration_rms_um" in p:
            parts.append(f"calibration {p['calibration_rms_um']:.3f}")
        parts.append(f"image noise {p['noise_rms_um']:.3f} at {p['sigma_px']:.3f} px")
        if "field_rms_um" in p:
            parts.append(f"glass field {p['field_rms_um']:.3f}")
        con.print(f"predicted recon error: rms {p['rms_um']:.3f} um (terms, rms um: {', '.join(parts)})",
                  highlight=False)
        for why in p.get("unreliable_because", []):
            con.print(f"  prediction not reliable: {why}; see docs/calibration.md", highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``calibrate`` and ``evaluate`` to the microcal app."""
    app.command("calibrate")(calibrate_cmd)
    app.command("evaluate")(evaluate_cmd)
