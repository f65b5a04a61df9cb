"""Simulated telecentric micro-vision bench (Q Sec. IV): ball silhouettes, sensor, stages, manipulator and capture plans.

Everything that a real bench would give its defaults from is named here with
its source.  The renderer draws backlit ball silhouettes through a
:class:`~microcal.camera.telecentric.TelecentricCamera`: orthographic, so a
sphere's outline is the circle of its radius about its centre in the camera's
XY plane, mapped to an ellipse by the affine intrinsics (Q Eq. 13).  Each
pixel's value is the analytic area coverage of the blurred silhouette: the
signed distance of the pixel centre to the outline, divided by
``sqrt(sigma_psf**2 + 1/12)`` (the Gaussian PSF and the pixel's box, whose
projection on the edge normal has variance 1/12 for every edge direction),
through the normal CDF.  The PSF's sigma grows with the distance from the
focus plane (Q Sec. II.B).  Sensor noise (shot, read, 8-bit quantisation,
saturation) comes from a seeded numpy Generator or, in a simulated capture,
from a :class:`PixelNoise` tied to the pixel; every error source of the
bench draws from its own stream (:func:`simulate_telecentric`).

World frame: camera 1's frame with its focus stage at 0 (Q Sec. III.D), in
micrometres.  Each camera's focus plane at stage position 0 passes through
the world origin; moving the stage by ``l`` moves the camera by
``l * focus_axis`` (see :class:`TelecentricCamera`).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.special import ndtr

from microcal.camera.telecentric import ESW_THRESHOLD_PX, TelecentricCamera
from microcal.errors import InputError
from microcal.geometry import euler_to_matrix, rodrigues
from microcal.targets.balls import OneBall, TwoBall

__all__ = [
    "BenchErrors",
    "ERROR_SOURCES",
    "Sensor",
    "Aperture",
    "APERTURES",
    "SENSOR",
    "ESW_THRESHOLD_PX",
    "TABLE1_VECTORS_UM",
    "default_cameras",
    "render_balls",
    "render_plate",
    "PLATE_TILTS_DEG",
    "PLATE_FOCUS_OFFSETS_UM",
    "SHARED_PLATE_POSES_DEG",
    "shared_plate_target",
    "plate_target",
    "make_move_and_grab",
    "PixelNoise",
    "simulate_telecentric",
    "presets_summary",
    "true_dof_um",
]


#: Q Table I, the eight manipulator moves (um, manipulator frame).
TABLE1_VECTORS_UM = np.array(
    [
        [-387, -1013, -1125],
        [-93, -1209, 93],
        [-744, 1302, -744],
        [-97, -307, 1084],
        [-269, -995, 659],
        [-1110, -222, 0],
        [-12, 2361, -1836],
        [-321, -1786, 0],
    ],
    dtype=np.float64,
)


@dataclass(frozen=True)
class Sensor:
    """An 8-bit machine-vision sensor.

    Defaults: Q Sec. IV.A, Basler piA2400-17gm: 2456 x 2058 px, 3.45 um
    pitch (Sony ICX625).  Full well about 10 000 e- and read noise about
    2 DN at 8 bit (the ICX625's datasheet full well is ~10 ke- at the
    camera's gain).  Backlight level
    80 % of full scale (exposure set below saturation, usual practice), ball
    (stray light on the dark side of the silhouette) 6 %, vignetting 3 %
    from centre to corner (a few percent, usual for a backlight; the
    bench's extra non-uniformity is :class:`BenchErrors`'s
    ``illumination_gradient``).
    """

    width: int = 2456
    height: int = 2058
    pixel_pitch_um: float = 3.45
    full_well_e: float = 10000.0
    read_noise_dn: float = 2.0
    bits: int = 8
    background: float = 0.80
    ball_level: float = 0.06
    shading: float = 0.03

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.width, self.height)


SENSOR = Sensor()


@dataclass(frozen=True)
class BenchErrors:
    """The bench's error sources, each named, each with its default's source.

    The defaults describe a real bench of Q Sec. IV.A's class; every field set
    to 0 switches that source off.  :meth:`ideal` is the bench microcal
    simulated before these sources were named (stage and manipulator
    repeatability 1 um, autofocus 2 um, nothing else), :meth:`none` switches
    off even those (sensor noise stays: it is part of the camera).

    Parameters
    ----------
    focus_repeat_um : float
        Focus-stage positioning error along its axis, 1-sigma per move.
        Q IV.A: Suruga KS102-100 stages with 1 um positioning resolution.
    focus_wobble_um : float
        Lateral (perpendicular to the focus axis) random error of the camera
        position at each stage move, 1-sigma per axis.  0.2 um: Q IV.C's
        offset-fit residuals of 0.02-0.1 px RMS are 0.07-0.35 um.
    focus_straightness_um : float
        Systematic lateral bow of the focus stage over its whole travel
        (crossed-roller stage of the 100 mm class: a few um of straightness);
        modelled as ``s (2 l / travel)^2`` along the camera's x axis.
    focus_travel_um : float
        Travel the straightness refers to (KS102-100: 100 mm).
    autofocus_um : float
        Error of the autofocus that sets each measuring position, 1-sigma.
    manipulator_repeat_um : float
        Manipulator positioning error per axis per position, 1-sigma.
        Q IV.A: Kohzu YA10A-L1 / ZA10A-X1T with 1 um resolution.
    manipulator_resolution_um : float
        Step of the manipulator: an extra uniform error of +-step/2 per axis.
    ball_diameter_tol_um : float
        Deviation of each ball's mean diameter from its nominal size, uniform
        within +-tol (the calibration is told the nominal size).  2.54 um:
        the basic diameter tolerance of grade 10 bearing balls (ABMA, +-0.0001 in).
    ball_form_um : float
        Deviation from spherical form of each ball (ISO 3290-1 grade G10:
        0.25 um), drawn as 2- and 3-lobed outlines of that peak-to-valley.
    glue_gap_um : float
        Glue film between the two balls of the two-ball object: the true
        centre distance is ``r1 + r2 + gap`` while the calibration takes
        ``L_b = r1 + r2`` (Q Sec. III.D).  3 um: a thin cyanoacrylate film.
    tv_distortion : float
        Lens TV distortion, as a fraction: a radial term
        ``x_d = x (1 + k1 (r / r_corner)^2)`` about the image centre with
        ``k1 = 2 tv`` (TV distortion is the bow of a frame's edge over its
        height, SMIA: half the corner displacement).  1e-4: Q IV.A's Myutron
        MGTL10VC datasheet, "TV distortion < 0.01 %".
    illumination_gradient : float
        Backlight non-uniformity: a linear ramp of this fraction from the
        left to the right edge of the field, on top of the vignetting.  5 %:
        a backlight of the "95 % uniformity" class.
    vibration_um : float
        Relative displacement of object and camera between frames, 1-sigma
        per axis (an isolated optical table: a fraction of a um).  0.1 um.
    plate_dot_sd_um : float
        Position error of each dot of the glass dot plate, 1-sigma per axis
        (chromium-on-glass calibration plates of the +-1 um accuracy class,
        read as 2 sigma).  0.5 um.
    """

    focus_repeat_um: float = 1.0
    focus_wobble_um: float = 0.2
    focus_straightness_um: float = 2.0
    focus_travel_um: float = 100000.0
    autofocus_um: float = 2.0
    manipulator_repeat_um: float = 1.0
    manipulator_resolution_um: float = 1.0
    ball_diameter_tol_um: float = 2.54
    ball_form_um: float = 0.25
    glue_gap_um: float = 3.0
    tv_distortion: float = 1e-4
    illumination_gradient: float = 0.05
    vibration_um: float = 0.1
    plate_dot_sd_um: float = 0.5

    def __post_init__(self):
        for k, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"bench errors: key {k!r} expected a finite number >= 0, got {v!r}")
        if self.focus_travel_um <= 0:
            raise InputError(f"bench errors: key 'focus_travel_um' expected > 0, got {self.focus_travel_um!r}")

    @classmethod
    def ideal(cls) -> "BenchErrors":
        """The earlier bench: 1 um stage and manipulator repeatability, 2 um autofocus, nothing else."""
        return cls.none().with_(focus_repeat_um=1.0, autofocus_um=2.0, manipulator_repeat_um=1.0)

    @classmethod
    def none(cls) -> "BenchErrors":
        """Every named source off (sensor noise stays)."""
        return cls(**{k: (v if k == "focus_travel_um" else 0.0) for k, v in asdict(cls()).items()})

    def with_(self, **changes) -> "BenchErrors":
        """A copy with some fields changed; InputError for an unknown key."""
        bad = set(changes) - set(asdict(self))
        if bad:
            raise InputError(f"bench errors: unknown key(s) {sorted(bad)}; expected some of {sorted(asdict(self))}")
        return BenchErrors(**{**asdict(self), **changes})

    def only(self, source: str) -> "BenchErrors":
        """This bench's values for one source of :data:`ERROR_SOURCES`, every other source off."""
        if source not in ERROR_SOURCES:
            raise InputError(f"error source {source!r}: expected one of {sorted(ERROR_SOURCES)}")
        keep = ERROR_SOURCES[source]
        return BenchErrors.none().with_(**{k: getattr(self, k) for k in keep})

    def to_dict(self) -> dict:
        return {"model": "telecentric-bench-errors", "version": 1, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "BenchErrors":
        """Inverse of :meth:`to_dict`; missing keys take their defaults."""
        if not isinstance(d, dict):
            raise InputError(f"bench errors: expected an object, got {type(d).__name__}")
        return cls().with_(**{k: v for k, v in d.items() if k not in ("model", "version")})


#: The error sources a budget switches on one at a time: name -> fields of :class:`BenchErrors`.
ERROR_SOURCES = {
    "focus stage": ("focus_repeat_um", "focus_wobble_um", "focus_straightness_um", "autofocus_um"),
    "manipulator": ("manipulator_repeat_um", "manipulator_resolution_um"),
    "ball tolerance": ("ball_diameter_tol_um", "ball_form_um"),
    "glue gap": ("glue_gap_um",),
    "lens distortion": ("tv_distortion",),
    "illumination": ("illumination_gradient",),
    "vibration": ("vibration_um",),
    "plate tolerance": ("plate_dot_sd_um",),
}


@dataclass(frozen=True)
class Aperture:
    """Blur of one aperture setting: ``sigma(dz) = sqrt(sigma_min**2 + (k dz)**2)`` px.

    ``k`` (px of sigma per um of defocus) is the geometric blur-circle growth
    ``2 NA |dz| M / pitch / 4`` folded into one number; ``sigma_min`` is the
    least blur circle (Q Sec. II.B).
    """

    name: str
    k_px_per_um: float
    sigma_min_px: float

    def sigma_px(self, defocus_um):
        """PSF sigma (px) at a distance ``defocus_um`` from the focus plane."""
        d = np.asarray(defocus_um, dtype=np.float64)
        return np.sqrt(self.sigma_min_px**2 + (self.k_px_per_um * d) ** 2)

    def true_dof_um(self, threshold_px: float = ESW_THRESHOLD_PX) -> float:
        """Length of the focus range with ESW = 4 sigma <= ``threshold_px``."""
        s = threshold_px / 4.0
        if s <= self.sigma_min_px:
            return 0.0
        return 2.0 * math.sqrt(s * s - self.sigma_min_px**2) / self.k_px_per_um


#: Least blur circle sigma 1.0 px (ESW 4 px at best focus): Q IV.A's optical
#: resolution 2.5 um is 0.72 px at x1.0; with the pixel's own spread and
#: residual aberration a best-focus edge of ~4 px ESW, about a third of
#: Phi_t, is what a x1.0 telecentric lens gives.
SIGMA_MIN_PX = 1.0


def _aperture_for_dof(name: str, dof_um: float) -> Aperture:
    s = ESW_THRESHOLD_PX / 4.0
    k = math.sqrt(s * s - SIGMA_MIN_PX**2) / (dof_um / 2.0)
    return Aperture(name, k, SIGMA_MIN_PX)


#: Aperture presets chosen so the true DOF at ESW <= 11.6 px is Q Sec. IV.B's
#: 450, 550 and 950 um for aperture sizes 1 > 2 > 3 (NA about 0.085, 0.07, 0.04).
APERTURES = {
    "1": _aperture_for_dof("1", 450.0),
    "2": _aperture_for_dof("2", 550.0),
    "3": _aperture_for_dof("3", 950.0),
}


def true_dof_um(aperture: str, threshold_px: float = ESW_THRESHOLD_PX) -> float:
    """True DOF (um) of an aperture preset."""
    return APERTURES[str(aperture)].true_dof_um(threshold_px)


def default_cameras(sensor: Sensor = SENSOR) -> dict[int, TelecentricCamera]:
    """The two cameras of Q Sec. IV.

    Intrinsics: Q Sec. IV.D (alpha1 = 0.286505, beta1 = 0.287274,
    gamma1 = 0.000583377; alpha2 = 0.287571, beta2 = 0.287516,
    gamma2 = 0.000187692 px/um).  Image offsets: Q Sec. IV.C
    ([0.000860294, -0.00359510] and [-0.000154902, 0.000296078] px/um).
    Rotation of camera 2: Q Sec. IV.E, omega = 91.0107, phi = -0.167998,
    kappa = -90.6705 degrees, ``R = Rz(kappa) Ry(phi) Rx(omega)``.
    ``u0, v0``: the sensor centre (the world origin images there).
    """
    c = ((sensor.width - 1) / 2.0, (sensor.height - 1) / 2.0)
    R2 = euler_to_matrix(np.radians([91.0107, -0.167998, -90.6705]), "xyz")
    cam1 = TelecentricCamera(0.286505, 0.287274, 0.000583377, c[0], c[1], np.eye(3), [0.000860294, -0.00359510], sensor.image_size)
    cam2 = TelecentricCamera(0.287571, 0.287516, 0.000187692, c[0], c[1], R2, [-0.000154902, 0.000296078], sensor.image_size)
    return {1: cam1, 2: cam2}


# ----------------------------------------------------------------------
# rendering


def _undistort_grid(u, v, k1, sensor):
    """Ideal pixel coordinates of the observed pixel grid ``u`` (w,), ``v`` (h,) under the radial term ``k1``.

    ``x_d = c + (x - c)(1 + k1 (r / r_corner)^2)`` about the sensor centre
    ``c``; inverted to first order in ``k1`` (error ``O(k1^2)``, below 1e-6 px
    for ``k1 <= 1e-3``).
    """
    cx, cy = (sensor.width - 1) / 2.0, (sensor.height - 1) / 2.0
    rc2 = cx * cx + cy * cy
    du = u[None, :] - cx
    dv = v[:, None] - cy
    f = 1.0 / (1.0 + k1 * (du * du + dv * dv) / rc2)
    return cx + du * f, cy + dv * f


def _ball_coverage(cam, centre_um, radius_um, focus_um, sigma_px, x0, y0, w, h, *, k1=0.0, form=None, sensor=SENSOR):
    """Blurred, area-integrated coverage of one ball in the ROI (h, w), or None if far away.

    ``k1`` distorts the image (see :func:`_undistort_grid`); ``form`` is
    ``(a2, phi2, a3, phi3)``: the outline's radius is
    ``r + a2 cos(2 t - phi2) + a3 cos(3 t - phi3)`` at the angle ``t`` about
    the centre (um, radians).
    """
    c = cam.project(np.asarray(centre_um, float), focus_um)
    K = cam.K
    Kinv = np.linalg.inv(K)
    # extent of the ellipse: |K q| for |q| = r, max over directions
    smax = np.linalg.svd(K, compute_uv=False)[0]
    reach = radius_um * smax + 7.0 * math.sqrt(sigma_px**2 + 1 / 12.0) + 2.0
    bx0 = max(int(math.floor(c[0] - reach)), x0)
    bx1 = min(int(math.ceil(c[0] + reach)) + 1, x0 + w)
    by0 = max(int(math.floor(c[1] - reach)), y0)
    by1 = min(int(math.ceil(c[1] + reach)) + 1, y0 + h)
    if bx0 >= bx1 or by0 >= by1:
        return None
    uu = np.arange(bx0, bx1, dtype=np.float64)
    vv = np.arange(by0, by1, dtype=np.float64)
    if k1:
        ui, vi = _undistort_grid(uu, vv, k1, sensor)
        du, dv = ui - c[0], vi - c[1]
    else:
        du, dv = (uu - c[0])[None, :], (vv - c[1])[:, None]
    # q = Kinv @ (p - c): q_x = a*du + b*dv, q_y = d*dv
    qx = Kinv[0, 0] * du + Kinv[0, 1] * dv
    qy = np.broadcast_to(Kinv[1, 1] * dv, qx.shape)
    rq = np.hypot(qx, qy)
    rq = np.maximum(rq, 1e-12)
    r_out = radius_um
    if form is not None:
        t = np.arctan2(qy, qx)
        r_out = radius_um + form[0] * np.cos(2 * t - form[1]) + form[2] * np.cos(3 * t - form[3])
    f = rq - r_out
    # |grad_p f| = |Kinv^T q_hat|
    gx = Kinv[0, 0] * qx / rq
    gy = (Kinv[0, 1] * qx + Kinv[1, 1] * qy) / rq
    d_px = f / np.hypot(gx, gy)
    cov = ndtr(-d_px / math.sqrt(sigma_px**2 + 1.0 / 12.0))
    return (by0 - y0, by1 - y0, bx0 - x0, bx1 - x0), cov


def render_balls(
    cam: TelecentricCamera,
    balls,
    focus_um: float,
    aperture: Aperture,
    *,
    sensor: Sensor = SENSOR,
    rng: np.random.Generator | None = None,
    roi=None,
    noise: bool = True,
    tv_distortion: float = 0.0,
    illumination_gradient: float = 0.0,
) -> np.ndarray:
    """Render backlit ball silhouettes.

    Parameters
    ----------
    cam : TelecentricCamera
    balls : sequence of (centre_um (3,), radius_um) or (centre_um, radius_um, form)
        World-frame ball centres and radii; ``form`` ``(a2, phi2, a3, phi3)``
        is a lobed outline (see :class:`BenchErrors` ``ball_form_um``).
    focus_um : float
        Actual focus-stage position.
    aperture : Aperture
        Blur model.
    sensor : Sensor
    rng : numpy.random.Generator or PixelNoise, optional
        Noise source; required when ``noise`` is True.
    roi : (x0, y0, w, h), optional
        Sensor window to read out (default: the full sensor).
    noise : bool
        False gives the noiseless float image scaled to DN (for tests).
    tv_distortion : float
        Lens TV distortion as a fraction (radial ``k1 = 2 tv``, see
        :class:`BenchErrors`); 0 for an undistorted lens.
    illumination_gradient : float
        Linear backlight ramp across the field, as a fraction.

    Returns
    -------
    (h, w) uint8 image (float64 when ``noise`` is False).
    """
    x0, y0, w, h = (0, 0, sensor.width, sensor.height) if roi is None else (int(v) for v in roi)
    if w <= 0 or h <= 0:
        raise InputError(f"roi: expected a positive width and height, got {roi!r}")
    # illumination with vignetting
    cx, cy = (sensor.width - 1) / 2.0, (sensor.height - 1) / 2.0
    rmax2 = cx * cx + cy * cy
    u = (np.arange(x0, x0 + w, dtype=np.float64) - cx) ** 2
    v = (np.arange(y0, y0 + h, dtype=np.float64) - cy) ** 2
    bg = sensor.background * (1.0 - sensor.shading * (v[:, None] + u[None, :]) / rmax2)
    if illumination_gradient:
        bg = bg * (1.0 + illumination_gradient * (np.arange(x0, x0 + w, dtype=np.float64)[None, :] - cx) / sensor.width)
    clear = np.ones((h, w))
    for ball in balls:
        centre, radius = ball[0], ball[1]
        form = ball[2] if len(ball) > 2 else None
        depth = float(cam.depth(np.asarray(centre, float), focus_um))
        sigma = float(aperture.sigma_px(depth))
        res = _ball_coverage(cam, centre, float(radius), focus_um, sigma, x0, y0, w, h, k1=2.0 * tv_distortion, form=form, sensor=sensor)
        if res is None:
            continue
        (r0, r1, c0, c1), cov = res
        clear[r0:r1, c0:c1] *= 1.0 - cov
    return _expose(sensor.ball_level + (bg - sensor.ball_level) * clear, sensor, noise, rng, (x0, y0))


def plate_target(rows: int = 11, cols: int = 15, dot_mm: float = 0.25, pitch_mm: float = 0.5):
    """The simulated glass dot plate: chromium dots on glass, dark on the backlight.

    Default 11 x 15 dots of 0.25 mm at 0.5 mm pitch (a 7 x 5 mm grid: the
    whole grid stays in Q IV.A's 8.5 x 7.1 mm field at a few degrees of
    tilt), as a :func:`microcal.targets.dots.circle_grid` so that the
    perspective side's grid detection and assignment apply unchanged.
    """
    from microcal.targets.dots import circle_grid

    return circle_grid(rows, cols, diameter=dot_mm, spacing=pitch_mm, polarity="dark")


def render_plate(
    cam: TelecentricCamera,
    target,
    R_world_plate,
    t_world_plate_um,
    focus_um: float,
    aperture: Aperture,
    *,
    sensor: Sensor = SENSOR,
    rng: np.random.Generator | None = None,
    noise: bool = True,
    tv_distortion: float = 0.0,
    illumination_gradient: float = 0.0,
) -> np.ndarray:
    """Render a backlit planar dot plate (dark dots on glass) through a telecentric camera.

    A dot of radius ``rho`` about its centre ``X`` on the plate images as the
    ellipse ``p = c + A q``, ``|q| = rho``, with ``A = K R_cam[:2] R_world_plate[:, :2]``
    (orthographic: exact).  Each pixel's coverage is the blurred signed
    distance through the normal CDF as for the balls, with each dot's PSF
    from its own depth (a tilted plate is sharp along one line only).

    Parameters
    ----------
    target : DotTarget
        Planar target, coordinates in mm in its own frame (Z = 0).
    R_world_plate : (3, 3) ndarray
    t_world_plate_um : (3,) ndarray
        Plate pose: ``X_world = R_world_plate @ X_plate + t`` (um).
    focus_um, aperture, sensor, rng, noise, tv_distortion, illumination_gradient
        As :func:`render_balls`.

    Returns
    -------
    (h, w) uint8 image (float64 when ``noise`` is False).
    """
    Rwp = np.asarray(R_world_plate, float)
    t = np.asarray(t_world_plate_um, float)
    w, h = sensor.width, sensor.height
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    uu = (np.arange(w, dtype=np.float64) - cx) ** 2
    vv = (np.arange(h, dtype=np.float64) - cy) ** 2
    bg = sensor.background * (1.0 - sensor.shading * (vv[:, None] + uu[None, :]) / (cx * cx + cy * cy))
    if illumination_gradient:
        bg = bg * (1.0 + illumination_gradient * (np.arange(w, dtype=np.float64)[None, :] - cx) / w)
    clear = np.ones((h, w))
    A = cam.K @ cam.R[:2] @ Rwp[:, :2]
    Ainv = np.linalg.inv(A)
    smax = float(np.linalg.svd(A, compute_uv=False)[0])
    k1 = 2.0 * tv_distortion
    X = np.asarray(target.xyz, float) * 1000.0 @ Rwp.T + t
    for Xk, dia in zip(X, np.asarray(target.diameter, float) * 1000.0):
        rho = 0.5 * dia
        c = cam.project(Xk, focus_um)
        sig = float(aperture.sigma_px(cam.depth(Xk, focus_um)))
        reach = rho * smax + 7.0 * math.sqrt(sig**2 + 1 / 12.0) + 2.0
        bx0, bx1 = max(int(math.floor(c[0] - reach)), 0), min(int(math.ceil(c[0] + reach)) + 1, w)
        by0, by1 = max(int(math.floor(c[1] - reach)), 0), min(int(math.ceil(c[1] + reach)) + 1, h)
        if bx0 >= bx1 or by0 >= by1:
            continue
        u = np.arange(bx0, bx1, dtype=np.float64)
        v = np.arange(by0, by1, dtype=np.float64)
        if k1:
            ui, vi = _undistort_grid(u, v, k1, sensor)
            du, dv = ui - c[0], vi - c[1]
        else:
            du, dv = np.broadcast_arrays((u - c[0])[None, :], (v - c[1])[:, None])
        qx = Ainv[0, 0] * du + Ainv[0, 1] * dv
        qy = Ainv[1, 0] * du + Ainv[1, 1] * dv
        rq = np.maximum(np.hypot(qx, qy), 1e-12)
        gx = (Ainv[0, 0] * qx + Ainv[1, 0] * qy) / rq
        gy = (Ainv[0, 1] * qx + Ainv[1, 1] * qy) / rq
        d_px = (rq - rho) / np.hypot(gx, gy)
        clear[by0:by1, bx0:bx1] *= 1.0 - ndtr(-d_px / math.sqrt(sig**2 + 1.0 / 12.0))
    return _expose(sensor.ball_level + (bg - sensor.ball_level) * clear, sensor, noise, rng)


class PixelNoise:
    """Sensor noise tied to pixels: the draws of a pixel depend only on ``key`` and the pixel's position on the sensor.

    The sensor is cut in tiles of :attr:`TILE` px, each with its own random
    stream seeded by ``(*key, tile column, tile row)``, so two windows of
    one image that overlap share the noise of their common pixels (a
    window moved by an error source keeps the noise of the pixels it still
    reads: runs are paired).
    """

    TILE = 128

    def __init__(self, *key: int):
        self.key = tuple(int(k) for k in key)

    def normal(self, x0: int, y0: int, w: int, h: int, n: int = 2) -> np.ndarray:
        """(n, h, w) standard normal draws of the window at ``(x0, y0)``."""
        T = self.TILE
        tx0, ty0, tx1, ty1 = x0 // T, y0 // T, (x0 + w - 1) // T, (y0 + h - 1) // T
        big = np.empty((n, (ty1 - ty0 + 1) * T, (tx1 - tx0 + 1) * T))
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                r, c = (ty - ty0) * T, (tx - tx0) * T
                big[:, r : r + T, c : c + T] = np.random.default_rng([*self.key, tx, ty]).standard_normal((n, T, T))
        ox, oy = x0 - tx0 * T, y0 - ty0 * T
        return big[:, oy : oy + h, ox : ox + w]


def _expose(frac, sensor, noise, rng, origin=(0, 0)):
    """Fraction of full scale -> digital numbers: shot noise (Gaussian
    approximation of Poisson: every pixel holds > 500 e-), read noise,
    rounding and clipping; ``noise=False`` returns the noiseless DN as floats.
    ``rng`` is a numpy Generator or a :class:`PixelNoise` (then ``origin``
    is the window's top-left pixel)."""
    full = float(2**sensor.bits - 1)
    if not noise:
        return frac * full
    if rng is None:
        raise InputError("rng: a numpy Generator is needed to render sensor noise")
    if isinstance(rng, PixelNoise):
        z = rng.normal(int(origin[0]), int(origin[1]), frac.shape[1], frac.shape[0])
    else:
        z = None
    e = frac * sensor.full_well_e
    e = e + np.sqrt(e) * (rng.standard_normal(e.shape) if z is None else z[0])
    dn = e * (full / sensor.full_well_e) + sensor.read_noise_dn * (rng.standard_normal(e.shape) if z is None else z[1])
    return np.clip(np.rint(dn), 0, full).astype(np.uint8 if sensor.bits <= 8 else np.uint16)


def make_move_and_grab(cam, balls, aperture, *, seed=0, sensor: Sensor = SENSOR, roi=None, stage_sigma_um=1.0):
    """A simulated focus stage + camera: ``move_and_grab(focus_um) -> image``.

    Each call moves the stage to the commanded position (plus a repeatability
    error of ``stage_sigma_um``, Q IV.A's 1 um positioning resolution) and grabs a noisy image.  The closure counts its calls in
    ``move_and_grab.calls``.
    """
    rng = np.random.default_rng(seed)

    def move_and_grab(focus_um: float) -> np.ndarray:
        move_and_grab.calls += 1
        actual = float(focus_um) + stage_sigma_um * rng.standard_normal()
        return render_balls(cam, balls, actual, aperture, sensor=sensor, rng=rng, roi=roi)

    move_and_grab.calls = 0
    return move_and_grab


def presets_summary() -> dict:
    """Aperture presets and sensor, for ``microcal info``."""
    return {
        "sensor": asdict(SENSOR),
        "esw_threshold_px": ESW_THRESHOLD_PX,
        "bench_errors": BenchErrors().to_dict(),
        "apertures": {
            k: {"k_px_per_um": a.k_px_per_um, "sigma_min_px": a.sigma_min_px, "true_dof_um": a.true_dof_um()} for k, a in APERTURES.items()
        },
    }


# ----------------------------------------------------------------------
# capture plan


@dataclass
class _Plan:
    """Numbers of one capture plan (full or quick)."""

    one_ball: OneBall
    two_ball: TwoBall
    measure_radius_um: float
    sweep_half_um: float
    sweep_step_um: float
    offset_half_um: float
    offset_step_um: float
    n_attitudes: int
    crop: bool
    jacobian_cube_um: float = 700.0
    table1: np.ndarray = field(default_factory=lambda: TABLE1_VECTORS_UM.copy())


def _plan(quick: bool) -> _Plan:
    if not quick:
        # Q IV.B: sweep -1000..+1000 um in 50 um steps; Q IV.C: -400..+400 in 50 um
        # steps; Q IV.E: 7 attitudes (we take 8); measure ball 3 mm (ours:
        # Q does not give it; the largest that keeps every Table I position in
        # both fields of view).
        return _Plan(OneBall(3175.0), TwoBall(), 1500.0, 1000.0, 50.0, 400.0, 50.0, 8, False)
    # quick: sensor windows (ROI readout) around the balls, smaller balls,
    # the same cameras, optics, noise and Table I moves.
    return _Plan(OneBall(1000.0), TwoBall(1000.0, 750.0), 600.0, 700.0, 50.0, 400.0, 100.0, 7, True)


def _roi_for(cams_imgs, sensor: Sensor, margin_px: float):
    """Bounding window (x0, y0, w, h) of ellipses given as (centre_px, radius_px)."""
    lo = np.array([np.inf, np.inf])
    hi = -lo
    for c, r in cams_imgs:
        lo = np.minimum(lo, np.asarray(c) - r - margin_px)
        hi = np.maximum(hi, np.asarray(c) + r + margin_px)
    x0 = int(max(0, math.floor(lo[0])))
    y0 = int(max(0, math.floor(lo[1])))
    x1 = int(min(sensor.width, math.ceil(hi[0]) + 1))
    y1 = int(min(sensor.height, math.ceil(hi[1]) + 1))
    return (x0, y0, x1 - x0, y1 - y0)


def _attitudes(rng, n, L, r1, r2, cams, sensor, mid_um=150.0):
    """Two-ball placements that both cameras can use: (direction, midpoint) pairs.

    The axis makes 37-72 degrees with each optical axis (``0.3 <= |d.z| <= 0.8``,
    so both cameras see a depth difference and a clear silhouette of each
    ball), the midpoint is within +-``mid_um`` of the world origin, and both
    balls stay 20 px inside both images.
    """
    out = []
    z2 = cams[2].R[2]
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 100000:
            raise InputError("two-ball plan: no attitude fits both fields of view; use smaller balls")
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        if d[2] < 0:
            d = -d
        mid = rng.uniform(-mid_um, mid_um, 3)
        dz1, dz2 = abs(d[2]), abs(d @ z2)
        if not (0.3 <= dz1 <= 0.8 and 0.3 <= dz2 <= 0.8):
            continue
        if any(abs(d @ o) > 0.97 for o, _ in out):
            continue
        ok = True
        for cam in cams.values():
            smax = float(np.linalg.svd(cam.K, compute_uv=False)[0])
            for X, r in ((mid - 0.5 * L * d, r1), (mid + 0.5 * L * d, r2)):
                p = cam.project(X, cam.focus_for(X))
                if np.any(p - r * smax < 20) or p[0] + r * smax > sensor.width - 20 or p[1] + r * smax > sensor.height - 20:
                    ok = False
        if ok:
            out.append((d, mid))
    return out


#: Plate attitudes of the simulated plate capture: (omega, phi, kappa) degrees of the tilt
#: (``R = Rz Ry Rx``) applied to a plate facing the camera (a few degrees: the
#: 7 x 5 mm plate stays within aperture 3's 950 um DOF).
PLATE_TILTS_DEG = ((3.0, 0.0, 10.0), (0.0, 3.0, -5.0), (-2.5, 2.5, 0.0), (2.0, -3.0, 5.0), (-3.0, -1.0, -8.0))
#: Focus positions (um) of each plate attitude about the focus of the plate's centre.
PLATE_FOCUS_OFFSETS_UM = (-150.0, 150.0)
#: Poses of the plate seen by both cameras at once: (tilt about the cameras' common axis
#: away from the 45-degree bisector, in-plane rotation), degrees.
SHARED_PLATE_POSES_DEG = ((0.0, 0.0), (8.0, 4.0), (-8.0, -4.0))


def _stream(seed, name: str, *more: int) -> np.random.Generator:
    """The random stream of one named quantity of the bench (a source, the plan, one image's sensor noise).

    Seeded by ``(seed, crc32(name), *more)``: switching a source's magnitude
    never shifts the draws of another, so runs with one source and with all
    sources are paired draw for draw.
    """
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), *(int(m) for m in more)])


