"""``microcal info``: the built-in targets, lens presets and telecentric presets."""

from __future__ import annotations

import json

import typer

from microcal import __version__


def register(app: typer.Typer) -> None:
    """Add ``microcal info`` to ``app``."""
    app.command()(info)


def info(json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout.")):
    """List the built-in targets, lens presets and telecentric presets.

    Example: microcal info --json
    """
    from microcal.targets import BUILTIN, load_target

    targets = {}
    for name in BUILTIN:
        t = load_target(name)
        targets[name] = {"markers": len(t), "layout": getattr(t, "layout", {})}
    out = {"version": __version__, "targets": targets}
    try:
        from microcal.simulate import optics

        keys = ("focal_mm", "spacer_mm", "magnification", "object_distance_mm", "principal_distance_px", "dof_um", "table_dof_um")
        out["lens_presets"] = {
            name: {k: v for k, v in p.to_dict().items() if k in keys} for name, p in optics.PRESETS.items()
        }
    except (ImportError, AttributeError):
        out["lens_presets"] = {}
    try:
        from microcal.simulate import telecentric as tsim

        out["telecentric_presets"] = tsim.presets_summary()
    except (ImportError, AttributeError):
        out["telecentric_presets"] = {}
    try:
        from microcal.targets import balls

        out["ball_targets"] = balls.builtin_summary()
    except (ImportError, AttributeError):
        pass
    from microcal.io import to_jsonable

    if json_out:
        typer.echo(json.dumps(to_jsonable(out)))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(f"microcal {__version__}")
    tab = Table(title="Built-in targets")
    tab.add_column("name")
    tab.add_column("markers", justify="right")
    for name, t in targets.items():
        tab.add_row(name, str(t["markers"]))
    con.print(tab)
    if out["lens_presets"]:
        short = {"focal_mm": "f mm", "spacer_mm": "spacer mm", "magnification": "magn.", "object_distance_mm": "object mm",
                 "principal_distance_px": "c px", "dof_um": "DOF um", "table_dof_um": "H DOF um"}
        tab = Table(title="Lens presets (H Table 1; DOF: ours, H's)")
        tab.add_column("preset", no_wrap=True)
        for k in short.values():
            tab.add_column(k, justify="right", no_wrap=True)

        def num(v):  # whole numbers stay whole (no 2.351e+…), at any width
            return str(v) if not isinstance(v, float) else (f"{v:.0f}" if abs(v) >= 1000 else f"{v:.4g}")

        for name, s in out["lens_presets"].items():
            tab.add_row(name, *[num(s.get(k, "")) for k in short])
        con.print(tab)
    tp = out["telecentric_presets"]
    if tp:
        tab = Table(title="Telecentric presets")
        for c in ("aperture", "PSF growth px/um", "min PSF sigma px", "true DOF um"):
            tab.add_column(c, justify="right", no_wrap=True)
        for name, a in (tp.get("apertures") or {}).items():
            tab.add_row(str(name), *[f"{a.get(k, float('nan')):.4g}" for k in ("k_px_per_um", "sigma_min_px", "true_dof_um")])
        con.print(tab)
        sen = tp.get("sensor") or {}
        con.print("sensor: " + ", ".join(f"{k} {v}" for k, v in sen.items())
                  + f"; ESW threshold {tp.get('esw_threshold_px')} px", soft_wrap=True)
