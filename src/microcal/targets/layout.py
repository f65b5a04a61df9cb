"""What a dot target's own geometry says: its levels, its lattice (kind,
basis, native places), each special marker's neighbourhood, the rule that
identifies the special markers, and the checks that refuse a target file no
stage could use safely (a special marker outside the lattice, a symmetric
set of special markers).

Everything here is derived from the target's coordinates, so an explicit
marker list without lattice indices or levels works like a generator. When
an explicit list gives them, its ``level`` keys are the levels, and its
``lattice`` keys decide whether the levels share one lattice or each has
its own (both checked against the coordinates when the file is read:
:meth:`microcal.targets.dots.DotTarget.from_dict`); the lattice places used
are the primitive ones of the coordinates.

Examples
--------
>>> from microcal.targets import two_level_plate
>>> lay = describe(two_level_plate())
>>> lay.lattice_kind, lay.n_levels, lay.special_rule
('staggered-two-level', 2, 'target geometry')
>>> [s.kind for s in lay.specials]
['square', 'triangle']
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from microcal.errors import InputError
from microcal.targets.dots import marker_area_mm2

__all__ = ["TargetLayout", "SpecialSignature", "LevelLattice", "describe", "check_target", "cached_layout",
           "dot_levels", "native_lattice"]


@dataclass(frozen=True)
class LevelLattice:
    """The lattice of one level of a target whose levels share none (a
    different pitch per level).

    Attributes
    ----------
    level : int
        Index into :attr:`TargetLayout.level_z_mm`.
    lattice_kind : str
        ``"square"``, ``"hexagonal"``, ``"rectangular"`` or ``"oblique"``.
    basis_mm, origin_mm : (2, 2), (2,)
        As :attr:`TargetLayout.basis_mm` and ``origin_mm``, for this level.
    native : (n, 2) int
        Native place of each of the level's dots.
    dot_rows : (n,) int
        Target rows of the level's dots.
    d_nn_mm : float
        The level's own pitch (nearest-neighbour distance).
    dot_diameter_mm : float
    steps : (K, 2) int
        Native differences of the level's nearest-neighbour pairs.
    symmetry_order : int
    """

    level: int
    lattice_kind: str
    basis_mm: np.ndarray
    origin_mm: np.ndarray
    native: np.ndarray
    dot_rows: np.ndarray
    d_nn_mm: float
    dot_diameter_mm: float
    steps: np.ndarray
    symmetry_order: int


@dataclass(frozen=True)
class SpecialSignature:
    """The neighbourhood of one special marker in the target frame.

    Attributes
    ----------
    row : int
        Row of the marker in the target.
    kind : str
    xy_mm : (2,) position
    level : int
        Index of its Z among the dot levels (nearest).
    vectors_mm : (K, 2)
        Vectors from the marker to its first shell of dots (those within
        1.3 x the nearest dot's distance; 1.6 x when the levels have their
        own lattices).
    neighbour_levels : (K,) int
    area_ratio : float
        Its outline's area over a dot's.
    """

    row: int
    kind: str
    xy_mm: np.ndarray
    level: int
    vectors_mm: np.ndarray
    neighbour_levels: np.ndarray
    area_ratio: float


@dataclass(frozen=True)
class TargetLayout:
    """A dot target's lattice, levels and special markers (see :func:`describe`).

    Attributes
    ----------
    lattice_kind : str
        ``"square"``, ``"hexagonal"``, ``"staggered-two-level"`` (a square
        lattice whose nearest neighbours lie on the other level),
        ``"rectangular"`` or ``"oblique"``.
    basis_mm : (2, 2)
        Rows: the two primitive steps of the dots' (X, Y) lattice.
    origin_mm : (2,)
        (X, Y) of native place (0, 0).
    native : (N,) int array of shape (n_dots, 2)
        Native place of each dot (rows ``dot_rows``).
    dot_rows : (n_dots,) int
    level_z_mm : (L,) the distinct dot heights, ascending
    dot_level : (n_dots,) int
    d_nn_mm : float
        Nearest-neighbour distance of the dots in (X, Y).
    steps : (K, 2) int
        Native differences of nearest-neighbour pairs.
    specials : list of SpecialSignature
    special_rule : str
        ``"H Eq. 8"`` (H's stepped field), ``"target geometry"`` or ``"none"``.
    orientation : str
        How a view's orientation is fixed.
    symmetry_order : int
        Rotations that map the (infinite) dot lattice with its levels onto
        itself (4 square, 6 hexagonal, 2 otherwise).
    level_lattices : tuple of LevelLattice
        Empty when all dots share one lattice; else one lattice per level
        (``lattice_kind`` is then ``"per-level"``, ``basis_mm``,
        ``origin_mm``, ``native`` and ``steps`` are the first level's and
        ``d_nn_mm`` is the nearest-neighbour distance over all dots).
    """

    lattice_kind: str
    basis_mm: np.ndarray
    origin_mm: np.ndarray
    native: np.ndarray
    dot_rows: np.ndarray
    level_z_mm: np.ndarray
    dot_level: np.ndarray
    d_nn_mm: float
    steps: np.ndarray
    specials: list = field(default_factory=list)
    special_rule: str = "none"
    orientation: str = ""
    symmetry_order: int = 2
    level_lattices: tuple = ()

    @property
    def n_levels(self) -> int:
        return int(len(self.level_z_mm))

    def summary(self) -> dict:
        """A JSON-able summary (``microcal target check``)."""
        extra = {}
        if self.level_lattices:
            extra["level_lattices"] = [{"level": int(ll.level), "z_mm": round(float(self.level_z_mm[ll.level]), 6),
                                        "lattice": ll.lattice_kind, "pitch_mm": round(float(ll.d_nn_mm), 6),
                                        "dots": int(len(ll.dot_rows))} for ll in self.level_lattices]
        return {
            "lattice": self.lattice_kind,
            **extra,
            "pitch_mm": round(float(self.d_nn_mm), 6),
            "levels_z_mm": [round(float(z), 6) for z in self.level_z_mm],
            "dots": int(len(self.dot_rows)),
            "special_markers": [{"kind": s.kind, "xy_mm": [round(float(v), 6) for v in s.xy_mm],
                                 "level": int(s.level), "z_mm": round(float(self.level_z_mm[s.level]), 6),
                                 "neighbours": int(len(s.vectors_mm))}
                                for s in self.specials],
            "special_rule": self.special_rule,
            "orientation": self.orientation,
        }


def dot_levels(z: np.ndarray, tol_mm: float = 0.05):
    """Distinct heights of ``z`` (clusters split at gaps > ``tol_mm``) and each value's level index."""
    z = np.asarray(z, float)
    o = np.argsort(z)
    cuts = np.nonzero(np.diff(z[o]) > tol_mm)[0]
    groups = np.split(o, cuts + 1)
    levels = np.array([float(np.mean(z[g])) for g in groups])
    idx = np.empty(len(z), dtype=np.int64)
    for k, g in enumerate(groups):
        idx[g] = k
    return levels, idx


def native_lattice(xy_mm: np.ndarray, *, where: str = "target", tol: float = 0.2):
    """Primitive basis of the points' (X, Y) lattice and each point's native place.

    Returns (basis (2, 2) rows, origin (2,), native (N, 2) int, d_nn). Raises
    InputError when the points do not lie on one lattice (within ``tol`` of a
    lattice step: measured coordinates are fine).
    """
    xy = np.asarray(xy_mm, float)
    if len(xy) < 4:
        raise InputError(f"{where}: needs at least 4 dots to form a lattice, has {len(xy)}")
    tree = cKDTree(xy)
    d, idx = tree.query(xy, k=min(9, len(xy)))
    d_nn = float(np.median(d[:, 1]))
    c = int(np.argmin(np.linalg.norm(xy - np.median(xy, axis=0), axis=1)))
    a = xy[idx[c, 1]] - xy[c]
    b = None
    for m in range(2, idx.shape[1]):
        v = xy[idx[c, m]] - xy[c]
        ang = np.degrees(np.arccos(np.clip(v @ a / np.linalg.norm(v) / np.linalg.norm(a), -1, 1)))
        if 35 <= ang <= 145:
            b = v
            break
    if b is None:
        raise InputError(f"{where}: the dots lie on a line, not a 2D lattice")
    if a[0] * b[1] - a[1] * b[0] < 0:
        b = -b
    B = np.array([a, b])
    n = np.linalg.solve(B.T, (xy - xy[c]).T).T
    nr = np.round(n)
    if np.max(np.abs(n - nr)) > tol:
        bad = int(np.argmax(np.max(np.abs(n - nr), axis=1)))
        raise InputError(f"{where}: dot at X={xy[bad, 0]:g}, Y={xy[bad, 1]:g} mm is not on the lattice of its neighbours "
                         f"(steps {a.round(4).tolist()} and {b.round(4).tolist()} mm)")
    nr = nr.astype(np.int64)
    # refine basis and origin by least squares
    X = np.column_stack([nr.astype(float), np.ones(len(nr))])
    sol, *_ = np.linalg.lstsq(X, xy, rcond=None)
    return sol[:2], sol[2], nr, d_nn


def _lattice_kind(basis, levels_of_native, native, n_levels):
    a, b = basis
    la, lb = np.linalg.norm(a), np.linalg.norm(b)
    ang = float(np.degrees(np.arccos(np.clip(a @ b / la / lb, -1, 1))))
    equal = abs(la / lb - 1) < 0.02
    if equal and abs(ang - 90) < 1:
        kind, order = "square", 4
    elif equal and (abs(ang - 60) < 1 or abs(ang - 120) < 1):
        kind, order = "hexagonal", 6
    elif abs(ang - 90) < 1:
        kind, order = "rectangular", 2
    else:
        kind, order = "oblique", 2
    if n_levels == 2 and kind == "square":
        par = levels_of_native
        if np.all(par == np.mod(native.sum(axis=1), 2)) or np.all(par == 1 - np.mod(native.sum(axis=1), 2)):
            kind = "staggered-two-level"
    return kind, order


def _rot(deg):
    t = np.radians(deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def describe(target, *, where: str | None = None) -> TargetLayout:
    """Derive a dot target's lattice, levels and special-marker neighbourhoods.

    Raises
    ------
    InputError
        Fewer than 4 dots, dots not on a lattice.
    """
    where = where or f"target {getattr(target, 'name', '?')!r}"
    kind = np.asarray(target.kind).astype(str)
    dot_rows = np.nonzero(kind == "dot")[0]
    xy = target.xyz[dot_rows, :2]
    level_lats = ()
    try:
        basis, origin, native, d_nn = native_lattice(xy, where=where)
        failure = None
    except InputError as exc:
        failure, d_nn = exc, _median_nn(xy)
    level_z, dot_level = _levels(target, dot_rows, d_nn)
    tl = getattr(target, "layout", {}) or {}
    if tl.get("lattice_given"):  # an explicit list's lattice indices say whether the levels share one
        own = not tl.get("lattice_shared")
    else:
        own = failure is not None or not _shared_lattice_usable(xy, d_nn)
    if len(level_z) > 1 and own:
        level_lats = _level_lattices(target, dot_rows, dot_level, level_z, where)
        first = level_lats[0]
        basis, origin, native = first.basis_mm, first.origin_mm, np.zeros((len(dot_rows), 2), np.int64)
        native[np.searchsorted(dot_rows, first.dot_rows)] = first.native
        lkind, order = "per-level", min(ll.symmetry_order for ll in level_lats)
        steps_arr = first.steps
    elif failure is not None:
        raise failure
    else:
        lkind, order = _lattice_kind(basis, dot_level, native, len(level_z))
        steps_arr = None
    tree = cKDTree(xy)
    pairs = np.array(sorted(tree.query_pairs(1.05 * d_nn)), dtype=np.int64).reshape(-1, 2)
    steps = set()
    for i, j in pairs:
        s = tuple(int(v) for v in native[j] - native[i])
        steps.add(s)
        steps.add((-s[0], -s[1]))
    dot_area = float(np.median([marker_area_mm2(target, r) for r in dot_rows[:50]]))
    specials = []
    for r in np.nonzero(kind != "dot")[0]:
        p = target.xyz[r, :2]
        dd, ii = tree.query(p, k=min(12, len(xy)))
        # levels with their own lattices: a wider shell, so that the parallax
        # of an oblique view cannot move a dot of the other level into it
        shell = dd <= (1.6 if level_lats else 1.3) * dd[0]
        lev = int(np.argmin(np.abs(level_z - target.xyz[r, 2])))
        specials.append(SpecialSignature(
            row=int(r), kind=str(kind[r]), xy_mm=p.copy(), level=lev,
            vectors_mm=xy[ii[shell]] - p, neighbour_levels=dot_level[ii[shell]],
            area_ratio=float(marker_area_mm2(target, r) / dot_area)))
    gen = (getattr(target, "layout", {}) or {}).get("generator", getattr(target, "name", ""))
    if not specials:
        rule = "none"
        orient = "lattice only: of the orientations its symmetry allows, target +X nearest image +u"
    elif gen == "stepped-field":
        rule = "H Eq. 8"
        orient = "square (origin) and triangle / cross (H Sec. 2.5.2)"
    else:
        rule = "target geometry"
        kinds = [s.kind for s in specials]
        if "triangle" in kinds:
            orient = "special markers and the triangle's apex (+Y)" if len(specials) > 1 else "triangle (origin, apex +Y) plus the lattice"
        elif len(specials) > 1:
            orient = "two or more special markers"
        else:
            orient = (f"the {kinds[0]} plus the lattice; the lattice's symmetry is resolved by "
                      "target +X nearest image +u")
    if steps_arr is None:
        steps_arr = np.array(sorted(steps), dtype=np.int64).reshape(-1, 2)
    return TargetLayout(lattice_kind=lkind, basis_mm=basis, origin_mm=origin, native=native, dot_rows=dot_rows,
                        level_z_mm=level_z, dot_level=dot_level, d_nn_mm=d_nn, steps=steps_arr, specials=specials,
                        special_rule=rule, orientation=orient, symmetry_order=order, level_lattices=level_lats)


def _median_nn(xy) -> float:
    d, _ = cKDTree(xy).query(xy, k=2)
    return float(np.median(d[:, 1]))


def _levels(target, dot_rows, d_nn):
    """Dot levels: the ``level`` keys of an explicit list when it gives them
    (checked against Z by :func:`check_target`), else the distinct heights."""
    given = (getattr(target, "layout", {}) or {}).get("levels_given")
    z = target.xyz[dot_rows, 2]
    if given:
        lv = np.asarray(target.layout["marker_levels"], dtype=np.int64)[dot_rows]
        names = np.unique(lv)
        idx = np.searchsorted(names, lv)
        return np.array([float(np.mean(z[idx == k])) for k in range(len(names))]), idx
    return dot_levels(z, tol_mm=max(0.02, 0.03 * d_nn))


def _shared_lattice_usable(xy, d_nn) -> bool:
    """A combined lattice that lattice growth can walk: most dots have at
    least two neighbours one lattice step away (a plate whose levels have
    different pitches may still lie on a fine common lattice, mostly empty)."""
    tree = cKDTree(xy)
    cnt = np.array([len(v) - 1 for v in tree.query_ball_point(xy, 1.05 * d_nn)])
    return bool(np.median(cnt) >= 2)


def _level_lattices(target, dot_rows, dot_level, level_z, where):
    """One :class:`LevelLattice` per level; InputError when a level is no
    lattice or two levels share a pitch (their dots could not be told apart)."""
    out = []
    for lv in range(len(level_z)):
        rows = dot_rows[dot_level == lv]
        at = f"{where}: level {lv} (Z = {level_z[lv]:g} mm)"
        basis, origin, native, d_nn = native_lattice(target.xyz[rows, :2], where=at)
        kind, order = _lattice_kind(basis, np.zeros(len(rows), int), native, 1)
        tree = cKDTree(target.xyz[rows, :2])
        steps = set()
        for i, j in tree.query_pairs(1.05 * d_nn):
            s = tuple(int(v) for v in native[j] - native[i])
            steps.update({s, (-s[0], -s[1])})
        out.append(LevelLattice(level=lv, lattice_kind=kind, basis_mm=basis, origin_mm=origin, native=native,
                                dot_rows=rows, d_nn_mm=d_nn, dot_diameter_mm=float(np.median(target.diameter[rows])),
                                steps=np.array(sorted(steps), dtype=np.int64).reshape(-1, 2), symmetry_order=order))
    pitches = sorted((ll.d_nn_mm, ll.level) for ll in out)
    for (p0, l0), (p1, l1) in zip(pitches, pitches[1:]):
        if p1 < 1.15 * p0:
            raise InputError(f"{where}: levels {l0} and {l1} have their own lattices but nearly the same pitch "
                             f"({p0:g} and {p1:g} mm), so their dots cannot be told apart in an image; expected the "
                             "levels on one shared lattice, or pitches that differ by more than 15 %")
    return tuple(out)


def _symmetric(lay: TargetLayout, target) -> str | None:
    """A rotation (deg) and centre mapping every special marker onto one of its
    kind and the dots near them onto dots of the same level, or None."""
    sp = lay.specials
    if len(sp) < 2 or any(s.kind == "triangle" for s in sp):
        return None  # one marker: handled by the lattice rule; a triangle's apex breaks every rotation
    xy = target.xyz[lay.dot_rows, :2]
    tree = cKDTree(xy)
    tol = 0.1 * lay.d_nn_mm
    fold = {"square": 90, "cross": 90}
    for k in range(1, lay.symmetry_order):
        ang = 360.0 * k / lay.symmetry_order
        if any(ang % fold.get(s.kind, 360) for s in sp):
            continue
        R = _rot(ang)
        s0 = sp[0]
        for s1 in sp:
            if s1.kind != s0.kind:
                continue
            # centre c: R (s0 - c) + c = s1
            c = np.linalg.solve(np.eye(2) - R, s1.xy_mm - R @ s0.xy_mm)
            ok = True
            for s in sp:
                q = R @ (s.xy_mm - c) + c
                if not any(t.kind == s.kind and t.level == s.level and np.linalg.norm(t.xy_mm - q) < tol for t in sp):
                    ok = False
                    break
            if not ok:
                continue
            near = np.unique(np.concatenate([tree.query_ball_point(s.xy_mm, 3.0 * lay.d_nn_mm) for s in sp]).astype(int))
            q = (xy[near] - c) @ R.T + c
            dd, jj = tree.query(q)
            if np.all(dd < tol) and np.all(lay.dot_level[jj] == lay.dot_level[near]):
                c = np.round(c, 6) + 0.0
                return f"{ang:g} deg about X={c[0]:g}, Y={c[1]:g} mm"
    return None


def check_target(target, *, where: str | None = None) -> TargetLayout:
    """Validate a dot target for detection and assignment; return its layout.

    Raises
    ------
    InputError
        A special marker outside the dot lattice or on top of a dot, or
        special markers placed symmetrically (no view could tell their
        orientation: a lattice growth from them would have to guess).
    """
    where = where or f"target {getattr(target, 'name', '?')!r}"
    lay = describe(target, where=where)
    xy = target.xyz[lay.dot_rows, :2]
    lo, hi = xy.min(axis=0) - 0.5 * lay.d_nn_mm, xy.max(axis=0) + 0.5 * lay.d_nn_mm
    dot_d = float(np.median(target.diameter[lay.dot_rows]))
    for s in lay.specials:
        dmin = float(np.min(np.linalg.norm(s.vectors_mm, axis=1)))
        at = f"{where}: the {s.kind} (id {int(target.ids[s.row])}) at X={s.xy_mm[0]:g}, Y={s.xy_mm[1]:g} mm"
        if np.any(s.xy_mm < lo) or np.any(s.xy_mm > hi) or dmin > 1.5 * lay.d_nn_mm:
            raise InputError(f"{at} lies outside the dot lattice (dots span X {xy[:, 0].min():g}..{xy[:, 0].max():g}, "
                             f"Y {xy[:, 1].min():g}..{xy[:, 1].max():g} mm); expected it among the dots")
        if dmin < 0.5 * (dot_d + float(target.diameter[s.row])) * 0.9:
            raise InputError(f"{at} overlaps a dot {dmin:g} mm away; expected it in a gap or in place of a dot")
    sym = _symmetric(lay, target)
    if sym is not None:
        raise InputError(f"{where}: the special markers are placed symmetrically (a rotation by {sym} maps them and the "
                         "lattice onto themselves), so no image can tell the target's orientation; "
                         "move one, or make one a triangle")
    return lay


_LAYOUT_CACHE: dict = {}


def cached_layout(target) -> TargetLayout:
    """:func:`check_target` of a target, cached by identity (detection and
    assignment of every image of a job ask for the same target's layout)."""
    key = id(target)
    hit = _LAYOUT_CACHE.get(key)
    if hit is None or hit[0] is not target:
        if len(_LAYOUT_CACHE) > 32:
            _LAYOUT_CACHE.clear()
        hit = _LAYOUT_CACHE[key] = (target, check_target(target))
    return hit[1]