class _Bench:
    """One simulated capture: the cameras, the error sources with their random streams, and the records written so far.

    Every source draws on every use, whatever its magnitude (the draw is
    scaled by it), from its own :func:`_stream`; each image's sensor noise
    is a :class:`PixelNoise` keyed by the image's name.
    """

    def __init__(self, out: Path, seed: int, E: BenchErrors, plan: _Plan, sensor: Sensor, say):
        self.out, self.seed, self.E, self.plan, self.sensor, self.say = out, int(seed), E, plan, sensor, say
        self.cams = default_cameras(sensor)
        names = ("plan", "focus repeat", "focus wobble", "autofocus", "manipulator repeat", "manipulator resolution", "ball diameter", "ball form", "vibration", "plate dots", "plate plan")
        self.rng = {n: _stream(seed, n) for n in names}
        self.images: list[dict] = []
        self.truth_images: list[dict] = []
        self.drawn = {"vibration_um": [], "focus_lateral_um": []}

    def noise_rng(self, name: str) -> PixelNoise:
        return PixelNoise(self.seed, zlib.crc32(b"sensor"), zlib.crc32(name.encode()))

    def true_ball(self, r_nominal):
        """True radius and lobed form of one physical ball."""
        E = self.E
        r = float(r_nominal) + 0.5 * E.ball_diameter_tol_um * self.rng["ball diameter"].uniform(-1.0, 1.0)
        a = 0.25 * E.ball_form_um
        phases = self.rng["ball form"].uniform(0, 2 * np.pi, 2)
        return r, ((a, float(phases[0]), a, float(phases[1])) if a > 0 else None)

    def focus_cmd(self, cam, X) -> float:
        """Autofocus on the point ``X``: the commanded stage position (whole um)."""
        return float(np.rint(cam.focus_for(X) + self.E.autofocus_um * self.rng["autofocus"].standard_normal()))

    def stage_move(self, cmd_um: float):
        """Actual stage position, lateral stage error (2,) and vibration (3,) of one move to ``cmd_um``."""
        E = self.E
        actual = cmd_um + E.focus_repeat_um * self.rng["focus repeat"].standard_normal()
        lateral = E.focus_wobble_um * self.rng["focus wobble"].standard_normal(2)
        lateral[0] += E.focus_straightness_um * (2.0 * actual / E.focus_travel_um) ** 2
        vib = E.vibration_um * self.rng["vibration"].standard_normal(3)
        self.drawn["focus_lateral_um"].append(lateral.tolist())
        self.drawn["vibration_um"].append(vib.tolist())
        return actual, lateral, vib

    def manipulator(self, cmd):
        """Actual manipulator positions (N, 3) for the commanded ones."""
        E = self.E
        actual = cmd + E.manipulator_repeat_um * self.rng["manipulator repeat"].standard_normal(cmd.shape)
        return actual + 0.5 * E.manipulator_resolution_um * self.rng["manipulator resolution"].uniform(-1.0, 1.0, cmd.shape)

    def shoot(self, name, cam_id, balls, focus_cmd_um, aperture, record, margin_px=30.0):
        """Render and write one ball image; append its manifest and truth records."""
        from microcal.io import write_image

        cam, sensor = self.cams[cam_id], self.sensor
        actual, lateral, vib = self.stage_move(focus_cmd_um)
        forms = [b[2] if len(b) > 2 else None for b in balls]
        w = cam.R.T @ np.array([lateral[0], lateral[1], 0.0]) - vib
        balls = [(np.asarray(b[0], float) - w, float(b[1])) for b in balls]
        smax = float(np.linalg.svd(cam.K, compute_uv=False)[0])
        roi = None
        if self.plan.crop:
            ell = [(cam.project(c, actual), r * smax + 5 * float(aperture.sigma_px(cam.depth(c, actual)))) for c, r in balls]
            roi = _roi_for(ell, sensor, margin_px)
        for c, r in balls:
            p = cam.project(c, actual)
            if np.any(p - r * smax < 2) or p[0] + r * smax > sensor.width - 3 or p[1] + r * smax > sensor.height - 3:
                raise InputError(f"capture plan: a ball of {name} leaves camera {cam_id}'s field of view; use smaller balls or moves")
        img = render_balls(
            cam, [(c, r, fm) for (c, r), fm in zip(balls, forms)], actual, aperture, sensor=sensor, rng=self.noise_rng(name), roi=roi,
            tv_distortion=self.E.tv_distortion, illumination_gradient=self.E.illumination_gradient,
        )
        write_image(self.out / name, img)
        rec = {"path": name, "camera_id": cam_id, "focus_um": focus_cmd_um, "aperture": aperture.name, **record}
        if roi is not None:
            rec["roi_px"] = [roi[0], roi[1]]
        self.images.append(rec)
        self.truth_images.append(
            {
                "path": name,
                "camera_id": cam_id,
                "focus_um_actual": actual,
                "ball_centres_um": [list(map(float, c)) for c, _ in balls],
                "radii_um": [float(r) for _, r in balls],
                "centres_px": [cam.project(c, actual).tolist() for c, _ in balls],
                "depth_um": [float(cam.depth(c, actual)) for c, _ in balls],
                "psf_sigma_px": [float(aperture.sigma_px(cam.depth(c, actual))) for c, _ in balls],
            }
        )

    def shoot_plate(self, name, cam_id, target, R_wp, t, cmd, record):
        """Render and write one plate image (full frame, aperture 3); append its records."""
        from microcal.io import write_image

        cam = self.cams[cam_id]
        actual, lateral, vib = self.stage_move(cmd)
        tt = t - (cam.R.T @ np.array([lateral[0], lateral[1], 0.0]) - vib)
        img = render_plate(
            cam, target, R_wp, tt, actual, APERTURES["3"], sensor=self.sensor, rng=self.noise_rng(name),
            tv_distortion=self.E.tv_distortion, illumination_gradient=self.E.illumination_gradient,
        )
        write_image(self.out / name, img)
        self.images.append({"path": name, "role": "plate", "camera_id": cam_id, "focus_um": cmd, "aperture": "3", **record})
        self.truth_images.append({"path": name, "camera_id": cam_id, "focus_um_actual": actual, "R_cam_plate": (cam.R @ R_wp).tolist(), "t_world_plate_um": tt.tolist()})


