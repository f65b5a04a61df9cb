"""Dot-field and planar targets: marker ids, nominal coordinates, sizes, kinds.

Every target is a :class:`DotTarget` (or :class:`ChessboardTarget`): thin
metadata plus arrays, built by a parametric generator whose parameters are
kept in ``layout`` so the file that describes a target is just
``{"target": "<generator>", "params": {...}}``. Coordinates are millimetres
in the target's own frame (X right, Y up as seen by the camera, Z up towards
the camera; docs/conventions.md).

Examples
--------
>>> f = stepped_field()
>>> sorted(set(f.kind.tolist()))
['cross', 'dot', 'square', 'triangle']
>>> f.xyz[f.kind == "square"][0].tolist()
[0.0, 0.0, 0.0]
>>> stepped_field(pitch_mm=-1)
Traceback (most recent call last):
...
microcal.errors.InputError: stepped_field: pitch_mm must be > 0, got -1
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from microcal.errors import InputError
from microcal.schemas import MARKER_KINDS

KINDS = MARKER_KINDS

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
    "split_holes",
]


def lattice_id(i, j):
    """Marker id of lattice place (i, j): ``(j + 1000) * 1000 + (i + 500)``."""
    return (np.asarray(j, dtype=np.int64) + 1000) * 1000 + (np.asarray(i, dtype=np.int64) + 500)


@dataclass(frozen=True, eq=False)
class DotTarget:
    """A field of circular markers (plus optional special markers).

    Attributes
    ----------
    name : str
        Generator name (``"stepped-field"``, ``"glass-field"``,
        ``"circle-grid"``, ``"custom"``).
    ids : (N,) ndarray of int64
        Unique marker ids.
    xyz : (N, 3) ndarray
        Coordinates in mm (nominal, or measured when replaced by
        :meth:`with_coordinates`).
    diameter : (N,) ndarray
        Circle diameter in mm; for a special marker its size (square side,
        triangle base, cross arm length).
    kind : (N,) ndarray of str
        One of ``dot``, ``square``, ``triangle``, ``cross``.
    lattice : (N, 2) ndarray of int
        Lattice indices ``(i, j)`` (i along a line, j the line index).
    classes : (N,) ndarray of int
        Size class (glass field: 0 = smallest dots), else 0.
    polarity : str
        ``"bright"`` (bright markers on a dark ground) or ``"dark"``.
    layout : dict
        The generator's parameters (pitch, line spacing, heights, ...).
    source : str
        Where the coordinates come from: ``"nominal"`` or a file path.
    """

    name: str
    ids: np.ndarray
    xyz: np.ndarray
    diameter: np.ndarray
    kind: np.ndarray
    lattice: np.ndarray
    classes: np.ndarray
    polarity: str = "bright"
    layout: dict = field(default_factory=dict)
    source: str = "nominal"

    def __post_init__(self):
        n = len(self.ids)
        for nm, shape in (("xyz", (n, 3)), ("diameter", (n,)), ("kind", (n,)), ("lattice", (n, 2)), ("classes", (n,))):
            if np.shape(getattr(self, nm)) != shape:
                raise InputError(f"target {self.name!r}: {nm} has shape {np.shape(getattr(self, nm))}, expected {shape}")
        if len(np.unique(self.ids)) != n:
            raise InputError(f"target {self.name!r}: marker ids are not unique")
        bad = set(np.unique(self.kind)) - set(KINDS)
        if bad:
            raise InputError(f"target {self.name!r}: unknown marker kind(s) {sorted(bad)}; expected one of {KINDS}")
        if self.polarity not in ("bright", "dark"):
            raise InputError(f"target {self.name!r}: polarity must be 'bright' or 'dark', got {self.polarity!r}")

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def is_planar(self) -> bool:
        """True when every marker has the same Z."""
        return bool(np.ptp(self.xyz[:, 2]) == 0.0)

    def dots(self) -> np.ndarray:
        """Boolean mask of the ordinary circular markers."""
        return self.kind == "dot"

    def index_of(self, ids) -> np.ndarray:
        """Row index of each id (``-1`` where the id is not in the target)."""
        ids = np.asarray(ids, dtype=np.int64)
        order = np.argsort(self.ids)
        pos = np.searchsorted(self.ids[order], ids)
        pos = np.clip(pos, 0, len(order) - 1)
        rows = order[pos]
        return np.where(self.ids[rows] == ids, rows, -1)

    def by_id(self, ids) -> np.ndarray:
        """Coordinates ``(N, 3)`` of the given ids; InputError for unknown ids."""
        rows = self.index_of(ids)
        if np.any(rows < 0):
            missing = np.asarray(ids)[rows < 0][:5].tolist()
            raise InputError(f"target {self.name!r}: unknown marker id(s) {missing}")
        return self.xyz[rows]

    def with_coordinates(self, ids, xyz, source: str = "measured") -> "DotTarget":
        """A copy whose coordinates of ``ids`` are replaced by ``xyz``."""
        rows = self.index_of(ids)
        if np.any(rows < 0):
            missing = np.asarray(ids)[rows < 0][:5].tolist()
            raise InputError(f"measured coordinates name marker id(s) {missing} that the target {self.name!r} lacks")
        new = self.xyz.copy()
        new[rows] = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        return dataclasses.replace(self, xyz=new, source=source)

    def subset(self, mask) -> "DotTarget":
        """A copy with only the rows in ``mask``."""
        m = np.asarray(mask)
        layout = self.layout
        if (layout or {}).get("marker_levels") is not None:
            layout = dict(layout, marker_levels=np.asarray(layout["marker_levels"])[m].tolist())
        return dataclasses.replace(
            self,
            layout=layout,
            ids=self.ids[m],
            xyz=self.xyz[m],
            diameter=self.diameter[m],
            kind=self.kind[m],
            lattice=self.lattice[m],
            classes=self.classes[m],
        )

    # -- serialisation --------------------------------------------------
    def to_dict(self, *, explicit: bool = True) -> dict:
        """JSON-able dict (``"model": "dot-target"``)."""
        lay = self.layout or {}
        derived = ("levels_given", "marker_levels", "lattice_given", "lattice_shared")
        d = {
            "model": "dot-target",
            "version": 1,
            "name": self.name,
            "polarity": self.polarity,
            "layout": _jsonable({k: v for k, v in lay.items() if k not in derived}),
            "source": self.source,
        }
        if explicit:
            # a hand-written list keeps the keys it was given: levels, and lattice
            # indices only when it had them (the placeholders are no lattice)
            with_lattice = bool(lay.get("generator") or lay.get("lattice_given"))
            levels = lay.get("marker_levels") if lay.get("levels_given") else None
            d["markers"] = []
            for r, (i, p, dm, k, lat, c) in enumerate(zip(self.ids, self.xyz, self.diameter, self.kind, self.lattice,
                                                          self.classes)):
                m = {"id": int(i), "xyz_mm": [float(v) for v in p], "diameter_mm": float(dm), "kind": str(k)}
                if with_lattice:
                    m["lattice"] = [int(a) for a in lat]
                if levels is not None:
                    m["level"] = int(levels[r])
                m["class"] = int(c)
                d["markers"].append(m)
        return d

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "target") -> "DotTarget":
        """Inverse of :meth:`to_dict`; InputError names the offending key."""
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping, got {type(d).__name__}")
        d, _ = split_holes(d, where=where)
        if "markers" not in d:
            raise InputError(f"{where}: missing key 'markers' (or give 'target' and 'params' for a generator)")
        ms = d["markers"]
        if not isinstance(ms, list) or not ms:
            raise InputError(f"{where}: key 'markers' must be a non-empty list")
        ids, xyz, dia, kind, lat, cls_ = [], [], [], [], [], []
        levels, has_lattice = [], []
        for n, m in enumerate(ms):
            key = f"{where}: markers[{n}]"
            if not isinstance(m, dict):
                raise InputError(f"{key}: expected a mapping")
            for k in ("id", "xyz_mm", "diameter_mm"):
                if k not in m:
                    raise InputError(f"{key}: missing key '{k}'")
            try:
                ids.append(int(m["id"]))
            except (TypeError, ValueError):
                raise InputError(f"{key}.id: expected an integer, got {m['id']!r}") from None
            p = m["xyz_mm"]
            if not (isinstance(p, (list, tuple)) and len(p) == 3 and all(isinstance(v, (int, float)) for v in p)):
                raise InputError(f"{key}.xyz_mm: expected three numbers, got {p!r}")
            xyz.append([float(v) for v in p])
            try:
                dm = float(m["diameter_mm"])
            except (TypeError, ValueError):
                raise InputError(f"{key}.diameter_mm: expected a number, got {m['diameter_mm']!r}") from None
            if not dm > 0:
                raise InputError(f"{key}.diameter_mm: must be > 0, got {dm}")
            dia.append(dm)
            k = m.get("kind", "dot")
            if k not in KINDS:
                raise InputError(f"{key}.kind: expected one of {KINDS}, got {k!r}")
            kind.append(k)
            if "level" in m and (not isinstance(m["level"], int) or isinstance(m["level"], bool)):
                raise InputError(f"{key}.level: expected an integer (0 = lowest Z), got {m['level']!r}")
            levels.append(m.get("level"))
            has_lattice.append("lattice" in m)
            lt = m.get("lattice", [n, 0])
            if not (isinstance(lt, (list, tuple)) and len(lt) == 2):
                raise InputError(f"{key}.lattice: expected two integers, got {lt!r}")
            lat.append([int(lt[0]), int(lt[1])])
            cls_.append(int(m.get("class", 0)))
        layout = dict(d.get("layout", {}))
        xyz_a, kind_a = np.array(xyz, dtype=np.float64), np.array(kind, dtype="<U8")
        ids_a, lat_a = np.array(ids, dtype=np.int64), np.array(lat, dtype=np.int64)
        if not layout.get("generator"):  # a list written by hand: its levels and lattice indices are used
            layout.update(_given_levels(levels, xyz_a, kind_a, ids_a, where))
            layout.update(_given_lattice(has_lattice, lat_a, xyz_a, kind_a, ids_a, layout, where))
        return cls(
            name=str(d.get("name", "custom")),
            ids=ids_a,
            xyz=xyz_a,
            diameter=np.array(dia),
            kind=kind_a,
            lattice=lat_a,
            classes=np.array(cls_, dtype=np.int64),
            polarity=str(d.get("polarity", "bright")),
            layout=layout,
            source=str(d.get("source", "nominal")),
        )


def split_holes(d: dict, *, where: str = "target") -> tuple[dict, dict]:
    """Take the ``kind: hole`` entries out of an explicit list's ``markers``.

    A drilled hole is no marker (nothing is detected at it; the simulator
    draws it as a dark ring, :func:`microcal.simulate.scenes.render_scene_image`),
    so it is kept in the layout: returns (the mapping without the holes,
    layout keys ``holes_xyz_mm`` and ``holes_diameter_mm``). Each hole needs
    ``xyz_mm`` (three numbers) and ``diameter_mm`` (> 0); ``id`` is optional.
    """
    ms = d.get("markers") if isinstance(d, dict) else None
    if not isinstance(ms, list) or not any(isinstance(m, dict) and m.get("kind") == "hole" for m in ms):
        return d, {}
    keep, xyz, dia = [], [], []
    for n, m in enumerate(ms):
        if not (isinstance(m, dict) and m.get("kind") == "hole"):
            keep.append(m)
            continue
        key = f"{where}: markers[{n}] (a hole)"
        p = m.get("xyz_mm")
        if not (isinstance(p, (list, tuple)) and len(p) == 3 and all(isinstance(v, (int, float)) and
                                                                    not isinstance(v, bool) for v in p)):
            raise InputError(f"{key}.xyz_mm: expected three numbers, got {p!r}")
        try:
            dm = float(m.get("diameter_mm"))
        except (TypeError, ValueError):
            raise InputError(f"{key}.diameter_mm: expected a number > 0, got {m.get('diameter_mm')!r}") from None
        if not dm > 0:
            raise InputError(f"{key}.diameter_mm: must be > 0, got {dm}")
        xyz.append([float(v) for v in p])
        dia.append(dm)
    lay = dict(d.get("layout") or {})
    out = dict(d, markers=keep)
    holes = {"holes_xyz_mm": list(lay.get("holes_xyz_mm") or []) + xyz,
             "holes_diameter_mm": (list(lay.get("holes_diameter_mm") or
                                        [float(lay.get("hole_diameter_mm", 5.0))] * len(lay.get("holes_xyz_mm") or []))
                                   + dia)}
    out["layout"] = dict(lay, **holes)
    return out, holes


def _z_clusters(z, tol_mm: float = 0.05):
    """Level index of each Z (clusters split at gaps > ``tol_mm``, ascending)."""
    o = np.argsort(z)
    idx = np.empty(len(z), dtype=np.int64)
    idx[o] = np.concatenate([[0], np.cumsum(np.diff(z[o]) > tol_mm)])
    return idx


def _given_levels(levels, xyz, kind, ids, where, tol_mm: float = 0.05) -> dict:
    """Layout keys of the ``level`` keys of an explicit list (every dot has
    one, or none does), after checking them against Z: one Z per level
    (within ``tol_mm``), levels ascending with Z, no two levels at one Z."""
    dots = np.nonzero(kind == "dot")[0]
    given = [levels[r] is not None for r in dots]
    if not any(given):
        return {}
    if not all(given):
        r = int(dots[given.index(False)])
        raise InputError(f"{where}: marker id {int(ids[r])}: key 'level' missing; give a level for every dot or for none")
    lv = np.array([levels[r] for r in dots], dtype=np.int64)
    z = xyz[dots, 2]
    names = np.unique(lv)
    zl = {int(L): float(np.median(z[lv == L])) for L in names}
    for r, L, zz in zip(dots, lv, z):
        if abs(zz - zl[int(L)]) > tol_mm:
            raise InputError(f"{where}: marker id {int(ids[r])}: key 'level' is {int(L)}, but its Z = {zz:g} mm is not "
                             f"the Z of the other dots of level {int(L)} ({zl[int(L)]:g} mm); expected one Z per level")
    order = sorted(names, key=lambda L: zl[int(L)])
    for a, b in zip(order, order[1:]):
        bad = None
        if zl[int(b)] - zl[int(a)] <= tol_mm:
            bad = f"lies at the Z of level {int(a)} ({zl[int(a)]:g} mm)"
        elif b < a:
            bad = f"is below level {int(a)} (Z {zl[int(a)]:g} mm) but numbered higher"
        if bad:
            r = int(dots[np.nonzero(lv == b)[0][0]])
            raise InputError(f"{where}: marker id {int(ids[r])}: key 'level' is {int(b)}, and level {int(b)} "
                             f"(Z {zl[int(b)]:g} mm) {bad}; expected levels numbered by Z, 0 = lowest")
    marker_levels = np.full(len(kind), -1, dtype=np.int64)
    marker_levels[dots] = lv
    for r in np.nonzero(kind != "dot")[0]:
        marker_levels[r] = int(levels[r]) if levels[r] is not None else int(order[int(np.argmin(
            [abs(xyz[r, 2] - zl[int(L)]) for L in order]))])
    return {"levels_given": True, "marker_levels": marker_levels.tolist()}


def _given_lattice(has_lattice, lat, xyz, kind, ids, layout, where) -> dict:
    """Layout keys of the ``lattice`` keys of an explicit list (all dots or
    none): on each level the indices must map to the coordinates by one
    affine map (within a fifth of a step; measured coordinates are fine),
    and whether one map holds all levels (a shared lattice) is kept."""
    dots = np.nonzero(kind == "dot")[0]
    given = [has_lattice[r] for r in dots]
    if not any(given):
        return {}
    if not all(given):
        r = int(dots[given.index(False)])
        raise InputError(f"{where}: marker id {int(ids[r])}: key 'lattice' missing; give lattice indices for every "
                         "dot or for none")
    lv = (np.asarray(layout["marker_levels"])[dots] if layout.get("levels_given")
          else _z_clusters(xyz[dots, 2]))

    def fit(rows):
        X = np.column_stack([lat[rows].astype(float), np.ones(len(rows))])
        sol, *_ = np.linalg.lstsq(X, xyz[rows, :2], rcond=None)
        step = float(min(np.linalg.norm(sol[0]), np.linalg.norm(sol[1])))
        return X @ sol, step, np.linalg.matrix_rank(X) == 3

    for L in np.unique(lv):
        rows = dots[lv == L]
        if len(rows) < 3:
            continue
        pred, step, ok = fit(rows)
        r_err = np.linalg.norm(pred - xyz[rows, :2], axis=1)
        if not ok or not step > 0:
            raise InputError(f"{where}: marker id {int(ids[rows[0]])}: key 'lattice': the indices of level {int(L)} lie "
                             "on a line; expected (i, j) places of a 2D lattice")
        k = int(np.argmax(r_err))
        if r_err[k] > 0.2 * step:
            r = int(rows[k])
            raise InputError(f"{where}: marker id {int(ids[r])}: key 'lattice' {lat[r].tolist()} contradicts its "
                             f"coordinates X={xyz[r, 0]:g}, Y={xyz[r, 1]:g} mm (the lattice of the other dots of its "
                             f"level puts it at X={pred[k, 0]:g}, Y={pred[k, 1]:g} mm)")
    pred, step, ok = fit(dots)
    shared = bool(ok and np.max(np.linalg.norm(pred - xyz[dots, :2], axis=1)) <= 0.2 * step)
    return {"lattice_given": True, "lattice_shared": shared}


@dataclass(frozen=True, eq=False)
class ChessboardTarget:
    """A planar chessboard; the points are its inner corners (Z = 0).

    ``cols`` x ``rows`` inner corners, ``square_mm`` apart; corner (c, r)
    sits at ``X = c * square_mm``, ``Y = -r * square_mm`` (rows run down the
    image, Y up), in the order cv2.findChessboardCorners returns them for
    pattern size ``(cols, rows)``.
    """

    cols: int
    rows: int
    square_mm: float
    name: str = "chessboard"

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.cols * self.rows, dtype=np.int64)

    @property
    def xyz(self) -> np.ndarray:
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([c.ravel() * self.square_mm, -r.ravel() * self.square_mm, np.zeros(c.size)], axis=1).astype(np.float64)

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    @property
    def layout(self) -> dict:
        return {"cols": self.cols, "rows": self.rows, "square_mm": self.square_mm}

    is_planar = True

    def __len__(self) -> int:
        return self.cols * self.rows

    def to_dict(self, **_) -> dict:
        return {"model": "chessboard-target", "version": 1, "target": "chessboard", "params": self.layout}


def marker_shape(target, row: int) -> tuple[str, float, float]:
    """Kind, size and second dimension (mm) of marker ``row``.

    dot: (``"dot"``, diameter, 0); square: side; triangle: base and height
    (``layout["triangle"]`` = [base, height] when the target gives it, else
    height = 6/7 of the base, the ratio of H's field); cross: arm length and
    arm width (``layout["cross"]`` = [length, width], else 0.27 of the length).
    """
    k = str(target.kind[row])
    d = float(target.diameter[row])
    lay = getattr(target, "layout", {}) or {}
    if k == "triangle":
        tri = lay.get("triangle")
        h = float(tri[1]) * d / float(tri[0]) if tri else d * 1.2 / 1.4
        return k, d, h
    if k == "cross":
        cro = lay.get("cross")
        w = float(cro[1]) * d / float(cro[0]) if cro else d * 0.35 / 1.3
        return k, d, w
    return k, d, 0.0


def marker_area_mm2(target, row: int) -> float:
    """Area (mm^2) of marker ``row``'s outline (:func:`marker_shape`)."""
    k, d, e = marker_shape(target, row)
    if k == "dot":
        return float(np.pi / 4 * d * d)
    if k == "square":
        return d * d
    if k == "triangle":
        return 0.5 * d * e
    return 2.0 * d * e - e * e


def two_level_plate(
    *,
    pitch_mm: float = 15.0,
    level_gap_mm: float = 3.0,
    dot_diameter_mm: float = 3.2,
    i_range: tuple[int, int] = (-3, 3),
    j_range: tuple[int, int] = (-3, 3),
    square_mm: float | None = 4.5,
    square_gap: tuple[int, int] = (1, 0),
    triangle: tuple[float, float] | None = (5.0, 6.0),
    triangle_gap: tuple[int, int] = (-2, 1),
    holes: tuple = (),
    hole_diameter_mm: float = 5.0,
    polarity: str = "bright",
    back_pitch_mm: float | None = None,
    back_offset_mm: tuple[float, float] | None = None,
) -> DotTarget:
    """A two-level staggered dot plate (stereo-PIV / 3D metrology style).

    Front level (Z = 0): dots at ``(pitch i, pitch j)`` for i, j in the
    ranges; back level (Z = ``-level_gap_mm``): dots offset by half a pitch
    in X and Y, ``(pitch (i + 1/2), pitch (j + 1/2))`` for i, j from the
    lower bound to one below the upper one. Every dot's nearest neighbours
    lie on the other level, at 45 degrees, ``pitch / sqrt(2)`` away.

    Lattice indices are the native places of the combined lattice,
    ``(2 X / pitch, 2 Y / pitch)``: front dots sit on (even, even) places,
    back dots on (odd, odd) ones, and the places with one odd and one even
    index are the gaps between four dots (two of each level). The special
    markers sit in gaps rather than replacing a dot: a filled square on the
    front level at native place ``square_gap`` (default (1, 0): between the
    front dots (0, 0) and (pitch, 0)) and a filled triangle (base, height;
    apex towards +Y) on the back level at ``triangle_gap`` (default
    (-2, 1)). Pass ``None`` to leave one out. Defaults (our choice, a common
    plate): 15 mm pitch, levels 3 mm apart, 3.2 mm white dots on black
    anodised aluminium (polarity "bright"), 7 x 7 front and 6 x 6 back dots
    (a 100 mm plate). The origin is the front dot (0, 0); ids are
    :func:`lattice_id` of the native place. ``holes``: native gap places of
    drilled holes (``hole_diameter_mm``) in the front level; they are not
    markers (the layout keeps them as ``holes_xyz_mm`` for the simulator,
    which draws each as a dark ring around a bright bore).

    A different pitch on the back level: ``back_pitch_mm`` (e.g. 7.5 mm
    behind a 15 mm front level). The back dots then sit at
    ``back_offset_mm + back_pitch (k, l)`` (default offset half a back pitch
    in X and Y) inside the front level's extent; the levels share no
    lattice, so each level has its own (:func:`microcal.targets.layout.describe`).
    Lattice indices of the back dots are ``(k, l)``, their ids
    ``2000000 + lattice_id(k, l)``; the special markers' gap places stay in
    units of half a front pitch, and a gap of one level need not be a gap of
    the other (the target check refuses a special marker that overlaps a dot).
    """
    _positive("two_level_plate", pitch_mm=pitch_mm, level_gap_mm=level_gap_mm, dot_diameter_mm=dot_diameter_mm)
    if i_range[0] >= i_range[1] or j_range[0] >= j_range[1]:
        raise InputError(f"two_level_plate: needs at least 2 x 2 front dots, got i {i_range}, j {j_range}")
    per_level = back_pitch_mm is not None and back_pitch_mm != pitch_mm
    if per_level:
        _positive("two_level_plate", back_pitch_mm=back_pitch_mm)
    nat, lev = [], []
    for j in range(j_range[0], j_range[1] + 1):
        for i in range(i_range[0], i_range[1] + 1):
            nat.append((2 * i, 2 * j)); lev.append(0)
    if per_level:
        back_nat, back_xy = _back_level(pitch_mm, float(back_pitch_mm), back_offset_mm, i_range, j_range,
                                        dot_diameter_mm)
    else:
        for j in range(j_range[0], j_range[1]):
            for i in range(i_range[0], i_range[1]):
                nat.append((2 * i + 1, 2 * j + 1)); lev.append(1)
        back_nat, back_xy = np.zeros((0, 2), np.int64), np.zeros((0, 2))
    n_front_grid = len(nat)
    kind = ["dot"] * (len(nat) + len(back_nat))
    dia = [float(dot_diameter_mm)] * (len(nat) + len(back_nat))
    spec_nat, spec_lev = [], []
    for name, size, gap, level in (("square", square_mm, square_gap, 0), ("triangle", triangle, triangle_gap, 1)):
        if size is None:
            continue
        g = (int(gap[0]), int(gap[1]))
        if not per_level and (g[0] + g[1]) % 2 == 0:
            raise InputError(f"two_level_plate: {name}_gap {list(g)} is a dot place, not a gap (one index odd, one even)")
        spec_nat.append(g); spec_lev.append(level); kind.append(name)
        dia.append(float(size if name == "square" else size[0]))
    grid_nat = np.array(nat + spec_nat, dtype=np.int64).reshape(-1, 2)
    grid_lev = np.array(lev + spec_lev)
    grid_xyz = np.column_stack([grid_nat * (pitch_mm / 2.0), -level_gap_mm * grid_lev]).astype(np.float64)
    back_xyz = np.column_stack([back_xy, np.full(len(back_xy), -float(level_gap_mm))]).reshape(-1, 3)
    xyz = np.concatenate([grid_xyz[:n_front_grid], back_xyz, grid_xyz[n_front_grid:]])
    nat = np.concatenate([grid_nat[:n_front_grid], back_nat, grid_nat[n_front_grid:]]).astype(np.int64)
    ids = np.concatenate([lattice_id(grid_nat[:n_front_grid, 0], grid_nat[:n_front_grid, 1]),
                          2000000 + lattice_id(back_nat[:, 0], back_nat[:, 1]),
                          lattice_id(grid_nat[n_front_grid:, 0], grid_nat[n_front_grid:, 1])])
    return DotTarget(
        name="two-level-plate",
        ids=ids.astype(np.int64),
        xyz=xyz,
        diameter=np.array(dia),
        kind=np.array(kind, dtype="<U8"),
        lattice=nat,
        classes=np.zeros(len(nat), dtype=np.int64),
        polarity=polarity,
        layout={
            "generator": "two-level-plate",
            "pitch_mm": pitch_mm,
            "level_gap_mm": level_gap_mm,
            "dot_diameter_mm": dot_diameter_mm,
            "i_range": list(i_range),
            "j_range": list(j_range),
            "square_mm": square_mm,
            "square_gap": list(square_gap),
            "triangle": list(triangle) if triangle is not None else None,
            "triangle_gap": list(triangle_gap),
            "holes_xyz_mm": [[float(g[0]) * pitch_mm / 2, float(g[1]) * pitch_mm / 2, 0.0] for g in holes],
            "hole_diameter_mm": float(hole_diameter_mm),
            "back_pitch_mm": float(back_pitch_mm) if per_level else None,
            "back_offset_mm": [float(v) for v in back_xy[0] - back_nat[0] * float(back_pitch_mm)] if per_level else None,
        },
    )


def _back_level(pitch_mm, back_pitch_mm, back_offset_mm, i_range, j_range, dot_diameter_mm):
    """Back-level places ``(k, l)`` and (X, Y) of a two-level plate with its own
    back pitch: inside the front level's extent, none overlapping a front dot."""
    off = (0.5 * back_pitch_mm, 0.5 * back_pitch_mm) if back_offset_mm is None else tuple(map(float, back_offset_mm))
    if len(off) != 2:
        raise InputError(f"two_level_plate: back_offset_mm must be two numbers, got {back_offset_mm!r}")
    lo = np.array([i_range[0], j_range[0]], float) * pitch_mm
    hi = np.array([i_range[1], j_range[1]], float) * pitch_mm
    k0 = np.ceil((lo - off) / back_pitch_mm - 1e-9).astype(int)
    k1 = np.floor((hi - off) / back_pitch_mm + 1e-9).astype(int)
    kk, ll = np.meshgrid(np.arange(k0[0], k1[0] + 1), np.arange(k0[1], k1[1] + 1))
    nat = np.stack([kk.ravel(), ll.ravel()], axis=1).astype(np.int64)
    xy = nat * back_pitch_mm + np.array(off)
    if len(xy) < 4:
        raise InputError(f"two_level_plate: back_pitch_mm {back_pitch_mm:g} leaves fewer than 4 back dots")
    fi, fj = np.meshgrid(np.arange(i_range[0], i_range[1] + 1), np.arange(j_range[0], j_range[1] + 1))
    front = np.stack([fi.ravel(), fj.ravel()], axis=1) * pitch_mm
    d = np.min(np.linalg.norm(xy[:, None, :] - front[None, :, :], axis=2))
    if d < 1.5 * dot_diameter_mm:
        raise InputError(f"two_level_plate: with back_pitch_mm {back_pitch_mm:g} and back_offset_mm {list(off)} a back "
                         f"dot lies {d:g} mm from a front dot (dots {dot_diameter_mm:g} mm); expected at least "
                         f"1.5 dot diameters: choose another back_offset_mm")
    return nat, xy


def hex_plate(
    *,
    pitch_mm: float = 10.0,
    rows: int = 9,
    cols: int = 9,
    level_gap_mm: float = 2.0,
    dot_diameter_mm: float = 2.5,
    triangle: tuple[float, float] | None = (3.0, 3.6),
    polarity: str = "bright",
) -> DotTarget:
    """A hexagonal-lattice 3D plate: rows of dots ``pitch_mm`` apart, every
    other row shifted by half a pitch, rows ``pitch sqrt(3) / 2`` apart, so
    each dot has six neighbours at ``pitch_mm``; alternate rows on two levels
    (even rows Z = 0, odd rows Z = ``-level_gap_mm``). A triangle (apex +Y)
    sits in the gap at the centre of the triangle of dots (0, 0), (1, 0) and
    (0, 1) on the front level (3 mm base, 3.6 mm high: a larger one would
    touch the back-level dot above it in an oblique view, whose parallax
    moves that dot towards it). Our choice of a test plate; lattice indices
    ``(2 col + row mod 2, row)``, the origin at dot (0, 0).
    """
    _positive("hex_plate", pitch_mm=pitch_mm, rows=rows, cols=cols, level_gap_mm=level_gap_mm,
              dot_diameter_mm=dot_diameter_mm)
    r0, c0 = rows // 2, cols // 2
    nat, xyz = [], []
    for r in range(-r0, rows - r0):
        for c in range(-c0, cols - c0):
            nat.append((2 * c + (r % 2), r))
            xyz.append([pitch_mm * (c + 0.5 * (r % 2)), pitch_mm * np.sqrt(3) / 2 * r, -level_gap_mm * (r % 2)])
    kind = ["dot"] * len(nat)
    dia = [float(dot_diameter_mm)] * len(nat)
    if triangle is not None:
        kind.append("triangle")
        dia.append(float(triangle[0]))
        nat.append((1, 10000))  # not a lattice place
        xyz.append([pitch_mm / 2.0, pitch_mm * np.sqrt(3) / 6.0, 0.0])
    nat = np.array(nat, dtype=np.int64)
    ids = np.arange(len(nat), dtype=np.int64) + 1
    return DotTarget(
        name="hex-plate", ids=ids, xyz=np.array(xyz, dtype=np.float64), diameter=np.array(dia),
        kind=np.array(kind, dtype="<U8"), lattice=nat, classes=np.zeros(len(nat), dtype=np.int64),
        polarity=polarity,
        layout={"generator": "hex-plate", "pitch_mm": pitch_mm, "rows": rows, "cols": cols,
                "level_gap_mm": level_gap_mm, "dot_diameter_mm": dot_diameter_mm,
                "triangle": list(triangle) if triangle is not None else None},
    )


def _jsonable(obj):
    from microcal.io import to_jsonable

    return to_jsonable(obj, nan_to_none=False)


def _positive(fn: str, **kw):
    for k, v in kw.items():
        if not (isinstance(v, (int, float, np.integer, np.floating)) and v > 0):
            raise InputError(f"{fn}: {k} must be > 0, got {v}")


def stepped_field(
    *,
    pitch_mm: float = 2.5,
    line_spacing_mm: float = 1.25,
    stagger_mm: float | None = None,
    heights_mm: tuple[float, ...] = (0.5, 0.0, 0.5, 1.0),
    height_offset: int = 1,
    dot_diameter_mm: float = 0.8,
    i_range: tuple[int, int] = (-6, 6),
    j_range: tuple[int, int] = (-24, 24),
    square_mm: float | None = 1.6,
    triangle: tuple[float, float] | None = (1.4, 1.2),
    triangle_line: int = -2,
    cross: tuple[float, float] | None = (1.3, 0.35),
    cross_line: int = 2,
    omit_around_square: bool = True,
    polarity: str = "bright",
) -> DotTarget:
    """The 3D stepped dot field of H Sec. 2.2 / Fig. 3, parametric.

    Dots lie on lines parallel to X. A dot at lattice place ``(i, j)`` sits at
    ``X = pitch_mm * i + stagger_mm * (j mod 2)``, ``Y = line_spacing_mm * j``,
    ``Z = heights_mm[(j + height_offset) mod len(heights_mm)]``.

    Defaults (H Sec. 2.2, Eq. 16; dimensions the paper leaves open are our
    choice and parameters): 2.5 mm in-line pitch, 1.25 mm line spacing,
    odd lines staggered by half the pitch (1.25 mm) so nearest neighbours
    form 90 degree angles; three height levels 0.5 mm apart assigned by line
    index as H Eq. 16 with the square's line as line index 1: Z = 0 on the
    square's line, 0.5 mm on lines +-1, 1.0 mm on lines +-2 (a stepped
    profile repeating every four lines); dots 0.8 mm in diameter (our choice);
    lattice i in [-6, 6], j in [-24, 24] (a 30 x 60 mm field, our choice).
    Special markers (our sizes): a 1.6 mm square at the origin (it replaces
    dot (0, 0); the four diagonal dots next to it are left out so its two
    nearest neighbours are the in-line dots at X = +-2.5 mm, as H Eq. 8
    needs), an isosceles triangle (base 1.4 mm, height 1.2 mm, apex towards
    +Y) replacing the dot on line ``triangle_line`` at X = 0 and a cross
    (arms 1.3 mm long, 0.35 mm wide) replacing the dot on line
    ``cross_line`` at X = 0. Pass ``None`` to leave a special marker out.
    A special marker's coordinates are its area centroid (for the triangle:
    one third of its height above its base).
    White laser-marked dots on black anodised aluminium: polarity "bright".
    """
    if stagger_mm is None:
        stagger_mm = pitch_mm / 2.0
    _positive("stepped_field", pitch_mm=pitch_mm, line_spacing_mm=line_spacing_mm, dot_diameter_mm=dot_diameter_mm)
    if not heights_mm:
        raise InputError("stepped_field: heights_mm must name at least one height")
    if i_range[0] > i_range[1] or j_range[0] > j_range[1]:
        raise InputError(f"stepped_field: empty lattice range i {i_range}, j {j_range}")
    heights = np.asarray(heights_mm, dtype=np.float64)
    ii, jj = np.meshgrid(np.arange(i_range[0], i_range[1] + 1), np.arange(j_range[0], j_range[1] + 1))
    ii, jj = ii.ravel(), jj.ravel()
    keep = np.ones(ii.size, dtype=bool)
    if square_mm is not None and omit_around_square:
        # the dots next to the square along the diagonals: (0 or -1, +-1) lattice places at X = +-stagger
        for di in (-1, 0):
            for dj in (-1, 1):
                keep &= ~((ii == di) & (jj == dj))
    ii, jj = ii[keep], jj[keep]
    X = pitch_mm * ii + stagger_mm * np.mod(jj, 2)
    Y = line_spacing_mm * jj
    Z = heights[np.mod(jj + height_offset, len(heights))]
    kind = np.full(ii.size, "dot", dtype="<U8")
    dia = np.full(ii.size, float(dot_diameter_mm))
    specials = {}
    if square_mm is not None:
        specials["square"] = (0, 0, float(square_mm))
    if triangle is not None:
        specials["triangle"] = (0, int(triangle_line), float(triangle[0]))
    if cross is not None:
        specials["cross"] = (0, int(cross_line), float(cross[0]))
    for name, (si, sj, size) in specials.items():
        hit = np.nonzero((ii == si) & (jj == sj))[0]
        if hit.size != 1:
            raise InputError(f"stepped_field: the {name} sits on lattice place ({si}, {sj}) outside the field")
        kind[hit[0]] = name
        dia[hit[0]] = size
    if square_mm is not None:
        # the origin is the square's centre
        k = np.nonzero(kind == "square")[0][0]
        X, Y, Z = X - X[k], Y - Y[k], Z - Z[k]
    layout = {
        "generator": "stepped-field",
        "pitch_mm": pitch_mm,
        "line_spacing_mm": line_spacing_mm,
        "stagger_mm": stagger_mm,
        "heights_mm": list(map(float, heights)),
        "height_offset": height_offset,
        "dot_diameter_mm": dot_diameter_mm,
        "i_range": list(i_range),
        "j_range": list(j_range),
        "square_mm": square_mm,
        "triangle": list(triangle) if triangle is not None else None,
        "triangle_line": triangle_line,
        "cross": list(cross) if cross is not None else None,
        "cross_line": cross_line,
        "omit_around_square": omit_around_square,
    }
    return DotTarget(
        name="stepped-field",
        ids=lattice_id(ii, jj),
        xyz=np.stack([X, Y, Z], axis=1).astype(np.float64),
        diameter=dia,
        kind=kind,
        lattice=np.stack([ii, jj], axis=1).astype(np.int64),
        classes=np.zeros(ii.size, dtype=np.int64),
        polarity=polarity,
        layout=layout,
    )


def glass_field(
    *,
    diameters_mm: tuple[float, float, float] = (0.25, 0.5, 1.0),
    pitches_mm: tuple[float, float, float] = (0.5, 1.0, 2.0),
    counts: tuple[int, int, int] = (9, 13, 15),
    polarity: str = "bright",
) -> DotTarget:
    """The 2D glass evaluation field of H Sec. 2.2 / Fig. 3b, d.

    Three nested square areas of chromium dots on glass, all at Z = 0:
    ``counts[c] x counts[c]`` places of class c at pitch ``pitches_mm[c]``,
    centred on the middle of the smallest area; places of class c that fall
    inside the area of class c - 1 (within half a pitch of its outer dots)
    are left empty. Defaults: 0.25, 0.5 and 1.0 mm dots at 0.5, 1.0 and
    2.0 mm pitch (H Sec. 2.2); 9 x 9, 13 x 13 and 15 x 15 places (our
    choice: 4, 12 and 28 mm wide areas). The origin is the upper-left dot of
    the smallest area (H Sec. 2.5.2), Y up, so the field extends to +X and
    -Y from it. Lattice (i, j): column and row within the class's own grid,
    row 0 at the top. ids: ``class * 100000 + row * 100 + col``.
    """
    _positive("glass_field", **{f"diameters_mm[{k}]": v for k, v in enumerate(diameters_mm)})
    _positive("glass_field", **{f"pitches_mm[{k}]": v for k, v in enumerate(pitches_mm)})
    n0 = counts[0]
    centre = np.array([(n0 - 1) / 2 * pitches_mm[0], -(n0 - 1) / 2 * pitches_mm[0]])
    ids, xyz, dia, lat, cls_ = [], [], [], [], []
    inner_half = -1.0
    for c, (d, p, n) in enumerate(zip(diameters_mm, pitches_mm, counts)):
        half = (n - 1) / 2 * p
        for row in range(n):
            for col in range(n):
                ox = -half + col * p
                oy = half - row * p
                if max(abs(ox), abs(oy)) < inner_half + p / 2 + 1e-9 and inner_half >= 0:
                    continue
                ids.append(c * 100000 + row * 100 + col)
                xyz.append([centre[0] + ox, centre[1] + oy, 0.0])
                dia.append(d)
                lat.append([col, row])
                cls_.append(c)
        inner_half = half
    return DotTarget(
        name="glass-field",
        ids=np.array(ids, dtype=np.int64),
        xyz=np.array(xyz, dtype=np.float64),
        diameter=np.array(dia, dtype=np.float64),
        kind=np.full(len(ids), "dot", dtype="<U8"),
        lattice=np.array(lat, dtype=np.int64),
        classes=np.array(cls_, dtype=np.int64),
        polarity=polarity,
        layout={
            "generator": "glass-field",
            "diameters_mm": list(diameters_mm),
            "pitches_mm": list(pitches_mm),
            "counts": list(counts),
        },
    )


def circle_grid(
    rows: int,
    cols: int,
    *,
    diameter: float,
    spacing: float,
    hexagonal: bool = False,
    polarity: str = "dark",
) -> DotTarget:
    """A planar regular or hexagonal circle grid as BoofCV describes it.

    Regular (``CIRCLE_GRID``): ``rows x cols`` circles ``spacing`` apart,
    circle (col c, row r) at ``X = c * spacing``, ``Y = -r * spacing``.
    Hexagonal (``CIRCLE_HEXAGONAL``): as BoofCV's current
    ``CalibrationDetectorCircleHexagonalGrid.createLayout``: row r at
    ``Y = r * spacing * sin(60 deg)`` and in row r only the columns with
    ``(r + c)`` even hold a circle, at ``X = c * spacing / 2``, so each
    circle's six neighbours are ``spacing`` away. (Older BoofCV releases
    counted rows the other way, which mirrors the layout; the real BoofCV
    views in the tests' real data fit this one.) Units are those of ``diameter`` and ``spacing``
    (BoofCV's files give no unit; ours are read as mm). Black circles on
    white paper: polarity "dark". ids: ``r * cols + c``.
    """
    _positive("circle_grid", rows=rows, cols=cols, diameter=diameter, spacing=spacing)
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    if hexagonal:
        m = (rr + cc) % 2 == 0
        rr, cc = rr[m], cc[m]
        X = cc * spacing / 2.0
        Y = rr * spacing * np.sqrt(3.0) / 2.0
    else:
        X = cc * float(spacing)
        Y = -rr * float(spacing)
    n = rr.size
    return DotTarget(
        name="circle-grid",
        ids=(rr * cols + cc).astype(np.int64),
        xyz=np.stack([X, Y, np.zeros(n)], axis=1).astype(np.float64),
        diameter=np.full(n, float(diameter)),
        kind=np.full(n, "dot", dtype="<U8"),
        lattice=np.stack([cc, rr], axis=1).astype(np.int64),
        classes=np.zeros(n, dtype=np.int64),
        polarity=polarity,
        layout={
            "generator": "circle-grid",
            "rows": rows,
            "cols": cols,
            "diameter": diameter,
            "spacing": spacing,
            "hexagonal": hexagonal,
        },
    )


def chessboard(cols: int = 19, rows: int = 19, square_mm: float = 1.2) -> ChessboardTarget:
    """A planar chessboard of ``cols x rows`` inner corners.

    Default: 19 x 19 inner corners of 1.2 mm squares (a 24 mm board, our
    choice, filling the 10 mm / 5.9 mm preset's field of view) for the
    Zhang baseline of H Sec. 2.1. OpenCV's sample board is
    ``chessboard(9, 6, 1.0)`` (built-in name ``chessboard-9x6``).
    """
    _positive("chessboard", cols=cols, rows=rows, square_mm=square_mm)
    if cols < 2 or rows < 2:
        raise InputError(f"chessboard: needs at least 2 x 2 inner corners, got {cols} x {rows}")
    return ChessboardTarget(int(cols), int(rows), float(square_mm))
