"""Thin-lens optics of a lens plus spacer ring: presets for H Table 1,
magnification, object/image distance, principal distance, depth of field,
defocus blur (circle of confusion, Gaussian and pillbox PSFs) and the lens
distortion each simulated lens has.

Model
-----
A thin lens of focal length ``f`` at magnification ``m`` (image size / object
size, ``m = 1 / image_scale`` with H Table 1's "image scale", the
photogrammetric scale number object/image) images a plane at the object
distance ``a = f (1 + 1/m)`` onto the sensor at the image distance
``b = f (1 + m)``; ``b`` is the principal distance of the equivalent pinhole,
``c = b / pitch`` in pixels.  A point ``dz`` in front of or behind the focus
plane is imaged ``m**2 dz`` away from the sensor (longitudinal magnification)
and blurs into a circle of diameter

``d_blur = m**2 |dz| / N_w``  with the working f-number ``N_w = N (1 + m)``

(pupil magnification 1).  The depth of field is the range of ``dz`` in which
``d_blur`` stays below the circle of confusion ``coc``:

``DOF = 2 N coc (1 + m) / m**2``.

Where the defaults come from
----------------------------
- Sensor: 2048 x 2048 px, 8 bit (H Sec. 2.1); pixel pitch 5.5 um (an
  assumption: a typical 4 MP 2048 x 2048 CMOS machine-vision sensor, e.g.
  CMOSIS CMV4000 class; H does not state it).  With it the 10 mm / 5.9 mm
  preset sees a field of view of 2048 * 5.5 um / 0.4545 = 24.8 mm.
- Circle of confusion 16 um and f-numbers 8 (10 mm and 25 mm lenses) and 11
  (16 mm lens): H Table 1's DOF equals ``K * scale**2`` to 0.1 % for 27 of its
  28 rows with ``K = 256 um`` (10 mm, 25 mm) and ``352 um`` (16 mm), i.e. the
  approximation ``DOF = 2 N coc / m**2`` with ``2 N coc = 256`` / ``352`` um,
  which is f/8 and f/11 at coc = 16 um.  The 10 mm / 5.9 mm row
  (749.6 um, DOF / scale**2 = 155 um) has a wider aperture; the preset uses
  f/3.3, which with the full formula above gives 749 um.  Our formula keeps
  the ``(1 + m)`` factor that the table's numbers drop, so other rows come
  out ``(1 + m)`` times the table value (+3 % .. +76 %); see
  :func:`table1_comparison`.
- Distortion: a barrel Brown-Conrady polynomial per lens (normalised
  coordinates, "opencv" convention), 10 mm strongest: k = (-0.12, 0.02),
  i.e. -3.3 % at the image corner of the 10 mm / 5.9 mm preset.  Chosen so
  that (a) the stepped field's nearest-neighbour 90-degree pairs are off by
  about 4.5 degrees on average before correction, as H Sec. 3.2 reports: we
  measure 4.4 degrees with the bench camera, 4.1 of them without any
  distortion (the perspective of the 0.5 mm height steps at a 32 mm object
  distance; a flat field with this distortion gives 0.7 degrees), and (b) the projected circle centre lies
  up to 0.06 px (0.044 px RMS) from the centre of the dot's projected
  outline, as is known for the 10 mm lens (we measure
  0.065 / 0.043 px).  Both are measured by tests/simulate and
  bench/bench_render.py.  16 and 25 mm lenses get weaker, typical C-mount
  values (assumption).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from microcal.camera.distortion import Distortion
from microcal.errors import InputError

__all__ = [
    "PIXEL_PITCH_UM",
    "IMAGE_SIZE",
    "COC_UM",
    "TABLE1",
    "LensPreset",
    "PRESETS",
    "get_preset",
    "preset_names",
    "object_distance_mm",
    "image_distance_mm",
    "dof_um",
    "blur_diameter_px",
    "gaussian_sigma_px",
    "gaussian_psf",
    "pillbox_psf",
    "lens_distortion",
    "table1_comparison",
]

#: Pixel pitch in um (assumption, see module docstring: 4 MP CMOS class).
PIXEL_PITCH_UM = 5.5
#: (width, height) of the sensor in px (H Sec. 2.1).
IMAGE_SIZE = (2048, 2048)
#: Circle of confusion in um (inferred from H Table 1, see module docstring).
COC_UM = 16.0

#: H Table 1 as data: (lens focal length mm, spacer mm, DOF um, image scale).
#: Typed in from the paper (Heinemann et al. 2020, Table 1) with the row
#: labels repaired: the "16 mm" label printed beside the 10 mm / 5.9 mm row
#: belongs to the next row, and "25 mm" beside 16 mm / 6.9 mm likewise.
TABLE1: tuple[tuple[float, float, float, float], ...] = (
    (10.0, 1.4, 235078.0, 30.303),
    (10.0, 1.9, 58770.0, 15.1515),
    (10.0, 2.4, 17485.0, 8.2645),
    (10.0, 2.9, 8264.0, 5.6818),
    (10.0, 3.4, 5289.0, 4.5455),
    (10.0, 3.9, 3999.0, 3.9526),
    (10.0, 4.4, 2351.0, 3.0303),
    (10.0, 4.9, 1830.0, 2.6738),
    (10.0, 5.4, 1465.0, 2.3923),
    (10.0, 5.9, 749.6, 2.2),
    (16.0, 2.4, 59369.0, 12.987),
    (16.0, 2.9, 35915.0, 10.101),
    (16.0, 3.4, 24042.0, 8.2645),
    (16.0, 3.9, 17214.0, 6.993),
    (16.0, 4.4, 10066.0, 5.3476),
    (16.0, 4.9, 8058.0, 4.7847),
    (16.0, 5.4, 5051.0, 3.7879),
    (16.0, 5.9, 3991.0, 3.367),
    (16.0, 6.9, 3027.0, 2.9326),
    (16.0, 8.4, 2245.0, 2.5253),
    (16.0, 10.1, 1263.0, 1.8939),
    (16.0, 12.5, 1036.0, 1.7153),
    (25.0, 1.4, 21157.0, 9.0909),
    (25.0, 1.9, 14692.0, 7.5758),
    (25.0, 6.1, 3385.0, 3.6364),
    (25.0, 10.1, 1199.0, 2.1645),
    (25.0, 16.2, 608.0, 1.5408),
    (25.0, 22.3, 444.0, 1.3175),
)

#: f-number per lens (inferred from Table 1, module docstring).
_F_NUMBER = {10.0: 8.0, 16.0: 11.0, 25.0: 8.0}
#: Per-preset f-number exceptions: 10 mm / 5.9 mm row has a wider aperture.
_F_NUMBER_EXCEPTIONS = {(10.0, 5.9): 3.3}

#: Radial (k1, k2) and tangential (p1, p2) per lens, normalised, "opencv".
#: 10 mm: tuned to H Sec. 3.2's 4.5 deg neighbour-angle error (module doc);
#: 16 / 25 mm: weaker barrel distortion typical of C-mount lenses (assumption).
_DISTORTION = {
    10.0: ((-0.12, 0.02), (1.0e-4, -1.0e-4)),
    16.0: ((-0.05, 0.008), (0.6e-4, -0.6e-4)),
    25.0: ((-0.02, 0.0), (0.3e-4, -0.3e-4)),
}


def _pos(v: Any, name: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a positive number, got {v!r}") from None
    if not (f > 0 and math.isfinite(f)):
        raise InputError(f"{name}: expected a positive number, got {v!r}")
    return f


def object_distance_mm(focal_mm: float, magnification: float) -> float:
    """Thin-lens object distance ``a = f (1 + 1/m)`` in mm (front principal
    plane to focus plane)."""
    f = _pos(focal_mm, "focal_mm")
    m = _pos(magnification, "magnification")
    return f * (1.0 + 1.0 / m)


def image_distance_mm(focal_mm: float, magnification: float) -> float:
    """Thin-lens image distance ``b = f (1 + m)`` in mm (= principal distance)."""
    f = _pos(focal_mm, "focal_mm")
    m = _pos(magnification, "magnification")
    return f * (1.0 + m)


def dof_um(magnification: float, f_number: float, coc_um: float = COC_UM) -> float:
    """Depth of field ``2 N coc (1 + m) / m**2`` in um (module docstring).

    Parameters
    ----------
    magnification : float
        Image size / object size.
    f_number : float
        Nominal f-number N (the working f-number is ``N (1 + m)``).
    coc_um : float
        Circle of confusion on the sensor in um (default 16 um, inferred from
        H Table 1).
    """
    m = _pos(magnification, "magnification")
    n = _pos(f_number, "f_number")
    c = _pos(coc_um, "coc_um")
    return 2.0 * n * c * (1.0 + m) / (m * m)


def blur_diameter_px(dz_mm: Any, magnification: float, f_number: float,
                     pixel_pitch_um: float = PIXEL_PITCH_UM) -> np.ndarray:
    """Geometric blur-circle diameter in px of a point ``dz_mm`` off the
    focus plane: ``m**2 |dz| / (N (1 + m)) / pitch``."""
    m = _pos(magnification, "magnification")
    n = _pos(f_number, "f_number")
    p = _pos(pixel_pitch_um, "pixel_pitch_um")
    dz = np.abs(np.asarray(dz_mm, dtype=np.float64))
    return m * m * dz * 1000.0 / (n * (1.0 + m)) / p


def gaussian_sigma_px(blur_diam_px: Any, floor_px: float = 0.0) -> np.ndarray:
    """Gaussian sigma with the same second moment as a pillbox of the given
    diameter (``sigma = d / 4``), combined in quadrature with ``floor_px``
    (e.g. the in-focus diffraction/aberration blur)."""
    d = np.asarray(blur_diam_px, dtype=np.float64)
    return np.sqrt((d / 4.0) ** 2 + float(floor_px) ** 2)


def gaussian_psf(sigma_px: float, radius_px: int | None = None) -> np.ndarray:
    """Normalised 2-D Gaussian kernel (odd size, sum 1); sigma 0 -> [[1]]."""
    s = float(sigma_px)
    if not (s >= 0 and math.isfinite(s)):
        raise InputError(f"sigma_px: expected a number >= 0, got {sigma_px!r}")
    if s < 1e-6:
        return np.ones((1, 1))
    r = int(math.ceil(3.5 * s)) if radius_px is None else int(radius_px)
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / s) ** 2)
    k = np.outer(g, g)
    return k / k.sum()


def pillbox_psf(diameter_px: float, oversample: int = 8) -> np.ndarray:
    """Normalised pillbox (uniform disc) kernel of the given diameter, with
    area-sampled edge pixels (``oversample`` x ``oversample`` per pixel)."""
    d = float(diameter_px)
    if not (d >= 0 and math.isfinite(d)):
        raise InputError(f"diameter_px: expected a number >= 0, got {diameter_px!r}")
    if d < 1e-6:
        return np.ones((1, 1))
    rad = d / 2.0
    r = int(math.ceil(rad + 0.5))
    n = 2 * r + 1
    o = int(oversample)
    sub = (np.arange(n * o) + 0.5) / o - (r + 0.5)
    xx, yy = np.meshgrid(sub, sub)
    inside = (xx * xx + yy * yy <= rad * rad).astype(np.float64)
    k = inside.reshape(n, o, n, o).mean(axis=(1, 3))
    if k.sum() == 0:  # a disc smaller than one sub-sample
        k[r, r] = 1.0
    return k / k.sum()


def lens_distortion(focal_mm: float):
    """The simulated lens's distortion as a ``microcal.camera.distortion.Distortion``
    ("opencv" convention, normalised coordinates); source in the module docstring."""
    key = float(focal_mm)
    if key not in _DISTORTION:
        raise InputError(f"focal_mm: no distortion model for a {focal_mm} mm lens "
                         f"(have {sorted(_DISTORTION)})")
    k, t = _DISTORTION[key]
    return Distortion(k=k, t=t, convention="opencv")


@dataclass(frozen=True)
class LensPreset:
    """One lens + spacer combination of H Table 1 on the simulated sensor.

    Attributes
    ----------
    name : str
        ``"<f>mm-<spacer>"``, e.g. ``"10mm-5.9"``.
    focal_mm, spacer_mm : float
        Lens focal length and spacer (H Table 1).
    image_scale : float
        H Table 1's image scale (object / image), ``1 / magnification``.
    table_dof_um : float
        H Table 1's DOF, for comparison only.
    f_number : float
        Nominal f-number (module docstring).
    coc_um : float
        Circle of confusion (16 um, module docstring).
    pixel_pitch_um : float
        Sensor pixel pitch (5.5 um default, an assumption).
    image_size : (int, int)
        (width, height) in px, 2048 x 2048 (H Sec. 2.1).
    blur_floor_px : float
        Gaussian sigma of the in-focus blur (diffraction + aberrations);
        default 0.5 px: the Airy core of f/8 light at 550 nm at m = 0.45 has
        sigma ~ 0.42 N_w lambda = 2.7 um = 0.5 px (assumption, standard
        Gaussian approximation of the Airy disc).
    """

    name: str
    focal_mm: float
    spacer_mm: float
    image_scale: float
    table_dof_um: float
    f_number: float
    coc_um: float = COC_UM
    pixel_pitch_um: float = PIXEL_PITCH_UM
    image_size: tuple[int, int] = IMAGE_SIZE
    blur_floor_px: float = 0.5

    @property
    def magnification(self) -> float:
        """Image size / object size = 1 / image_scale."""
        return 1.0 / self.image_scale

    @property
    def object_distance_mm(self) -> float:
        """Focus plane to (front) principal plane, ``f (1 + 1/m)``."""
        return object_distance_mm(self.focal_mm, self.magnification)

    @property
    def image_distance_mm(self) -> float:
        """Principal plane to sensor, ``f (1 + m)``."""
        return image_distance_mm(self.focal_mm, self.magnification)

    @property
    def principal_distance_px(self) -> float:
        """Image distance in pixels: ``b / pitch``."""
        return self.image_distance_mm * 1000.0 / self.pixel_pitch_um

    @property
    def field_of_view_mm(self) -> tuple[float, float]:
        """(width, height) of the focus plane seen by the sensor, mm."""
        w, h = self.image_size
        s = self.pixel_pitch_um / 1000.0 / self.magnification
        return (w * s, h * s)

    @property
    def dof_um(self) -> float:
        """Depth of field by :func:`dof_um`."""
        return dof_um(self.magnification, self.f_number, self.coc_um)

    @property
    def mm_per_px(self) -> float:
        """Object-side size of one pixel at the focus plane, mm."""
        return self.pixel_pitch_um / 1000.0 / self.magnification

    def blur_diameter_px(self, dz_mm: Any) -> np.ndarray:
        """Geometric defocus blur diameter (px) at ``dz_mm`` from the focus plane."""
        return blur_diameter_px(dz_mm, self.magnification, self.f_number, self.pixel_pitch_um)

    def blur_sigma_px(self, dz_mm: Any) -> np.ndarray:
        """Gaussian sigma (px) of the blur at ``dz_mm``, including the floor."""
        return gaussian_sigma_px(self.blur_diameter_px(dz_mm), self.blur_floor_px)

    def distortion(self):
        """The lens's distortion (:func:`lens_distortion`)."""
        return lens_distortion(self.focal_mm)

    def with_options(self, **kw: Any) -> "LensPreset":
        """A copy with fields replaced (e.g. ``pixel_pitch_um=3.45``)."""
        return replace(self, **kw)

    def to_dict(self) -> dict:
        """JSON-ready summary with the derived quantities."""
        return {
            "name": self.name, "focal_mm": self.focal_mm, "spacer_mm": self.spacer_mm,
            "image_scale": self.image_scale, "magnification": self.magnification,
            "f_number": self.f_number, "coc_um": self.coc_um,
            "pixel_pitch_um": self.pixel_pitch_um, "image_size": list(self.image_size),
            "object_distance_mm": self.object_distance_mm,
            "image_distance_mm": self.image_distance_mm,
            "principal_distance_px": self.principal_distance_px,
            "field_of_view_mm": list(self.field_of_view_mm),
            "dof_um": self.dof_um, "table_dof_um": self.table_dof_um,
            "blur_floor_px": self.blur_floor_px,
        }


