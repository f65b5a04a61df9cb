"""The print program of a jet-printed PCB: the deposits a printer was told to
print (id, position in the board frame, volume, diameter), read from and
written to CSV or JSON, and the spherical-cap geometry that links a
deposit's volume, diameter and height (H Sec. 1.1: 5 nl / 330 um up to
50 nl / 1 mm).

File formats
------------
CSV with a header row ``id,x_mm,y_mm,volume_nl,diameter_um`` (more columns
are ignored), or JSON ``{"deposits": [{"id", "x_mm", "y_mm", "volume_nl",
"diameter_um"}], "board_origin_mm": [x, y]}`` (``board_origin_mm``
optional).  ``x_mm, y_mm`` are in the board frame; the dataset ties it to the
stage (docs/inspection.md).

Examples
--------
>>> p = PrintProgram(ids=[1], xy_mm=[[0.0, 0.0]], volume_nl=[5.0], diameter_um=[330.0])
>>> round(float(cap_height_mm(p.volume_nl[0] * 1e-3, p.diameter_um[0] * 1e-3) * 1000), 1)
103.4
>>> PrintProgram(ids=[1, 1], xy_mm=[[0, 0], [1, 1]], volume_nl=[5, 5], diameter_um=[330, 330])
Traceback (most recent call last):
...
microcal.errors.InputError: program: deposit id 1 appears twice
"""

from __future__ import annotations

import csv
import io as _io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from microcal.errors import InputError

__all__ = ["PrintProgram", "read_program", "cap_height_mm", "cap_volume_mm3",
           "diameter_for_volume_um", "PROGRAM_COLUMNS"]

#: The columns a program file must have.
PROGRAM_COLUMNS = ("id", "x_mm", "y_mm", "volume_nl", "diameter_um")


def cap_volume_mm3(height_mm, diameter_mm):
    """Volume of a spherical cap of base ``diameter_mm`` and height ``height_mm``:
    ``pi h (3 a^2 + h^2) / 6`` with ``a`` the base radius (mm^3 = ul)."""
    h = np.asarray(height_mm, float)
    a = 0.5 * np.asarray(diameter_mm, float)
    return np.pi * h * (3 * a * a + h * h) / 6.0


def cap_height_mm(volume_mm3, diameter_mm):
    """Height of the spherical cap of volume ``volume_mm3`` over a base of
    ``diameter_mm`` (the real root of the cubic, by Cardano).  1 nl = 1e-3 mm^3."""
    V = np.asarray(volume_mm3, float)
    a = 0.5 * np.asarray(diameter_mm, float)
    # h^3 + 3 a^2 h - 6 V / pi = 0  -> depressed cubic with p = 3 a^2, q = -6 V / pi
    p = 3 * a * a
    q = -6.0 * V / np.pi
    disc = np.sqrt(q * q / 4 + p ** 3 / 27)
    return np.cbrt(-q / 2 + disc) + np.cbrt(-q / 2 - disc)


def diameter_for_volume_um(volume_nl):
    """The jet printer's deposit diameter for a volume: a power law through
    H Sec. 1.1's two end points (5 nl -> 330 um, 50 nl -> 1000 um)."""
    v = np.asarray(volume_nl, float)
    e = np.log(1000.0 / 330.0) / np.log(10.0)
    return 330.0 * (v / 5.0) ** e


