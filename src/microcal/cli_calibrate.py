"""The ``microcal calibrate`` and ``microcal evaluate`` commands: a dataset ->
camera model JSON (+ OpenCV YAML), and a camera model -> glass-field errors."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def _opencv_yaml(path: Path, cam: dict) -> None:
    from microcal.calibrate.methods import CalibrationResult
    from microcal.io import write_opencv_yaml

    res = CalibrationResult.from_dict(cam)
    write_opencv_yaml(path, res.camera(0))


def register(app: typer.Typer) -> None:
    """Add ``calibrate`` and ``evaluate`` to the microcal app."""

    @app.command("calibrate")
    def calibrate_cmd(
        dataset: Path = typer.Argument(..., help="dataset folder (with dataset.json)"),
        method: str = typer.Option("mcco", "--method", "-m",
                                   help="dlt | sc | mc | mcco | mcco-joint | zhang | sc2d"),
        lens: str = typer.Option("k1-k2", "--lens", "-k",
                                 help="none | k1 | k1-k2 | k1-k3 | k1-k4 | k1-k4-t1-t2 | opencv"),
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

        con = Console(stderr=True)
        check_outputs(out, inputs=[dataset, correspondences], overwrite=overwrite)
        check_outputs(opencv_yaml, inputs=[dataset, correspondences, out], overwrite=overwrite,
                      option="--opencv-yaml")
        corr = read_json(correspondences, schema="correspondences") if correspondences else None
        con.print(f"calibrating {dataset} with {method}, lens {lens}")
        cam = calibrate_dataset(dataset, method, lens, use_stage=use_stage, conic=conic,
                                correspondences=corr, field_sd_um=field_sd_um, force=force)
        write_json(out, cam)
        if cam.get("status") == "failed":
            con.print(f"[red]written marked as failed[/red] (--force): {'; '.join(cam['failed_checks'])}")
        if opencv_yaml is not None:
            _opencv_yaml(opencv_yaml, cam)
        if json_:
            typer.echo(json.dumps(to_jsonable(cam)))
            return
        K = cam["K"]
        r = cam["repro_error_px"]
        con.print(f"K: cx {K[0][0]:.3f}  cy {K[1][1]:.3f}  hx {K[0][2]:.3f}  hy {K[1][2]:.3f} px")
        std = cam.get("std", {})
        if std:
            con.print("std: " + "  ".join(f"{k} {std[k]:.3g}" for k in ("cx", "cy", "hx", "hy") if k in std))
        con.print(f"distortion ({cam['distortion']['convention']}): k {cam['distortion']['k']} "
                  f"t {cam['distortion']['t']}")
        for p in cam["poses"]:
            con.print(f"  {p['path']}: rms {p.get('rms_px', float('nan')):.4f} px")
        con.print(f"repro error: mean {r['mean']:.4f} px, rms {r['rms']:.4f} px; "
                  f"solver: {cam['solver']['message']}")
        con.print(f"written {out}")

    @app.command("evaluate")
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

        con = Console(stderr=True)
        corr = read_json(correspondences, schema="correspondences") if correspondences else None
        res = evaluate_dataset(dataset, camera, correspondences=corr,
                               field_sd_um=field_sd_um)
        if json_:
            typer.echo(json.dumps(to_jsonable(res)))
            return
        e = res["recon_error_um"]
        r = res["repro_error_px"]
        con.print(f"recon error: mean {e['mean']:.3f} um, rms {e['rms']:.3f} um, "
                  f"xy {e['xy']:.3f} um, z {e['z']:.3f} um ({e['n_points']} points)")
        con.print(f"repro error: mean {r['mean']:.4f} px, rms {r['rms']:.4f} px")
        p = res.get("predicted_um")
        if p:
            con.print(f"predicted: rms {p['rms_um']:.3f} um (calibration "
                      f"{p.get('calibration_rms_um', float('nan')):.3f}, image noise "
                      f"{p['noise_rms_um']:.3f} um at {p['sigma_px']:.3f} px"
                      + (f", glass field {p['field_rms_um']:.3f} um" if "field_rms_um" in p else "")
                      + ")")
            if p.get("reliable") is False:
                con.print(f"  (not reliable: the principal distance is uncertain by "
                          f"{100 * p['principal_distance_rel_sd']:.1f} % > 1 %, where the linear "
                          "prediction overstates the error; see docs/calibration.md)")