def _fmt_spacer(s: float) -> str:
    return f"{s:g}"


def _build_presets() -> dict[str, LensPreset]:
    out: dict[str, LensPreset] = {}
    for f, s, dof, scale in TABLE1:
        name = f"{f:g}mm-{_fmt_spacer(s)}"
        n = _F_NUMBER_EXCEPTIONS.get((f, s), _F_NUMBER[f])
        out[name] = LensPreset(name=name, focal_mm=f, spacer_mm=s, image_scale=scale,
                               table_dof_um=dof, f_number=n)
    return out


#: Every row of H Table 1 as a preset, keyed by name ("10mm-5.9", ...).
PRESETS: dict[str, LensPreset] = _build_presets()


def preset_names() -> list[str]:
    """Names of all presets in Table 1 order."""
    return list(PRESETS)


def get_preset(name: "str | LensPreset", **overrides: Any) -> LensPreset:
    """Look a preset up by name (``"10mm-5.9"``; ``"10mm/5.9"`` also accepted),
    optionally replacing fields (``pixel_pitch_um=...``)."""
    if isinstance(name, LensPreset):
        p = name
    else:
        key = str(name).strip().replace("/", "-").replace(" ", "")
        if key not in PRESETS:
            raise InputError(f"preset: unknown lens preset {name!r}; choose one of "
                             f"{', '.join(PRESETS)}")
        p = PRESETS[key]
    return replace(p, **overrides) if overrides else p


def table1_comparison() -> list[dict]:
    """Model DOF against H Table 1 for every preset (for docs and tests)."""
    rows = []
    for p in PRESETS.values():
        rows.append({"preset": p.name, "magnification": p.magnification,
                     "f_number": p.f_number, "dof_model_um": p.dof_um,
                     "dof_table_um": p.table_dof_um,
                     "ratio": p.dof_um / p.table_dof_um})
    return rows
