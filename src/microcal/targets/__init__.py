"""What is being looked at: dot fields, planar grids, chessboards (and balls,
in :mod:`microcal.targets.balls`), built-in or from a target file.

A target file (YAML or JSON) is either a generator with parameters::

    target: stepped-field          # or glass-field, circle-grid, chessboard
    params: {pitch_mm: 2.0, heights_mm: [0.0, 0.5], dot_diameter_mm: 0.6}

or an explicit marker list (what :meth:`DotTarget.to_dict` writes)::

    model: dot-target
    markers:
      - {id: 1, xyz_mm: [0, 0, 0], diameter_mm: 0.8, kind: dot}

(``lattice`` and ``level`` per marker are optional: the lattice and the
levels are derived from the coordinates, :mod:`microcal.targets.layout`),

or a BoofCV ``calibration_target.yaml`` (CIRCLE_GRID, CIRCLE_HEXAGONAL).
A user's measured field (CMM or structured-light scan) loads with
:func:`load_measured_coordinates` from CSV (``id,X,Y,Z`` in mm) or YAML /
JSON (``{points: [{id, X, Y, Z}]}``) and replaces the nominal coordinates.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from microcal.errors import InputError
from microcal.targets.dots import (
    ChessboardTarget,
    DotTarget,
    chessboard,
    circle_grid,
    glass_field,
    hex_plate,
    lattice_id,
    marker_shape,
    stepped_field,
    two_level_plate,
)
from microcal.targets.layout import TargetLayout, check_target, describe

__all__ = [
    "DotTarget",
    "ChessboardTarget",
    "stepped_field",
    "glass_field",
    "circle_grid",
    "chessboard",
    "lattice_id",
    "two_level_plate",
    "hex_plate",
    "marker_shape",
    "TargetLayout",
    "describe",
    "check_target",
    "BUILTIN",
    "load_target",
    "target_from_dict",
    "load_measured_coordinates",
    "save_target",
]

#: Built-in targets by name, each a zero-argument factory.
BUILTIN = {
    "stepped-field": stepped_field,
    "glass-field": glass_field,
    "chessboard": chessboard,
    "chessboard-9x6": lambda: chessboard(9, 6, 1.0),
    "two-level-plate": two_level_plate,
    "hex-plate": hex_plate,
    "boofcv-circle-regular": lambda: circle_grid(8, 10, diameter=1.5, spacing=2.5),
    "boofcv-circle-hexagonal": lambda: circle_grid(24, 28, diameter=1.0, spacing=1.2, hexagonal=True),
}

_GENERATORS = {
    "stepped-field": stepped_field,
    "glass-field": glass_field,
    "chessboard": chessboard,
    "circle-grid": circle_grid,
    "two-level-plate": two_level_plate,
    "hex-plate": hex_plate,
}


def _read_mapping(path: Path) -> dict:
    from microcal.io import read_text

    text = read_text(path, "target file")
    if not text.strip():
        raise InputError(f"{path}: target file is empty")
    try:
        if path.suffix.lower() == ".json":
            from microcal.io import parse_json_text

            return _mapping(parse_json_text(text, path), path)
        else:
            import yaml

            # BoofCV writes a header line of the form "key: value" without a
            # space-free issue, plain YAML otherwise
            data = yaml.safe_load(text)
    except InputError:
        raise
    except Exception as exc:  # yaml and json raise many kinds
        raise InputError(f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'} ({exc.__class__.__name__}: {str(exc).splitlines()[0]})") from None
    return _mapping(data, path)


def _mapping(data, path) -> dict:
    from microcal import limits
    from microcal.io import _depth

    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    if _depth(data, int(limits.get("max_json_depth"))) > limits.get("max_json_depth"):
        from microcal.errors import LimitError

        raise LimitError(f"{path}: nested deeper than the limit max_json_depth = {limits.get('max_json_depth')}")
    return data


def _boofcv(data: dict, where: str):
    cfg = data["boofcv.alg.fiducial.calib.ConfigCalibrationTarget"]
    try:
        grid = cfg["grid"]
        kind = cfg["type"]
        rows, cols = int(grid["numRows"]), int(grid["numCols"])
        size, dist = float(grid["shapeSize"]), float(grid["shapeDistance"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: BoofCV target lacks or mangles key {exc}") from None
    if kind == "CIRCLE_GRID":
        return circle_grid(rows, cols, diameter=size, spacing=dist)
    if kind == "CIRCLE_HEXAGONAL":
        return circle_grid(rows, cols, diameter=size, spacing=dist, hexagonal=True)
    if kind == "CHESSBOARD":
        return chessboard(cols - 1, rows - 1, dist)
    raise InputError(f"{where}: BoofCV target type {kind!r} is not supported (CIRCLE_GRID, CIRCLE_HEXAGONAL, CHESSBOARD)")


def _checked(t, where):
    """A dot target with special markers passes :func:`check_target` (else InputError naming ``where``)."""
    if isinstance(t, DotTarget) and np.any(t.kind != "dot"):
        check_target(t, where=where)
    return t


def target_from_dict(data: dict, *, where: str = "target"):
    """Build a target from a parsed target file (see the module docstring)."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a mapping, got {type(data).__name__}")
    from microcal.schemas import validate
    from microcal.targets.dots import split_holes

    data, _ = split_holes(data, where=where)  # holes are no markers (kind "hole" is not a marker kind)
    validate("target", data, where=where)
    if "boofcv.alg.fiducial.calib.ConfigCalibrationTarget" in data:
        return _boofcv(data, where)
    if "markers" in data:
        return _checked(DotTarget.from_dict(data, where=where), where)
    if "target" in data:
        gen = data["target"]
        if gen not in _GENERATORS:
            raise InputError(f"{where}: key 'target' names unknown generator {gen!r}; known: {sorted(_GENERATORS)}")
        params = data.get("params", {}) or {}
        if not isinstance(params, dict):
            raise InputError(f"{where}: key 'params' must be a mapping")
        # YAML lists -> tuples for the generators' tuple parameters
        params = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}
        try:
            t = _GENERATORS[gen](**params)
        except TypeError as exc:
            raise InputError(f"{where}: params: {exc}") from None
        return _checked(t, where)
    raise InputError(f"{where}: expected key 'target' (a generator with 'params') or 'markers' (an explicit list)")