def _shoot_one_ball(B: _Bench, focus_sweeps: bool) -> dict:
    """Focus sweeps (camera 1, three apertures), offset sweeps and intrinsics images (both cameras) of the one-ball object."""
    plan = B.plan
    rb, form = B.true_ball(plan.one_ball.radius_um)
    ball0 = np.array([35.0, -22.0, 12.0])
    l_true = B.cams[1].focus_for(ball0)
    steps = np.arange(-plan.sweep_half_um, plan.sweep_half_um + 1e-9, plan.sweep_step_um)
    start = float(np.rint(l_true + 30.0 * B.rng["plan"].standard_normal()))  # a hand-focused start (Q IV.B)
    one = [(ball0, rb, form)]
    for ap_name, ap in APERTURES.items() if focus_sweeps else ():
        B.say(f"focus sweep, aperture {ap_name}")
        for i, s in enumerate(steps):
            B.shoot(f"sweep_a{ap_name}_{i:03d}.png", 1, one, start + float(s), ap, {"role": "focus-sweep", "ball": "one"})
    offs = np.arange(-plan.offset_half_um, plan.offset_half_um + 1e-9, plan.offset_step_um)
    for cid, cam in B.cams.items():
        B.say(f"offset sweep, camera {cid}")
        af = B.focus_cmd(cam, ball0)
        for i, s in enumerate(offs):
            B.shoot(f"offset_c{cid}_{i:03d}.png", cid, one, af + float(s), APERTURES["3"], {"role": "offset-sweep", "ball": "one"})
        B.shoot(f"intrinsics_c{cid}.png", cid, one, B.focus_cmd(cam, ball0), APERTURES["3"], {"role": "intrinsics", "ball": "one"})
    return {"radius_um": rb, "form": form, "centre_um": ball0, "best_focus_um": l_true}