def _col(v: Any, name: str, n: int | None = None, cols: int = 1) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"program: {name} must be numbers") from None
    want = (n,) if cols == 1 else (n, cols)
    if n is not None and a.shape != want:
        raise InputError(f"program: {name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"program: {name} contains NaN or infinite values")
    return a


@dataclass(frozen=True, eq=False)
class PrintProgram:
    """The deposits a printer was told to print, in the board frame.

    Parameters
    ----------
    ids : (N,) int
        Unique deposit ids.
    xy_mm : (N, 2) float
        Nominal centres in the board frame, mm.
    volume_nl : (N,) float
        Nominal volumes, nl (positive).
    diameter_um : (N,) float
        Nominal diameters, um (positive).
    board_origin_mm : (2,) float
        Where the board frame's origin lies in the stage frame (mm);
        docs/inspection.md.
    """

    ids: np.ndarray
    xy_mm: np.ndarray
    volume_nl: np.ndarray
    diameter_um: np.ndarray
    board_origin_mm: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        try:
            ids = np.array(self.ids).astype(np.int64)
        except (TypeError, ValueError):
            raise InputError("program: id must be integers") from None
        if ids.ndim != 1 or ids.size == 0:
            raise InputError("program: expected at least one deposit")
        n = ids.size
        u, c = np.unique(ids, return_counts=True)
        if np.any(c > 1):
            raise InputError(f"program: deposit id {int(u[c > 1][0])} appears twice")
        xy = _col(self.xy_mm, "x_mm, y_mm", n, 2)
        vol = _col(self.volume_nl, "volume_nl", n)
        dia = _col(self.diameter_um, "diameter_um", n)
        if np.any(vol <= 0):
            raise InputError(f"program: volume_nl must be positive (deposit id {int(ids[np.argmax(vol <= 0)])})")
        if np.any(dia <= 0):
            raise InputError(f"program: diameter_um must be positive (deposit id {int(ids[np.argmax(dia <= 0)])})")
        org = _col(self.board_origin_mm, "board_origin_mm", 2)
        for name, a in (("ids", ids), ("xy_mm", xy), ("volume_nl", vol), ("diameter_um", dia),
                        ("board_origin_mm", org)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.ids.size)

    @property
    def stage_xy_mm(self) -> np.ndarray:
        """Nominal centres in the stage frame, (N, 2) mm."""
        return self.xy_mm + self.board_origin_mm

    @property
    def height_um(self) -> np.ndarray:
        """Nominal heights of spherical caps of the programmed volume and diameter."""
        return cap_height_mm(self.volume_nl * 1e-3, self.diameter_um * 1e-3) * 1000.0

    def to_dict(self) -> dict:
        """``{"model": "print-program", "version": 1, "board_origin_mm", "deposits": [...]}``."""
        return {"model": "print-program", "version": 1,
                "board_origin_mm": self.board_origin_mm.tolist(),
                "deposits": [{"id": int(i), "x_mm": float(x), "y_mm": float(y),
                              "volume_nl": float(v), "diameter_um": float(d)}
                             for i, (x, y), v, d in zip(self.ids, self.xy_mm, self.volume_nl,
                                                        self.diameter_um)]}

    def to_csv(self) -> str:
        """The program as CSV text (header ``id,x_mm,y_mm,volume_nl,diameter_um``)."""
        buf = _io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(PROGRAM_COLUMNS)
        for i, (x, y), v, d in zip(self.ids, self.xy_mm, self.volume_nl, self.diameter_um):
            w.writerow([int(i), f"{x:.6f}", f"{y:.6f}", f"{v:.6g}", f"{d:.6g}"])
        return buf.getvalue()

    @classmethod
    def from_rows(cls, rows: list, where: str, board_origin_mm=(0.0, 0.0)) -> "PrintProgram":
        """From a list of dicts with the keys of :data:`PROGRAM_COLUMNS`;
        InputError names ``where``, the row and the key."""
        vals: dict[str, list] = {k: [] for k in PROGRAM_COLUMNS}
        for n, r in enumerate(rows):
            if not isinstance(r, dict):
                raise InputError(f"{where}: deposit {n}: expected an object with keys {', '.join(PROGRAM_COLUMNS)}")
            for k in PROGRAM_COLUMNS:
                if k not in r or r[k] in (None, ""):
                    raise InputError(f"{where}: deposit {n}: missing key {k!r}")
                try:
                    vals[k].append(int(r[k]) if k == "id" else float(r[k]))
                except (TypeError, ValueError):
                    raise InputError(f"{where}: deposit {n}: key {k!r} expected a number, got {r[k]!r}") from None
        if not rows:
            raise InputError(f"{where}: the program lists no deposits")
        try:
            return cls(ids=vals["id"], xy_mm=np.stack([vals["x_mm"], vals["y_mm"]], 1),
                       volume_nl=vals["volume_nl"], diameter_um=vals["diameter_um"],
                       board_origin_mm=board_origin_mm)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None

    @classmethod
    def from_dict(cls, d: Any, where: str = "program") -> "PrintProgram":
        """Inverse of :meth:`to_dict` (``model``/``version`` optional)."""
        if not isinstance(d, dict) or not isinstance(d.get("deposits"), list):
            raise InputError(f"{where}: expected a JSON object with a 'deposits' list")
        org = d.get("board_origin_mm", (0.0, 0.0))
        return cls.from_rows(d["deposits"], where, board_origin_mm=org)


def read_program(path, board_origin_mm=None) -> PrintProgram:
    """Read a print program from a CSV or JSON file (module docstring).

    ``board_origin_mm`` overrides the file's own.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: program file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        prog = PrintProgram.from_dict(d, where=str(path))
    else:
        reader = csv.DictReader(_io.StringIO(text))
        missing = [k for k in PROGRAM_COLUMNS if k not in (reader.fieldnames or [])]
        if missing:
            raise InputError(f"{path}: expected CSV columns {','.join(PROGRAM_COLUMNS)}; "
                             f"missing {', '.join(missing)}")
        prog = PrintProgram.from_rows(list(reader), str(path))
    if board_origin_mm is not None:
        prog = PrintProgram(prog.ids, prog.xy_mm, prog.volume_nl, prog.diameter_um,
                            board_origin_mm=board_origin_mm)
    return prog
