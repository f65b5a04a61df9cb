"""The ``microcal target`` commands: draw a target file (``show``), validate
it and say how the stages will use it (``check``), and write templates
(``new``)."""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

__all__ = ["register", "draw_target", "template"]

#: generators ``target new`` writes templates for
TEMPLATES = ("two-level-plate", "stepped-field", "glass-field", "hex-plate", "circle-grid")


def template(kind: str, **overrides) -> dict:
    """The ``{"target", "params"}`` mapping of a generator with every parameter
    at its default, ``overrides`` (None = keep) applied."""
    from microcal.errors import InputError
    from microcal.targets import _GENERATORS

    if kind not in TEMPLATES:
        raise InputError(f"target new: unknown kind {kind!r}; expected one of {list(TEMPLATES)}")
    fn = _GENERATORS[kind]
    params = {}
    for name, p in inspect.signature(fn).parameters.items():
        if p.default is inspect.Parameter.empty:
            params[name] = None
        else:
            params[name] = list(p.default) if isinstance(p.default, tuple) else p.default
    if kind == "circle-grid":
        params.update({"rows": 8, "cols": 10, "diameter": 1.5, "spacing": 2.5})
    for k, v in overrides.items():
        if v is None:
            continue
        if k not in params:
            raise InputError(f"target new {kind}: --{k.replace('_', '-')} does not apply "
                             f"(parameters: {', '.join(sorted(params))})")
        params[k] = v
    d = {"target": kind, "params": params}
    from microcal.targets import target_from_dict

    target_from_dict(d, where=f"target new {kind}")  # the template must load
    return d


