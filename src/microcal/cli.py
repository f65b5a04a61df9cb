"""The ``microcal`` command: parse arguments, call a pipeline, print results.

Thin by design: each stage registers its commands from its own
``microcal.cli_<stage>`` module, heavy imports happen inside the commands
(so ``microcal --help`` is quick), and every :class:`MicrocalError` becomes
one line on stderr with exit code 2.

Example::

    microcal demo --quick
    microcal simulate perspective --preset 10mm-5.9 --grid 3x3 --out data/
    microcal calibrate data/ --method mcco --lens k1-k2 --out camera.json
"""

from __future__ import annotations

import importlib
import json
import os
import sys

import typer

from . import __version__
from .errors import MicrocalError

app = typer.Typer(
    name="microcal",
    help=(
        "Calibrate and measure with normal-case ultra-close-range and telecentric cameras.\n\n"
        "Example: microcal demo --quick"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

#: The stage modules that add commands, in the order of the help text.
STAGES = ("simulate", "detect", "correspond", "calibrate", "telecentric", "inspect", "study", "report", "demo")


def _version(value: bool):
    if value:
        typer.echo(f"microcal {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
):
    """microcal: calibration for cameras ordinary tools cannot handle."""


@app.command()
def info(json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout.")):
    """List the built-in targets, lens presets and telecentric presets.

    Example: microcal info --json
    """
    from .targets import BUILTIN, load_target

    targets = {}
    for name in BUILTIN:
        t = load_target(name)
        targets[name] = {"markers": len(t), "layout": getattr(t, "layout", {})}
    out = {"version": __version__, "targets": targets}
    try:
        from .simulate import optics

        keys = ("focal_mm", "spacer_mm", "magnification", "object_distance_mm", "principal_distance_px", "dof_um", "table_dof_um")
        out["lens_presets"] = {
            name: {k: v for k, v in p.to_dict().items() if k in keys} for name, p in optics.PRESETS.items()
        }
    except (ImportError, AttributeError):
        out["lens_presets"] = {}
    try:
        from .simulate import telecentric as tsim

        out["telecentric_presets"] = tsim.presets_summary()
    except (ImportError, AttributeError):
        out["telecentric_presets"] = {}
    try:
        from .targets import balls

        out["ball_targets"] = balls.builtin_summary()
    except (ImportError, AttributeError):
        pass
    from .io import to_jsonable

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
        tab = Table(title="Lens presets (H Table 1)")
        tab.add_column("preset")
        for k in short.values():
            tab.add_column(k, justify="right")
        for name, s in out["lens_presets"].items():
            tab.add_row(name, *[f"{s[k]:.4g}" if isinstance(s.get(k), float) else str(s.get(k, "")) for k in short])
        con.print(tab)
    if out["telecentric_presets"]:
        con.print("Telecentric presets:", to_jsonable(out["telecentric_presets"]))


def _register_stages() -> list[str]:
    missing = []
    for stage in STAGES:
        try:
            mod = importlib.import_module(f"microcal.cli_{stage}")
        except ModuleNotFoundError as exc:
            if exc.name == f"microcal.cli_{stage}":
                missing.append(stage)
                continue
            raise
        mod.register(app)
    return missing


MISSING_STAGES = _register_stages()


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning user errors into one line and exit 2."""
    try:
        app(args=argv, standalone_mode=False)
    except MicrocalError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        print(f"microcal: error: {msg}", file=sys.stderr)
        return exc.exit_code
    except (typer.Exit, SystemExit) as exc:
        code = getattr(exc, "exit_code", None)
        if code is None:
            code = getattr(exc, "code", 0)
        return int(code or 0)
    except typer.Abort:
        print("microcal: aborted", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("microcal: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # click usage errors
        if hasattr(exc, "show") and hasattr(exc, "exit_code"):  # click/typer usage errors
            exc.show()
            return 2
        if os.environ.get("MICROCAL_DEBUG"):
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        print(
            f"microcal: internal error: {exc.__class__.__name__}: {first} "
            "(a bug: please report it; MICROCAL_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