def _shoot_two_ball(B: _Bench) -> dict:
    """The two-ball object at the plan's attitudes, each camera focused on each ball (Q IV.E)."""
    tb = B.plan.two_ball
    (r1t, f1), (r2t, f2) = B.true_ball(tb.r1_um), B.true_ball(tb.r2_um)
    L = r1t + r2t + B.E.glue_gap_um
    dirs = _attitudes(B.rng["plan"], B.plan.n_attitudes, L, tb.r1_um, tb.r2_um, B.cams, B.sensor)
    rows = []
    B.say("two-ball attitudes")
    for k, (d, mid) in enumerate(dirs):
        A, Bb = mid - 0.5 * L * d, mid + 0.5 * L * d
        balls = [(A, r1t, f1), (Bb, r2t, f2)]
        for cid, cam in B.cams.items():
            for name, X in (("A", A), ("B", Bb)):
                rec = {"role": "two-ball", "ball": name, "attitude": k}
                B.shoot(f"twoball_c{cid}_att{k}_{name}.png", cid, balls, B.focus_cmd(cam, X), APERTURES["3"], rec, margin_px=40.0)
        rows.append({"attitude": k, "A_um": A.tolist(), "B_um": Bb.tolist(), "dP_c1_um": (Bb - A).tolist(), "dP_c2_um": (B.cams[2].R @ (Bb - A)).tolist()})
    return {"radii_um": [r1t, r2t], "forms": [f1, f2], "distance_um": L, "attitudes": rows}


