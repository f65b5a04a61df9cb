"""Per-deposit measurement on a fused height map: segmentation near the
nominal position, the bare board plane fitted around each deposit, volume
(nl), maximum and mean height (um), area, centroid offset against the print
program (um) and the flags (missing, insufficient, excess, uncertain, offset,
bridged; :data:`FLAG_MEANINGS`).

Defaults of the flags follow IPC-7527 practice: volume outside 50-150 % of
the programmed volume, the centroid more than half the programmed diameter
off.  Every threshold is the user's to set (:class:`Thresholds`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from microcal.errors import InputError

__all__ = ["Thresholds", "DepositResult", "measure_deposits", "apply_cap_fit", "add_calibration_uncertainty",
           "flags_under", "summary", "FLAGS", "FLAG_MEANINGS"]

#: Flag names in the order they are listed.
FLAGS = ("not-seen", "missing", "insufficient", "excess", "uncertain", "offset", "bridged")

#: What each flag says, as a report prints it.
FLAG_MEANINGS = {
    "not-seen": "fewer than two images see the deposit's surroundings: not measured",
    "missing": "volume below the missing threshold, or no paste texture on the footprint",
    "insufficient": "volume below the window, or too near its lower limit to prove it inside "
                    "(the guard band: reading - k u)",
    "excess": "volume above the window, or too near its upper limit to prove it inside (reading + k u)",
    "uncertain": "the reading is inside the volume window, but its standard uncertainty exceeds the "
                 "measurement's limit (max_u_pct): neither good nor bad can be shown; measure it again",
    "offset": "centroid farther off the program than the offset threshold (less the guard band)",
    "bridged": "the paste runs into a neighbour's footprint",
}


@dataclass(frozen=True)
class Thresholds:
    """Flag thresholds (percent of the programmed volume; fraction of the
    programmed diameter; um).

    missing_pct : below this volume a deposit is ``missing`` (default 25 %).
    insufficient_pct, excess_pct : the volume window (default 50-150 %,
        IPC-7527 practice); outside it: ``insufficient`` / ``excess``.
    offset_fraction : centroid offset beyond this fraction of the
        diameter: ``offset`` (default 0.5).
    segment_um : height above the local board plane that counts as paste
        (default 15 um).
    paste_texture_dn : local grey-level standard deviation (DN) above which
        a cell looks like paste (grains) rather than flat copper or mask;
        the segmentation keeps only such cells, which undoes the fattening
        of window matching over the flat surroundings (default 0: off).
    guard : the coverage factor ``k`` of the guard bands (ISO 14253-1's
        rule for proving conformance): a deposit passes the volume window
        only when ``volume_pct +- k u`` lies inside it, ``u`` its standard
        uncertainty (``volume_u_pct``); the offset likewise with
        ``offset_u_um``.  A measurement on the threshold is not proof of a
        good deposit.  Default 3: a defect exactly at a limit (the jet's
        50 % and 150 % drops are) is flagged with probability Phi(k) under
        an honest u, 99.87 % at k = 3 against 97.7 % at k = 2, so of 23 such
        defects k = 2 lets one escape in two runs out of five (1 - 0.977^23)
        and k = 3 one in thirty-three.  A good deposit is flagged only when
        it reads within ``k u`` of a limit (u is 1-2 % of the volume).  0:
        the plain window (a deposit without an uncertainty, e.g. a
        dense-map figure, is always judged so).
    max_u_pct : the largest standard uncertainty of the volume (percent of
        the programmed volume) with which a reading inside the window but
        within ``k u`` of a limit is judged against that limit
        (``insufficient`` / ``excess``).  Above it the measurement cannot
        tell a good deposit from a bad one and the deposit is ``uncertain``
        instead: it is not passed, but neither is a 109 % reading with u =
        17 % (a deposit at the edge of a single short stage pair) called
        ``excess``.  A reading outside the window keeps its flag whatever
        its u.  Default 5 %: six standard uncertainties are then at most 30 %
        of the default window's 100 % width (a precision-to-tolerance ratio
        of 0.3, the edge of what gauge studies call marginal); on the
        bench's 12 boards no good deposit's u exceeds 2.2 %.  0: off
        (every such reading is judged against the nearer limit, as before).
    missing_texture_dn : a deposit whose programmed footprint (its inner
        60 %) shows a median local grey-level standard deviation below this
        has no paste there: ``missing``, whatever height the matching read
        on the textureless pad (default 5 DN: the simulated paste reads 11-15
        DN, a bare pad 1-2 DN; 0 switches the test off, e.g. for a paste
        without visible grains).
    """

    missing_pct: float = 25.0
    insufficient_pct: float = 50.0
    excess_pct: float = 150.0
    offset_fraction: float = 0.5
    segment_um: float = 15.0
    paste_texture_dn: float = 0.0
    missing_texture_dn: float = 5.0
    guard: float = 3.0
    max_u_pct: float = 5.0

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise InputError(f"thresholds: {k} must be a number >= 0, got {v!r}")
        if not self.missing_pct <= self.insufficient_pct < self.excess_pct:
            raise InputError("thresholds: expected missing_pct <= insufficient_pct < excess_pct, got "
                             f"{self.missing_pct}, {self.insufficient_pct}, {self.excess_pct}")


@dataclass
class DepositResult:
    """One deposit's measurement (board frame, units in the names).

    ``*_u_*`` are standard uncertainties (k = 1) of the cap fit from its
    intensity residuals (the image noise and the misfit they show, the board
    plane's spread), combined with the calibration's share where the camera
    carries a covariance (``volume_u_cal_pct``, ``height_u_cal_um``,
    ``offset_u_cal_um``, also given alone; :func:`add_calibration_uncertainty`), and the centre's
    with the stage errors' share the stage registration cannot correct (``offset_u_stage_um``;
    :func:`add_stage_uncertainty`): NaN for a dense-map figure (docs/inspection.md)."""

    id: int
    x_mm: float
    y_mm: float
    volume_nominal_nl: float
    diameter_nominal_um: float
    volume_nl: float = float("nan")
    volume_pct: float = float("nan")
    volume_u_pct: float = float("nan")
    height_max_um: float = float("nan")
    height_u_um: float = float("nan")
    height_mean_um: float = float("nan")
    area_mm2: float = float("nan")
    centroid_x_mm: float = float("nan")
    centroid_y_mm: float = float("nan")
    offset_x_um: float = float("nan")
    offset_y_um: float = float("nan")
    offset_um: float = float("nan")
    offset_u_um: float = float("nan")
    volume_u_cal_pct: float = float("nan")
    height_u_cal_um: float = float("nan")
    offset_u_cal_um: float = float("nan")
    offset_u_stage_um: float = float("nan")
    confidence: float = 0.0
    plane_cells: int = 0
    method: str = "dense"
    flags: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _plane_fit(x, y, z):
    """Least-squares plane z = a + b x + c y with two rounds of 3-sigma rejection."""
    from microcal.geometry import robust_lstsq

    coef, keep, _ = robust_lstsq(np.stack([np.ones_like(x), x, y], 1), z, min_points=10, floor=1e-6,
                                 start=[np.median(z), 0.0, 0.0])
    return coef, int(keep.sum())


def _apex(h: np.ndarray, comp: np.ndarray, cell_mm: float) -> float:
    """Maximum height: a quadratic fitted to the smoothed map within 6
    cells of its highest point inside the component."""
    import cv2

    hs = cv2.GaussianBlur(np.where(np.isfinite(h), h, 0).astype(np.float32), (0, 0), 1.0)
    hs = np.where(comp, hs, -np.inf)
    i, j = np.unravel_index(int(np.argmax(hs)), hs.shape)
    r = 6
    i0, i1, j0, j1 = max(0, i - r), min(h.shape[0], i + r + 1), max(0, j - r), min(h.shape[1], j + r + 1)
    ii, jj = np.mgrid[i0:i1, j0:j1]
    z = h[i0:i1, j0:j1]
    ok = np.isfinite(z) & ((ii - i) ** 2 + (jj - j) ** 2 <= r * r)
    if ok.sum() < 8:
        return float(np.nanmax(np.where(comp, h, np.nan)))
    x, y = (jj - j)[ok].astype(float), (ii - i)[ok].astype(float)
    A = np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], 1)
    c, *_ = np.linalg.lstsq(A, z[ok].astype(float), rcond=None)
    H = np.array([[2 * c[3], c[5]], [c[5], 2 * c[4]]])
    try:
        p = -np.linalg.solve(H, c[1:3])
    except np.linalg.LinAlgError:
        return float(c[0])
    if np.any(np.abs(p) > r) or np.any(np.linalg.eigvalsh(H) >= 0):
        return float(c[0])
    return float(c[0] + 0.5 * c[1:3] @ p)


def measure_deposits(hmap, program, thresholds: Thresholds | None = None,
                     progress=None) -> list[DepositResult]:
    """Measure every deposit of ``program`` on ``hmap``.

    Parameters
    ----------
    hmap : microcal.measure.stereo.HeightMap
    program : microcal.targets.board.PrintProgram
    thresholds : Thresholds, optional
    progress : callable, optional
        ``progress(n_done)`` after every deposit.

    Returns
    -------
    list of DepositResult, in program order.  A deposit whose surroundings
    fewer than two images see gets the flag ``not-seen`` and NaN figures.

    Raises
    ------
    InputError
        No deposit of the program lies inside the reconstructed area.
    """
    import cv2
    from scipy.spatial import cKDTree

    th = thresholds or Thresholds()
    g = hmap.grid
    cell = g.cell_mm
    z = hmap.z_mm.astype(np.float64)
    conf = hmap.confidence
    centres = program.stage_xy_mm
    tree = cKDTree(centres)
    D = program.diameter_um * 1e-3
    # how far the bridge test looks: into the cells of the neighbours beside
    # each deposit (those within 1.5 x the nearest one's distance: on a grid
    # the row, the column and the diagonal), half the way to the farthest
    d_nn = _neighbour_reach(centres, tree)
    out: list[DepositResult] = []
    partners: dict[int, set] = {}
    seen_any = False
    for n in range(len(program)):
        c = centres[n]
        res = DepositResult(id=int(program.ids[n]), x_mm=float(program.xy_mm[n, 0]),
                            y_mm=float(program.xy_mm[n, 1]),
                            volume_nominal_nl=float(program.volume_nl[n]),
                            diameter_nominal_um=float(program.diameter_um[n]))
        out.append(res)
        r_out = 0.5 * D[n] + 0.35
        cj, ci = g.to_cell(c)[0]
        rr = int(np.ceil(r_out / cell))
        i0, i1 = int(round(ci)) - rr, int(round(ci)) + rr + 1
        j0, j1 = int(round(cj)) - rr, int(round(cj)) + rr + 1
        if i0 < 0 or j0 < 0 or i1 > g.shape[0] or j1 > g.shape[1]:
            res.flags = ["not-seen"]
            continue
        zz = z[i0:i1, j0:j1]
        pt = _paste_cells(hmap, (slice(i0, i1), slice(j0, j1)), th)
        cc = conf[i0:i1, j0:j1]
        nv = hmap.n_views[i0:i1, j0:j1]
        ii, jj = np.mgrid[i0:i1, j0:j1]
        X = g.origin_mm[0] + jj * cell
        Y = g.origin_mm[1] + ii * cell
        rad = np.hypot(X - c[0], Y - c[1])
        disc = rad <= r_out
        if np.mean(nv[disc] >= 2) < 0.99 or not np.all(np.isfinite(zz[disc & (rad < 0.5 * D[n] + 0.1)])):
            res.flags = ["not-seen"]
            continue
        seen_any = True
        if hmap.texture_dn is not None and th.missing_texture_dn > 0 and \
                float(np.median(hmap.texture_dn[i0:i1, j0:j1][rad < 0.3 * D[n]])) < th.missing_texture_dn:
            # no paste texture where the deposit should be (a bare pad: any height fits it)
            _missing(res, cc, rad, D[n])
            continue
        # the deposit's own region: nearer to it than to any other nominal centre
        # (a cell of the disc has its nearest centre within 2 r_out of this one)
        owner, _ = _owners(X, Y, c, centres, tree, 2 * r_out)
        own = (owner == n) & disc
        # first pass: the board from the map's plane (a board not level in
        # its clamp) and the median of the disc's outer ring (one bowed),
        # segment, then the local plane
        base = hmap.board_z(X, Y)
        h = (zz - base) * 1000.0
        outer = disc & own & np.isfinite(h) & (rad > 0.5 * D[n] + 0.15)
        if outer.sum() >= 30:
            h = h - float(np.median(h[outer]))
        comp_all = _component(h, th.segment_um, rad, 0.5 * D[n] + 0.1, disc)
        near = cv2.dilate(comp_all.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
        ring = disc & own & ~near & (cc > 0.2) & np.isfinite(zz) & (rad > 0.5 * D[n] + 0.05)
        if ring.sum() >= 30:
            coef, res.plane_cells = _plane_fit(X[ring] - c[0], Y[ring] - c[1], zz[ring])
            plane = coef[0] + coef[1] * (X - c[0]) + coef[2] * (Y - c[1])
        else:
            plane = base
        h = (zz - plane) * 1000.0
        comp_all = _component(h, th.segment_um, rad, 0.5 * D[n] + 0.1, disc & pt)
        comp = comp_all & own
        # (paste that stops inside the disc bridges nothing beyond it)
        reached = _bridged_to(owner[comp_all & ~own & disc], hmap, c, n, centres, tree, D, r_out,
                              float(d_nn[n]) if np.any(comp_all & (rad >= r_out - 2 * cell)) else 0.0,
                              0.5 * D[n] + 0.1, th)
        bridged = bool(reached)
        for m in reached:
            # the paste runs into the regions of these neighbours: they are bridged too
            partners.setdefault(m, set()).add(n)
        if not comp.any():
            _missing(res, cc, rad, D[n])
            continue
        skirt = (cv2.dilate(comp.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0) & own
        hv = np.where(skirt & np.isfinite(h), h, 0.0)
        vol_mm3 = float(hv.sum()) * 1e-3 * cell * cell
        res.volume_nl = vol_mm3 * 1e3
        res.volume_pct = 100.0 * res.volume_nl / float(program.volume_nl[n])
        res.area_mm2 = float(comp.sum()) * cell * cell
        res.height_mean_um = 1000.0 * vol_mm3 / max(res.area_mm2, 1e-12)
        res.height_max_um = _apex(h, comp, cell)
        w = np.clip(hv, 0, None)
        sw = float(w.sum())
        if sw > 0:
            cx, cy = (float(v) for v in program.to_board([(w * X).sum() / sw, (w * Y).sum() / sw]))
            res.centroid_x_mm, res.centroid_y_mm = cx, cy
            res.offset_x_um = (cx - res.x_mm) * 1000.0
            res.offset_y_um = (cy - res.y_mm) * 1000.0
            res.offset_um = float(np.hypot(res.offset_x_um, res.offset_y_um))
        res.confidence = float(np.mean(cc[comp]))
        res.flags = _flags(res, th, bridged)
        if progress is not None:
            progress(n + 1)
    _flag_bridge_partners(out, partners)
    if not seen_any:
        raise InputError("program: no deposit lies inside the area the images reconstruct "
                         "(check the board origin and the program's coordinates)")
    return out


def _paste_cells(hmap, sl, th) -> np.ndarray:
    """The cells of the map's slices ``sl`` that may hold paste: where the
    grey level's texture exceeds ``th.paste_texture_dn`` (dilated by a
    cell), all of them when that test is off."""
    import cv2

    shape = hmap.z_mm[sl].shape
    if hmap.texture_dn is None or th.paste_texture_dn <= 0:
        return np.ones(shape, bool)
    return cv2.dilate((hmap.texture_dn[sl] > th.paste_texture_dn).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


def _owners(X, Y, c, centres, tree, radius_mm: float):
    """Each cell's deposit (the index of the nominal centre nearest to it,
    of those within ``radius_mm`` of ``c``) and ``(those indices, the
    squared distances (cells, indices))``; ``X``, ``Y`` the cells' world x
    and y (arrays that broadcast to the cells' shape)."""
    cand = np.asarray(tree.query_ball_point(c, radius_mm + 1e-9), int)
    d2 = (X[..., None] - centres[cand, 0]) ** 2 + (Y[..., None] - centres[cand, 1]) ** 2
    return cand[np.argmin(d2, axis=-1)], (cand, d2)


def _neighbour_reach(centres, tree) -> np.ndarray:
    """Per deposit, the distance (mm) to the farthest of its neighbours
    within 1.5 x its nearest one's (inf for a lone deposit)."""
    out = np.full(len(centres), np.inf)
    if len(centres) < 2:
        return out
    nearest = tree.query(centres, k=2)[0][:, 1]
    for n, c in enumerate(centres):
        near = [m for m in tree.query_ball_point(c, 1.5 * nearest[n] + 1e-9) if m != n]
        out[n] = max(float(np.hypot(*(centres[m] - c))) for m in near)
    return out


def _bridged_to(seen, hmap, c, n: int, centres, tree, D_mm, r_out: float, d_nn: float, r_in_mm: float,
                th) -> set:
    """The neighbours into whose cells (those nearer to their nominal centre
    than to deposit ``n``'s) the paste connected to deposit ``n`` runs:
    those of ``seen`` (the owners of its paste's cells in its measuring
    disc, radius ``r_out``), else those it reaches within half the way to
    the farthest neighbour beside it (``d_nn`` away: :func:`_neighbour_reach`;
    0 when its paste stops inside the disc) and 0.1 mm on (at most ``r_out
    + 1`` mm; the window clipped to the map), above the board plane fitted
    to that window's cells off every programmed deposit (discs of 0.6 D +
    0.1 mm; ``D_mm`` the programmed diameters), else the map's
    (:meth:`~microcal.measure.stereo.HeightMap.board_z`).  Two small
    deposits 1.5 mm apart were not seen bridged by a 180 um ridge from
    either disc, nor two 1.7 mm apart with a third deposit nearer.  (The
    deposit's own plane, fitted on its ring, is no plane to look this far
    on: one tilted 64 um per mm by a misplaced deposit's paste made paste
    of the bare board around it.)"""
    reached = {int(m) for m in np.unique(seen)}
    r_mm = min(0.5 * d_nn + 0.1, r_out + 1.0)
    if reached or r_mm <= r_out:
        return reached
    g = hmap.grid
    cell = g.cell_mm
    cj, ci = g.to_cell(c)[0]
    rr = int(np.ceil(r_mm / cell))
    i0, i1 = max(0, int(round(ci)) - rr), min(g.shape[0], int(round(ci)) + rr + 1)
    j0, j1 = max(0, int(round(cj)) - rr), min(g.shape[1], int(round(cj)) + rr + 1)
    if i1 <= i0 or j1 <= j0:
        return set()
    zz = hmap.z_mm[i0:i1, j0:j1].astype(np.float64)
    X = g.origin_mm[0] + np.arange(j0, j1)[None, :] * cell
    Y = g.origin_mm[1] + np.arange(i0, i1)[:, None] * cell
    rad = np.hypot(X - c[0], Y - c[1])
    reach = rad <= r_mm
    owner, (cand, d2) = _owners(X, Y, c, centres, tree, 2 * r_mm)
    board = reach & np.isfinite(zz) & np.all(d2 > (0.6 * D_mm[cand] + 0.1) ** 2, axis=-1)
    plane = np.broadcast_to(hmap.board_z(X, Y), zz.shape)
    if board.sum() >= 30:
        Xb, Yb = (np.broadcast_to(a, zz.shape)[board] for a in (X, Y))
        coef, _ = _plane_fit(Xb - c[0], Yb - c[1], zz[board])
        plane = coef[0] + coef[1] * (X - c[0]) + coef[2] * (Y - c[1])
    h = (zz - plane) * 1000.0
    comp = _component(h, th.segment_um, rad, r_in_mm, reach & _paste_cells(hmap, (slice(i0, i1), slice(j0, j1)), th))
    return {int(m) for m in np.unique(owner[comp & (owner != n)])}


def _flag_bridge_partners(out: list, partners: dict) -> None:
    """A bridge joins two deposits: the neighbour a deposit's paste runs into
    is bridged too, even where its own disc does not reach the bridge."""
    for m in partners:
        r = out[m]
        if "bridged" not in r.flags and not set(r.flags) & {"not-seen", "missing"}:
            r.flags = r.flags + ["bridged"]


def _missing(res: DepositResult, cc, rad, d_mm: float) -> None:
    res.volume_nl = 0.0
    res.volume_pct = 0.0
    res.height_max_um = 0.0
    res.height_mean_um = 0.0
    res.area_mm2 = 0.0
    res.confidence = float(np.mean(cc[rad < 0.5 * d_mm]))
    res.flags = ["missing"]


def _flags(res: DepositResult, th: Thresholds, bridged: bool) -> list:
    """The flags of a measured deposit under the thresholds ``th`` (with the
    guard bands of ``th.guard`` where the deposit has an uncertainty)."""
    k = th.guard
    gv = k * res.volume_u_pct if np.isfinite(res.volume_u_pct) else 0.0
    go = k * res.offset_u_um if np.isfinite(res.offset_u_um) else 0.0
    flags = []
    near = res.volume_pct < th.insufficient_pct + gv or res.volume_pct > th.excess_pct - gv
    inside = th.insufficient_pct <= res.volume_pct <= th.excess_pct
    if res.volume_pct < th.missing_pct:
        flags.append("missing")
    elif near and inside and 0 < th.max_u_pct < res.volume_u_pct:
        # inside the window, within k u of a limit, and u too large to judge
        flags.append("uncertain")
    elif res.volume_pct < th.insufficient_pct + gv:
        flags.append("insufficient")
    elif res.volume_pct > th.excess_pct - gv:
        flags.append("excess")
    if "missing" not in flags and res.offset_um > th.offset_fraction * res.diameter_nominal_um - go:
        flags.append("offset")
    if bridged:
        flags.append("bridged")
    return flags


def flags_under(res: DepositResult, thresholds: Thresholds) -> list:
    """The flags a measured deposit gets under other ``thresholds`` (e.g.
    another guard factor), its bridged flag kept: the inspection's own rule,
    for judging a run again without measuring it again."""
    if "not-seen" in res.flags:
        return list(res.flags)
    return _flags(res, thresholds, "bridged" in res.flags)


def apply_cap_fit(res: DepositResult, centre_mm, a_mm: float, h_mm: float, volume_nl: float,
                  board_origin_mm, thresholds: Thresholds | None = None, *, u_volume_nl: float = float("nan"),
                  u_height_um: float = float("nan"), u_centre_um: float = float("nan")) -> DepositResult:
    """Replace a deposit's figures by those of its cap fit (centre in the
    world frame, base radius, height, volume, and their standard
    uncertainties) and flag it again.  ``board_origin_mm``: the board
    frame's origin in the world (stage) frame, or the program (its
    placement: :meth:`microcal.targets.board.PrintProgram.to_board`).

    The area becomes the cap's base ``pi a^2``, the mean height volume /
    area; the confidence and the bridged flag stay those of the dense map.
    """
    th = thresholds or Thresholds()
    res.volume_nl = float(volume_nl)
    res.volume_pct = 100.0 * res.volume_nl / res.volume_nominal_nl
    res.height_max_um = 1000.0 * float(h_mm)
    res.area_mm2 = float(np.pi * a_mm * a_mm)
    res.height_mean_um = 1000.0 * res.volume_nl * 1e-3 / max(res.area_mm2, 1e-12)
    b = board_origin_mm.to_board(centre_mm) if hasattr(board_origin_mm, "to_board") else \
        np.asarray(centre_mm, float) - np.asarray(board_origin_mm, float)
    res.centroid_x_mm, res.centroid_y_mm = float(b[0]), float(b[1])
    res.offset_x_um = (res.centroid_x_mm - res.x_mm) * 1000.0
    res.offset_y_um = (res.centroid_y_mm - res.y_mm) * 1000.0
    res.offset_um = float(np.hypot(res.offset_x_um, res.offset_y_um))
    res.volume_u_pct = 100.0 * float(u_volume_nl) / res.volume_nominal_nl
    res.height_u_um = float(u_height_um)
    res.offset_u_um = float(u_centre_um)
    res.method = "cap-fit"
    res.flags = flags_under(res, th)
    return res


def _component(h, thr_um, rad, r_in, disc):
    """The connected region of ``h > thr_um`` inside ``disc`` that overlaps
    the nominal footprint ``rad <= r_in`` most."""
    import cv2

    m = (np.nan_to_num(h, nan=0.0) > thr_um) & disc
    # an opening cuts the thin noise bridges of the flat copper around a deposit
    m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    n, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(m)
    cnt = np.bincount(lab[(rad <= r_in) & m], minlength=n)
    cnt[0] = 0
    if cnt.max() == 0:
        return np.zeros_like(m)
    return lab == int(np.argmax(cnt))


def summary(results: list[DepositResult]) -> dict:
    """Counts per flag and the number of deposits measured."""
    counts = {f: 0 for f in FLAGS}
    for r in results:
        for f in r.flags:
            counts[f] = counts.get(f, 0) + 1
    return {"deposits": len(results), "flagged": sum(1 for r in results if r.flags),
            "flags": counts}


def add_calibration_uncertainty(res: DepositResult, u_volume_rel: float, u_height_um: float,
                                thresholds: Thresholds | None = None,
                                u_centre_um: float = float("nan")) -> DepositResult:
    """Combine a cap-fit deposit's uncertainties with the calibration's
    share (``u_volume_rel``: relative standard uncertainty of the volume;
    ``u_height_um``; ``u_centre_um``, radial, when given;
    :mod:`microcal.measure.cal_uncertainty`) in quadrature, record the
    share alone and flag the deposit again.  A deposit without a cap fit,
    or a volume or height share that is not finite, is left as it is."""
    if res.method != "cap-fit" or not (np.isfinite(u_volume_rel) and np.isfinite(u_height_um)):
        return res
    res.volume_u_cal_pct = float(100.0 * u_volume_rel * res.volume_pct / 100.0)
    res.height_u_cal_um = float(u_height_um)
    res.volume_u_pct = float(np.hypot(res.volume_u_pct, res.volume_u_cal_pct))
    res.height_u_um = float(np.hypot(res.height_u_um, res.height_u_cal_um))
    if np.isfinite(u_centre_um):
        res.offset_u_cal_um = float(u_centre_um)
        res.offset_u_um = float(np.hypot(res.offset_u_um, res.offset_u_cal_um))
    res.flags = flags_under(res, thresholds or Thresholds())
    return res


def add_stage_uncertainty(res: DepositResult, u_centre_um: float,
                          thresholds: Thresholds | None = None) -> DepositResult:
    """Combine a cap-fit deposit's centre uncertainty with the stage
    errors' share (radial, um; :mod:`microcal.measure.stage_uncertainty`)
    in quadrature, record the share alone and flag the deposit again.  A
    deposit without a cap fit, or a share that is not finite, is left as
    it is."""
    if res.method != "cap-fit" or not np.isfinite(u_centre_um):
        return res
    res.offset_u_stage_um = float(u_centre_um)
    res.offset_u_um = float(np.hypot(res.offset_u_um, res.offset_u_stage_um))
    res.flags = flags_under(res, thresholds or Thresholds())
    return res