def draw_target(target, path, *, ids: bool = True, title: str | None = None) -> None:
    """Draw a dot target to ``path`` (PNG): markers in their true shapes and
    sizes, coloured by level, ids, the origin and the +X / +Y axes, as seen
    by a camera looking at the target's front (Y up)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    from microcal.io import atomic_write
    from microcal.targets import marker_shape
    from microcal.targets.layout import dot_levels

    xyz = target.xyz
    levels, lev = dot_levels(xyz[:, 2])
    cmap = plt.get_cmap("viridis", max(len(levels), 2))
    span = float(np.max(np.ptp(xyz[:, :2], axis=0))) or 1.0
    fig, ax = plt.subplots(figsize=(9, 9 * max(0.4, min(2.5, np.ptp(xyz[:, 1]) / max(np.ptp(xyz[:, 0]), 1e-9)))))
    for r in range(len(target)):
        k, d, e = marker_shape(target, r)
        x, y = xyz[r, :2]
        col = cmap(lev[r] / max(len(levels) - 1, 1))
        if k == "dot":
            ax.add_patch(Circle((x, y), d / 2, color=col))
        elif k == "square":
            ax.add_patch(Polygon([(x - d / 2, y - d / 2), (x + d / 2, y - d / 2), (x + d / 2, y + d / 2),
                                  (x - d / 2, y + d / 2)], color=col, ec="red", lw=1.5))
        elif k == "triangle":
            ax.add_patch(Polygon([(x - d / 2, y - e / 3), (x + d / 2, y - e / 3), (x, y + 2 * e / 3)],
                                 color=col, ec="red", lw=1.5))
        else:
            w = e / 2
            ax.add_patch(Polygon([(x - d / 2, y - w), (x + d / 2, y - w), (x + d / 2, y + w), (x - d / 2, y + w)],
                                 color=col, ec="red", lw=1.0))
            ax.add_patch(Polygon([(x - w, y - d / 2), (x + w, y - d / 2), (x + w, y + d / 2), (x - w, y + d / 2)],
                                 color=col, ec="red", lw=1.0))
        if ids and (len(target) <= 400 or k != "dot"):
            ax.annotate(f"{int(target.ids[r])}" + ("" if k == "dot" else f" {k}"), (x, y), fontsize=5,
                        ha="center", va="top", xytext=(0, -0.6 * d / span * 500), textcoords="offset points",
                        color="red" if k != "dot" else "0.3")
    L = 0.12 * span
    ax.annotate("", xy=(L, 0), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": "red", "lw": 2})
    ax.annotate("", xy=(0, L), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": "green", "lw": 2})
    ax.text(L, 0, " +X", color="red", va="center")
    ax.text(0, L, "+Y", color="green", ha="center", va="bottom")
    ax.plot([0], [0], "k+", ms=14, mew=2)
    for i, z in enumerate(levels):
        ax.plot([], [], "o", color=cmap(i / max(len(levels) - 1, 1)), label=f"Z = {z:g} mm")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    m = 0.05 * span + float(np.max(target.diameter))
    ax.set_xlim(xyz[:, 0].min() - m, xyz[:, 0].max() + m)
    ax.set_ylim(xyz[:, 1].min() - m, xyz[:, 1].max() + m)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Y (mm)")
    ax.set_title(title or f"{target.name}: {len(target)} markers, front view (Y up)")
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=150, bbox_inches="tight")
    plt.close(fig)


def _load(spec):
    from microcal.errors import InputError
    from microcal.targets import DotTarget, load_target

    t = load_target(str(spec))
    if not isinstance(t, DotTarget):
        raise InputError(f"{spec}: a chessboard target has no dot layout to show or check")
    return t


def register(app: typer.Typer) -> None:
    """Add the ``target`` sub-app (``show``, ``check``, ``new``) to ``app``."""
    tg = typer.Typer(help="Draw, validate and template target files.\n\n"
                          "Example: microcal target new two-level-plate --pitch-mm 15 > plate.yaml",
                     no_args_is_help=True)

    @tg.command("show")
    def show(
        file: str = typer.Argument(..., help="A target file (YAML / JSON / BoofCV) or a built-in name."),
        out: Path = typer.Option(..., "--out", "-o", help="PNG to write."),
        no_ids: bool = typer.Option(False, "--no-ids", help="Leave the marker ids out."),
    ):
        """Draw a target (ids, kinds, levels in colour, origin and axes) to hold beside a photo of the plate.

        Example: microcal target show plate.yaml --out target.png
        """
        from microcal.errors import InputError

        if out.suffix.lower() != ".png":
            raise InputError(f"--out: expected a .png file, got {out}")
        if Path(file).exists() and out.resolve() == Path(file).resolve():
            raise InputError(f"--out {out}: that is the target file; refusing to overwrite it")
        t = _load(file)
        draw_target(t, out, ids=not no_ids)
        typer.echo(str(out), err=True)

    @tg.command("check")
    def check(
        file: str = typer.Argument(..., help="A target file or a built-in name."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    ):
        """Validate a target file; say which special-marker rule and lattice the stages will use.

        Example: microcal target check plate.yaml
        """
        from microcal.targets.layout import check_target

        t = _load(file)
        lay = check_target(t, where=str(file))
        res = {"target": t.name, "markers": len(t), "ok": True, **lay.summary()}
        if json_out:
            from microcal.io import to_jsonable

            typer.echo(json.dumps(to_jsonable(res)))
            return
        typer.echo(f"{file}: ok, {len(t)} markers ({res['dots']} dots) of target {t.name!r}")
        typer.echo(f"  lattice: {res['lattice']}, nearest-neighbour distance {res['pitch_mm']:g} mm, "
                   f"levels Z = {', '.join(f'{z:g}' for z in res['levels_z_mm'])} mm")
        for ll in res.get("level_lattices", []):
            typer.echo(f"  level Z = {ll['z_mm']:g} mm: its own {ll['lattice']} lattice, pitch {ll['pitch_mm']:g} mm, "
                       f"{ll['dots']} dots")
        for s in res["special_markers"]:
            typer.echo(f"  special marker: {s['kind']} at X={s['xy_mm'][0]:g}, Y={s['xy_mm'][1]:g} mm, "
                       f"on the level Z = {s['z_mm']:g} mm, {s['neighbours']} nearest dots")
        typer.echo(f"  special-marker rule: {res['special_rule']}")
        typer.echo(f"  orientation: {res['orientation']}")

    @tg.command("new")
    def new(
        kind: str = typer.Argument(..., help=f"One of: {', '.join(TEMPLATES)}."),
        pitch_mm: Optional[float] = typer.Option(None, "--pitch-mm", help="Dot pitch (mm)."),
        level_gap_mm: Optional[float] = typer.Option(None, "--level-gap-mm", help="Distance between the levels (mm)."),
        dot_diameter_mm: Optional[float] = typer.Option(None, "--dot-diameter-mm", help="Dot diameter (mm)."),
    ):
        """Write a target-file template (YAML) to stdout.

        Example: microcal target new two-level-plate --pitch-mm 15 --level-gap-mm 3 > plate.yaml
        """
        import yaml

        d = template(kind, pitch_mm=pitch_mm, level_gap_mm=level_gap_mm, dot_diameter_mm=dot_diameter_mm)
        typer.echo(f"# microcal target file: {kind} (edit the params; `microcal target check` validates it)")
        typer.echo(yaml.safe_dump(d, sort_keys=False, default_flow_style=None).rstrip())

    app.add_typer(tg, name="target")