def _shoot_manipulator(B: _Bench) -> dict:
    """A ball on the manipulator through the active-motion cube and Q Table I's moves (Q IV.E-F)."""
    plan = B.plan
    rm, form = B.true_ball(plan.measure_radius_um)
    cum = np.vstack([np.zeros(3), np.cumsum(plan.table1, axis=0)])
    home = -0.5 * (cum.min(axis=0) + cum.max(axis=0))
    # manipulator frame {M}: mounted at a small rotation to camera 1 (hand set-up)
    R_w_m = euler_to_matrix(np.radians([0.8, -0.5, 1.2]), "xyz")
    cube = plan.jacobian_cube_um * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    manip = {}
    for set_name, cmd in (("jacobian", np.vstack([np.zeros(3), cube])), ("table1", cum)):
        B.say(f"manipulator moves ({set_name})")
        actual = B.manipulator(cmd)
        # Table I runs from the home that centres its path; the cube about the manipulator's zero
        base = home if set_name == "table1" else np.zeros(3)
        world = (base + actual) @ R_w_m.T
        manip[set_name] = {"commanded_um": cmd.tolist(), "actual_um": actual.tolist(), "centres_world_um": world.tolist()}
        for i, Xw in enumerate(world):
            for cid, cam in B.cams.items():
                rec = {"role": "measure", "ball": "measure", "move_set": set_name, "position": i, "move_um": cmd[i].tolist()}
                B.shoot(f"measure_{set_name}_{i:02d}_c{cid}.png", cid, [(Xw, rm, form)], B.focus_cmd(cam, Xw), APERTURES["3"], rec)
    return {"radius_um": rm, "form": form, "home_um": home, "R_world_manipulator": R_w_m, "moves": manip}


