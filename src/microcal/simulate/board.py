"""The simulated PCB patch with jet-printed solder-paste deposits: its layout,
defects and height field, images ray cast into the height field from the
bench's stage grid (the calibration bench's camera, optics and sensor), and
the truth every inspection is judged against.

The board (defaults, each with its source)
------------------------------------------
- Board plane at world Z = 0 (the stage frame of
  :func:`microcal.simulate.scenes.perspective_camera`: x-y stage moves of the
  camera, R fixed), focus plane 50 um above it (the middle of a 100 um
  deposit; the 10mm-5.9 depth of field is 743 um, so the whole board is
  sharp to within 0.3 px of defocus blur).
- Solder mask: dark green ~45 DN with a weak texture (4 % low-frequency, 2 %
  fine; our choice).  Copper pads: ~140 DN discs of 1.25 x the deposit's
  diameter, flush with the mask (the mask's ~20 um step is not modelled).
- Deposits (H Sec. 1.1): spherical caps from 5 nl / 330 um to 50 nl / 1 mm
  (diameter by :func:`microcal.targets.board.diameter_for_volume_um`), on a
  jittered grid; the jet's own scatter N(0, 2 %) in volume and N(0, 3 um) in
  position (our assumption, inside the printer's 33 um accuracy).  The paste
  is a grainy texture of 15-40 um grains (solder powder type 3-5 clusters),
  ~115 DN +- 30 %, shaded ``0.75 + 0.25 n_z`` (diffuse ring light); an
  optional specular lobe (``specular``, DN at the mirror direction,
  Gaussian in the half-vector angle with 8 deg sigma).
- Defects from a seeded list (``defect_rate`` of the deposits): missing,
  50 % and 150 % volume, 60 um offset, a satellite drop (80 um, 0.02 nl,
  0.35-0.5 mm away), two neighbours bridged by a paste ridge.
- Images: 3 x 3 rays per pixel (``supersample``) through the camera model
  (distortion inverted), marched down into each deposit's height raster
  (2 um cells) and refined by bisection to 0.1 um; the paste albedo is
  pre-filtered to the sub-pixel footprint.  The preset's blur at the
  board's defocus is applied on the sub-pixel grid and each pixel averages
  its rays (the sensor integrates over its area: a point-sampled edge
  moves in whole pixels and biases sub-pixel matching).  Then the bench's
  shading (two bar lights and vignetting, fixed to the sensor) and the
  calibration images' sensor noise
  (:func:`microcal.simulate.render.add_sensor_noise`).

truth.json
----------
``{"seed", "preset", "board": {"z_mm", "origin_stage_xy_mm", "focus_z_mm",
"pitch_mm", "defect_rate", "specular"}, "deposits": [{"id", "defect",
"volume_nl", "height_um", "centroid_mm" (board frame), "diameter_um",
"area_mm2", "bridged_with"}], "satellites": [...], "bridges": [...],
"height_map": {"path", "origin_mm", "cell_mm", "shape"}, "images":
[{"path", "stage_xy_mm", "stage_xy_true_mm", "camera"}]}``; the true height
map (um, float32, board frame, row = y) is a TIFF beside it.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microcal.errors import InputError
from microcal.targets.board import Fiducials, PrintProgram, cap_height_mm, diameter_for_volume_um

__all__ = ["BOARD", "DEFECTS", "BoardScene", "board_rays", "make_board", "render_blur_mm", "render_board",
           "simulate_board", "true_height_map"]

#: Board defaults (module docstring).
BOARD = {
    "focus_above_board_mm": 0.05,
    "pitch_mm": 1.5,
    "volumes_nl": (5.0, 10.0, 20.0, 35.0, 50.0),
    "defect_rate": 0.15,
    "jet_volume_sd": 0.02,
    "jet_position_sd_um": 3.0,
    "mask_dn": 45.0,
    "copper_dn": 140.0,
    "paste_dn": 115.0,
    "paste_contrast": 0.30,
    "grain_um": (15.0, 40.0),
    "pad_scale": 1.25,
    "offset_um": 60.0,
    "satellite_um": 80.0,
    "raster_mm": 0.002,
    "specular": 0.0,
    "specular_sigma_deg": 8.0,
    "fiducial_um": 1000.0,
}

#: The defect kinds the simulator draws from.
DEFECTS = ("missing", "volume-50", "volume-150", "offset-60um", "satellite", "bridged")


@dataclass
class _Patch:
    """One height raster (2 um cells) with its paste albedo, world bbox."""

    x0: float
    y0: float
    res: float
    height: np.ndarray      # (H, W) float32, mm
    albedo: np.ndarray      # (H, W) float32, DN
    gx: np.ndarray
    gy: np.ndarray

    @property
    def hmax(self) -> float:
        return float(self.height.max())

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        h, w = self.height.shape
        return self.x0, self.y0, self.x0 + w * self.res, self.y0 + h * self.res


@dataclass
class BoardScene:
    """A simulated board: the program, the truth and the height patches.

    ``caps`` rows: ``(x, y, a, h)`` in world mm of every rendered cap
    (deposits, satellites); ``ridges``: ``(x1, y1, x2, y2, w, h)``.
    """

    program: PrintProgram
    truth: list
    satellites: list
    bridges: list
    caps: np.ndarray
    ridges: np.ndarray
    pads: np.ndarray          # (N, 3): x, y, radius (world mm)
    patches: list
    region_mm: tuple[float, float, float, float]
    mask_tex: np.ndarray
    mask_res: float
    params: dict
    fiducials: Fiducials | None = None


# ----------------------------------------------------------------------------- geometry
def _cap_z(dx, dy, a, h):
    """Spherical cap heights (mm) at offsets from its centre; 0 outside."""
    R = (a * a + h * h) / (2 * h)
    r2 = dx * dx + dy * dy
    z = np.sqrt(np.maximum(R * R - r2, 0.0)) - (R - h)
    return np.where(r2 < a * a, np.maximum(z, 0.0), 0.0)


def _ridge_z(X, Y, r):
    x1, y1, x2, y2, w, h = r
    d = np.array([x2 - x1, y2 - y1])
    L = float(np.hypot(*d))
    t = ((X - x1) * d[0] + (Y - y1) * d[1]) / (L * L)
    inside = (t > 0) & (t < 1)
    px = X - (x1 + t * d[0])
    py = Y - (y1 + t * d[1])
    q = 1 - (px * px + py * py) / (0.25 * w * w)
    return np.where(inside & (q > 0), h * np.maximum(q, 0.0), 0.0)


def _surface(X, Y, caps, ridges):
    z = np.zeros(np.broadcast(X, Y).shape)
    for x, y, a, h in caps:
        z = np.maximum(z, _cap_z(X - x, Y - y, a, h))
    for r in ridges:
        z = np.maximum(z, _ridge_z(X, Y, r))
    return z


def board_surface(params: dict):
    """The bare board's height ``Z_b(X, Y)`` (world mm) of a scene whose
    ``params["surface"]`` tilts, bows, warps or raises it, as a function
    with its gradient ``(Z, dZ/dX, dZ/dY)``; None for the flat board at
    ``Z = 0``.

    ``Z_b = tx dX + ty dY - bow (dX^2 + dY^2) / R^2`` about the deposit
    region's centre (``dX, dY``), ``R`` the region's half diagonal: tilts
    ``tx, ty`` (mrad) and a bow that leaves the region's corners ``bow``
    below its centre (a PCB's warp, domed up for ``bow > 0``).  Deposits
    stand on it as the flat board's, their heights added along Z (a shear:
    the volume, the height above the board and the footprint are the flat
    board's), so the truth does not change.

    Warps no quadratic describes, each added when its key is there:
    ``s_um``, an S-shaped warp along x, ``s (dX / hx)^3`` (``hx`` the
    region's half width: its left and right edges ``s`` below and above its
    middle, the curvature changing sign there); ``wave_um`` and
    ``wave_mm``, a sinusoidal warp ``A cos(2 pi w / L)`` along the diagonal
    ``w = (dX + dY) / sqrt 2`` (a crest through the centre: local bumps
    and dips of amplitude ``A`` and wavelength ``L``); and ``z_mm``, the
    whole board raised by ``z`` (above the plane the bench focuses on and
    the calibration's board plane; the camera stays where it was)."""
    sf = params.get("surface")
    if not sf:
        return None
    tx, ty = (1e-3 * float(v) for v in sf["tilt_mrad"])
    b = 1e-3 * float(sf["bow_um"]) / float(sf["radius_mm"]) ** 2
    xc, yc = (float(v) for v in sf["centre_mm"])
    extra = _warp_terms(sf)

    def zb(X, Y):
        dX, dY = X - xc, Y - yc
        out = tx * dX + ty * dY - b * (dX * dX + dY * dY), tx - 2 * b * dX, ty - 2 * b * dY
        return out if extra is None else extra(dX, dY, out)

    return zb


def _warp_terms(sf: dict):
    """The terms of :func:`board_surface` beyond the tilt and bow (S-warp,
    sinusoid, height), as a function adding them to ``(Z, dZ/dX, dZ/dY)``
    at offsets ``dX, dY`` from the centre; None when there are none (the
    tilted and bowed boards' arithmetic as it was)."""
    s = 1e-3 * float(sf.get("s_um", 0.0))
    amp = 1e-3 * float(sf.get("wave_um", 0.0))
    z0 = float(sf.get("z_mm", 0.0))
    if s == 0.0 and amp == 0.0 and z0 == 0.0:
        return None
    hx = float(sf.get("half_width_mm", 1.0))
    k = 2 * math.pi / float(sf.get("wave_mm", 1.0))
    r2 = math.sqrt(0.5)

    def add(dX, dY, zg):
        z, gx, gy = zg
        u = dX / hx
        w = (dX + dY) * r2
        slope = -amp * k * np.sin(k * w) * r2
        return (z + s * u ** 3 + amp * np.cos(k * w) + z0, gx + 3 * s * u * u / hx + slope, gy + slope)

    return add


def true_height_map(scene: BoardScene, origin_mm, cell_mm: float, shape) -> np.ndarray:
    """The true height (um, float32) at cell centres ``origin + (j, i) cell``
    of a board-frame grid of ``shape = (rows, cols)`` (row = y)."""
    org = np.asarray(origin_mm, float) + scene.program.board_origin_mm
    out = np.zeros(shape, np.float32)
    for p in scene.patches:
        bx0, by0, bx1, by1 = p.bbox
        j0 = max(0, int(math.floor((bx0 - org[0]) / cell_mm)))
        j1 = min(shape[1], int(math.ceil((bx1 - org[0]) / cell_mm)) + 1)
        i0 = max(0, int(math.floor((by0 - org[1]) / cell_mm)))
        i1 = min(shape[0], int(math.ceil((by1 - org[1]) / cell_mm)) + 1)
        if j1 <= j0 or i1 <= i0:
            continue
        X, Y = np.meshgrid(org[0] + np.arange(j0, j1) * cell_mm, org[1] + np.arange(i0, i1) * cell_mm)
        z = _surface(X, Y, scene.caps, scene.ridges)
        out[i0:i1, j0:j1] = np.maximum(out[i0:i1, j0:j1], (z * 1000).astype(np.float32))
    return out


# ----------------------------------------------------------------------------- layout
def make_board(region_mm, *, seed=0, pitch_mm: float = BOARD["pitch_mm"],
               volumes_nl=BOARD["volumes_nl"], defect_rate: float = BOARD["defect_rate"],
               defects=DEFECTS, board_origin_mm=(0.0, 0.0), mm_per_px: float = 0.0121,
               specular: float = BOARD["specular"], fiducials: bool = False,
               placement_um=(0.0, 0.0), placement_deg: float = 0.0, placement_ppm: float = 0.0,
               tilt_mrad=(0.0, 0.0), bow_um: float = 0.0, s_um: float = 0.0, wave_um: float = 0.0,
               wave_mm: float = 10.0, z_mm: float = 0.0) -> BoardScene:
    """Lay out deposits on a jittered grid inside ``region_mm`` (world
    ``x0, y0, x1, y1``), draw the jet's scatter and the defects, and build
    the height patches.

    Parameters
    ----------
    region_mm : (4,) float
        Where deposit centres may lie (world = stage frame, mm).
    pitch_mm : float
        Grid pitch; must exceed 1.3 x the largest diameter.
    volumes_nl : sequence of float
        Programmed volumes, drawn uniformly per deposit.
    defect_rate : float
        Fraction of deposits given a defect from ``defects``.
    mm_per_px : float
        Pixel footprint on the board (pre-filter of the paste texture).
    fiducials : bool
        Three of the grid's corners hold a fiducial (a bare copper disc of
        ``BOARD["fiducial_um"]``) instead of a deposit: ``scene.fiducials``.
    placement_um, placement_deg : the board's placement error: the board
        lies at ``origin + placement + s R(placement_deg) board`` on the
        stage, while the program and the manifest give ``origin`` (a board
        clamped off where it was meant to be).  The truth is in the board
        frame.
    placement_ppm : the board's scale ``s = 1 + ppm 1e-6`` against its
        program (a PCB's shrink or stretch: its pads, fiducials and the
        deposits printed on them).
    tilt_mrad, bow_um : the bare board tilted and bowed about the region's
        centre (:func:`board_surface`; a board not level in its clamp, a
        warped PCB); default flat at ``Z = 0``.
    s_um, wave_um, wave_mm, z_mm : an S-shaped warp along x, a sinusoidal
        warp of amplitude ``wave_um`` and wavelength ``wave_mm`` along the
        diagonal, and the board raised by ``z_mm`` (:func:`board_surface`).
    """
    rng = np.random.default_rng(seed)
    vols = np.asarray(volumes_nl, float)
    if vols.size == 0 or np.any(vols <= 0):
        raise InputError("volumes_nl: expected positive volumes")
    dmax = float(diameter_for_volume_um(vols.max())) / 1000.0
    if pitch_mm < 1.3 * dmax:
        raise InputError(f"pitch_mm: expected at least {1.3 * dmax:.2f} mm for {vols.max()} nl deposits, got {pitch_mm}")
    unknown = set(defects) - set(DEFECTS)
    if unknown:
        raise InputError(f"defects: unknown kind(s) {sorted(unknown)}; expected some of {DEFECTS}")
    x0, y0, x1, y1 = (float(v) for v in region_mm)
    m = 0.5 * dmax + 0.1
    nx = int((x1 - x0 - 2 * m) // pitch_mm) + 1
    ny = int((y1 - y0 - 2 * m) // pitch_mm) + 1
    if nx < 1 or ny < 1:
        raise InputError(f"region_mm: {region_mm} holds no deposit at pitch {pitch_mm} mm")
    cx = 0.5 * (x0 + x1) + (np.arange(nx) - (nx - 1) / 2) * pitch_mm
    cy = 0.5 * (y0 + y1) + (np.arange(ny) - (ny - 1) / 2) * pitch_mm
    GX, GY, fid_xy = _fiducial_corners(*np.meshgrid(cx, cy), fiducials, region_mm)
    n = GX.size
    V = rng.choice(vols, size=n)
    D = diameter_for_volume_um(V)
    jit = 0.1 * (pitch_mm - D[:, None] / 1000.0) * rng.uniform(-1, 1, (n, 2))
    nom = np.stack([GX.ravel(), GY.ravel()], 1) + jit
    origin = np.asarray(board_origin_mm, float)
    placed, to_board, moved = _placement(origin, placement_um, placement_deg, placement_ppm)
    prog = PrintProgram(ids=np.arange(1, n + 1), xy_mm=nom - origin, volume_nl=V, diameter_um=D,
                        board_origin_mm=origin)
    # defects
    kind = np.array(["none"] * n, dtype=object)
    has = rng.random(n) < defect_rate
    kind[has] = rng.choice(list(defects), size=int(has.sum()))
    partner = _pair_bridges(kind, nx) if not fiducials else _pair_bridges_xy(kind, nom, pitch_mm)
    nom = placed(nom)
    vt = V * (1 + BOARD["jet_volume_sd"] * rng.standard_normal(n))
    pos = nom + BOARD["jet_position_sd_um"] * 1e-3 * rng.standard_normal((n, 2))
    ang = rng.uniform(0, 2 * np.pi, n)
    vt[kind == "volume-50"] = 0.5 * V[kind == "volume-50"]
    vt[kind == "volume-150"] = 1.5 * V[kind == "volume-150"]
    off = kind == "offset-60um"
    pos[off] = nom[off] + BOARD["offset_um"] * 1e-3 * np.stack([np.cos(ang[off]), np.sin(ang[off])], 1)
    # a 150 % deposit spreads wider (a power law in volume), a 50 % one narrower
    dt = diameter_for_volume_um(np.maximum(vt, 1e-6)) * (D / diameter_for_volume_um(V))
    a = 0.5e-3 * dt
    h = cap_height_mm(vt * 1e-3, 2 * a)
    caps, truth, sats, bridges, ridges = [], [], [], [], []
    for i in range(n):
        t = {"id": int(prog.ids[i]), "defect": str(kind[i]),
             "volume_nl": 0.0, "height_um": 0.0, "centroid_mm": [float(v) for v in to_board(pos[i])],
             "diameter_um": 0.0, "area_mm2": 0.0,
             "bridged_with": int(prog.ids[partner[i]]) if partner[i] >= 0 else None}
        if kind[i] != "missing":
            caps.append((pos[i, 0], pos[i, 1], a[i], h[i]))
            t.update(volume_nl=float(vt[i]), height_um=float(h[i] * 1000), diameter_um=float(2000 * a[i]),
                     area_mm2=float(np.pi * a[i] ** 2))
        truth.append(t)
        if kind[i] == "satellite":
            r = rng.uniform(0.35, 0.5) + a[i]
            s = pos[i] + r * np.array([np.cos(ang[i]), np.sin(ang[i])])
            sa = 0.5e-3 * BOARD["satellite_um"]
            sv = 0.02e-3
            sh = float(cap_height_mm(sv, 2 * sa))
            caps.append((s[0], s[1], sa, sh))
            sats.append({"of": int(prog.ids[i]), "centroid_mm": [float(v) for v in to_board(s)],
                         "volume_nl": 0.02, "diameter_um": BOARD["satellite_um"], "height_um": sh * 1000})
        if kind[i] == "bridged" and partner[i] > i:
            j = partner[i]
            w = 0.4 * min(2 * a[i], 2 * a[j])
            rh = 0.4 * min(h[i], h[j])
            ridges.append((pos[i, 0], pos[i, 1], pos[j, 0], pos[j, 1], w, rh))
            bridges.append({"ids": [int(prog.ids[i]), int(prog.ids[j])], "width_um": w * 1000,
                            "height_um": rh * 1000})
    caps_a = np.array(caps, float).reshape(-1, 4)
    ridges_a = np.array(ridges, float).reshape(-1, 6)
    patches = _height_patches(caps_a, ridges_a, kind, partner, mm_per_px, rng)
    pads = np.concatenate([nom, (0.5e-3 * BOARD["pad_scale"] * D)[:, None]], 1)
    fid_board = fid_xy - origin
    if len(fid_xy):
        # the fiducials: bare copper discs (no paste), drawn as pads
        pads = np.concatenate([pads, np.c_[placed(fid_xy), np.full(len(fid_xy), 0.5e-3 * BOARD["fiducial_um"])]])
    tex, mres = _mask_texture((x0, y0, x1, y1), pads, rng)
    fid = None
    if len(fid_xy):
        fid = Fiducials(tuple(f"F{k + 1}" for k in range(len(fid_xy))), fid_board,
                        np.full(len(fid_xy), BOARD["fiducial_um"]))
    return BoardScene(program=prog, truth=truth, satellites=sats, bridges=bridges, caps=caps_a,
                      ridges=ridges_a, pads=pads, patches=patches,
                      region_mm=(x0, y0, x1, y1), mask_tex=tex, mask_res=mres,
                      params={"pitch_mm": pitch_mm, "defect_rate": defect_rate,
                              "volumes_nl": vols.tolist(), "specular": float(specular),
                              "mask_origin_mm": [x0 - 15.0, y0 - 15.0],
                              **_surface_params((x0, y0, x1, y1), tilt_mrad, bow_um, s_um, wave_um, wave_mm,
                                                z_mm),
                              **({"placement": {"offset_um": [float(v) for v in placement_um],
                                                "rotation_deg": float(placement_deg),
                                                "scale_ppm": float(placement_ppm),
                                                "origin_stage_xy_mm": [float(v) for v in moved]}}
                                 if fiducials or moved is not origin else {})},
                      fiducials=fid)


def _surface_params(region, tilt_mrad, bow_um, s_um, wave_um, wave_mm, z_mm) -> dict:
    """``{"surface": {...}}`` for :func:`board_surface` (truth.json
    ``board.surface``), ``{}`` for the flat board; the warp terms' keys
    only when they are not zero (the tilted and bowed boards' record as it
    was)."""
    x0, y0, x1, y1 = region
    warped = float(s_um) != 0.0 or float(wave_um) != 0.0 or float(z_mm) != 0.0
    if not (warped or any(float(v) != 0.0 for v in tilt_mrad) or float(bow_um) != 0.0):
        return {}
    sf = {"tilt_mrad": [float(v) for v in tilt_mrad], "bow_um": float(bow_um),
          "centre_mm": [0.5 * (x0 + x1), 0.5 * (y0 + y1)], "radius_mm": 0.5 * float(np.hypot(x1 - x0, y1 - y0))}
    if float(s_um) != 0.0:
        sf.update(s_um=float(s_um), half_width_mm=0.5 * (x1 - x0))
    if float(wave_um) != 0.0:
        if not float(wave_mm) > 0.0:
            raise InputError(f"wave_mm: expected a positive wavelength in mm, got {wave_mm!r}")
        sf.update(wave_um=float(wave_um), wave_mm=float(wave_mm))
    if float(z_mm) != 0.0:
        sf["z_mm"] = float(z_mm)
    return {"surface": sf}


def _pair_bridges(kind, nx: int) -> np.ndarray:
    """Pair each ``bridged`` deposit with its row neighbour (``kind`` is
    edited: a deposit without a free neighbour is made ``none``); the
    partner's row per deposit, -1 for none."""
    return _pair(kind, lambda i: i + 1 if (i + 1) % nx != 0 else i - 1)


def _pair(kind, neighbour) -> np.ndarray:
    """:func:`_pair_bridges` with the row neighbour of deposit ``i`` given by
    ``neighbour(i)`` (-1 or out of range: none)."""
    n = len(kind)
    partner = np.full(n, -1)
    for i in np.flatnonzero(kind == "bridged"):
        if partner[i] >= 0:
            continue
        j = neighbour(i)
        if j < 0 or j >= n or partner[j] >= 0 or kind[j] not in ("none", "bridged"):
            kind[i] = "none"
            continue
        kind[j] = "bridged"
        partner[i], partner[j] = j, i
    for i in np.flatnonzero((kind == "bridged") & (partner < 0)):
        kind[i] = "none"
    return partner


def _fiducial_corners(GX, GY, fiducials: bool, region_mm):
    """The grid's centres less three corners, and those corners (world mm):
    where the fiducials go (none without ``fiducials``)."""
    if not fiducials:
        return GX, GY, np.zeros((0, 2))
    corner = np.zeros(GX.shape, bool)
    corner[0, 0] = corner[0, -1] = corner[-1, 0] = True
    if corner.sum() < 3:
        raise InputError(f"region_mm: {region_mm} holds too few grid positions for three fiducials")
    return GX[~corner], GY[~corner], np.stack([GX[corner], GY[corner]], 1)


def _placement(origin, placement_um, placement_deg: float, placement_ppm: float = 0.0):
    """Where the board really lies, ``stage = origin + offset + s R board``:
    the maps from the stage position a point was meant to have (``origin +
    board``) to where it is, and from the stage to the board frame, and the
    real origin (``origin`` itself without a placement error)."""
    t = math.radians(float(placement_deg))
    k = 1.0 + 1e-6 * float(placement_ppm)
    Rp = k * np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    off = 1e-3 * np.asarray(placement_um, float)
    if not np.any(off) and t == 0 and k == 1.0:
        # (no placement error: the points as they are, to the bit)
        return (lambda w: np.asarray(w, float)), (lambda w: np.asarray(w, float) - origin), origin
    moved = origin + off

    def placed(world_nominal):
        return moved + (np.asarray(world_nominal, float) - origin) @ Rp.T

    def to_board(world):
        return (np.asarray(world, float) - moved) @ Rp / (k * k)

    return placed, to_board, moved


def _pair_bridges_xy(kind, nom, pitch_mm: float) -> np.ndarray:
    """:func:`_pair_bridges` for a grid with positions left out (the
    fiducials' corners): the row neighbour is the deposit one pitch to the
    right (else to the left) of the nominal centre ``nom``."""
    def neighbour(i):
        for dx in (pitch_mm, -pitch_mm):
            d = np.hypot(nom[:, 0] - nom[i, 0] - dx, nom[:, 1] - nom[i, 1])
            if d.min() < 0.5 * pitch_mm:
                return int(np.argmin(d))
        return -1

    return _pair(kind, neighbour)


def _height_patches(caps_a, ridges_a, kind, partner, mm_per_px: float, rng) -> list:
    """The height patches: one per cap (a satellite is a cap of its own),
    merged along the ridges of bridged pairs, each with its paste texture."""
    import cv2

    n = len(kind)
    # height patches: one per cap, merged along ridges
    res = BOARD["raster_mm"]
    groups: list[list[int]] = [[k] for k in range(len(caps_a))]
    cap_of = {}
    k = 0
    for i in range(n):
        if kind[i] != "missing":
            cap_of[i] = k
            k += 1
            if kind[i] == "satellite":
                k += 1
    for i in range(n):
        if kind[i] == "bridged" and partner[i] > i:
            gi, gj = cap_of[i], cap_of[partner[i]]
            groups[gi] = groups[gi] + groups[gj]
            groups[gj] = []
    patches = []
    sig = 0.29 * mm_per_px / res
    for g in groups:
        if not g:
            continue
        cs = caps_a[g]
        bx0 = float((cs[:, 0] - cs[:, 2]).min()) - 0.01
        by0 = float((cs[:, 1] - cs[:, 2]).min()) - 0.01
        bx1 = float((cs[:, 0] + cs[:, 2]).max()) + 0.01
        by1 = float((cs[:, 1] + cs[:, 2]).max()) + 0.01
        W = int(math.ceil((bx1 - bx0) / res)) + 1
        H = int(math.ceil((by1 - by0) / res)) + 1
        X, Y = np.meshgrid(bx0 + np.arange(W) * res, by0 + np.arange(H) * res)
        rg = [r for r in ridges_a if any(np.allclose(r[:2], c[:2]) for c in cs)]
        z = _surface(X, Y, cs, rg).astype(np.float32)
        gy, gx = np.gradient(z, res)
        alb = _paste_texture((H, W), res, rng)
        alb = cv2.GaussianBlur(alb, (0, 0), sig)
        patches.append(_Patch(bx0, by0, res, z, alb, gx.astype(np.float32), gy.astype(np.float32)))
    return patches


def _mask_texture(region, pads, rng) -> tuple[np.ndarray, float]:
    """The solder mask's weak texture with the copper pads drawn in
    (anti-aliased), on a 10 um raster over the region + 15 mm each side;
    returns the raster and its resolution (mm)."""
    import cv2

    x0, y0, x1, y1 = region
    # weak solder-mask texture on a 10 um raster over the region + 2 mm
    mres = 0.01
    mw = int((x1 - x0 + 30) / mres)
    mh = int((y1 - y0 + 30) / mres)
    lo = rng.standard_normal((mh // 40 + 3, mw // 40 + 3)).astype(np.float32)
    lo = cv2.resize(cv2.GaussianBlur(lo, (0, 0), 1.0), (mw, mh), interpolation=cv2.INTER_CUBIC)
    lo *= 0.04 / max(float(lo.std()), 1e-6)
    fi = cv2.GaussianBlur(rng.standard_normal((mh, mw)).astype(np.float32), (0, 0), 1.2)
    fi *= 0.02 / max(float(fi.std()), 1e-6)
    tex = (BOARD["mask_dn"] * (1 + lo + fi)).astype(np.float32)
    # copper pads drawn into the raster, anti-aliased (1/16 px positions)
    cov = np.zeros((mh, mw), np.float32)
    for x, y, r in pads:
        cv2.circle(cov, (int(round((x - x0 + 15.0) / mres * 16)), int(round((y - y0 + 15.0) / mres * 16))),
                   int(round(r / mres * 16)), 1.0, -1, cv2.LINE_AA, 4)
    tex += cov * (BOARD["copper_dn"] * (1 + 0.5 * fi) - tex)
    return tex, mres


def _paste_texture(shape, res, rng) -> np.ndarray:
    """Grains of 15-40 um diameter, packed (later grains paint over earlier)."""
    import cv2

    H, W = shape
    g0, g1 = BOARD["grain_um"]
    scale = 4  # cv2.circle sub-pixel bits
    img = np.full((H, W), BOARD["paste_dn"], np.float32)
    area = H * W * res * res
    mean_r = 0.25e-3 * (g0 + g1)
    n = int(1.6 * area / (np.pi * mean_r * mean_r)) + 1
    cx = rng.uniform(0, W, n)
    cy = rng.uniform(0, H, n)
    r = rng.uniform(0.5e-3 * g0, 0.5e-3 * g1, n) / res
    b = BOARD["paste_dn"] * (1 + BOARD["paste_contrast"] * np.clip(rng.standard_normal(n), -2.5, 2.5))
    for x, y, rr, bb in zip(cx, cy, r, b):
        cv2.circle(img, (int(x * 16), int(y * 16)), int(rr * 16), float(bb), -1, cv2.LINE_AA, scale)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


# ----------------------------------------------------------------------------- rendering
def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray, border: float = 0.0) -> np.ndarray:
    """Bilinear samples of ``img`` at float pixel coordinates (any shape)."""
    import cv2

    sh = u.shape
    mu = np.ascontiguousarray(u.reshape(1, -1), dtype=np.float32)
    mv = np.ascontiguousarray(v.reshape(1, -1), dtype=np.float32)
    out = np.empty(mu.shape, np.float32)
    # cv2.remap keeps maps below 32767 in width: go in chunks
    step = 32000
    for s in range(0, mu.shape[1], step):
        out[:, s:s + step] = cv2.remap(img, mu[:, s:s + step], mv[:, s:s + step], cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out.reshape(sh)


def _board_albedo(scene: BoardScene, X: np.ndarray, Y: np.ndarray, mm_per_px: float) -> np.ndarray:
    ox, oy = scene.params["mask_origin_mm"]
    tex = _sample(scene.mask_tex, (X - ox) / scene.mask_res, (Y - oy) / scene.mask_res,
                  border=BOARD["mask_dn"])
    return tex.astype(np.float32)


def _pixel_rays(camera):
    """World ray directions (H, W, 3) through every pixel centre (distortion inverted)."""
    w, h = camera.image_size
    U, V = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = camera.pixel_to_normalised(np.stack([U.ravel(), V.ravel()], 1))
    if not camera.distortion.is_identity:
        xy = camera.distortion.undistort(xy)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.asarray(camera.R)
    return d.reshape(h, w, 3)


def _cast_patch(p: _Patch, C: np.ndarray, d: np.ndarray, base=None, zrange=None):
    """March rays (m, 3) from C down into patch ``p``: the paste's height
    above the board at the hit (mm; 0 on the bare board), x, y.  ``base``:
    the board's surface (:func:`board_surface`; None: ``Z = 0``) and
    ``zrange`` its lowest and highest Z over the patch."""
    b0, b1 = (0.0, 0.0) if base is None else zrange
    hmax = p.hmax + b1 + 1e-4
    lo_z = b0 - 1e-4 if base is not None else 0.0
    nz = max(4, int(math.ceil((hmax - lo_z) / 0.006)) + 1)
    Zs = np.linspace(hmax, lo_z, nz)

    def surface(X, Y):
        Hs = _sample(p.height, (X - p.x0) / p.res, (Y - p.y0) / p.res)
        return Hs if base is None else Hs + base(X, Y)[0]

    lam = (Zs[:, None] - C[2]) / d[None, :, 2]
    X = C[0] + lam * d[None, :, 0]
    Y = C[1] + lam * d[None, :, 1]
    Hs = surface(X, Y)
    below = Zs[:, None] <= Hs + 1e-9
    below[-1] = True
    k = np.argmax(below, axis=0)
    hi = Zs[np.maximum(k - 1, 0)]
    lo = Zs[k]
    hi = np.where(k == 0, lo, hi)
    for _ in range(7):
        mid = 0.5 * (hi + lo)
        lm = (mid - C[2]) / d[:, 2]
        hm = surface(C[0] + lm * d[:, 0], C[1] + lm * d[:, 1])
        inside = mid <= hm
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    z = lo
    lm = (z - C[2]) / d[:, 2]
    x, y = C[0] + lm * d[:, 0], C[1] + lm * d[:, 1]
    if base is not None:
        z = z - base(x, y)[0]
    return z, x, y


def _zrange(base, sf: dict, bbox) -> tuple[float, float]:
    """The lowest and highest Z of the board's surface ``base`` over a
    patch's ``bbox``, 0.1 um wider each way: from a 5 x 5 grid for the
    tilted and bowed board (its extremes at the corners or within 0.1 um
    of a grid point), from a 0.05 mm grid widened by the curvature's bound
    between its points for the S-warp and the sinusoid."""
    bx0, by0, bx1, by1 = bbox
    n, pad = 5, 1e-4
    if "s_um" in sf or "wave_um" in sf:
        n = max(5, int(math.ceil(max(bx1 - bx0, by1 - by0) / 0.05)) + 1)
        h = max(bx1 - bx0, by1 - by0) / (n - 1)
        curv = 6e-3 * abs(float(sf.get("s_um", 0.0))) / float(sf.get("half_width_mm", 1.0)) ** 2 * 2.0
        curv += 1e-3 * abs(float(sf.get("wave_um", 0.0))) * (2 * math.pi / float(sf.get("wave_mm", 1.0))) ** 2
        pad += curv * h * h / 4
    gx_, gy_ = np.meshgrid(np.linspace(bx0, bx1, n), np.linspace(by0, by1, n))
    zb_ = base(gx_, gy_)[0]
    return float(zb_.min()) - pad, float(zb_.max()) + pad


def _radiance(scene: BoardScene, camera, d: np.ndarray) -> np.ndarray:
    """The board's radiance (DN, float32) at the ray of every pixel centre
    of ``camera`` (directions ``d``, (H, W, 3)): the mask and pads where the
    ray meets the board plane, the shaded paste where it meets a deposit."""
    h, w = d.shape[:2]
    C = np.asarray(camera.C, float)
    lam0 = -C[2] / d[..., 2]
    X0 = C[0] + lam0 * d[..., 0]
    Y0 = C[1] + lam0 * d[..., 1]
    base = board_surface(scene.params)
    if base is not None:
        # where the ray meets the tilted or bowed board (fixed point: the
        # board's slopes times the ray's are ~1e-3)
        for _ in range(4):
            lam0 = (base(X0, Y0)[0] - C[2]) / d[..., 2]
            X0 = C[0] + lam0 * d[..., 0]
            Y0 = C[1] + lam0 * d[..., 1]
    img = _board_albedo(scene, X0, Y0, 0.0)
    spec = float(scene.params.get("specular", 0.0))
    sig_s = math.radians(BOARD["specular_sigma_deg"])
    for p in scene.patches:
        bx0, by0, bx1, by1 = p.bbox
        zr = (0.0, 0.0) if base is None else _zrange(base, scene.params["surface"], p.bbox)
        corners = np.array([[x, y, z] for x in (bx0, bx1) for y in (by0, by1) for z in (zr[0], p.hmax + zr[1])])
        uv = camera.project(corners, on_fail="nan")
        if not np.all(np.isfinite(uv)):
            continue
        c0 = max(0, int(np.floor(uv[:, 0].min())) - 3)
        c1 = min(w, int(np.ceil(uv[:, 0].max())) + 4)
        r0 = max(0, int(np.floor(uv[:, 1].min())) - 3)
        r1 = min(h, int(np.ceil(uv[:, 1].max())) + 4)
        if c1 <= c0 or r1 <= r0:
            continue
        rr, cc = np.mgrid[r0:r1, c0:c1]
        rr, cc = rr.ravel(), cc.ravel()
        dd = d[rr, cc].astype(np.float64)
        z, x, y = _cast_patch(p, C, dd, base, zr)
        on = z > 1e-5
        if not on.any():
            continue
        u = (x - p.x0) / p.res
        v = (y - p.y0) / p.res
        alb = _sample(p.albedo, u, v, border=BOARD["paste_dn"])
        gx = _sample(p.gx, u, v)
        gy = _sample(p.gy, u, v)
        if base is not None:
            _, sx, sy = base(x, y)
            gx, gy = gx + sx, gy + sy
        nrm = np.stack([-gx, -gy, np.ones_like(gx)], 1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        val = alb * (0.75 + 0.25 * nrm[:, 2])
        if spec > 0:
            view = -dd / np.linalg.norm(dd, axis=1, keepdims=True)
            half = view + np.array([0.0, 0.0, 1.0])
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            ang = np.arccos(np.clip(np.sum(half * nrm, 1), -1, 1))
            val = val + spec * np.exp(-0.5 * (ang / sig_s) ** 2)
        # soft edge over the first micrometres of paste
        wgt = np.clip(z / 0.002, 0, 1).astype(np.float32)
        cur = img[rr[on], cc[on]]
        img[rr[on], cc[on]] = cur + wgt[on] * (val[on] - cur)
    return img


def _fine_camera(camera, ss: int, row0: int = 0, rows: int | None = None):
    """The camera of an ``ss`` x ``ss`` sub-pixel grid (fine pixel ``(U, V)``
    centred at coarse ``((U + 0.5) / ss - 0.5, ...)``), cropped to the fine
    rows ``row0 .. row0 + rows``."""
    w, h = camera.image_size
    rows = h * ss - row0 if rows is None else rows
    return camera._replace(fx=camera.fx * ss, fy=camera.fy * ss, s=camera.s * ss,
                           cx=(camera.cx + 0.5) * ss - 0.5, cy=(camera.cy + 0.5) * ss - 0.5 - row0,
                           image_size=(w * ss, rows))


def board_rays(camera, supersample: int = 1, strip_rows: int = 128) -> list:
    """The world ray directions of every (sub-)pixel, as strips of
    ``strip_rows`` sensor rows: ``[(row0, d), ...]`` with ``d`` (rows * ss,
    W * ss, 3) float32.  The same for every stage position of the normal case,
    so a dataset computes them once."""
    ss = int(supersample)
    h = camera.image_size[1]
    out = []
    for r0 in range(0, h, strip_rows):
        n = min(strip_rows, h - r0)
        fc = _fine_camera(camera, ss, r0 * ss, n * ss)
        out.append((r0, _pixel_rays(fc).astype(np.float32)))
    return out


def render_board(scene: BoardScene, camera, *, optics=None, rays=None, seed=0,
                 noise: bool = True, blur: bool = True, shading: bool = True,
                 focus_z_mm: float = BOARD["focus_above_board_mm"], supersample: int = 1) -> np.ndarray:
    """One uint8 image of the board through ``camera`` (a PinholeCamera).

    ``supersample``: rays per pixel along each axis.  1 samples the scene at
    the pixel centres and blurs the sampled image (the renders of earlier
    versions); ``ss > 1`` casts ``ss x ss`` rays per pixel, blurs with the
    optics' PSF on that fine grid and averages each pixel's rays: the
    sensor integrates the blurred irradiance over the pixel's area, so an
    edge's sub-pixel position reaches the image (a point-sampled edge moves
    in whole pixels, which biases every sub-pixel matcher).
    ``rays``: :func:`_pixel_rays` of the camera (``supersample`` 1) or
    :func:`board_rays` (any), the same for every stage position of the
    normal case: pass them to save the distortion inversion.
    """
    import cv2

    from microcal.simulate.optics import gaussian_sigma_px, get_preset
    from microcal.simulate.render import _defocus_px, _focus_depth, add_sensor_noise, shading_map

    rng = np.random.default_rng(seed)
    optics = get_preset("10mm-5.9") if optics is None else optics
    ss = int(supersample)
    if ss < 1:
        raise InputError(f"supersample: expected an integer >= 1, got {supersample!r}")
    w, h = camera.image_size
    sg = 0.0
    if blur:
        zf = _focus_depth(camera, focus_z_mm)
        # the board's defocus (a board raised by z_mm is nearer the camera)
        z0 = float((scene.params.get("surface") or {}).get("z_mm", 0.0))
        dpx = float(_defocus_px(camera, optics, np.array([zf + focus_z_mm - z0]), zf)[0])
        sg = float(gaussian_sigma_px(dpx, optics.blur_floor_px))
    if ss == 1 and (rays is None or not isinstance(rays, list)):
        d = _pixel_rays(camera) if rays is None else rays
        img = _radiance(scene, camera, d)
        if shading:
            img = img * shading_map((w, h), rng=rng)
        if blur:
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sg, borderType=cv2.BORDER_REFLECT)
        return add_sensor_noise(img, rng, noise=noise)
    strips = board_rays(camera, ss) if rays is None else rays
    fine = np.empty((h * ss, w * ss), np.float32)
    for r0, d in strips:
        fc = _fine_camera(camera, ss, r0 * ss, d.shape[0])
        fine[r0 * ss:r0 * ss + d.shape[0]] = _radiance(scene, fc, d)
    if blur:
        fine = cv2.GaussianBlur(fine, (0, 0), sg * ss, borderType=cv2.BORDER_REFLECT)
    img = fine.reshape(h, ss, w, ss).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
    del fine
    if shading:
        img = img * shading_map((w, h), rng=rng)
    return add_sensor_noise(img, rng, noise=noise)


def render_blur_mm(truth: dict) -> float:
    """The blur a knife-edge image of a simulated board would show (the
    truth's stand-in for a user's measurement of ``microcal inspect
    --blur-um``): the standard deviation of :func:`render_board`'s Gaussian
    PSF at the board (its defocus and floor) combined with the pixel's area
    (1/12 px^2), in mm on the board.  ``truth``: the board's truth.json."""
    from microcal.camera.pinhole import PinholeCamera
    from microcal.simulate.optics import gaussian_sigma_px, get_preset
    from microcal.simulate.render import _defocus_px, _focus_depth

    cam = PinholeCamera.from_dict(truth["images"][0]["camera"])
    optics = get_preset(truth["preset"])
    fz = float(truth["board"]["focus_z_mm"])
    z0 = float(truth["board"].get("z_mm", 0.0))
    zf = _focus_depth(cam, fz)
    s_px = float(gaussian_sigma_px(_defocus_px(cam, optics, np.array([zf + fz - z0]), zf)[0], optics.blur_floor_px))
    return float(np.sqrt(s_px ** 2 + 1.0 / 12.0)) * zf / cam.fx


# ----------------------------------------------------------------------------- dataset
def simulate_board(out_dir, preset: str = "10mm-5.9", grid=(2, 2), seed: int = 0, *,
                   step_mm: float | None = None, image_size=None, quick: bool = False,
                   pitch_mm: float = BOARD["pitch_mm"], volumes_nl=BOARD["volumes_nl"],
                   defect_rate: float = BOARD["defect_rate"], defects=DEFECTS,
                   specular: float = BOARD["specular"], noise: bool = True,
                   stage_repeat_um: float = 1.0, truth_cell_mm: float = 0.01,
                   board_origin_mm=(0.0, 0.0), supersample: int = 3, area: str = "common",
                   fiducials: bool = False, placement_um=(0.0, 0.0), placement_deg: float = 0.0,
                   placement_ppm: float = 0.0, noise_seed: int | None = None, tilt_mrad=(0.0, 0.0),
                   bow_um: float = 0.0, s_um: float = 0.0, wave_um: float = 0.0, wave_mm: float = 10.0,
                   z_mm: float = 0.0) -> Path:
    """Write a board dataset: ``board_NN.png``, ``dataset.json`` (images with
    role ``inspection`` and ``stage_xy_mm``, the program's file name and the board
    origin), ``deposits.csv`` (the print program), ``truth.json`` and
    ``truth_height_um.tiff``.

    Parameters
    ----------
    grid : (nx, ny)
        Stage positions, centred on the board, stepped by ``step_mm``
        (default 25 % of the field of view, as the calibration bench).
    image_size : (w, h), optional
        Sensor crop (default the preset's 2048 x 2048; 512 x 512 with ``quick``).
    pitch_mm, volumes_nl, defect_rate, defects, specular
        See :func:`make_board` and the module docstring.
    fiducials, placement_um, placement_deg, placement_ppm
        Three fiducials at the deposit grid's corners (``fiducials.csv``,
        named by the manifest's ``board.fiducials``), and the board's
        placement error against the origin the manifest gives
        (:func:`make_board`; truth.json ``board.placement``).
    tilt_mrad, bow_um
        The bare board tilted (mrad about x and y) and bowed (its region's
        corners ``bow_um`` below its centre), :func:`board_surface`
        (truth.json ``board.surface``); default flat.
    s_um, wave_um, wave_mm
        Warps no quadratic describes: an S-shaped warp along x (the
        region's left and right edges ``s_um`` below and above its
        middle) and a sinusoid of amplitude ``wave_um`` and wavelength
        ``wave_mm`` along the diagonal (:func:`board_surface`).
    z_mm
        The board ``z_mm`` above the plane the bench focuses on and its
        calibration was made for (truth.json ``board.z_mm``); the camera
        stays, so the board is defocused and seen nearer or farther.
    noise_seed : int, optional
        The stage's repeatability errors and the sensor noise from this
        seed, the board from ``seed``: the same board imaged again (e.g.
        for a repeatability study); default: both from ``seed``.
    area : {"common", "union"}
        Where deposits are laid out: the area every image sees ("common"),
        or all of the grid's footprints that two or more images see
        ("union": a board that grows with the grid).
    supersample : int
        Rays per pixel along each axis (:func:`render_board`; default 3: the
        sensor integrates over the pixel; 1 is the point-sampled render of
        earlier versions).

    Returns
    -------
    Path of ``dataset.json``.
    """
    import tifffile

    from microcal.io import atomic_write, write_dataset, write_image, write_json

    from microcal.simulate.optics import get_preset
    from microcal.simulate.scenes import perspective_camera

    p = get_preset(preset)
    try:
        nx, ny = int(grid[0]), int(grid[1])
    except (TypeError, ValueError, IndexError):
        raise InputError(f"grid: expected (nx, ny), got {grid!r}") from None
    if nx < 1 or ny < 1 or nx * ny < 2:
        raise InputError(f"grid: expected at least two stage positions, got {grid!r}")
    size = tuple(image_size) if image_size is not None else ((512, 512) if quick else p.image_size)
    fov = (size[0] * p.mm_per_px, size[1] * p.mm_per_px)
    step = float(step_mm) if step_mm is not None else 0.25 * min(fov)
    rng = np.random.default_rng(seed)
    stages = [((i - (nx - 1) / 2) * step, (j - (ny - 1) / 2) * step) for j in range(ny) for i in range(nx)]
    # deposits where every image sees them
    mx, my = 0.5 * fov[0] - 0.5, 0.5 * fov[1] - 0.5
    xs = [s[0] for s in stages]
    ys = [s[1] for s in stages]
    if area == "common":
        region = (max(xs) - mx, max(ys) - my, min(xs) + mx, min(ys) + my)
    elif area == "union":
        # inset by one step along an axis with two or more positions: every
        # point is then inside the footprints of two neighbouring positions
        ix, iy = (step if nx > 1 else 0.0), (step if ny > 1 else 0.0)
        region = (min(xs) - mx + ix, min(ys) - my + iy, max(xs) + mx - ix, max(ys) + my - iy)
    else:
        raise InputError(f"area: expected 'common' or 'union', got {area!r}")
    if region[2] <= region[0] or region[3] <= region[1]:
        raise InputError(f"step_mm: {step} mm leaves no area seen by every image of the {nx}x{ny} grid")
    scene = make_board(region, seed=rng, pitch_mm=pitch_mm, volumes_nl=volumes_nl,
                       defect_rate=defect_rate, defects=defects, board_origin_mm=board_origin_mm,
                       mm_per_px=p.mm_per_px / max(int(supersample), 1), specular=specular,
                       fiducials=fiducials, placement_um=placement_um, placement_deg=placement_deg,
                       placement_ppm=placement_ppm, tilt_mrad=tilt_mrad, bow_um=bow_um, s_um=s_um,
                       wave_um=wave_um, wave_mm=wave_mm, z_mm=z_mm)
    if noise_seed is not None:
        rng = np.random.default_rng([int(seed), int(noise_seed)])
    focus = BOARD["focus_above_board_mm"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cams = []
    rays = None
    images, timgs = [], []
    for k, s in enumerate(stages):
        st = np.array(s) + stage_repeat_um * 1e-3 * rng.standard_normal(2)
        cam = perspective_camera(p, stage_xy_mm=st, focus_z_mm=focus, image_size=size)
        if rays is None:
            rays = _pixel_rays(cam) if supersample == 1 else board_rays(cam, supersample)
        cams.append(cam)
        img = render_board(scene, cam, optics=p, rays=rays, seed=rng, noise=noise, focus_z_mm=focus,
                           supersample=supersample)
        name = f"board_{k:02d}.png"
        write_image(out / name, img)
        images.append({"path": name, "role": "inspection", "stage_xy_mm": [float(s[0]), float(s[1])]})
        timgs.append({"path": name, "stage_xy_mm": [float(s[0]), float(s[1])],
                      "stage_xy_true_mm": st.tolist(), "camera": cam.to_dict()})
    with atomic_write(out / "deposits.csv") as fh:
        fh.write(scene.program.to_csv())
    if scene.fiducials is not None:
        with atomic_write(out / "fiducials.csv") as fh:
            fh.write(scene.fiducials.to_csv())
    # the true height map on a 10 um board grid over the region
    x0, y0, x1, y1 = region
    org = np.array([x0 - 1.0, y0 - 1.0]) - scene.program.board_origin_mm
    shape = (int((y1 - y0 + 2) / truth_cell_mm) + 1, int((x1 - x0 + 2) / truth_cell_mm) + 1)
    hmap = true_height_map(scene, org, truth_cell_mm, shape)
    buf = io.BytesIO()
    tifffile.imwrite(buf, hmap)
    with atomic_write(out / "truth_height_um.tiff", "wb") as fh:
        fh.write(buf.getvalue())
    truth = {
        "seed": seed, **({"noise_seed": int(noise_seed)} if noise_seed is not None else {}),
        "preset": p.name, "optics": p.to_dict(),
        "board": {"z_mm": float(z_mm), "origin_stage_xy_mm": list(map(float, board_origin_mm)),
                  "focus_z_mm": focus, "grid": [nx, ny], "step_mm": step, "supersample": int(supersample),
                  **scene.params,
                  "region_mm": list(region)},
        "deposits": scene.truth, "satellites": scene.satellites, "bridges": scene.bridges,
        **({"fiducials": scene.fiducials.to_rows()} if scene.fiducials is not None else {}),
        "height_map": {"path": "truth_height_um.tiff", "origin_mm": org.tolist(),
                       "cell_mm": truth_cell_mm, "shape": list(shape), "unit": "um"},
        "images": timgs,
    }
    write_json(out / "truth.json", truth)
    manifest = {"kind": "perspective", "target": "board",
                "camera": {"pixel_pitch_um": p.pixel_pitch_um, "image_size": list(size)},
                "board": {"program": "deposits.csv",
                          "origin_stage_xy_mm": list(map(float, board_origin_mm)),
                          **({"fiducials": "fiducials.csv"} if scene.fiducials is not None else {})},
                "images": images}
    return write_dataset(out, manifest)