def load_target(spec, *, base: Path | None = None):
    """A target from a built-in name, a target file, or an existing target.

    Parameters
    ----------
    spec : str, Path, DotTarget or ChessboardTarget
        A built-in name (``microcal info`` lists them), ``"chessboard:CxR:S"``
        (C x R inner corners of S mm squares), or the path of a target file.
    base : Path, optional
        Folder that relative file paths are taken from (a dataset's folder).
    """
    if isinstance(spec, (DotTarget, ChessboardTarget)):
        return spec
    if isinstance(spec, dict):
        return target_from_dict(spec)
    s = str(spec)
    if s in BUILTIN:
        return BUILTIN[s]()
    if s.startswith("chessboard:"):
        try:
            _, size, sq = s.split(":")
            c, r = size.lower().split("x")
            c, r, sq = int(c), int(r), float(sq)
        except ValueError:
            raise InputError(f"target {s!r}: expected 'chessboard:COLSxROWS:SQUARE_MM', e.g. 'chessboard:9x6:25'") from None
        from microcal.schemas import ChessboardParams, validate

        validate(ChessboardParams, {"cols": c, "rows": r, "square_mm": sq}, where=f"target {s!r}")
        return chessboard(c, r, sq)
    path = Path(s)
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    try:
        exists = path.exists()
    except OSError:  # a name longer than the file system allows
        exists = False
    if path.suffix.lower() in (".yaml", ".yml", ".json") or exists:
        return target_from_dict(_read_mapping(path), where=str(path))
    raise InputError(f"unknown target {s!r}: use a built-in name ({', '.join(sorted(BUILTIN))}) or a target file")


def save_target(target, path) -> None:
    """Write a target as JSON (explicit marker list), atomically."""
    from microcal.io import write_json

    write_json(path, target.to_dict())


def load_measured_coordinates(target: DotTarget, path) -> DotTarget:
    """Replace nominal coordinates by measured ones from CSV, YAML or JSON.

    CSV: a header with ``id, X, Y, Z`` (case-insensitive; mm), one marker a
    row. YAML/JSON: ``{"points": [{"id", "X", "Y", "Z"}]}``. Markers the file
    does not name keep their nominal coordinates.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: measured coordinates file not found")
    ids, xyz = [], []
    if path.suffix.lower() == ".csv":
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None:
                raise InputError(f"{path}: empty CSV file")
            cols = {c.strip().lower(): c for c in reader.fieldnames}
            for k in ("id", "x", "y", "z"):
                if k not in cols:
                    raise InputError(f"{path}: CSV lacks column '{k}' (need id, X, Y, Z in mm)")
            for n, row in enumerate(reader, start=2):
                try:
                    ids.append(int(row[cols["id"]]))
                    xyz.append([float(row[cols[k]]) for k in ("x", "y", "z")])
                except (TypeError, ValueError):
                    raise InputError(f"{path}: line {n}: expected an integer id and three numbers") from None
    else:
        data = _read_mapping(path)
        pts = data.get("points")
        if not isinstance(pts, list):
            raise InputError(f"{path}: missing list key 'points' ([{{id, X, Y, Z}}, ...])")
        for n, p in enumerate(pts):
            try:
                ids.append(int(p["id"]))
                xyz.append([float(p[k]) for k in ("X", "Y", "Z")])
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"{path}: points[{n}]: missing or malformed key {exc}") from None
    if not ids:
        raise InputError(f"{path}: no measured points")
    return target.with_coordinates(np.array(ids), np.array(xyz), source=str(path))