def shared_plate_target():
    """The plate both cameras see at once: a 3 x 11 strip of 0.25 mm dots at 0.5 mm pitch.

    Q's cameras look along nearly perpendicular axes, so a plate seen by both
    stands at about 45 degrees to each optical axis; only a strip 1 mm wide
    across the tilt stays within aperture 3's 950 um depth of field
    (0.7 mm of depth), and 5 mm along the cameras' common axis fit both fields.
    """
    from microcal.targets.dots import circle_grid

    return circle_grid(3, 11, diameter=0.25, spacing=0.5, polarity="dark")


def _physical_plate(B: _Bench, tg, stream: str):
    """The plate as made: each dot displaced by the plate tolerance (its own stream per plate)."""
    xyz = tg.xyz.copy()
    xyz[:, :2] += 1e-3 * B.E.plate_dot_sd_um * _stream(B.seed, stream).standard_normal((len(xyz), 2))
    return tg.with_coordinates(tg.ids, xyz, source="simulated plate"), xyz


def _shoot_plates(B: _Bench) -> dict:
    """Each camera's own plate images (the tilts of :data:`PLATE_TILTS_DEG`) and the plate seen by both (:data:`SHARED_PLATE_POSES_DEG`)."""
    from microcal.targets import save_target

    tg = plate_target()
    save_target(tg, B.out / "plate_target.json")
    physical, xyz = _physical_plate(B, tg, "plate dots")
    ctr = tg.xyz.mean(axis=0) * 1000.0
    facing = np.diag([1.0, -1.0, -1.0])  # plate X right, Y up, Z towards the camera
    truth = {"target": "plate_target.json", "dot_xyz_mm": xyz.tolist(), "cameras": {}}
    rp = B.rng["plate plan"]
    for cid, cam in B.cams.items():
        B.say(f"plate, camera {cid}")
        poses = []
        for a, ang in enumerate(PLATE_TILTS_DEG):
            R_cp = euler_to_matrix(np.radians(ang), "xyz") @ facing
            R_wp = cam.R.T @ R_cp
            shift = np.array([rp.uniform(-300, 300), rp.uniform(-300, 300), 0.0])
            t = cam.R.T @ shift - R_wp @ ctr
            l0 = cam.focus_for(R_wp @ ctr + t)
            for j, dl in enumerate(PLATE_FOCUS_OFFSETS_UM):
                cmd = float(np.rint(l0 + dl + B.E.autofocus_um * B.rng["autofocus"].standard_normal()))
                B.shoot_plate(f"plate_c{cid}_att{a}_{j}.png", cid, physical, R_wp, t, cmd, {"attitude": a})
            poses.append({"attitude": a, "R_cam_plate": R_cp.tolist(), "tilt_deg": float(np.degrees(np.arccos(abs(R_cp[2, 2]))))})
        truth["cameras"][str(cid)] = {"poses": poses}
    truth["shared"] = _shoot_shared_plate(B)
    return truth


