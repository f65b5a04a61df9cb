"""The print program of a jet-printed PCB: the deposits a printer was told to
print (id, position in the board frame, volume, diameter), read from and
written to CSV or JSON, and the spherical-cap geometry that links a
deposit's volume, diameter and height (H Sec. 1.1: 5 nl / 330 um up to
50 nl / 1 mm).

File formats
------------
CSV with a header row ``id,x_mm,y_mm,volume_nl,diameter_um`` (more columns
are ignored), or JSON ``{"deposits": [{"id", "x_mm", "y_mm", "volume_nl",
"diameter_um"}], "board_origin_mm": [x, y], "fiducials": [{"id", "x_mm",
"y_mm", "diameter_um"}]}`` (``board_origin_mm`` and ``fiducials`` optional;
the schema ``program`` of docs/schemas.md, numbers strict).
``x_mm, y_mm`` are in the board frame; the dataset ties it to the stage
(docs/inspection.md): ``stage = origin + R(rotation) board``, the origin
given, or measured on the board's fiducials (:func:`fit_placement`).
Fiducials may also come as a CSV of their own, ``id,x_mm,y_mm,diameter_um``
(:func:`read_fiducials`; ``id`` any name).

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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from microcal.errors import InputError

__all__ = ["PrintProgram", "Fiducials", "Placement", "read_program", "read_fiducials", "fit_placement",
           "cap_height_mm", "cap_volume_mm3", "diameter_for_volume_um", "PROGRAM_COLUMNS", "FIDUCIAL_COLUMNS"]

#: The columns a program file must have.
PROGRAM_COLUMNS = ("id", "x_mm", "y_mm", "volume_nl", "diameter_um")

#: The columns of a fiducials file.
FIDUCIAL_COLUMNS = ("id", "x_mm", "y_mm", "diameter_um")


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


#: The largest |x|, |y| (mm) of a programmed deposit and of a board origin:
#: a board of 10 m is no PCB (and 1e300 overflowed the neighbour search).
MAX_COORDINATE_MM = 1e4


def _plausible(ids, xy, vol, dia) -> None:
    """Refuse positions beyond :data:`MAX_COORDINATE_MM` and a volume that
    would stand taller than its diameter on its footprint (a cap of height
    2 a is a sphere: a volume in pl or a diameter in mm read as nl / um)."""
    if np.any(np.abs(xy) > MAX_COORDINATE_MM):
        k = int(np.argmax(np.any(np.abs(xy) > MAX_COORDINATE_MM, axis=1)))
        raise InputError(f"program: deposit id {int(ids[k])} at {xy[k].tolist()} mm: expected x_mm, y_mm within "
                         f"+-{MAX_COORDINATE_MM:g} mm")
    with np.errstate(all="ignore"):
        h = cap_height_mm(vol * 1e-3, dia * 1e-3) * 1e3
    bad = ~(h <= dia)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise InputError(f"program: deposit id {int(ids[k])}: {vol[k]:g} nl on a {dia[k]:g} um footprint would stand "
                         f"{h[k]:.4g} um high, more than its diameter: expected volume_nl in nl and diameter_um in um")


def _no_stacked_deposits(ids, xy, dia) -> None:
    """Refuse two deposits one of whose centres lies inside the other's
    footprint: one deposit listed twice (each would read the other's paste
    as a bridge, one of them missing)."""
    if len(ids) < 2:
        return
    from scipy.spatial import cKDTree

    r = 0.5e-3 * dia
    for i, j in sorted(cKDTree(xy).query_pairs(float(r.max()))):
        d = float(np.hypot(*(xy[j] - xy[i])))
        if d < max(r[i], r[j]):
            raise InputError(f"program: deposits {int(ids[i])} and {int(ids[j])} lie {d:.3f} mm apart, one inside "
                             f"the other's footprint ({max(dia[i], dia[j]):g} um): expected each deposit listed once")


def _col(v: Any, name: str, n: int | None = None, cols: int = 1) -> np.ndarray:
    """``v`` as a float array of ``n`` (x ``cols``) finite values.  The
    files' values arrive parsed (CSV cells by :meth:`PrintProgram.from_rows`,
    JSON through its schema, ``microcal.schemas.ProgramFile``); an array of
    booleans or strings handed over from Python is refused here."""
    try:
        a = np.asarray(v)
        if a.dtype.kind not in "iuf":
            raise TypeError
        a = a.astype(np.float64)
    except (TypeError, ValueError):
        raise InputError(f"program: {name} must be numbers") from None
    want = (n,) if cols == 1 else (n, cols)
    if n is not None and a.shape != want:
        raise InputError(f"program: {name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"program: {name} contains NaN or infinite values")
    return a


@dataclass(frozen=True, eq=False)
class Fiducials:
    """The board's fiducial marks (copper discs with a clearance around
    them) in the board frame: names, centres (mm) and diameters (um)."""

    ids: tuple
    xy_mm: np.ndarray
    diameter_um: np.ndarray

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.ids)
        n = len(ids)
        if n == 0:
            raise InputError("fiducials: expected at least one")
        if len(set(ids)) < n:
            raise InputError(f"fiducials: id {next(i for i in ids if ids.count(i) > 1)!r} appears twice")
        xy = _col(self.xy_mm, "fiducial x_mm, y_mm", n, 2)
        dia = _col(self.diameter_um, "fiducial diameter_um", n)
        if np.any(dia <= 0):
            raise InputError(f"fiducials: diameter_um must be positive (fiducial {ids[int(np.argmax(dia <= 0))]!r})")
        for name, a in (("xy_mm", xy), ("diameter_um", dia)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        object.__setattr__(self, "ids", ids)

    def __len__(self) -> int:
        return len(self.ids)

    def to_rows(self) -> list:
        return [{"id": i, "x_mm": float(x), "y_mm": float(y), "diameter_um": float(d)}
                for i, (x, y), d in zip(self.ids, self.xy_mm, self.diameter_um)]

    def to_csv(self) -> str:
        buf = _io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(FIDUCIAL_COLUMNS)
        for r in self.to_rows():
            w.writerow([r["id"], f"{r['x_mm']:.6f}", f"{r['y_mm']:.6f}", f"{r['diameter_um']:.6g}"])
        return buf.getvalue()

    @classmethod
    def from_rows(cls, rows: list, where: str) -> "Fiducials":
        vals: dict[str, list] = {k: [] for k in FIDUCIAL_COLUMNS}
        if not isinstance(rows, list) or not rows:
            raise InputError(f"{where}: expected a list of fiducials with keys {', '.join(FIDUCIAL_COLUMNS)}")
        for n, r in enumerate(rows):
            if not isinstance(r, dict):
                raise InputError(f"{where}: fiducial {n}: expected an object with keys {', '.join(FIDUCIAL_COLUMNS)}")
            for k in FIDUCIAL_COLUMNS:
                if k not in r or r[k] in (None, ""):
                    raise InputError(f"{where}: fiducial {n}: missing key {k!r}")
                if k == "id":
                    vals[k].append(str(r[k]))
                    continue
                try:
                    vals[k].append(float(r[k]))
                except (TypeError, ValueError):
                    raise InputError(f"{where}: fiducial {n}: key {k!r} expected a number, got {r[k]!r}") from None
        try:
            return cls(tuple(vals["id"]), np.stack([vals["x_mm"], vals["y_mm"]], 1), vals["diameter_um"])
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None


def _rotation(deg: float) -> np.ndarray:
    t = np.radians(float(deg))
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


class Placement(NamedTuple):
    """A board's placement fitted on points known in both frames
    (:func:`fit_placement`)."""

    origin_mm: np.ndarray    # (2,) the board origin in the stage frame
    rotation_deg: float
    residuals_mm: np.ndarray  # (N, 2) measured less placed
    scale: float = 1.0       # the board's scale against its program


def fit_placement(board_xy_mm, stage_xy_mm, weights=None, *, scale: bool = False) -> Placement:
    """The board's placement on the stage from points known in both frames
    (fiducials): ``stage = origin + s R(rotation) board`` by weighted least
    squares (the 2-D Kabsch solution, with ``scale`` Umeyama's: ``s`` fitted
    too, else 1); one point gives the translation alone (rotation 0, scale
    1), two points with ``scale`` fit exactly."""
    b = np.asarray(board_xy_mm, float).reshape(-1, 2)
    s = np.asarray(stage_xy_mm, float).reshape(-1, 2)
    if b.shape != s.shape or len(b) == 0 or not (np.all(np.isfinite(b)) and np.all(np.isfinite(s))):
        raise InputError(f"fit_placement: expected matching finite (N, 2) points, got {b.shape} and {s.shape}")
    w = np.ones(len(b)) if weights is None else np.asarray(weights, float).ravel()
    w = w / w.sum()
    mb, ms = w @ b, w @ s
    deg, k = 0.0, 1.0
    if len(b) >= 2:
        db, ds = b - mb, s - ms
        c = float(np.sum(w * (db[:, 0] * ds[:, 0] + db[:, 1] * ds[:, 1])))
        sn = float(np.sum(w * (db[:, 0] * ds[:, 1] - db[:, 1] * ds[:, 0])))
        deg = float(np.degrees(np.arctan2(sn, c)))
        spread = float(np.sum(w * np.sum(db * db, axis=1)))
        if scale and spread > 0:
            k = float(np.hypot(c, sn) / spread)
    R = k * _rotation(deg)
    origin = ms - R @ mb
    return Placement(origin, deg, s - (origin + b @ R.T), k)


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
    rotation_deg : float
        The board frame's rotation in the stage frame (degrees,
        counter-clockwise from the stage's x axis): ``stage = origin +
        s R board``.  0 unless measured on the fiducials (:meth:`placed`).
    scale : float
        The board's scale ``s`` against its program (a PCB's shrink or
        stretch; within +-5 %).  1 unless measured on the fiducials.
    fiducials : Fiducials, optional
        The board's fiducial marks, where the placement is measured.
    """

    ids: np.ndarray
    xy_mm: np.ndarray
    volume_nl: np.ndarray
    diameter_um: np.ndarray
    board_origin_mm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    rotation_deg: float = 0.0
    fiducials: Fiducials | None = None
    scale: float = 1.0

    def __post_init__(self) -> None:
        try:
            ids = np.array(self.ids).astype(np.int64)
        except (TypeError, ValueError, OverflowError):
            raise InputError("program: id must be integers") from None
        if not np.array_equal(np.asarray(self.ids, dtype=float).ravel(), ids.astype(float).ravel()):
            raise InputError("program: id must be integers")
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
        _plausible(ids, xy, vol, dia)
        _no_stacked_deposits(ids, xy, dia)
        org = _col(self.board_origin_mm, "board_origin_mm", 2)
        if np.any(np.abs(org) > MAX_COORDINATE_MM):
            raise InputError(f"program: board_origin_mm {org.tolist()}: expected within +-{MAX_COORDINATE_MM:g} mm")
        for name, a in (("ids", ids), ("xy_mm", xy), ("volume_nl", vol), ("diameter_um", dia),
                        ("board_origin_mm", org)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        rot = float(_col(self.rotation_deg, "rotation_deg"))
        if not abs(rot) <= 180.0:
            raise InputError(f"program: rotation_deg must lie within +-180, got {rot}")
        object.__setattr__(self, "rotation_deg", rot)
        k = float(_col(self.scale, "scale"))
        if not 0.95 <= k <= 1.05:
            raise InputError(f"program: scale must lie within 0.95-1.05, got {k}")
        object.__setattr__(self, "scale", k)
        if self.fiducials is not None and not isinstance(self.fiducials, Fiducials):
            raise InputError(f"program: fiducials must be a Fiducials, got {type(self.fiducials).__name__}")

    def __len__(self) -> int:
        return int(self.ids.size)

    @property
    def stage_xy_mm(self) -> np.ndarray:
        """Nominal centres in the stage frame, (N, 2) mm."""
        return self.to_stage(self.xy_mm)

    def to_stage(self, board_xy_mm) -> np.ndarray:
        """Board-frame points -> stage frame (``origin + s R board``; (2,) or (N, 2))."""
        b = np.asarray(board_xy_mm, float)
        if self.rotation_deg == 0.0 and self.scale == 1.0:
            return b + self.board_origin_mm
        return b @ (self.scale * _rotation(self.rotation_deg)).T + self.board_origin_mm

    def to_board(self, stage_xy_mm) -> np.ndarray:
        """Stage-frame points -> board frame (the inverse of :meth:`to_stage`)."""
        s = np.asarray(stage_xy_mm, float) - self.board_origin_mm
        if self.rotation_deg == 0.0 and self.scale == 1.0:
            return s
        return s @ _rotation(self.rotation_deg) / self.scale

    def subset(self, idx) -> "PrintProgram":
        """The deposits at rows ``idx``, with the same placement and fiducials."""
        return replace(self, ids=self.ids[idx], xy_mm=self.xy_mm[idx], volume_nl=self.volume_nl[idx],
                       diameter_um=self.diameter_um[idx])

    def placed(self, board_origin_mm, rotation_deg: float = 0.0, scale: float = 1.0) -> "PrintProgram":
        """The same program on another placement (e.g. measured on the fiducials)."""
        return replace(self, board_origin_mm=board_origin_mm, rotation_deg=rotation_deg, scale=scale)

    def with_fiducials(self, fiducials: Fiducials | None) -> "PrintProgram":
        return replace(self, fiducials=fiducials)

    @property
    def height_um(self) -> np.ndarray:
        """Nominal heights of spherical caps of the programmed volume and diameter."""
        return cap_height_mm(self.volume_nl * 1e-3, self.diameter_um * 1e-3) * 1000.0

    def to_dict(self) -> dict:
        """``{"model": "print-program", "version": 1, "board_origin_mm", "deposits": [...]}``."""
        out = {"model": "print-program", "version": 1,
               "board_origin_mm": self.board_origin_mm.tolist(),
               "deposits": [{"id": int(i), "x_mm": float(x), "y_mm": float(y),
                             "volume_nl": float(v), "diameter_um": float(d)}
                            for i, (x, y), v, d in zip(self.ids, self.xy_mm, self.volume_nl,
                                                       self.diameter_um)]}
        if self.rotation_deg != 0.0:
            out["rotation_deg"] = self.rotation_deg
        if self.scale != 1.0:
            out["scale"] = self.scale
        if self.fiducials is not None:
            out["fiducials"] = self.fiducials.to_rows()
        return out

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
        """From a CSV's rows: dicts with the keys of :data:`PROGRAM_COLUMNS`,
        their values text (a number's digits); InputError names ``where``,
        the row and the key.  The JSON form is :meth:`from_dict`'s."""
        vals: dict[str, list] = {k: [] for k in PROGRAM_COLUMNS}
        for n, r in enumerate(rows):
            if not isinstance(r, dict):
                raise InputError(f"{where}: deposit {n}: expected an object with keys {', '.join(PROGRAM_COLUMNS)}")
            for k in PROGRAM_COLUMNS:
                if k not in r or r[k] in (None, ""):
                    raise InputError(f"{where}: deposit {n}: missing key {k!r}")
                try:
                    if isinstance(r[k], bool) or (k == "id" and isinstance(r[k], float) and not r[k].is_integer()):
                        raise TypeError
                    vals[k].append(int(r[k]) if k == "id" else float(r[k]))
                except (TypeError, ValueError, OverflowError):
                    raise InputError(f"{where}: deposit {n}: key {k!r} expected {'an integer' if k == 'id' else 'a number'}, "
                                     f"got {r[k]!r}") from None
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
        """Inverse of :meth:`to_dict` (``model``/``version`` optional),
        validated by the schema ``program`` (``microcal.schemas.ProgramFile``:
        InputError names ``where`` and the key)."""
        from microcal.schemas import validate

        doc = validate("program", d, where=where)
        dep = doc.deposits
        try:
            fid = _fiducials_of(doc.fiducials) if doc.fiducials is not None else None
            return cls(ids=[r.id for r in dep], xy_mm=[[r.x_mm, r.y_mm] for r in dep],
                       volume_nl=[r.volume_nl for r in dep], diameter_um=[r.diameter_um for r in dep],
                       board_origin_mm=doc.board_origin_mm, rotation_deg=doc.rotation_deg, scale=doc.scale,
                       fiducials=fid)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None


def _fiducials_of(entries) -> Fiducials:
    """Fiducials from the schema's validated entries (``FiducialEntry``)."""
    return Fiducials(tuple(str(f.id) for f in entries), [[f.x_mm, f.y_mm] for f in entries],
                     [f.diameter_um for f in entries])


def _read_table(path, what: str, columns) -> tuple:
    """A program's or fiducials' file: ``("json", the parsed object)`` or
    ``("csv", its rows)`` (the header checked for ``columns``)."""
    path = Path(path)
    try:
        found = path.is_file()
    except OSError as exc:       # a name too long for the file system
        raise InputError(f"{str(path)[:120]}: cannot read the {what} file ({exc.strerror})") from None
    if not found:
        raise InputError(f"{path}: {what} file not found")
    # (utf-8-sig: a spreadsheet's CSV starts with a byte-order mark)
    text = path.read_text(encoding="utf-8-sig", errors="replace")
    if path.suffix.lower() == ".json":
        try:
            return "json", json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    reader = csv.DictReader(_io.StringIO(text))
    if reader.fieldnames:
        # a header written "id, x_mm, ..." names the same columns
        reader.fieldnames = [f.strip() for f in reader.fieldnames]
    missing = [k for k in columns if k not in (reader.fieldnames or [])]
    if missing:
        raise InputError(f"{path}: expected CSV columns {','.join(columns)}; missing {', '.join(missing)}")
    return "csv", list(reader)


def read_program(path, board_origin_mm=None) -> PrintProgram:
    """Read a print program from a CSV or JSON file (module docstring).

    ``board_origin_mm`` overrides the file's own.
    """
    kind, data = _read_table(path, "program", PROGRAM_COLUMNS)
    prog = PrintProgram.from_dict(data, where=str(path)) if kind == "json" else PrintProgram.from_rows(data, str(path))
    if board_origin_mm is not None:
        prog = prog.placed(board_origin_mm, prog.rotation_deg, prog.scale)
    return prog


def read_fiducials(path) -> Fiducials:
    """Read the board's fiducials from a CSV (``id,x_mm,y_mm,diameter_um``)
    or a JSON file (a program's ``{"fiducials": [...]}``, or the list;
    validated by the schema ``fiducials``)."""
    kind, data = _read_table(path, "fiducials", FIDUCIAL_COLUMNS)
    if kind == "csv":
        return Fiducials.from_rows(data, str(path))
    from microcal.schemas import validate

    doc = validate("fiducials", data if isinstance(data, dict) else {"fiducials": data}, where=str(path))
    try:
        return _fiducials_of(doc.fiducials)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
