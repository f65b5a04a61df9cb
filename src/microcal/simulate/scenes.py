"""Capture plans of the perspective bench (H Sec. 2.1): the simulated
camera, the field's manufacturing deviations, stage positions, and the
datasets (images + dataset.json + truth.json) they produce; plus
:func:`render_target`, one image of any target for other stages' tests.

The bench (defaults, each with its source)
------------------------------------------
- Camera: the lens preset's principal distance (thin lens, H Table 1, see
  :mod:`microcal.simulate.optics`), square pixels, no skew, principal point
  offset (+10, -6) px from the sensor centre (a typical mounting offset of
  a C-mount sensor; our choice), the lens's distortion.
- Mount: the optical axis tilted 0.2 deg from the stage normal (rotation
  vector (0.16, 0.12, 0) deg: a real mount is never exactly normal; our
  choice) and the sensor rows rolled 0.3 deg against the stage's x axis.
- Normal case (H Sec. 1.3): R fixed for every image, no z motion; the x-y
  stage moves the camera over the field.  The recorded ``stage_xy_mm`` is
  the commanded position; the true one differs by N(0, 1 um) per axis
  (stage repeatability ~1 um).
- Focus plane at the middle height level of the stepped field (Z = 0.5 mm),
  so the three levels are at -0.5, 0, +0.5 mm of defocus.
- 3D field: :func:`microcal.targets.stepped_field`, true coordinates =
  nominal + N(0, 5 um) in x, y and z (about 5 um, what a
  structured-light check at 2 um accuracy would find, H Sec. 2.2).
- 2D glass field: :func:`microcal.targets.glass_field`, chromium on glass,
  deviations N(0, 0.5 um) (H Sec. 2.2: "an accuracy of 0.5 um"), its top
  surface at the focus plane (Z = 0.5 mm), rotated 0.3 deg about Z and
  centred under the grid (our choice).
- Chessboard (Zhang baseline, H Sec. 2.1): 15 x 15 inner corners with the
  square chosen so the board spans ~78 % of the field of view, tilted by
  at most the angle the depth of field allows (``atan(DOF / FOV)``, and
  never more than 20 deg), 50-100 % of it, in evenly spread directions.
  The board is not perfect: its printed lines sit N(0, 2 um) off their
  nominal places and it bows 5 um towards the camera at its centre (a
  photoplotted film target on a glass carrier; our assumption, configurable
  with ``chess_line_sd_um`` and ``chess_bow_um``).  At this magnification
  5 um of height moves a corner at the image edge by ~0.15 px.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from microcal.camera.pinhole import PinholeCamera
from microcal.camera.rig import CalibrationResult
from microcal.errors import InputError
from microcal.geometry import rodrigues
from microcal.io import read_json, write_dataset, write_image, write_json
from microcal.targets import ChessboardTarget, chessboard, glass_field, load_target, marker_shape, stepped_field

from microcal.simulate.optics import get_preset
from microcal.simulate.render import (DEFAULTS, Shape, board_height_mm, render_chessboard, render_dots,
                     warm_ideal_cache)

__all__ = [
    "BENCH",
    "perspective_camera",
    "target_shapes",
    "field_with_deviations",
    "render_target",
    "simulate_perspective",
    "chessboard_for",
    "truth_calibration",
    "SCENES",
    "scene_camera",
    "render_scene_image",
    "simulate_scene",
]

#: Bench defaults (see the module docstring for sources).
BENCH = {
    "principal_offset_px": (10.0, -6.0),
    "tilt_rvec_deg": (0.16, 0.12, 0.0),
    "roll_deg": 0.3,
    "focus_z_mm": 0.5,
    "field_sd_um": (5.0, 5.0, 5.0),
    "glass_sd_um": 0.5,
    "glass_rot_deg": 0.3,
    "stage_repeat_um": 1.0,
    "step_fraction": 0.25,
    "zhang_views": 10,
    "chess_corners": 15,
    "chess_line_sd_um": 2.0,
    "chess_bow_um": 5.0,
}


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def perspective_camera(preset: Any = "10mm-5.9", *, stage_xy_mm=(0.0, 0.0),
                       focus_z_mm: float = BENCH["focus_z_mm"],
                       principal_offset_px=BENCH["principal_offset_px"],
                       tilt_rvec_deg=BENCH["tilt_rvec_deg"], roll_deg: float = BENCH["roll_deg"],
                       image_size=None, distortion=None):
    """The bench camera for a lens preset, over stage position ``stage_xy_mm``.

    ``R_cam_world = Rx/y(tilt) @ diag(1, -1, -1) @ Rz(roll)`` (looking down
    at the field, docs/conventions.md), ``C = (x, y, focus_z + a)`` with the
    thin-lens object distance ``a``.  ``image_size`` defaults to the
    preset's (2048 x 2048); a smaller size crops the sensor around its
    centre (same pitch and principal distance).
    """
    p = get_preset(preset)
    w, h = p.image_size if image_size is None else (int(image_size[0]), int(image_size[1]))
    c = p.principal_distance_px
    Rt = rodrigues(np.radians(np.asarray(tilt_rvec_deg, dtype=np.float64)))
    Rr = rodrigues(np.array([0.0, 0.0, math.radians(roll_deg)]))
    R = Rr @ np.diag([1.0, -1.0, -1.0]) @ Rt
    C = np.array([float(stage_xy_mm[0]), float(stage_xy_mm[1]), focus_z_mm + p.object_distance_mm])
    return PinholeCamera(fx=c, fy=c, cx=(w - 1) / 2 + principal_offset_px[0],
                         cy=(h - 1) / 2 + principal_offset_px[1], s=0.0,
                         distortion=p.distortion() if distortion is None else distortion,
                         R=R, C=C, image_size=(w, h))


def target_shapes(target) -> list:
    """One :class:`~microcal.simulate.render.Shape` per marker of a DotTarget.

    Dots: circles of their diameter; the square: its side; the triangle:
    base and height (:func:`microcal.targets.marker_shape`: ``layout["triangle"]``
    scaled to the marker's base, else H's 1.4 : 1.2), its centroid at the
    marker position, apex towards +Y; the cross: arm length and width
    (``layout["cross"]``, else H's 1.3 : 0.35).
    """
    out = []
    for r in range(len(target.kind)):
        k, d, e = marker_shape(target, r)
        if k == "dot":
            out.append(Shape("circle", d))
        elif k == "square":
            out.append(Shape("square", d))
        elif k == "triangle":
            out.append(Shape("triangle", d, height=e))
        elif k == "cross":
            out.append(Shape("cross", d, width=e))
        else:
            raise InputError(f"target {target.name!r}: marker kind {k!r} cannot be rendered")
    return out


def field_with_deviations(target, sd_um=BENCH["field_sd_um"], seed=0) -> np.ndarray:
    """True coordinates: nominal + N(0, sd) per axis (sd in um, scalar or 3)."""
    rng = _rng(seed)
    sd = np.broadcast_to(np.asarray(sd_um, dtype=np.float64), (3,)) / 1000.0
    return target.xyz + rng.standard_normal(target.xyz.shape) * sd


def _looks_for(target) -> dict:
    """Grey levels and textures: chromium on glass (smooth) or laser marks on
    anodised aluminium (grainy) -- see render.DEFAULTS / render_dots."""
    if getattr(target, "name", "") == "glass-field":
        return {"ground_dn": DEFAULTS.glass_ground_dn, "mark_dn": DEFAULTS.glass_mark_dn,
                "mark_grain": 0.005, "ground_texture": (0.02, 0.01), "mark_variation": 0.005}
    return {"ground_dn": DEFAULTS.stepped_ground_dn, "mark_dn": DEFAULTS.stepped_mark_dn}


def render_target(camera, target, *, seed=0, noise: bool = True, artefacts: bool = False,
                  blur: bool = True, shading: bool = True, focus_z_mm: float | None = None,
                  optics: Any = None, xyz=None, R_world_target=None, t_world_target=None,
                  psf: str = "gaussian", texture: bool | None = None,
                  supersample: int | None = None, **kw):
    """Render one image of a target through a PinholeCamera.

    Parameters
    ----------
    camera : PinholeCamera
    target : DotTarget, ChessboardTarget or a name for ``load_target``
    seed : int or Generator
        All randomness; same seed, same image.
    noise, artefacts, blur, shading, texture : bool
        Switches (texture follows noise unless given).
    focus_z_mm : float, optional
        World Z of the focus plane (default: dot targets the median marker Z
        after posing, chessboards the board's centre).
    optics : LensPreset or name, optional
        f-number / CoC / pitch for the defocus (default "10mm-5.9").
    xyz : (N, 3), optional
        True marker coordinates in the target frame (e.g. with manufacturing
        deviations); default the target's own.
    R_world_target, t_world_target : optional
        Pose of the target: ``X_world = R @ X_target + t`` (default identity).
    psf : "gaussian" | "pillbox"
    supersample : int, optional
        Sub-samples per edge-pixel side (default 8 for dots, 4 for boards).
    **kw
        Passed to :func:`microcal.simulate.render.render_dots` (grey levels,
        noise parameters, ``artefact_density``...); for chessboards
        ``line_dev_mm`` and ``bow_mm`` (:func:`~microcal.simulate.render.render_chessboard`).

    Returns
    -------
    image : (H, W) uint8
    truth : dict
        ``"markers"``: list of ``{"id", "kind", "u", "v", "u_ell", "v_ell",
        "u_proj", "v_proj", "visible", "area_px", "blur_px"}`` (chessboards:
        inner corners with ``kind = "corner"``), ``"artefacts"``,
        ``"focus_z_mm"``.
    """
    target = load_target(target)
    Rw = np.eye(3) if R_world_target is None else np.asarray(R_world_target, dtype=np.float64)
    tw = np.zeros(3) if t_world_target is None else np.asarray(t_world_target, dtype=np.float64)
    if isinstance(target, ChessboardTarget):
        xc = target.xyz.mean(axis=0)
        fz = float((Rw @ xc + tw)[2]) if focus_z_mm is None else focus_z_mm
        img, tr = render_chessboard(camera, target.cols, target.rows, target.square_mm, Rw, tw,
                                    optics=optics, focus_z_mm=fz, seed=seed, noise=noise,
                                    texture=texture, blur=blur, shading=shading,
                                    artefacts=artefacts, supersample=supersample or 4,
                                    line_dev_mm=kw.pop("line_dev_mm", None),
                                    bow_mm=float(kw.pop("bow_mm", 0.0)))
        if kw:
            raise InputError(f"render_target: option(s) {sorted(kw)} do not apply to a chessboard")
        markers = []
        for c in tr.pop("corners"):
            markers.append({"id": c["id"], "kind": "corner", "u": c["u"], "v": c["v"],
                            "u_proj": c["u"], "v_proj": c["v"], "visible": c["visible"]})
        tr["markers"] = markers
        return img, tr
    X_t = target.xyz if xyz is None else np.asarray(xyz, dtype=np.float64)
    if X_t.shape != target.xyz.shape:
        raise InputError(f"xyz: expected shape {target.xyz.shape} for target {target.name!r}, "
                         f"got {X_t.shape}")
    X = X_t @ Rw.T + tw
    for k, v in _looks_for(target).items():
        kw.setdefault(k, v)
    img, tr = render_dots(camera, X, target_shapes(target), ids=target.ids, optics=optics,
                          polarity=target.polarity, focus_z_mm=focus_z_mm, seed=seed,
                          noise=noise, texture=texture, blur=blur, psf=psf, shading=shading,
                          artefacts=artefacts, supersample=supersample or 8,
                          plane_axes=(Rw[:, 0], Rw[:, 1]), **kw)
    for mk in tr["markers"]:
        mk["kind"] = str(target.kind[mk.pop("index")])
    return img, tr


def chessboard_for(preset: Any, image_size=None, corners: int = BENCH["chess_corners"]):
    """A square chessboard spanning ~78 % of the preset's field of view:
    ``corners x corners`` inner corners, square rounded to 0.05 mm."""
    p = get_preset(preset)
    w = p.image_size[0] if image_size is None else image_size[0]
    fov = w * p.mm_per_px
    sq = max(0.05, round(0.78 * fov / (corners + 1) / 0.05) * 0.05)
    return chessboard(corners, corners, sq)


def _board_corners(board, line_dev, bow_mm) -> np.ndarray:
    """True inner corners of a displaced, bowed board in its own frame (N, 3)."""
    cs = np.arange(board.cols) * board.square_mm + np.asarray(line_dev[0])[1:-1]
    rt = np.arange(board.rows) * board.square_mm + np.asarray(line_dev[1])[1:-1]
    xy = np.stack(np.meshgrid(cs, -rt), axis=-1).reshape(-1, 2)
    z = board_height_mm(xy, board.cols, board.rows, board.square_mm, bow_mm)
    return np.column_stack([xy, z])


def _marker_list(tr: dict) -> list[dict]:
    keys = ("id", "kind", "u", "v", "u_ell", "v_ell", "u_proj", "v_proj", "visible", "blur_px")
    out = []
    for m in tr["markers"]:
        out.append({k: m[k] for k in keys if k in m})
    return out


def simulate_perspective(out_dir, preset: str = "10mm-5.9", grid=None, seed: int = 0,
                         step_mm: float | None = None, artefacts: bool = True,
                         zhang_views: int | None = None, quick: bool = False,
                         **overrides) -> Path:
    """Write a perspective dataset: calibration images of the stepped field,
    evaluation images of the glass field, chessboard images for Zhang.

    Parameters
    ----------
    out_dir : path
        Folder to write (created); ``dataset.json``, ``truth.json`` and PNGs.
    preset : str
        Lens preset (:data:`microcal.simulate.optics.PRESETS`).
    grid : (nx, ny), optional
        Stage positions, centred on the field's origin, row by row
        (default 3 x 3; 2 x 2 with ``quick``).
    seed : int
        Everything random (field deviations, stage errors, images) derives
        from it: the same seed writes identical files.
    step_mm : float, optional
        Stage step; default 25 % of the field of view (views overlap by
        75 %), at most 6.25 mm (fields of view over 25 mm hold the whole
        30 x 60 mm field anyway).
    artefacts : bool
        Dust, scratches, reflections (H Sec. 2.4) in the calibration images
        (evaluation and chessboard images get a few at half density).
    zhang_views : int, optional
        Number of chessboard images (default 10; 4 with ``quick``).
    quick : bool
        A small, fast variant for tests and ``microcal demo --quick``:
        1024 x 1024 px sensor crop, 2 x 2 grid unless ``grid`` is given,
        4 chessboard views, 4 x 4 supersampling.
    **overrides
        ``field_sd_um``, ``glass_sd_um``, ``stage_repeat_um``, ``focus_z_mm``,
        ``principal_offset_px``, ``tilt_rvec_deg``, ``roll_deg``,
        ``image_size``, ``noise``, ``blur``, ``shading``, ``psf``,
        ``chess_line_sd_um``, ``chess_bow_um``,
        ``evaluation`` (bool, default True), ``supersample``, ``pixel_pitch_um``.

    Returns
    -------
    Path of the written ``dataset.json``.
    """
    o = _perspective_setup(preset, grid, quick, step_mm, zhang_views, overrides)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ss = np.random.SeedSequence(int(seed))
    s_field, s_glass, s_stage, s_img, s_chess = ss.spawn(5)
    field = stepped_field()
    field_xyz = field_with_deviations(field, overrides.get("field_sd_um", BENCH["field_sd_um"]),
                                      np.random.default_rng(s_field))
    glass = glass_field()
    glass_xyz_t = field_with_deviations(glass, overrides.get("glass_sd_um", BENCH["glass_sd_um"]),
                                        np.random.default_rng(s_glass))
    a = math.radians(BENCH["glass_rot_deg"])
    R_glass = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                        [0.0, 0.0, 1.0]])
    gc = glass.xyz.mean(axis=0)
    t_glass = np.array([0.0, 0.0, o.focus_z]) - R_glass @ np.array([gc[0], gc[1], 0.0])
    rep = float(overrides.get("stage_repeat_um", BENCH["stage_repeat_um"])) / 1000.0
    positions = _stage_positions(o.nx, o.ny, o.step_mm, rep, np.random.default_rng(s_stage))
    # every image shares the intrinsics: invert the distortion once
    warm_ideal_cache(perspective_camera(o.p, focus_z_mm=o.focus_z, image_size=o.image_size, **o.cam_kw))
    scenes = {"calibration": (field, field_xyz, {}),
              "evaluation": (glass, glass_xyz_t, {"R_world_target": R_glass, "t_world_target": t_glass,
                                                  "artefact_density": 0.3})}
    images, truth_images = _field_images(out, o, positions, scenes, s_img.spawn(2 * len(positions)),
                                         artefacts, bool(overrides.get("evaluation", True)))
    board, board_truth, cam0 = _chessboard_images(out, o, s_chess, artefacts, overrides, images, truth_images)
    manifest = {
        "kind": "perspective",
        "target": "stepped-field",
        "camera": {"pixel_pitch_um": o.p.pixel_pitch_um, "image_size": list(o.image_size)},
        "lens": o.p.name,
        "simulated": True,
        "evaluation_field_sd_um": float(overrides.get("glass_sd_um", BENCH["glass_sd_um"])),
        "images": images,
    }
    truth = {
        "seed": int(seed),
        "preset": o.p.name,
        "quick": bool(quick),
        "optics": o.p.to_dict(),
        "bench": {"focus_z_mm": o.focus_z, "step_mm": o.step_mm, "grid": [o.nx, o.ny],
                  "stage_repeat_um": rep * 1000.0,
                  "field_sd_um": list(np.broadcast_to(np.asarray(
                      overrides.get("field_sd_um", BENCH["field_sd_um"]), float), (3,))),
                  "glass_sd_um": float(overrides.get("glass_sd_um", BENCH["glass_sd_um"])),
                  "chessboard_max_tilt_deg": board_truth.pop("max_tilt_deg"),
                  "truth_centre": "u, v: centroid of the area enclosed by the projected "
                                  "outline (720 samples); u_ell, v_ell: centre of the conic "
                                  "fitted to it; u_proj, v_proj: projected marker centre"},
        "cameras": {"calibration": cam0.to_dict()},
        "field_true": {"ids": field.ids.tolist(), "xyz": field_xyz.tolist(),
                       "kind": [str(k) for k in field.kind]},
        "field_nominal": {"ids": field.ids.tolist(), "xyz": field.xyz.tolist()},
        "glass_true": {"ids": glass.ids.tolist(),
                       "xyz": (glass_xyz_t @ R_glass.T + t_glass).tolist(),
                       "xyz_target": glass_xyz_t.tolist()},
        "glass_nominal": {"ids": glass.ids.tolist(), "xyz": glass.xyz.tolist()},
        "glass_pose": {"R_world_target": R_glass.tolist(), "t_world_target": t_glass.tolist()},
        "chessboard": board_truth,
        "images": truth_images,
    }
    write_json(out / "truth.json", truth)
    return write_dataset(out, manifest)


@dataclass(frozen=True)
class _PerspectiveSetup:
    """The checked options of one :func:`simulate_perspective` run."""

    p: Any
    nx: int
    ny: int
    image_size: tuple
    zhang_views: int
    supersample: int
    focus_z: float
    noise: bool
    blur: bool
    shading: bool
    psf: Any
    cam_kw: dict
    fov: float
    step_mm: float


_PERSPECTIVE_OPTIONS = {"field_sd_um", "glass_sd_um", "stage_repeat_um", "focus_z_mm",
                        "chess_line_sd_um", "chess_bow_um",
                        "principal_offset_px", "tilt_rvec_deg", "roll_deg", "image_size", "noise",
                        "blur", "shading", "psf", "evaluation", "supersample", "pixel_pitch_um"}


def _perspective_setup(preset, grid, quick, step_mm, zhang_views, overrides) -> _PerspectiveSetup:
    """Validate :func:`simulate_perspective`'s options and fill the defaults."""
    bad = set(overrides) - _PERSPECTIVE_OPTIONS
    if bad:
        raise InputError(f"simulate_perspective: unknown option(s) {sorted(bad)}; "
                         f"known: {sorted(_PERSPECTIVE_OPTIONS)}")
    if grid is None:
        grid = (2, 2) if quick else (3, 3)
    try:
        nx, ny = (int(grid[0]), int(grid[1]))
    except (TypeError, ValueError, IndexError):
        raise InputError(f"grid: expected (nx, ny), got {grid!r}") from None
    if nx < 1 or ny < 1 or nx * ny > 400:
        raise InputError(f"grid: expected 1..400 positions, got {nx} x {ny}")
    p = get_preset(preset)
    if "pixel_pitch_um" in overrides:
        p = p.with_options(pixel_pitch_um=float(overrides["pixel_pitch_um"]))
    image_size = overrides.get("image_size", (1024, 1024) if quick else p.image_size)
    image_size = (int(image_size[0]), int(image_size[1]))
    if zhang_views is None:
        zhang_views = 4 if quick else BENCH["zhang_views"]
    fov = image_size[0] * p.mm_per_px
    if step_mm is None:
        # 25 % of the field of view, but no more than the 3D field (30 x 60 mm)
        # allows for low magnifications, whose view holds the whole field
        step_mm = round(BENCH["step_fraction"] * min(fov, 25.0), 2)
    step_mm = float(step_mm)
    if not step_mm >= 0:
        raise InputError(f"step_mm: expected a number >= 0, got {step_mm!r}")
    return _PerspectiveSetup(
        p=p, nx=nx, ny=ny, image_size=image_size, zhang_views=zhang_views,
        supersample=int(overrides.get("supersample", 4 if quick else 8)),
        focus_z=float(overrides.get("focus_z_mm", BENCH["focus_z_mm"])),
        noise=bool(overrides.get("noise", True)), blur=bool(overrides.get("blur", True)),
        shading=bool(overrides.get("shading", True)), psf=overrides.get("psf", "gaussian"),
        cam_kw={k: overrides[k] for k in ("principal_offset_px", "tilt_rvec_deg", "roll_deg") if k in overrides},
        fov=fov, step_mm=step_mm)


def _stage_positions(nx: int, ny: int, step_mm: float, rep: float, rng) -> list:
    """``[(commanded, true)]`` stage positions (mm), row by row, centred."""
    positions = []
    for iy in range(ny):
        for ix in range(nx):
            cmd = ((ix - (nx - 1) / 2) * step_mm, ((ny - 1) / 2 - iy) * step_mm)
            true = (cmd[0] + rep * rng.standard_normal(),
                    cmd[1] + rep * rng.standard_normal())
            positions.append((cmd, true))
    return positions


def _field_images(out, o: _PerspectiveSetup, positions, scenes, img_seeds, artefacts, evaluation):
    """Render and write the stepped-field (and glass-field) images:
    ``(manifest records, truth records)``."""
    images, truth_images = [], []
    jobs = [("calibration", "stepped-field", k) for k in range(len(positions))]
    if evaluation:
        jobs += [("evaluation", "glass-field", k) for k in range(len(positions))]
    for role, tname, k in jobs:
        cmd, true = positions[k]
        cam = perspective_camera(o.p, stage_xy_mm=true, focus_z_mm=o.focus_z,
                                 image_size=o.image_size, **o.cam_kw)
        target, xyz, kw = scenes[role]
        seed = img_seeds[k] if role == "calibration" else img_seeds[len(positions) + k]
        name = f"{'cal' if role == 'calibration' else 'eval'}_{k:02d}.png"
        img, tr = render_target(cam, target, xyz=xyz, seed=np.random.default_rng(seed), noise=o.noise,
                                artefacts=artefacts, blur=o.blur, shading=o.shading, focus_z_mm=o.focus_z,
                                optics=o.p, psf=o.psf, supersample=o.supersample, **kw)
        write_image(out / name, img)
        rec = {"path": name, "role": role, "stage_xy_mm": [float(cmd[0]), float(cmd[1])]}
        if role == "evaluation":
            rec["target"] = "glass-field"
        images.append(rec)
        truth_images.append({"path": name, "role": role, "target": tname,
                             "stage_xy_mm": rec["stage_xy_mm"],
                             "stage_xy_true_mm": [float(true[0]), float(true[1])],
                             "camera": cam.to_dict(), "markers": _marker_list(tr),
                             "artefacts": tr["artefacts"], "focus_z_mm": tr["focus_z_mm"]})
    return images, truth_images


def _chessboard_images(out, o: _PerspectiveSetup, s_chess, artefacts, overrides, images, truth_images):
    """Render and write the chessboard views of the Zhang baseline (appended
    to ``images`` and ``truth_images``): ``(board, truth of the board, camera)``."""
    p, focus_z, fov = o.p, o.focus_z, o.fov
    board = chessboard_for(p, o.image_size)
    board_name = f"chessboard:{board.cols}x{board.rows}:{board.square_mm:g}"
    rng_ch = np.random.default_rng(s_chess)
    tilt_max = min(math.atan(p.dof_um / 1000.0 / fov), math.radians(20.0))
    cam0 = perspective_camera(p, stage_xy_mm=(0.0, 0.0), focus_z_mm=focus_z,
                              image_size=o.image_size, **o.cam_kw)
    n = max(o.zhang_views, 0)
    ch_seeds = s_chess.spawn(n)
    rng_board = np.random.default_rng(s_chess.spawn(1)[0])
    lsd = float(overrides.get("chess_line_sd_um", BENCH["chess_line_sd_um"])) / 1000.0
    bow = float(overrides.get("chess_bow_um", BENCH["chess_bow_um"])) / 1000.0
    line_dev = (lsd * rng_board.standard_normal(board.cols + 2),
                lsd * rng_board.standard_normal(board.rows + 2))
    half = np.array([(board.cols - 1) / 2 * board.square_mm, -(board.rows - 1) / 2 * board.square_mm, 0.0])
    for k in range(n):
        mag = tilt_max * rng_ch.uniform(0.5, 1.0)
        phi = 2 * math.pi * (k / max(o.zhang_views, 1)) + rng_ch.uniform(-0.3, 0.3)
        rot_z = math.radians(rng_ch.uniform(-10, 10))
        Rb = rodrigues(np.array([mag * math.cos(phi), mag * math.sin(phi), 0.0])) @ \
            rodrigues(np.array([0.0, 0.0, rot_z]))
        shift = np.array([rng_ch.uniform(-0.03, 0.03) * fov, rng_ch.uniform(-0.03, 0.03) * fov, 0.0])
        tb = np.array([0.0, 0.0, focus_z]) + shift - Rb @ half
        img, tr = render_target(cam0, board, R_world_target=Rb, t_world_target=tb,
                                seed=np.random.default_rng(ch_seeds[k]), noise=o.noise,
                                artefacts=artefacts, blur=o.blur, shading=o.shading,
                                focus_z_mm=focus_z, optics=p, supersample=min(o.supersample, 4),
                                line_dev_mm=line_dev, bow_mm=bow)
        name = f"zhang_{k:02d}.png"
        write_image(out / name, img)
        images.append({"path": name, "role": "zhang", "target": board_name})
        truth_images.append({"path": name, "role": "zhang", "target": board_name,
                             "camera": cam0.to_dict(), "markers": _marker_list(tr),
                             "board_pose": {"R_world_board": Rb.tolist(),
                                            "t_world_board": tb.tolist()},
                             "tilt_deg": math.degrees(mag),
                             "corners_world_mm": tr["corners_world_mm"],
                             "artefacts": tr["artefacts"], "focus_z_mm": tr["focus_z_mm"]})
    truth = {"name": board_name, "cols": board.cols, "rows": board.rows,
             "square_mm": board.square_mm, "bow_um": bow * 1000.0,
             "line_dev_um": [(line_dev[0] * 1000).tolist(), (line_dev[1] * 1000).tolist()],
             "corners_true_board_mm": _board_corners(board, line_dev, bow).tolist(),
             "max_tilt_deg": math.degrees(tilt_max)}
    return board, truth, cam0


def truth_calibration(dataset_dir):
    """The simulator's true cameras of a perspective dataset's calibration
    images as a ``microcal.camera.rig.CalibrationResult`` (lens k1-k2-t1-t2,
    the true poses at the true stage positions, recorded stage moves
    attached): the reference that benches and tests perturb or compare with.
    """
    tr = read_json(Path(dataset_dir) / "truth.json")
    cal = [im for im in tr["images"] if im["role"] == "calibration"]
    if not cal:
        raise InputError(f"{dataset_dir}/truth.json: no calibration images")
    cam0 = cal[0]["camera"]
    return CalibrationResult.from_dict({
        "model": "pinhole", "method": "truth", "lens": "k1-k2-t1-t2",
        "image_size": cam0["image_size"], "K": cam0["K"], "distortion": cam0["distortion"],
        "poses": [{"path": im["path"], "R": im["camera"]["R"], "C": im["camera"]["C"],
                   "stage_xy_mm": im["stage_xy_mm"]} for im in cal]})


# ---------------------------------------------------------------------------
# scenes of any target: a fixed camera, the target moved along its normal
# ---------------------------------------------------------------------------

#: Scene presets (our choice, each a common real setup; sources in the docs):
#: a two-level staggered plate seen frontally by a 1024 x 1024 16-bit camera
#: with a telephoto lens (f = 6400 px, 0.5 m away; the plate moved along its
#: normal through 7 planes 1 mm apart), the same plate seen by an oblique
#: camera (35 deg), and H's stepped field seen obliquely (30 deg, 0.42 m).
#: "plate-steep": the two-level plate at 45 deg (the steep end of 30-45 deg).
#: "pitches-*": a two-level plate with a different pitch per level (15 mm
#: front, 7.5 mm back, 3.5 mm square, 4 x 4.5 mm triangle) by the same cameras.
PITCHES_PLATE = {"target": "two-level-plate",
                 "params": {"back_pitch_mm": 7.5, "square_mm": 3.5, "triangle": [4.0, 4.5]}}
SCENES = {
    "plate-frontal": {"target": "two-level-plate", "tilt_deg": 0.0, "distance_mm": 500.0, "f_px": 6400.0},
    "plate-oblique": {"target": "two-level-plate", "tilt_deg": 35.0, "distance_mm": 500.0, "f_px": 6400.0},
    "stepped-oblique": {"target": "stepped-field", "tilt_deg": 30.0, "distance_mm": 420.0, "f_px": 6400.0},
    "plate-steep": {"target": "two-level-plate", "tilt_deg": 45.0, "distance_mm": 500.0, "f_px": 6400.0},
    "pitches-frontal": {"target": PITCHES_PLATE, "tilt_deg": 0.0, "distance_mm": 500.0, "f_px": 6400.0},
    "pitches-oblique": {"target": PITCHES_PLATE, "tilt_deg": 35.0, "distance_mm": 500.0, "f_px": 6400.0},
}

#: the scene camera's sensor and lens (our choice: 5.5 um pixels, f/11, a
#: telephoto with a little barrel distortion, 16-bit output with a dark,
#: low-contrast ground as real 12-16 bit cameras under weak light give)
SCENE_CAMERA = {"image_size": (1024, 1024), "pixel_pitch_um": 5.5, "f_number": 11.0,
                "k": (-0.08, 0.0), "t": (0.0, 0.0), "principal_offset_px": (6.0, -4.0), "roll_deg": 1.5,
                "ground_dn": 5.0, "mark_dn": 40.0, "full_well_e": 20000.0, "read_noise_dn16": 24.0}


def scene_camera(tilt_deg: float = 0.0, distance_mm: float = 500.0, f_px: float = 6400.0, *, image_size=None):
    """The scene camera looking at the world origin from ``distance_mm``,
    tilted by ``tilt_deg`` about world X (its centre at
    ``(0, -D sin t, D cos t)``), rolled by ``SCENE_CAMERA["roll_deg"]``."""
    from microcal.camera.distortion import Distortion
    from microcal.camera.pinhole import PinholeCamera
    from microcal.geometry import rodrigues

    w, h = SCENE_CAMERA["image_size"] if image_size is None else image_size
    t = math.radians(tilt_deg)
    C = np.array([0.0, -distance_mm * math.sin(t), distance_mm * math.cos(t)])
    z = -C / np.linalg.norm(C)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = rodrigues(np.array([0.0, 0.0, math.radians(SCENE_CAMERA["roll_deg"])])) @ np.array([x, y, z])
    off = SCENE_CAMERA["principal_offset_px"]
    return PinholeCamera(fx=f_px, fy=f_px, cx=(w - 1) / 2 + off[0], cy=(h - 1) / 2 + off[1], s=0.0,
                         distortion=Distortion(k=SCENE_CAMERA["k"], t=SCENE_CAMERA["t"], convention="opencv"),
                         R=R, C=C, image_size=(w, h))


def _noise16(img_dn8: np.ndarray, rng: np.random.Generator, noise: bool = True) -> np.ndarray:
    """16-bit sensor: DN of the 0..255 render scale to 0..65535, shot noise from
    ``SCENE_CAMERA["full_well_e"]`` at saturation, read noise, rounding."""
    x = np.asarray(img_dn8, dtype=np.float64) * 257.0
    if noise:
        gain = SCENE_CAMERA["full_well_e"] / 65535.0
        sd = np.sqrt(np.maximum(x, 0.0) / gain + SCENE_CAMERA["read_noise_dn16"] ** 2)
        x = x + sd * rng.standard_normal(x.shape)
    return np.clip(np.rint(x), 0, 65535).astype(np.uint16)


def render_scene_image(camera, target, *, plane_mm: float = 0.0, seed=0, noise: bool = True,
                       artefacts: bool = False, xyz=None, supersample: int = 4):
    """One 16-bit image of ``target`` (any dot target) moved by ``plane_mm``
    along its normal, through ``camera``; returns (image uint16, truth)."""
    from microcal.simulate.optics import get_preset

    target_obj = target
    optics = get_preset("10mm-5.9").with_options(pixel_pitch_um=SCENE_CAMERA["pixel_pitch_um"],
                                                 f_number=SCENE_CAMERA["f_number"])
    rng = _rng(seed)
    z_mid = float(np.median(target_obj.xyz[:, 2]))
    img, tr = render_target(camera, target_obj, xyz=xyz, t_world_target=np.array([0.0, 0.0, plane_mm]),
                            seed=rng, noise=noise, artefacts=artefacts, optics=optics,
                            focus_z_mm=z_mid, supersample=supersample, return_float=True,
                            ground_dn=SCENE_CAMERA["ground_dn"], mark_dn=SCENE_CAMERA["mark_dn"])
    lay = getattr(target_obj, "layout", {}) or {}
    holes = lay.get("holes_xyz_mm") or []
    if holes:
        xyz_h = np.asarray(holes, float).reshape(-1, 3) + np.array([0.0, 0.0, plane_mm])
        dia = lay.get("holes_diameter_mm") or [float(lay.get("hole_diameter_mm", 5.0))] * len(xyz_h)
        for c, dm in zip(xyz_h, dia):  # each hole with its own diameter (explicit lists give one per hole)
            _draw_holes(img, camera, c[None], float(dm))
        tr["holes_uv"] = camera.project(xyz_h).tolist()
    return _noise16(img, rng, noise), tr


def _draw_holes(img, camera, xyz, diameter_mm, ss: int = 8):
    """Draw drilled holes into a float image in place: a dark ring (the bore's
    wall, 30 % of the ground) around a bright bore (the light behind the
    plate, 90 % of a mark) of 60 % of the hole's diameter; the outlines are
    projected through the camera and area-sampled ``ss`` x ``ss``."""
    import cv2

    g, mk = SCENE_CAMERA["ground_dn"], SCENE_CAMERA["mark_dn"]
    t = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    h, w = img.shape
    for c in xyz:
        for frac, val in ((1.0, 0.3 * g), (0.6, 0.9 * mk)):
            r = 0.5 * diameter_mm * frac
            pts = c + np.stack([r * np.cos(t), r * np.sin(t), np.zeros_like(t)], axis=1)
            uv = camera.project(pts, on_fail="nan")
            if not np.isfinite(uv).all():
                continue
            u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 2
            u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 3
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
            if u1 <= u0 or v1 <= v0:
                continue
            canvas = np.zeros(((v1 - v0) * ss, (u1 - u0) * ss), np.uint8)
            poly = np.round((uv - [u0, v0] + 0.5) * ss - 0.5).astype(np.int32)
            cv2.fillPoly(canvas, [poly], 255)
            cov = canvas.reshape(v1 - v0, ss, u1 - u0, ss).mean(axis=(1, 3)) / 255.0
            img[v0:v1, u0:u1] = img[v0:v1, u0:u1] * (1 - cov) + val * cov


def simulate_scene(out_dir, scene: str = "plate-frontal", *, target=None, seed: int = 0, n_planes: int = 7,
                   plane_step_mm: float = 1.0, noise: bool = True, artefacts: bool = True,
                   field_sd_um: float = 2.0, supersample: int = 4, n_evaluation: int = 0,
                   evaluation_stage_mm: float = 20.0) -> Path:
    """Write a dataset of one scene preset (:data:`SCENES`): ``n_planes``
    16-bit images of the target moved along its normal ``plane_step_mm``
    apart (centred on the start pose), with dataset.json and truth.json.

    Parameters
    ----------
    out_dir : path
    scene : str
        A key of :data:`SCENES`.
    target : DotTarget, name or target file, optional
        Replaces the scene's target (any dot target a target file describes).
    seed : int
    n_planes, plane_step_mm : int, float
    noise, artefacts : bool
    field_sd_um : float
        Manufacturing deviations of the plate (N(0, sd) per axis).
    supersample : int
    n_evaluation : int
        Evaluation images (role ``evaluation``) of a second plate of the
        same design (its own deviations, ``evaluation.json`` its true
        coordinates): the camera moved parallel to the plate by
        ``evaluation_stage_mm`` (0, +Y, -X, +X, -Y in turn, at most 5) from its
        pose at the first plane, every image with its ``stage_xy_mm`` (the
        calibration images then carry theirs, all (0, 0)), so that
        ``microcal evaluate`` can triangulate the plate (H Sec. 2.6).

    Returns
    -------
    Path of the written ``dataset.json``.
    """
    import dataclasses

    from microcal.io import write_dataset, write_image, write_json
    from microcal.targets import DotTarget, load_target

    if scene not in SCENES:
        raise InputError(f"scene: unknown scene {scene!r}; known: {sorted(SCENES)}")
    sc = SCENES[scene]
    spec = sc["target"] if target is None else target
    tg = load_target(spec)
    if not isinstance(tg, DotTarget):
        raise InputError(f"scene {scene!r}: target {getattr(tg, 'name', spec)!r} is not a dot target")
    if not (1 <= int(n_planes) <= 50):
        raise InputError(f"n_planes: expected 1..50, got {n_planes}")
    cam = scene_camera(sc["tilt_deg"], sc["distance_mm"], sc["f_px"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ss = np.random.SeedSequence(int(seed))
    s_field, s_img = ss.spawn(2)
    xyz_true = field_with_deviations(tg, field_sd_um, np.random.default_rng(s_field))
    seeds = s_img.spawn(int(n_planes))
    target_file = out / "target.json"
    write_json(target_file, tg.to_dict())
    images, truth_images = [], []
    for k in range(int(n_planes)):
        dz = (k - (int(n_planes) - 1) / 2.0) * float(plane_step_mm)
        img, tr = render_scene_image(cam, tg, plane_mm=dz, seed=np.random.default_rng(seeds[k]), noise=noise,
                                     artefacts=artefacts, xyz=xyz_true, supersample=supersample)
        name = f"plane_{k:02d}.tif"
        write_image(out / name, img)
        images.append({"path": name, "role": "calibration"})
        # the camera in the target's frame: world = target + (0, 0, dz)
        cam_t = dataclasses.replace(cam, C=np.asarray(cam.C) - np.array([0.0, 0.0, dz]))
        truth_images.append({"path": name, "role": "calibration", "plane_mm": dz, "camera": cam_t.to_dict(),
                             "markers": [dict(mk, area_px=float(m0["area_px"])) for mk, m0 in
                                         zip(_marker_list(tr), tr["markers"])],
                             "artefacts": tr["artefacts"]})
    manifest = {"kind": "perspective", "target": target_file.name,
                "camera": {"pixel_pitch_um": SCENE_CAMERA["pixel_pitch_um"], "image_size": list(cam.image_size)},
                "simulated": True, "scene": scene, "images": images}
    truth = {"seed": int(seed), "scene": scene, "scene_params": sc, "scene_camera": dict(SCENE_CAMERA),
             "camera": cam.to_dict(), "field_true": {"ids": tg.ids.tolist(), "xyz": xyz_true.tolist(),
                                                     "kind": [str(k) for k in tg.kind]},
             "images": truth_images}
    if n_evaluation:
        _scene_evaluation(out, cam, tg, manifest, truth, int(n_evaluation), float(evaluation_stage_mm),
                          -(int(n_planes) - 1) / 2.0 * float(plane_step_mm), field_sd_um, ss.spawn(1)[0],
                          noise=noise, artefacts=artefacts, supersample=supersample)
    write_json(out / "truth.json", truth)
    return write_dataset(out, manifest)


def _scene_evaluation(out, cam, tg, manifest, truth, n, stage_mm, dz0, field_sd_um, seq, **render):
    """Evaluation images of a second plate of ``tg``'s design for
    :func:`simulate_scene` (added to ``manifest`` and ``truth`` in place)."""
    import dataclasses

    from microcal.io import write_image, write_json

    if not (1 <= n <= 5):
        raise InputError(f"n_evaluation: expected 0..5, got {n}")
    s_field, s_img = seq.spawn(2)
    xyz_eval = field_with_deviations(tg, field_sd_um, np.random.default_rng(s_field))
    write_json(out / "evaluation.json", tg.to_dict())
    for im in manifest["images"]:
        im["stage_xy_mm"] = [0.0, 0.0]
    for im in truth["images"]:
        im["stage_xy_mm"] = [0.0, 0.0]
    stages = [(0.0, 0.0), (0.0, stage_mm), (-stage_mm, 0.0), (stage_mm, 0.0), (0.0, -stage_mm)][:n]
    for k, (st, sd) in enumerate(zip(stages, s_img.spawn(n))):
        # the camera at its first-plane pose, moved parallel to the plate by the stage
        cam_e = dataclasses.replace(cam, C=np.asarray(cam.C) + np.array([st[0], st[1], -dz0]))
        img, tr = render_scene_image(cam_e, tg, plane_mm=0.0, seed=np.random.default_rng(sd), xyz=xyz_eval, **render)
        name = f"eval_{k:02d}.tif"
        write_image(out / name, img)
        manifest["images"].append({"path": name, "role": "evaluation", "target": "evaluation.json",
                                   "stage_xy_mm": list(st)})
        truth["images"].append({"path": name, "role": "evaluation", "stage_xy_mm": list(st),
                                "camera": cam_e.to_dict(),
                                "markers": [dict(mk, area_px=float(m0["area_px"])) for mk, m0 in
                                            zip(_marker_list(tr), tr["markers"])],
                                "artefacts": tr["artefacts"]})
    manifest["evaluation_field_sd_um"] = float(field_sd_um)
    truth["evaluation_field_true"] = {"ids": tg.ids.tolist(), "xyz": xyz_eval.tolist()}