def _shoot_shared_plate(B: _Bench) -> dict:
    """The strip plate at poses both cameras see, each camera at the focus offsets of :data:`PLATE_FOCUS_OFFSETS_UM`."""
    from microcal.targets import save_target

    tg = shared_plate_target()
    save_target(tg, B.out / "shared_plate_target.json")
    physical, xyz = _physical_plate(B, tg, "shared plate dots")
    ctr = tg.xyz.mean(axis=0) * 1000.0
    z1, z2 = B.cams[1].R[2], B.cams[2].R[2]
    axis = np.cross(z1, z2)
    axis /= np.linalg.norm(axis)  # the cameras' common image direction
    bis = -(z1 + z2) / np.linalg.norm(z1 + z2)  # plate normal towards both cameras
    rp = B.rng["plate plan"]
    poses = []
    for k, (tilt, spin) in enumerate(SHARED_PLATE_POSES_DEG):
        n = rodrigues(axis * math.radians(tilt)) @ bis
        ex = axis - (axis @ n) * n
        ex /= np.linalg.norm(ex)
        R_wp0 = np.column_stack([ex, np.cross(n, ex), n])  # plate X along the common axis, Z = n
        R_wp = R_wp0 @ rodrigues([0.0, 0.0, math.radians(spin)])
        t = rp.uniform(-200, 200, 3) - R_wp @ ctr
        for cid, cam in B.cams.items():
            l0 = cam.focus_for(R_wp @ ctr + t)
            for j, dl in enumerate(PLATE_FOCUS_OFFSETS_UM):
                cmd = float(np.rint(l0 + dl + B.E.autofocus_um * B.rng["autofocus"].standard_normal()))
                B.shoot_plate(f"shared_plate_c{cid}_pose{k}_{j}.png", cid, physical, R_wp, t, cmd, {"attitude": k, "shared_pose": k, "target": "shared_plate_target.json"})
        poses.append({"pose": k, "R_world_plate": R_wp.tolist(), "t_world_plate_um": t.tolist(), **{f"R_cam{c}_plate": (cam.R @ R_wp).tolist() for c, cam in B.cams.items()}})
    return {"target": "shared_plate_target.json", "dot_xyz_mm": xyz.tolist(), "poses": poses}


def simulate_telecentric(
    out_dir,
    seed: int = 0,
    quick: bool = False,
    *,
    sensor: Sensor = SENSOR,
    errors: BenchErrors | None = None,
    ideal: bool = False,
    stage_wobble_um: float | None = None,
    two_ball_gap_um: float | None = None,
    plate: bool = False,
    focus_sweeps: bool = True,
    progress=None,
) -> Path:
    """Write a simulated telecentric dataset (images, dataset.json, truth.json).

    The plan follows Q Sec. IV: camera 1 focus sweeps at the three aperture
    presets (-1000..+1000 um about the focus in 50 um steps, Q IV.B); offset
    sweeps of both cameras at aperture 3 (-400..+400 um in 50 um steps,
    Q IV.C); one intrinsics image per camera at best focus (Q IV.D); the
    two-ball object at 8 attitudes, each camera focused on each ball
    (Q IV.E); a ball on the manipulator moved by Q Table I's eight vectors
    (Q IV.F) and, for the active-motion baseline, through the eight corners
    of a +-700 um cube (Q IV.E's "translated for 8 times").  The manual
    focus of the sweeps' start is off by 30 um (1-sigma, a hand-focused
    start, Q IV.B).  The bench's error sources (:class:`BenchErrors`) are on
    by default with their documented defaults; ``ideal=True`` gives
    :meth:`BenchErrors.ideal` (1 um stage and manipulator repeatability, 2 um
    autofocus).  Every source draws from its own random stream on every use,
    scaled by its magnitude, and each image's sensor noise from a stream of
    its own: two runs of one seed that differ in one source's magnitude share
    every other draw (the error budget's runs are paired); the sensor noise
    is tied to the pixel (:class:`PixelNoise`), so a sensor window that an
    error source moves keeps the noise of the pixels it still reads.  The manifest
    states the nominal ball sizes; truth.json holds the sources' values and
    every drawn error.

    ``quick=True`` keeps the cameras, optics, noise and moves, but reads out
    sensor windows around smaller balls (one-ball r = 1000 um, two-ball
    1000 + 750 um, measure ball 600 um), sweeps -700..+700 um and the offset
    -400..+400 um in 100 um steps, and takes 7 attitudes.

    Parameters
    ----------
    out_dir : path
        Folder to write (created).
    seed : int
        Seed of every random number; the same seed gives identical files.
    quick : bool
    sensor : Sensor
    errors : BenchErrors, optional
        The bench's error sources; default ``BenchErrors()`` (on, with the
        defaults documented there).
    ideal : bool
        Use :meth:`BenchErrors.ideal` (when ``errors`` is not given).
    stage_wobble_um : float, optional
        Override of ``errors.focus_wobble_um`` (sensitivity runs).
    two_ball_gap_um : float, optional
        Override of ``errors.glue_gap_um`` (sensitivity runs).
    focus_sweeps : bool
        Write the DOF focus sweeps (False: a smaller set for error budgets,
        which need no DOF).
    plate : bool
        Also image a glass dot plate (:func:`plate_target`, written as
        ``plate_target.json``) with each camera, full frames, aperture 3, at
        the tilts of :data:`PLATE_TILTS_DEG`, each at the focus positions
        of :data:`PLATE_FOCUS_OFFSETS_UM` about the plate centre's focus
        (role ``"plate"``, keys ``attitude`` and ``focus_um``), and the strip
        plate of :func:`shared_plate_target` at the poses of
        :data:`SHARED_PLATE_POSES_DEG`, seen by both cameras at once (role
        ``"plate"`` with the key ``shared_pose`` and the image's ``target``).
    progress : callable(str), optional

    Returns
    -------
    Path of the dataset folder.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    E = errors if errors is not None else (BenchErrors.ideal() if ideal else BenchErrors())
    if stage_wobble_um is not None:
        E = E.with_(focus_wobble_um=float(stage_wobble_um))
    if two_ball_gap_um is not None:
        E = E.with_(glue_gap_um=float(two_ball_gap_um))
    B = _Bench(out, seed, E, _plan(quick), sensor, progress or (lambda s: None))
    one = _shoot_one_ball(B, focus_sweeps)
    two = _shoot_two_ball(B)
    man = _shoot_manipulator(B)
    plate_truth = _shoot_plates(B) if plate else None
    _write_simulation(B, quick, one, two, man, plate_truth)
    return out


def _write_simulation(B: _Bench, quick: bool, one: dict, two: dict, man: dict, plate_truth) -> None:
    """Write dataset.json (what a user would know) and truth.json (everything drawn)."""
    from microcal.io import write_dataset, write_json

    plan, sensor, cams, E = B.plan, B.sensor, B.cams, B.E
    tb = plan.two_ball
    balls_meta = {
        "one_ball": plan.one_ball.to_dict(),
        "two_ball": tb.to_dict(),
        "measure_ball": OneBall(plan.measure_radius_um).to_dict(),
    }
    manifest = {
        "kind": "telecentric",
        "target": "balls",
        "camera": {"pixel_pitch_um": sensor.pixel_pitch_um, "image_size": [sensor.width, sensor.height], "magnification": 1.0},
        "balls": balls_meta,
        "esw_threshold_px": ESW_THRESHOLD_PX,
        "images": B.images,
    }
    if plate_truth is not None:
        manifest["plate_target"] = "plate_target.json"
    R21 = cams[2].R @ cams[1].R.T
    truth = {
        "seed": B.seed,
        "quick": bool(quick),
        "stage_wobble_um": float(E.focus_wobble_um),
        "two_ball_gap_um": float(E.glue_gap_um),
        "bench_errors": E.to_dict(),
        "true_balls": {
            "one_ball_radius_um": one["radius_um"],
            "two_ball_radii_um": two["radii_um"],
            "two_ball_distance_um": two["distance_um"],
            "two_ball_nominal_L_b_um": tb.L_b,
            "measure_ball_radius_um": man["radius_um"],
            "forms": {"one_ball": one["form"], "two_ball": two["forms"], "measure_ball": man["form"]},
        },
        "drawn_errors": B.drawn,
        "distortion": {"tv_distortion": E.tv_distortion, "k1": 2.0 * E.tv_distortion, "convention": "x_d = x (1 + k1 |x|^2), x = (p - sensor centre) / half-diagonal"},
        "plate": plate_truth,
        "cameras": {str(k): c.to_dict() for k, c in cams.items()},
        "offsets_px_per_um": {str(k): c.offset.tolist() for k, c in cams.items()},
        "rotation": {"R_c2_c1": R21.tolist(), "euler_deg": [91.0107, -0.167998, -90.6705], "convention": "xyz"},
        "apertures": {
            k: {"k_px_per_um": a.k_px_per_um, "sigma_min_px": a.sigma_min_px, "dof_um": a.true_dof_um()} for k, a in APERTURES.items()
        },
        "dof_um": {k: a.true_dof_um() for k, a in APERTURES.items()},
        "best_focus_um": {"one_ball_camera_1": one["best_focus_um"]},
        "balls": balls_meta,
        "one_ball_centre_um": one["centre_um"].tolist(),
        "two_ball": two["attitudes"],
        "manipulator": {"home_um": man["home_um"].tolist(), "home_note": "table1 starts at home_um, the jacobian cube at the manipulator's zero", "R_world_manipulator": man["R_world_manipulator"].tolist(), **man["moves"]},
        "sensor": asdict(sensor),
        "images": B.truth_images,
    }
    write_json(B.out / "truth.json", truth)
    write_dataset(B.out, manifest)
