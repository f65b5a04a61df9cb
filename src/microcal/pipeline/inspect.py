"""The inspection job: a board dataset + a calibrated camera + the print
program -> fused height map -> per-deposit measurement and flags, and the
files of ``microcal inspect`` (deposits.csv/.json, height map TIFF and PNG,
PLY point cloud, HTML page)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from microcal.errors import DegenerateGeometryError, InputError
from microcal.pipeline.blur import BlurCurve, blur_at_depth, check_blur_table

__all__ = ["board_cameras", "check_output_folder", "fit_caps", "inspect_dataset", "write_outputs", "OUTPUT_FILES"]

#: The files ``write_outputs`` writes into the output folder.
OUTPUT_FILES = ("deposits.csv", "deposits.json", "height_um.tiff", "height.png", "points.ply",
                "report.html")


def board_cameras(camera, records, where: str) -> list:
    """One PinholeCamera per board image: the calibrated intrinsics and
    orientation (pose 0), the centre moved by the stage from where the
    calibration placed it: ``C = C_0 + (s - s_0, 0)`` when the calibration
    recorded its stage position ``s_0``, else ``(s_x, s_y, C_0z)``.  A
    calibration has a pose (the camera.json schema refuses none)."""
    cam0 = camera.camera(0) if hasattr(camera, "camera") else camera
    st = getattr(camera, "stage_xy_mm", None)
    s0 = np.asarray(st[0], float) if st and st[0] is not None else None
    out = []
    for r in records:
        if r.stage_xy_mm is None:
            raise InputError(f"{where}: image {r.name!r} has no stage_xy_mm; the inspection needs "
                             "the stage position of every board image")
        s = np.asarray(r.stage_xy_mm, float)
        C = np.r_[cam0.C[:2] + (s - s0), cam0.C[2]] if s0 is not None else np.r_[s, cam0.C[2]]
        out.append(cam0.with_pose(cam0.R, C))
    return out


#: The held-plane pass resamples the views at the median of the first
#: pass's fitted planes when that lies this far (mm) or more from the plane
#: they were resampled at: a resampling plane 0.2-5.6 um off moved the
#: median by 0.01-0.14 um (2.5 % of the offset) on the bench's boards, so
#: within 1 um the fitted planes move by < 0.03 um (< 0.05 % of a 5 nl
#: deposit's volume) for one resampling less.
REFIT_PLANE_MM = 1e-3

#: Half width of the held-plane fit's window, ``(p, q)``: ``p a + q`` mm
#: around the first pass's cap of base radius ``a`` (:func:`fit_caps`).
HELD_WINDOW = (1.15, 0.08)


#: The first pass's stopping tolerance (relative cost decrease): its fits
#: give the pooled planes and the held-plane pass's start, and each is
#: fitted again.  Against the held pass's 1e-6 it takes 5.1 evaluations a
#: fit instead of 6.7 on the speed section's board (2.6 of 11.6 ms a fit);
#: on the bench's 12 boards the RMS volume errors moved by -0.01 / +0.00
#: percentage point (5 / 50 nl), the flags not at all; on the true camera's
#: 2 x 2 test board (40 good deposits) 0.72 -> 0.74 % RMS, mean -0.32 ->
#: -0.34 %, height 0.54 -> 0.55 um.
FIRST_PASS_FTOL = 1e-5


def fit_caps(results, images, cameras, program, z_board_mm: float, thresholds=None, *,
             cell_mm: float = 0.01, grid=None, plane_rounds: int = 1, progress=None,
             warm_start: bool = True, blur_mm: float = 0.0, held_window=HELD_WINDOW, only=None,
             ortho=None, glare_highpass_mm: float | None = 0.0, board_slopes=(0.0, 0.0), info=None) -> int:
    """Measure the deposits again by least-squares image matching of a cap
    on a local board plane (:func:`microcal.measure.deposit_fit.fit_deposit`),
    started from the dense map's figures, and replace them in ``results``
    (in place) where the fit converged inside its window.  Two passes: each
    deposit with its own board plane, then again, without the band around
    the first pass's base circle, with the board plane held at the one
    pooled over its neighbours
    (:func:`microcal.measure.deposit_fit.pooled_planes`).  Missing, unseen
    and bridged deposits keep the dense figures.  Returns the number fitted.
    With the height map's ``grid`` the views are resampled onto it at the
    dense map's board plane and every window is cut from them; before the
    held-plane pass they are resampled again at the median of the first
    pass's fitted planes (the dense map's plane was 0.2-5.6 um below it on
    the bench's boards).  ``plane_rounds`` > 1 repeats the first pass at
    that median too (a secant step towards the fixed point, while it moves
    by > 0.2 um): an earlier version of the fit was pulled ~60 % of the
    way towards the resampling plane, which made that necessary; now a
    resampling plane 0.2-5.6 um off moves the median by -0.01 to -0.14 um
    (9 bench boards), and the second round changed the RMS volume errors by
    <= 0.01 percentage point for a third of the fits' time.  The held-plane
    pass's window (half width ``held_window = (p, q)``: ``p a + q`` mm)
    is smaller than the first pass's (``1.35 a + 0.12``): with the plane
    held, the board cells far from the base only inform the views' gain
    and offset (the bench's figures moved by <= 0.02 percentage point and
    0.01 um for ~40 % less of that pass's time).  With ``warm_start``
    every fit after a deposit's first starts from its previous solution,
    photometric parameters included (``fit_cap(..., warm=)``): fewer
    evaluations than the dense map's start.  The first pass leaves out the
    covariance; a deposit whose held-plane fit fails is fitted once more
    from its first-pass solution with it.  ``only``: the indices of the
    deposits to fit (default all; a tile fits its own, the others around
    it are its neighbours).  ``ortho``: the views already resampled onto
    ``grid`` at ``z_board_mm`` with ``cameras``
    (:func:`microcal.measure.deposit_fit.map_orthos`), else they are.
    ``board_slopes``: the height map's board plane's (dz/dx, dz/dy), held
    for a deposit with fewer than four fitted neighbours within 4 mm to
    pool a plane over.  ``glare_highpass_mm`` > 0: deposits of
    :data:`~microcal.measure.deposit_fit.SHADING_MIN_DIAMETER_MM` or more
    are fitted on views high-passed at that sigma (shiny paste); 0: never;
    None: at :data:`GLARE_HIGHPASS_MM` when the first pass's fits find the
    paste shiny (:func:`_glare_verdict`), the verdict in ``info["glare"]``
    (a dict the caller gives).
    """
    from concurrent.futures import ThreadPoolExecutor

    from scipy.spatial import cKDTree

    from microcal.inspect import apply_cap_fit
    from microcal.measure.deposit_fit import (SHADING_MIN_DIAMETER_MM, fit_deposit, held_plane_uncertainty,
                                              map_orthos, pooled_planes)
    from microcal.measure.stereo import worker_threads

    centres = program.stage_xy_mm
    tree = cKDTree(centres)
    # with glare_highpass_mm, the larger deposits are fitted on views
    # high-passed against shiny paste's glow (deposit_fit._flatten)
    large = 1e-3 * np.asarray(program.diameter_um, float) >= SHADING_MIN_DIAMETER_MM
    auto = glare_highpass_mm is None
    hp = np.where(large, 0.0 if auto else float(glare_highpass_mm), 0.0)

    todo = [n for n, r in enumerate(results)
            if not (set(r.flags) & {"not-seen", "missing", "bridged"}) and r.area_mm2 > 0 and r.height_max_um > 0
            and (only is None or n in only)]
    # first pass: each deposit with its own board plane (deposits in
    # parallel threads: a fit's evaluations, most of its time, run without
    # the GIL, measure.cap_kernel; its window's set-up and covariance hold it)
    def first_fit(n, prev=None, uncertainty=False, slopes=None):
        r = results[n]
        c = program.to_stage([r.centroid_x_mm, r.centroid_y_mm])
        a0 = float(np.sqrt(r.area_mm2 / np.pi))
        h0 = min(1e-3 * r.height_max_um, 0.9 * a0)
        if prev is not None:
            a0, h0 = prev.a_mm, prev.h_mm
        near = [j for j in tree.query_ball_point(centres[n], 3.0 * a0 + 1.0) if j != n]
        # a later round starts from the previous round's whole solution (the
        # same window, the views resampled a little higher or lower)
        f = fit_deposit(images, cameras, c, a0, h0, z_ref, cell_mm=cell_mm, others_mm=centres[near],
                        rounds=0, ortho=ortho, highpass_mm=float(hp[n]), uncertainty=uncertainty, blur_mm=blur_mm,
                        slopes=slopes,
                        ftol=FIRST_PASS_FTOL if not uncertainty else 1e-6,
                        **({"warm": prev} if warm_start and prev is not None else {}))
        return n, f, c, near

    # the first pass at the dense map's board plane (and again at the median
    # of its fitted planes while that moves by > 0.2 um, up to plane_rounds)
    z_ref = float(z_board_mm)
    last = (z_ref, z_ref)
    first: dict = {}
    given = ortho if ortho is not None and grid is not None and ortho.z_ref == z_ref else None
    for rnd in range(max(1, int(plane_rounds))):
        if rnd == 0 and given is not None:
            ortho = given
        else:
            ortho = map_orthos(images, cameras, grid, z_ref) if grid is not None else None
        prev = first
        first = {}
        items = todo if rnd == 0 else list(prev)
        with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
            jobs = pool.map(lambda n: first_fit(n, prev[n][0] if n in prev else None), items)
            for k, (n, f, c, near) in enumerate(jobs):
                if f.success:
                    first[n] = (f, c, near)
                if progress is not None and rnd == 0:
                    progress(0.5 * (k + 1) * len(results) / max(len(todo), 1))
        zs = [f.plane[0] + f.plane[1] * (f.x_mm - c[0]) + f.plane[2] * (f.y_mm - c[1]) for f, c, _ in first.values()]
        if len(zs) < 4 or grid is None:
            break
        z_new = float(np.median(zs))
        if abs(z_new - z_ref) < 2e-4:
            break
        # the fitted plane moves a fraction alpha of the resampling plane's
        # move: aim at the fixed point (secant on the last two rounds)
        alpha = 0.0
        if rnd > 0 and abs(z_ref - last[0]) > 1e-6:
            alpha = float(np.clip((z_new - last[1]) / (z_ref - last[0]), 0.0, 0.8))
        last = (z_ref, z_new)
        z_ref = (z_new - alpha * z_ref) / (1.0 - alpha)
    if auto and ortho is not None:
        # shiny paste told from matte by the first pass's fits, on the views
        # they were fitted on; shiny: the large deposits fitted again on
        # high-passed views (first_fit and second_fit read hp when called)
        verdict = _glare_verdict(first, large, ortho, cameras, blur_mm)
        if info is not None:
            info["glare"] = verdict
        if verdict["shiny"]:
            hp[large] = GLARE_HIGHPASS_MM
            _refit(first, [n for n in first if large[n]], first_fit)
    if grid is not None and abs(z_ref - ortho.z_ref) >= REFIT_PLANE_MM:
        # the held-plane pass at the plane the first pass found (ortho.z_ref:
        # the plane the views are resampled at now)
        ortho = map_orthos(images, cameras, grid, z_ref)
    # second pass: the board plane pooled over the neighbours' fits, held
    xy = np.full((len(results), 2), np.nan)
    zb = np.full(len(results), np.nan)
    for n, (f, c, _) in first.items():
        xy[n] = (f.x_mm, f.y_mm)
        zb[n] = f.plane[0] + f.plane[1] * (f.x_mm - c[0]) + f.plane[2] * (f.y_mm - c[1])
    pooled, u_pooled = pooled_planes(np.where(np.isfinite(xy), xy, centres), zb, with_uncertainty=True)

    def second_fit(item):
        # -> the fit, its volume and height uncertainty with the plane's
        n, (f, c, near) = item
        pl = pooled[n]
        if np.all(np.isfinite(pl)):
            cc = np.array([f.x_mm, f.y_mm])
            f2 = fit_deposit(images, cameras, cc, f.a_mm, f.h_mm, float(pl[0]), cell_mm=cell_mm,
                             others_mm=centres[near], plane=pl, rounds=0, band_at_start=True,
                             ortho=ortho, highpass_mm=float(hp[n]),
                             blur_mm=blur_mm, window_mm=held_window[0] * f.a_mm + held_window[1],
                             **({"warm": f} if warm_start else {}))
            if f2.success:
                return (n, f2, *held_plane_uncertainty(f2, u_pooled[n]))
        # too few neighbours to pool over (a sparse board): the plane's offset
        # fitted with the deposit, its slopes held at the height map's
        # board's; else the first pass's fit stands, again from its own
        # solution, now with the covariance (the first pass leaves it out,
        # most fits being replaced by a later round's or the held plane's)
        f1 = first_fit(n, f, uncertainty=True, slopes=None if np.all(np.isfinite(pl)) else board_slopes)[1]
        if f1.success:
            f = f1
        return n, f, f.u_volume_nl, f.u_h_mm

    done = 0
    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        for k, (n, f, u_v, u_h) in enumerate(pool.map(second_fit, list(first.items()))):
            apply_cap_fit(results[n], (f.x_mm, f.y_mm), f.a_mm, f.h_mm, f.volume_nl, program,
                          thresholds, u_volume_nl=u_v, u_height_um=1000.0 * u_h, u_centre_um=1000.0 * f.u_xy_mm)
            done += 1
            if progress is not None:
                progress(0.5 * len(results) * (1 + (k + 1) / max(len(first), 1)))
    return done


#: The high-pass sigma (mm) the large deposits of a board found shiny are
#: fitted at (``inspect_dataset(glare_highpass_mm=None)``, the default):
#: on the bench's boards with a 20 / 40 DN specular lobe it took the 50 nl
#: error from 1.47 / 3.40 % to 0.52 / 0.70 % RMS.
GLARE_HIGHPASS_MM = 0.12

#: The most large deposits the glare verdict is scored on (evenly over the
#: program): a median of 15 stands where the bench's matte and shiny
#: boards' medians lie 6.6 x apart, at ~10 ms a deposit.
GLARE_SCORED = 15


def _refit(first: dict, items, first_fit) -> None:
    """The first pass's fits of the deposits ``items`` made again from their
    own (``first_fit(n, prev)``, in threads): replaced in ``first``, or
    dropped where the new fit fails."""
    from concurrent.futures import ThreadPoolExecutor

    from microcal.measure.stereo import worker_threads

    with ThreadPoolExecutor(max_workers=worker_threads()) as pool:
        for n, f, c, near in pool.map(lambda n: first_fit(n, first[n][0]), items):
            if f.success:
                first[n] = (f, c, near)
            else:
                del first[n]


def _glare_verdict(first: dict, large, ortho, cameras, blur_mm: float) -> dict:
    """Whether a board's paste is shiny, from up to :data:`GLARE_SCORED`
    of its large deposits' first-pass fits (:func:`microcal.measure.glare.glare_score`,
    :func:`~microcal.measure.glare.board_glare`): ``{"shiny", "score",
    "deposits", "threshold"}`` (``score`` the median, NaN when fewer than
    three could be scored: no verdict, not shiny)."""
    from microcal.measure.glare import GLARE_THRESHOLD, board_glare, glare_score

    big = [n for n in sorted(first) if large[n]]
    pick = [big[int(k)] for k in np.unique(np.linspace(0, len(big) - 1, min(len(big), GLARE_SCORED)).round())] \
        if big else []
    shiny, med, n = board_glare([glare_score(first[k][0], ortho, cameras, blur_mm=blur_mm) for k in pick])
    return {"shiny": bool(shiny), "score": med, "deposits": int(n), "threshold": GLARE_THRESHOLD}


def _board_program(ds, where: str, program, board_origin_mm, fiducials):
    """The print program (and the argument it came from) with its placement
    as given and the board's fiducials: the arguments, else what the
    dataset's ``board`` object names (its keys' kinds checked where the
    manifest was read: ``microcal.schemas.BoardBlock``)."""
    from microcal.targets.board import Fiducials, PrintProgram, read_fiducials, read_program

    board = ds.manifest.get("board") or {}
    org = board_origin_mm if board_origin_mm is not None else board.get("origin_stage_xy_mm", (0.0, 0.0))
    if program is None:
        if board.get("program") is None:
            raise InputError(f"{where}: no --program given and the manifest names none (board.program)")
        program = ds.root / str(board["program"])
    prog = program if isinstance(program, PrintProgram) else read_program(program, board_origin_mm=org)
    if fiducials is False:
        return prog.with_fiducials(None), program
    if fiducials is None and prog.fiducials is None and board.get("fiducials"):
        fiducials = ds.root / str(board["fiducials"])
    if fiducials is not None:
        prog = prog.with_fiducials(fiducials if isinstance(fiducials, Fiducials) else read_fiducials(fiducials))
    return prog, program


#: A fiducial farther than this from where the others place the board is a
#: wrong list or a wrong mark (mm).
PLACEMENT_TOLERANCE_MM = 0.05


def _fit_on_fiducials(prog, board_xy, stage_xy, scale):
    """The placement fitted on the fiducials (:func:`fit_placement`) and
    whether the board's scale was (``scale`` None: with three or more
    fiducials; True: with two or more; False: never); one fiducial: the
    origin alone, the program's rotation held."""
    from microcal.targets.board import Placement, fit_placement

    fitted = len(board_xy) >= (3 if scale is None else 2) and scale is not False
    if len(board_xy) >= 2:
        return fit_placement(board_xy, stage_xy, scale=fitted), fitted
    rot = prog.rotation_deg
    return Placement(stage_xy[0] - prog.placed((0.0, 0.0), rot).to_stage(board_xy[0]), rot, np.zeros((1, 2))), False


def _place_on_fiducials(imgs, cams, prog, recs, cell_mm: float, search_mm: float, tick, scale=None):
    """``prog`` placed where its fiducials are found, and the placement
    (``None`` without fiducials): the board plane from the coarse StereoSGBM
    search around the program's area (:func:`microcal.measure.stereo.coarse_plane`),
    the fiducials looked for at that plane and triangulated
    (:func:`microcal.detect.fiducials.locate_fiducials`), the origin,
    rotation and scale fitted to them (``scale``: :func:`_fit_on_fiducials`;
    one fiducial: the origin alone, the rotation as given, and a warning)."""
    from microcal.detect.fiducials import locate_fiducials
    from microcal.measure.stereo import coarse_plane

    fid = prog.fiducials
    if fid is None:
        return prog, None
    if not (np.isfinite(search_mm) and search_mm > 0):
        raise InputError(f"fiducial_search_mm: expected a search radius in mm > 0, got {search_mm!r}")
    x0, y0, x1, y1 = _area_bbox(prog)
    m = search_mm + 0.5
    try:
        z = coarse_plane(imgs, cams, cell_mm=cell_mm, bbox_mm=(x0 - m, y0 - m, x1 + m, y1 + m),
                         not_board_mm=np.c_[prog.stage_xy_mm, 0.6e-3 * prog.diameter_um + search_mm])
    except DegenerateGeometryError as exc:
        raise InputError(f"{recs[0].path.parent}: {exc}") from None
    fixes = locate_fiducials(imgs, cams, fid, prog.to_stage, z, search_mm=search_mm,
                             names=[r.path.name for r in recs])
    board_xy = np.array([f.board_xy_mm for f in fixes])
    stage_xy = np.array([f.stage_xy_mm for f in fixes])
    warnings = []
    pl, fitted = _fit_on_fiducials(prog, board_xy, stage_xy, scale)
    origin, rot, resid = pl.origin_mm, pl.rotation_deg, pl.residuals_mm
    if len(fixes) == 1:
        warnings.append(f"one fiducial ({fixes[0].id!r}): the board's origin is measured on it, its rotation is "
                        f"not (held at {rot:g} deg); give two or more fiducials")
    far = np.hypot(resid[:, 0], resid[:, 1])
    if far.max() > PLACEMENT_TOLERANCE_MM:
        k = int(np.argmax(far))
        raise InputError(f"fiducial {fixes[k].id!r}: found {far[k]:.3f} mm from where the other fiducials place "
                         f"the board (expected < {PLACEMENT_TOLERANCE_MM} mm): the fiducial list does not match "
                         "the board, or another mark was found")
    placed = prog.placed(origin, rot, pl.scale)
    tick("fiducials", 1.0)
    return placed, {"origin_stage_xy_mm": [float(v) for v in origin], "rotation_deg": float(rot),
                    "scale_ppm": round(1e6 * (pl.scale - 1.0), 2), "scale_fitted": bool(fitted),
                    "given_origin_stage_xy_mm": [float(v) for v in prog.board_origin_mm],
                    "given_rotation_deg": float(prog.rotation_deg),
                    "moved_um": [round(1000.0 * float(v), 2) for v in origin - prog.board_origin_mm],
                    "board_plane_mm": float(z),
                    "residual_rms_um": float(1000.0 * np.sqrt(np.mean(far ** 2))),
                    "fiducials": [dict(f.to_dict(), residual_um=round(1000.0 * float(d), 3))
                                  for f, d in zip(fixes, far)], "warnings": warnings}


def _board_records(ds):
    recs = [r for r in ds.images if r.role == "inspection"]
    if not recs:   # datasets written before the role existed
        recs = [r for r in ds.images if r.role == "other"]
    if len(recs) < 2:
        raise InputError(f"{ds.root / 'dataset.json'}: expected two or more board images "
                         f"(role 'inspection', with stage_xy_mm), found {len(recs)}")
    return recs


def inspect_dataset(data_dir, camera, program=None, *, thresholds=None, cell_mm: float = 0.01,
                    refine: bool = True, fit: bool = True, board_origin_mm=None,
                    blur_mm: float | None = None, tile_mm: float | None = None, progress=None,
                    fiducials=None, fiducial_search_mm: float = 0.5, stage_repeat_um: float | None = None,
                    placement_scale: bool | None = None, bit_depth: int | None = None,
                    glare_highpass_mm: float | None = None) -> dict:
    """Inspect the board of a dataset.

    Parameters
    ----------
    data_dir : path
        Folder with ``dataset.json`` and the board images (role
        ``inspection``, or ``other`` when no image has that role;
        ``stage_xy_mm`` each); its ``"board"`` object may name the program
        file and the board origin (docs/inspection.md).
    camera : path, dict or CalibrationResult
        The calibrated camera (``microcal calibrate`` output).
    program : path or PrintProgram, optional
        Default: the dataset's ``board.program``.
    fiducials : path, Fiducials or False, optional
        The board's fiducial marks (default: the program's own, else the
        dataset's ``board.fiducials`` file; False: none, the origin as
        given).  With them the board's
        placement (origin and rotation) is measured
        (:func:`microcal.detect.fiducials.locate_fiducials`, each within
        ``fiducial_search_mm`` of where the given origin puts it) and the
        program placed there; the result's ``"placement"`` says where.
    placement_scale : bool, optional
        Whether the placement fits the board's scale (a PCB's shrink or
        stretch) too: None (default) with three or more fiducials, True
        with two or more, False never (rigid).
    thresholds : microcal.inspect.Thresholds, optional
    refine : bool
        False: StereoSGBM alone (the comparison peer).
    fit : bool
        True (default): every deposit the dense map found (not missing,
        not bridged) is measured again by the cap fit of
        :func:`fit_caps`; False: the dense map's figures.
    glare_highpass_mm : float, optional
        Shiny paste: the deposits of 0.6 mm or more are fitted on views
        high-passed at this Gaussian sigma (mm; 0: never); None (the
        default): at :data:`GLARE_HIGHPASS_MM` when the first fits find the
        paste shiny (:func:`fit_caps`; the result's ``"glare"``: each
        area's verdict).  See docs/inspection.md, "Shiny paste".
    blur_mm : float, optional
        The blur's standard deviation on the board (mm; the optics' point
        spread and the pixel's area together).  The views of a curved
        deposit agree on its blurred surface, which is lower by
        ``(sigma^2 / 2) |lap z|``; the cap fit undoes that
        (:func:`microcal.measure.deposit_fit.fit_cap`).  None (default): the
        camera's own measurement on the calibration plate's dot rims
        (camera.json ``blur``, :mod:`microcal.pipeline.blur`) at the board's
        depth, or 0 when the camera carries none (then small deposits read
        low, ~0.5 % of a 5 nl deposit for a 7 um blur; docs/inspection.md).
        0: not corrected.
    tile_mm : float, optional
        Inspect the board in square tiles of this side (mm; each with the
        images that reach it: :func:`plan_tiles`), so memory stays at a
        tile's.  None (default): tiles only when the whole board would not
        fit in half of the memory available; 0: never.
    stage_repeat_um : float, optional
        The stage's repeatability (um, standard deviation per axis), for
        the share of its errors the stage registration cannot correct in
        each deposit centre's uncertainty
        (:mod:`microcal.measure.stage_uncertainty`).  Default: the
        dataset's ``board.stage_repeat_um``, else what the registration
        measured; the result's ``"stage"`` says which.
    bit_depth : int, optional
        The bits of the sensor's grey levels (8-16) in 16-bit images.
        Every grey-level threshold of the inspection is in 8-bit levels
        (DN of 255): 16-bit images are scaled by ``255 / (2^bits - 1)``
        (:func:`_grey_levels`).  Default: the dataset's
        ``camera.bit_depth``, else the fewest of 10, 12, 14 and 16 bits
        that hold the largest grey level of the board's images (12-bit
        data stored in 16-bit files, as most machine-vision cameras write
        it, reads as 12-bit, with a warning that says so; data shifted to
        the top bits as 16-bit); the result's ``"grey_levels"`` says which.
    progress : callable, optional
        ``progress(step, fraction)``.

    Returns
    -------
    dict
        ``{"results": [DepositResult], "hmap": HeightMap, "program", "summary", "timing_s"}``,
        and ``"tiles"`` (each tile's square, images, deposits, board plane
        and stage correction) when tiled.
    """
    import time

    from microcal.inspect import summary
    from microcal.io import load_dataset
    from microcal.pipeline.perspective import load_camera

    tick = progress or (lambda step, frac: None)
    _check_fit_options(blur_mm, glare_highpass_mm)
    t0 = time.perf_counter()
    ds = load_dataset(data_dir)
    where = str(ds.root / "dataset.json")
    prog, program = _board_program(ds, where, program, board_origin_mm, fiducials)
    stage_um = _stage_repeat(ds, stage_repeat_um)
    cal = camera if hasattr(camera, "camera") else load_camera(camera)
    recs = _board_records(ds)
    cam_name = camera if isinstance(camera, (str, Path)) else "the camera"
    cams = board_cameras(cal, recs, where)
    if blur_mm is None and cal.blur is not None:
        check_blur_table(cal.blur, str(cam_name))
    imgs, grey, grey_w = _grey_levels(_load_images(recs, cams, cam_name), recs, ds, where, bit_depth)
    _check_stage_positions(imgs, cams, recs, where)
    imgs, grey["exposure"], expo_w = _equal_exposure(imgs, cams, recs)
    tick("load", 1.0)
    prog, placement = _place_on_fiducials(imgs, cams, prog, recs, cell_mm, fiducial_search_mm, tick,
                                          placement_scale)
    t_load = time.perf_counter()
    inside = _in_some_image(prog, cams)
    if not inside.any():
        raise InputError(f"{getattr(program, 'name', program)}: no deposit of the program lies inside any "
                         f"image of {ds.root} (board origin {list(map(float, prog.board_origin_mm))} mm; "
                         "check the origin and the program's units, mm)")
    n_all = len(prog)
    tiles = plan_tiles(prog, cams, inside, tile_mm, sum(int(np.prod(cam.image_size)) for cam in cams))
    ctx = dict(cal=cal, cam_name=cam_name, where=where, thresholds=thresholds, cell_mm=cell_mm, refine=refine,
               fit=fit, blur_mm=blur_mm, program=program, root=ds.root, recs=recs, glare_highpass_mm=glare_highpass_mm,
               coarse_z_mm=None if placement is None else placement["board_plane_mm"], stage_um=stage_um,
               all_cameras=cams)
    use_fit = refine and fit
    areas = [(list(range(len(imgs))), prog, None)] if tiles is None else \
        [(t["views"], _sub_program(prog, t["deposits"]), t) for t in tiles]
    step = (lambda k: "") if tiles is None else (lambda k: f"tile {k + 1}/{len(tiles)}: ")
    lattice = None if tiles is None else tuple(map(float, tiles.lattice_mm))
    dense, timing = [], {"reconstruct": t_load - t0, "measure": 0.0, "fit": 0.0}
    # in one area the stage registration runs beside the dense figures (it
    # needs the map's grid, plane and views only; the figures hold the GIL,
    # the registration mostly OpenCV and numpy, which release it)
    beside = {"during_measure": lambda hm: _register_on_map(imgs, cams, prog, where, hm)} \
        if tiles is None and use_fit else {}
    for k, (views, sub, t) in enumerate(areas):
        a = _dense_area([imgs[v] for v in views], [cams[v] for v in views], sub,
                        dict(ctx, tick=lambda name, f, k=k: tick(step(k) + name, f), lattice_mm=lattice,
                             bbox_mm=None if t is None else t["bbox_mm"], **beside))
        dense.append(a)
        timing["reconstruct"] += a["timing_s"]["reconstruct"]
        timing["measure"] += a["timing_s"]["measure"]
    warnings, reg, cal_u, per_area = [], None, "not used (no cap fit)", []
    if use_fit:
        t2 = time.perf_counter()
        (reg, reg_w), ortho = _board_registration(dense, tiles, imgs, cams, prog, cell_mm, lattice, where)
        tick("register", 1.0)
        timing["fit"] += time.perf_counter() - t2
        stage, stage_w = _stage_record(reg, stage_um, where)
        if placement is not None and np.all(np.isfinite(reg.shifts_mm)):
            # the fiducials in the registered frame, the board placed again there
            old = prog
            prog, placement = _placed_registered(prog, placement, reg, cams, [r.path.name for r in recs],
                                                 1e-3 * stage["repeatability_um"])
            areas = [(v, _replaced(sub, old, prog), t) for v, sub, t in areas]
            for a in dense:
                _move_results(a["results"], old, prog, thresholds)
        blur_w, cal_w = [], []
        for k, ((views, sub, t), a) in enumerate(zip(areas, dense)):
            only = None if t is None else {n for n, j in enumerate(t["deposits"]) if t["core"][int(j)]}
            f = _fit_area(a, [imgs[v] for v in views], [cams[v] for v in views], [reg.cameras[v] for v in views],
                          sub, dict(ctx, tick=lambda name, fr, k=k: tick(step(k) + name, fr), only=only, ortho=ortho,
                                    registration=reg, stage_mm=1e-3 * stage["repeatability_um"],
                                    fiducials_mm=None if placement is None else placement.get("_sigma")))
            blur_w += [w for w in f["blur_warnings"] if w not in blur_w]
            cal_w += [w for w in f["warnings"] if w not in cal_w]
            cal_u = f["calibration_uncertainty"]
            per_area.append((f["blur_mm"], f["blur_source"], f["glare"]))
            timing["fit"] += f["fit_s"]
        # in the order a user reads them: the blur, the stage, the calibration
        warnings = blur_w + reg_w + stage_w + cal_w
    blur_mm, blur_source = (float(np.median([b[0] for b in per_area])), per_area[0][1]) if per_area else \
        (0.0, "not used (no cap fit)")
    if tiles is None:
        res, hmap, tile_info = dense[0]["results"], dense[0]["hmap"], None
    else:
        res, hmap, tile_info = _merge_tiles(areas, dense, n_all, cell_mm, lattice)
    timing["total"] = time.perf_counter() - t0
    shifts = None if reg is None else reg.shifts_mm
    out = {"results": res, "hmap": hmap, "program": prog, "summary": summary(res), "timing_s": timing,
           "stage_correction_um": None if shifts is None or not np.all(np.isfinite(shifts))
           else [[round(1000 * float(v), 3) for v in d] for d in shifts],
           "dataset": str(ds.root), "n_images": len(imgs), "grey_levels": grey, "blur_um": 1000.0 * float(blur_mm),
           **_glare_record(glare_highpass_mm, [b[2] for b in per_area]),
           "blur_source": blur_source, "calibration_uncertainty": cal_u,
           "warnings": grey_w + expo_w + (placement or {}).get("warnings", []) + warnings +
           _glare_warning([b[2] for b in per_area]) + _most_flagged(res, program)}
    if reg is not None:
        out["stage"] = stage
    if placement is not None:
        out["placement"] = {k: v for k, v in placement.items() if k not in ("warnings", "_sigma")}
    if tile_info is not None:
        out["tiles"] = tile_info
    return out


#: Bytes of working memory per image pixel that an inspection of one area
#: may take (the bench's 16-image board measured 68 bytes above the
#: imports; 2 images, 181): :func:`plan_tiles` cuts the board into tiles
#: when the images' pixels times this exceed half of the memory available.
BYTES_PER_IMAGE_PIXEL = 200


class Tiles(list):
    """The tiles of a board (:func:`plan_tiles`): a list of dicts, with the
    lattice every tile's grid is snapped to (so that their maps mosaic)."""

    lattice_mm: tuple = (0.0, 0.0)


def _available_bytes() -> int:
    """The memory this process may still use (Linux MemAvailable; else the
    physical memory)."""
    import os

    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 8 * 2 ** 30


def plan_tiles(prog, cams, inside, tile_mm=None, pixels: int | None = None):
    """Cut the board into square tiles of ``tile_mm`` (stage frame, mm,
    over the deposits that an image sees), or None for one area.

    ``tile_mm=None``: one area while ``pixels`` (all the images') times
    :data:`BYTES_PER_IMAGE_PIXEL` fits in half of the memory available,
    else tiles of the largest side that fits.  ``tile_mm=0``: one area.
    Each tile holds the deposits whose centres lie in its square (those no
    image sees go to the nearest tile), is inspected with the deposits
    within its reach around it too (so bridges and the fits' neighbours
    across its edge are seen) and with the images whose footprints reach
    it (at the board's nominal plane, widened by 1 mm)."""
    from microcal.measure.stereo import grid_for

    c = prog.stage_xy_mm
    lo, hi = c[inside].min(0), c[inside].max(0)
    if tile_mm is None:
        need = (pixels or 0) * BYTES_PER_IMAGE_PIXEL
        budget = 0.5 * _available_bytes()
        if need <= budget:
            return None
        # the images per tile that fit, as a side: the stage's footprint per image
        side = float(max(hi - lo)) + 1.0
        tile_mm = side * float(np.sqrt(budget / need))
    elif float(tile_mm) < 0:
        raise InputError(f"tile_mm: expected a tile side in mm (0: one area), got {tile_mm!r}")
    elif float(tile_mm) == 0:
        return None
    t = float(tile_mm)
    nx, ny = (max(1, int(np.ceil((hi[k] - lo[k]) / t))) for k in (0, 1))
    if nx * ny == 1:
        return None
    ix = np.clip(((c[:, 0] - lo[0]) / t).astype(int), 0, nx - 1)
    iy = np.clip(((c[:, 1] - lo[1]) / t).astype(int), 0, ny - 1)
    cell = ix + nx * iy
    reach = 0.5 * prog.diameter_um.max() * 1e-3 + 0.6      # the area around a deposit an inspection needs
    foot = []
    for cam in cams:
        # the image's footprint at Z = 0 (the grid over it), widened by 1 mm
        g = grid_for([cam], 0.0, 0.01, margin_px=0.0)
        f0 = np.asarray(g.origin_mm)
        foot.append((f0 - 1.0, f0 + (np.asarray(g.shape[::-1]) - 1) * g.cell_mm + 1.0))
    tiles = Tiles()
    tiles.lattice_mm = (float(lo[0]), float(lo[1]))
    for k in np.unique(cell[inside]):
        core = cell == k
        a, b = c[core].min(0) - reach, c[core].max(0) + reach
        near = np.flatnonzero(np.all((c >= a - reach) & (c <= b + reach), 1) | core)
        x0, y0 = lo[0] + (k % nx) * t, lo[1] + (k // nx) * t
        # the area reconstructed: the tile's square (within the board's
        # area) and the surroundings of its deposits; the deposits around it
        # are measured too, for bridges and as the fits' neighbours
        sq0 = np.maximum([x0 if k % nx else -np.inf, y0 if k // nx else -np.inf], lo - reach)
        sq1 = np.minimum([x0 + t if k % nx < nx - 1 else np.inf, y0 + t if k // nx < ny - 1 else np.inf],
                         hi + reach)
        a, b = np.minimum(a, sq0), np.maximum(b, sq1)
        views = [v for v, (f0, f1) in enumerate(foot) if np.all(f0 <= b) and np.all(f1 >= a)]
        tiles.append({"deposits": near, "core": {int(j): bool(core[j]) for j in near}, "views": views,
                      "rect_mm": (x0, y0, x0 + t, y0 + t), "bbox_mm": (*map(float, a), *map(float, b))})
    # deposits no image sees: with the tile of the nearest seen one
    for j in np.flatnonzero(~inside):
        if any(t_["core"].get(int(j)) for t_ in tiles):
            continue
        k = int(np.argmin([np.min(np.hypot(*(c[[i for i, v in t_["core"].items() if v]] - c[j]).T))
                           for t_ in tiles]))
        t_ = tiles[k]
        if j not in t_["core"]:
            t_["deposits"] = np.r_[t_["deposits"], j]
        t_["core"][int(j)] = True
    for t_ in tiles:
        t_["deposits"] = np.sort(np.asarray(t_["deposits"], int))
    return tiles


def _in_some_image(prog, cams) -> np.ndarray:
    """Which programmed deposits' centres (at Z = 0) fall inside an image."""
    c = prog.stage_xy_mm
    inside = np.zeros(len(prog), bool)
    for cam in cams:
        uv = cam.project(np.concatenate([c, np.zeros((len(c), 1))], 1), on_fail="nan")
        w, h = cam.image_size
        inside |= np.all(np.isfinite(uv), 1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & \
            (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
    return inside


def _merge_tiles(areas, dense, n_all: int, cell_mm: float, lattice):
    """The tiles' results (each deposit from the tile whose core holds it,
    in program order), their mosaicked map and what each tile was."""
    res = [None] * n_all
    tile_info = []
    for (views, sub, t), a in zip(areas, dense):
        for j, r in zip(t["deposits"], a["results"]):
            if t["core"][int(j)]:
                res[j] = r
        tile_info.append({"rect_mm": [float(v) for v in t["rect_mm"]], "images": [int(v) for v in views],
                          "deposits": int(sum(t["core"].values())), "z_board_mm": float(a["hmap"].z_board_mm)})
    hmap = _mosaic([(a["hmap"], t["rect_mm"]) for (_, _, t), a in zip(areas, dense)], cell_mm, lattice)
    return res, hmap, tile_info


def _sub_program(prog, idx):
    """The deposits ``idx`` of ``prog`` as a program of their own."""
    return prog.subset(idx)


def _mosaic(maps, cell_mm: float, lattice_mm):
    """One HeightMap from the tiles' maps ``[(hmap, rect_mm)]`` (grids on
    one lattice): each cell from the tile whose square holds it (the outer
    tiles' squares extend outwards), NaN where that tile's map does not
    reach.  Its board plane is the median of the tiles'."""
    from microcal.measure.stereo import BoardGrid, HeightMap

    org = np.array([m.grid.origin_mm for m, _ in maps])
    ends = np.array([np.asarray(m.grid.origin_mm) + (np.asarray(m.grid.shape[::-1]) - 1) * cell_mm
                     for m, _ in maps])
    o = org.min(0)
    shape = tuple(int(round(v)) + 1 for v in ((ends.max(0) - o) / cell_mm)[::-1])
    grid = BoardGrid((float(o[0]), float(o[1])), float(cell_mm), shape)
    z = np.full(shape, np.nan, np.float32)
    conf = np.zeros(shape, np.float32)
    nv = np.zeros(shape, np.uint8)
    tex = np.zeros(shape, np.float32)
    rects = np.array([r for _, r in maps], float)
    xs, ys = np.unique(rects[:, 0]), np.unique(rects[:, 1])
    for m, r in maps:
        i0, j0 = (int(round(v)) for v in ((np.asarray(m.grid.origin_mm) - o) / cell_mm)[::-1])
        X = m.grid.origin_mm[0] + np.arange(m.grid.shape[1]) * cell_mm
        Y = m.grid.origin_mm[1] + np.arange(m.grid.shape[0]) * cell_mm
        # the squares' edges, the outer ones open
        kx = (X >= (r[0] if r[0] > xs[0] else -np.inf)) & (X < (r[2] if r[0] < xs[-1] else np.inf))
        ky = (Y >= (r[1] if r[1] > ys[0] else -np.inf)) & (Y < (r[3] if r[1] < ys[-1] else np.inf))
        own = ky[:, None] & kx[None, :]
        sl = (slice(i0, i0 + m.grid.shape[0]), slice(j0, j0 + m.grid.shape[1]))
        z[sl] = np.where(own, m.z_mm, z[sl])
        conf[sl] = np.where(own, m.confidence, conf[sl])
        nv[sl] = np.where(own, m.n_views, nv[sl])
        if m.texture_dn is not None:
            tex[sl] = np.where(own, m.texture_dn, tex[sl])
    info = dict(maps[0][0].info, tiles=len(maps), tile_board_planes_mm=[float(m.z_board_mm) for m, _ in maps])
    # one board plane through the tiles' own, each sampled over its square
    pts = []
    for m, r in maps:
        if m.board_plane is not None:
            gx, gy = np.meshgrid(np.linspace(r[0], r[2], 5), np.linspace(r[1], r[3], 5))
            pts.append(np.c_[gx.ravel(), gy.ravel(), m.board_z(gx, gy).ravel()])
    plane = None
    if pts:
        P = np.concatenate(pts)
        c = P[:, :2].mean(0)
        A = np.c_[np.ones(len(P)), P[:, :2] - c]
        k, *_ = np.linalg.lstsq(A, P[:, 2], rcond=None)
        plane = (float(k[0]), float(k[1]), float(k[2]), float(c[0]), float(c[1]))
    return HeightMap(grid, z, float(np.median([m.z_board_mm for m, _ in maps])), conf, nv, info=info,
                     texture_dn=tex, board_plane=plane)


def _area_bbox(prog) -> tuple:
    """The area to reconstruct: around the program's deposits."""
    c = prog.stage_xy_mm
    m = 0.5 * prog.diameter_um.max() * 1e-3 + 0.6
    return (float(c[:, 0].min() - m), float(c[:, 1].min() - m), float(c[:, 0].max() + m),
            float(c[:, 1].max() + m))


def _dense_area(imgs, cams, prog, ctx: dict) -> dict:
    """Reconstruct the area of ``prog``'s deposits from the images ``imgs``
    (the whole board, or one tile of it) and measure them on the map;
    ``ctx["during_measure"](hmap)``, when given, runs beside the
    measurement (in a thread), its result in ``"during_measure"``."""
    import time

    from microcal.inspect import measure_deposits
    from microcal.measure.stereo import reconstruct

    tick, where, program = ctx["tick"], ctx["where"], ctx["program"]
    t0 = time.perf_counter()
    c = prog.stage_xy_mm
    try:
        # the board plane is looked for off the programmed paste (0.6 D: a
        # 150 % deposit's radius, inside the pad's edge at 0.625 D); on a
        # board crowded with large deposits its mode lands on the paste
        hmap = reconstruct(imgs, cams, cell_mm=ctx["cell_mm"], bbox_mm=ctx.get("bbox_mm") or _area_bbox(prog),
                           refine=ctx["refine"], keep_views="during_measure" in ctx,
                           z_guess_mm=None, not_board_mm=np.c_[c, 0.6e-3 * prog.diameter_um],
                           lattice_mm=ctx.get("lattice_mm"), progress=lambda name: tick(name, 1.0),
                           coarse_z_mm=ctx.get("coarse_z_mm"))
    except DegenerateGeometryError as exc:
        raise InputError(f"{where}: {exc} (stage positions "
                         f"{[list(r.stage_xy_mm) for r in ctx['recs']]})") from None
    except InputError as exc:
        if "outside every image" in str(exc):
            raise InputError(f"{getattr(program, 'name', program)}: the program's deposits lie outside "
                             f"every image of {ctx['root']}") from None
        raise
    t1 = time.perf_counter()
    n = len(prog)
    hmap.info["focus"] = _in_focus(ctx["cal"], cams[0], hmap.z_board_mm, str(ctx["cam_name"]))
    out = {"hmap": hmap}
    beside = ctx.get("during_measure")
    if beside is None:
        res = measure_deposits(hmap, prog, ctx["thresholds"], progress=lambda k: tick("measure", k / n))
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1) as ex:
            job = ex.submit(beside, hmap)
            res = measure_deposits(hmap, prog, ctx["thresholds"], progress=lambda k: tick("measure", k / n))
            out["during_measure"] = job.result()
    return dict(out, results=res, timing_s={"reconstruct": t1 - t0, "measure": time.perf_counter() - t1})


def _load_images(recs, cams, cam_name) -> list:
    """The board images, each checked against its camera's size."""
    from microcal.io import read_image

    imgs = []
    for r, cam in zip(recs, cams):
        im = read_image(r.path)
        h, w = im.shape[:2]
        if (w, h) != tuple(cam.image_size):
            raise InputError(f"{r.path}: {w} x {h} px, but {cam_name} is calibrated for "
                             f"{cam.image_size[0]} x {cam.image_size[1]} px")
        imgs.append(im)
    return imgs


def _grey_levels(imgs, recs, ds, where: str, bit_depth=None) -> tuple[list, dict, list]:
    """The board images in 8-bit grey levels, the scale every grey-level
    threshold of the inspection is in (texture, the matching's noise
    floor, StereoSGBM's 8-bit input), what was done and the warnings.  8-bit images are
    used as they are; 16-bit ones become float32 scaled by ``255 / (2^b -
    1)``, ``b`` from :func:`_bit_depth`.  (Unscaled, a 16-bit board read
    100 % off at every deposit, every one flagged: StereoSGBM saw its grey
    levels clipped at 255.)  A blank image (its grey levels within 2 of
    each other, 8-bit) is refused: it would only pull the other views'
    mean towards its own flat grey."""
    key = "bit_depth"
    if bit_depth is None:
        bit_depth = (ds.manifest.get("camera") or {}).get("bit_depth")
        key = "camera.bit_depth"
    if bit_depth is not None and (isinstance(bit_depth, bool) or not isinstance(bit_depth, (int, np.integer))
                                  or not 8 <= int(bit_depth) <= 16):
        raise InputError((f"{where}: key {key!r}" if key.startswith("camera") else key) +
                         f": expected the sensor's bits per grey level, an integer 8 to 16, got {bit_depth!r}")
    wide = [im.dtype == np.uint16 for im in imgs]
    if any(wide) and not all(wide):
        n = wide.index(not wide[0])
        raise InputError(f"{recs[n].path}: {imgs[n].dtype} grey levels, but {recs[0].path.name} has "
                         f"{imgs[0].dtype}: expected every board image at the same bit depth")
    span = [(int(im.min()), int(im.max())) for im in imgs]
    top = max(hi for _, hi in span)
    if not wide[0] and bit_depth is not None and int(bit_depth) != 8:
        raise InputError(f"{where}: key {key!r}: {bit_depth} bits given, but the board images are 8-bit")
    bits, source, warnings = _bit_depth(span, recs, where, key, bit_depth) if wide[0] else (8, "8-bit images", [])
    k = 255.0 / (2 ** bits - 1)
    for r, (lo, hi) in zip(recs, span):
        if (hi - lo) * k < 2.0:
            raise InputError(f"{r.path}: the image is blank (every grey level {lo}" +
                             (f" to {hi}" if hi > lo else "") + "): expected an image of the lit board")
    rec = {"dtype": str(imgs[0].dtype), "bits": bits, "source": source, "largest_dn": top}
    if not wide[0]:
        return imgs, rec, warnings
    out = []
    for im in imgs:
        a = im.astype(np.float32)
        a *= np.float32(k)
        out.append(a)
    return out, dict(rec, scale_to_8bit=float(np.float32(k))), warnings


def _bit_depth(span, recs, where: str, key: str, bit_depth) -> tuple[int, str, list]:
    """The bits per grey level of 16-bit board images (``span``: each
    one's smallest and largest grey level): ``bit_depth`` (given as
    ``key``), else the fewest of the sensors' 10, 12, 14 and 16 that hold
    the largest grey level (a dark image need not reach its top bit, and a
    depth read too small only brightens it; below 16 with a warning);
    with its source and the warnings."""
    top = max(hi for _, hi in span)
    if bit_depth is None:
        bits = next(b for b in (10, 12, 14, 16) if top <= 2 ** b - 1)
        warnings = [] if bits == 16 else [
            f"{where}: the board images are 16-bit files with grey levels up to {top}: read as {bits}-bit data; "
            "if the sensor has more bits per grey level, give --bit-depth (or camera.bit_depth in dataset.json)"]
        return bits, f"the fewest of 10, 12, 14 and 16 bits that hold the largest grey level ({top})", warnings
    bits = int(bit_depth)
    if top > 2 ** bits - 1:
        n = int(np.argmax([hi for _, hi in span]))
        raise InputError(f"{recs[n].path}: grey level {top} exceeds the {bits}-bit range ({key} {bits}): "
                         "expected the sensor's bits per grey level")
    return bits, "given" if key == "bit_depth" else f"the dataset's {key}", []


def _glare_record(glare_highpass_mm, verdicts: list) -> dict:
    """The result's glare high-pass (um, the sigma the large deposits were
    fitted at: 0 none) and how it was chosen (``"glare"``: ``"given"``, or
    each area's verdict, :func:`_glare_verdict`)."""
    if glare_highpass_mm is not None:
        return {"glare_highpass_um": 1000.0 * float(glare_highpass_mm), "glare": "given"}
    shiny = any(v and v["shiny"] for v in verdicts)
    return {"glare_highpass_um": 1000.0 * GLARE_HIGHPASS_MM if shiny else 0.0,
            "glare": [v for v in verdicts if v is not None] or "not judged (no cap fit)"}


def _glare_warning(verdicts: list) -> list:
    """A line for an area whose paste the fits found shiny (the user's
    paste or light changed, or the board is not what the program says)."""
    shiny = [v for v in verdicts if v and v["shiny"]]
    if not shiny:
        return []
    return [f"the paste looks shiny (glare score {shiny[0]['score']:.1f} over {shiny[0]['deposits']} deposits, "
            f"matte below {shiny[0]['threshold']:g}): the deposits of 0.6 mm or more were fitted on images "
            f"high-passed at {1000.0 * GLARE_HIGHPASS_MM:g} um (--glare-highpass-um 0: never)"]


def _glare_line(run: dict) -> str:
    """The report's line on the glare high-pass: the sigma and why."""
    um, g = run.get("glare_highpass_um", 0.0), run.get("glare", "given")
    head = f"{um:g} um" if um else "off"
    if not isinstance(g, list):
        return f"{head} ({g})"
    scores = ", ".join("no verdict (too few large deposits)" if not np.isfinite(v["score"]) else
                       f"score {v['score']:.1f} over {v['deposits']} deposits" for v in g)
    return f"{head} (auto: {scores}; shiny above {g[0]['threshold']:g})" if g else head


def _check_fit_options(blur_mm, glare_highpass_mm) -> None:
    """``inspect_dataset``'s blur and glare high-pass, checked before any work."""
    if blur_mm is not None and not (0.0 <= float(blur_mm) < 0.1):
        raise InputError(f"blur_mm: expected the blur's standard deviation in mm, 0 to 0.1, got {blur_mm!r}")
    if glare_highpass_mm is not None and not (0.0 <= float(glare_highpass_mm) <= 1.0):
        raise InputError(f"glare_highpass_mm: expected a high-pass sigma in mm, 0 (off) to 1, got "
                         f"{glare_highpass_mm!r}")


def _check_stage_positions(imgs, cams, recs, where: str) -> None:
    """The stage positions against the images, before anything is
    reconstructed: read as a whole (:func:`_check_stage_motion`), then each
    image at its own (:func:`_check_image_order`), on the images reduced
    once for both; two images at one stage position are refused first
    (no baseline: nothing to triangulate between them)."""
    from microcal.measure.stage_check import Reduced, neighbour_scores, same_pictures

    xy = np.array([np.asarray(r.stage_xy_mm, float) for r in recs])
    for i in range(len(xy)):
        for j in range(i + 1, len(xy)):
            if np.hypot(*(xy[j] - xy[i])) < 1e-3:
                raise InputError(f"{where}: {recs[i].path.name} and {recs[j].path.name} are at one stage position "
                                 f"(stage_xy_mm {[round(float(v), 4) for v in xy[i]]}): two views from one place "
                                 "show no parallax; expected each board image at its own stage position")
    small = Reduced(imgs)
    same = same_pictures(small, cams)
    if same:
        i, j = same[0]
        raise InputError(f"{where}: {recs[i].path.name} and {recs[j].path.name} are one picture, though their "
                         f"stage positions lie {np.hypot(*(xy[j] - xy[i])):.3f} mm apart: a file copied twice, or a "
                         "camera that handed over its last frame again; expected an image from each position")
    nb = neighbour_scores(small, cams)
    _check_stage_motion(small, cams, recs, where, nb)
    _check_image_order(small, cams, recs, where, nb)


#: The least agreement (:func:`microcal.measure.stage_check.motion_scores`)
#: of board images under the best reading of the stage below which they are
#: refused as not one board (:func:`_check_stage_motion`).
MIN_AGREEMENT = 0.5


def _check_stage_motion(imgs, cams, recs, where: str, neighbours: dict | None = None) -> None:
    """Refuse stage positions the images contradict: when the images agree
    (:func:`microcal.measure.stage_check.motion_scores`, a correlation) to
    0.8 or more where another reading of the stage puts the board and
    0.2 or more better than where the positions as given put it (a stage
    that moves the board under a fixed camera reads x and y negated; its
    axes may be swapped against the camera's).  Anything less proves
    nothing (a board too plain to match, its depth far from the
    calibration's): the inspection goes on.  But images that agree to
    less than :data:`MIN_AGREEMENT` where the positions as given put the
    board, with texture to tell, whose neighbours (``neighbours``,
    :func:`microcal.measure.stage_check.neighbour_scores`) agree no better
    and which no other reading explains (0.8 or more), are not one board
    where the stage and the camera put it: refused.  One image of noise
    read 0.02-0.04 at best and was inspected, every deposit flagged; the
    bench's pair with one image rotated 180 deg read 0.26 as given and
    0.43-0.58 read the other ways, and was reconstructed 2.7 mm off and
    refused as out of focus; the bench's boards read 0.96-0.98 as given,
    and their wrong readings up to 0.63 by chance (so the best of every
    reading is no measure of agreement)."""
    from microcal.measure.stage_check import motion_scores, neighbour_scores

    pairs, sc, textured = motion_scores(imgs, cams)
    given = sc.get("as given", float("nan"))
    # the evidence that they are not: the positions as given, on patches with texture to tell
    g = textured.get("as given", float("nan"))
    other = max((v for k, v in sc.items() if k != "as given" and np.isfinite(v)), default=float("nan"))
    if np.isfinite(g) and g < MIN_AGREEMENT and not other >= 0.8 and \
            not any(v >= MIN_AGREEMENT for v in (neighbours if neighbours is not None else
                                                 neighbour_scores(imgs, cams)).values()):
        names = ", ".join(f"{recs[i].path.name} / {recs[j].path.name}" for i, j in pairs)
        raise InputError(f"{where}: the board images ({names}) agree to {g:.2f} where stage_xy_mm puts the board "
                         f"(expected {MIN_AGREEMENT} or more for images of one board), and to {other:.2f} at best "
                         "with the stage read any other way: an image rotated or mirrored, of another board or "
                         "broken, or a camera.json of another lens or setting")
    best = max((k for k in sc if np.isfinite(sc[k])), key=sc.get, default="as given")
    if best == "as given" or sc[best] < 0.8 or (np.isfinite(given) and sc[best] - given < 0.2):
        return
    ties = [k for k in sc if k != "as given" and np.isfinite(sc[k]) and sc[k] >= sc[best] - 0.02]
    names = ", ".join(f"{recs[i].path.name} / {recs[j].path.name}" for i, j in pairs)
    raise InputError(f"{where}: the board images ({names}) agree to {sc[best]:.2f} where stage_xy_mm with "
                     f"{' or '.join(ties)} puts the board, to {given:.2f} where it does as given: the stage "
                     "positions must be the camera's moves (a stage that moves the board under a fixed "
                     "camera reads x and y negated)")


def _check_image_order(imgs, cams, recs, where: str, sc: dict | None = None) -> None:
    """Refuse an image that agrees with none of its neighbours where the
    stage positions put the board (below 0.75, each pair with texture to
    tell, :func:`microcal.measure.stage_check.neighbour_scores`) while
    the others agree with theirs (0.9 or more, and half the images or
    more; the bench's boards agree to 0.95-1.0, the two swapped images of
    one to 0.61 at best): images
    listed against the wrong stage positions (two swapped read 116 of
    121 deposits flagged, the only hint a warning to check the program).
    A stage misread as a whole is :func:`_check_stage_motion`'s; a plain
    or ambiguous board proves nothing and the inspection goes on.  ``sc``:
    the neighbour scores when the caller has them."""
    from microcal.measure.stage_check import neighbour_scores

    sc = neighbour_scores(imgs, cams) if sc is None else sc
    best = {}
    for (i, j), s in sc.items():
        for k in (i, j):
            best.setdefault(k, []).append(s)
    # an image with a neighbour to tell by, all of them disagreeing
    off = sorted(k for k, v in best.items() if all(np.isfinite(v)) and max(v) < 0.75)
    good = [k for k, v in best.items() if k not in off and np.nanmax(np.r_[v, -1.0]) >= 0.9]
    if not off or len(good) < max(2, len(off)) or len(good) < 0.5 * len(imgs):
        return
    names = ", ".join(f"{recs[k].path.name} (stage_xy_mm {[round(float(v), 4) for v in recs[k].stage_xy_mm]}, "
                      f"best {max(best[k]):.2f})" for k in off)
    raise InputError(f"{where}: {names} {'agrees' if len(off) == 1 else 'agree'} with none of the neighbouring "
                     f"images where the stage positions put the board, while {len(good)} others agree with "
                     "theirs to 0.9 or more: check that each image is listed with its own stage position "
                     "(the images' order)")


#: Exposures within these of each other (gain, relative; offset, 8-bit
#: levels) are left as they are: the bench's boards, lit alike, read
#: within 0.8 % and 0.4 DN of each other (:mod:`microcal.measure.exposure`).
EXPOSURE_TOLERANCE = (0.02, 2.0)


def _equal_exposure(imgs, cams, recs) -> tuple[list, dict, list]:
    """The board images at one exposure (:func:`microcal.measure.exposure.exposure`:
    each ``(image - offset) / gain``) when their gains or offsets differ by
    more than :data:`EXPOSURE_TOLERANCE`, with a warning; what was
    measured; the warnings."""
    from microcal.measure.exposure import exposure

    gain, offset, pairs = exposure(imgs, cams)
    rec = {"gain": [round(float(g), 4) for g in gain], "offset_dn": [round(float(o), 2) for o in offset],
           "pairs": len(pairs), "equalised": False}
    tol_g, tol_o = EXPOSURE_TOLERANCE
    if np.all(np.abs(gain - 1.0) <= tol_g) and np.all(np.abs(offset) <= tol_o):
        return imgs, rec, []
    out = []
    for im, g, o in zip(imgs, gain, offset):
        a = np.asarray(im, np.float32) - np.float32(o)
        a /= np.float32(g)
        out.append(a)
    k = int(np.argmax(np.abs(np.log(gain))))
    return out, dict(rec, equalised=True), [
        f"the board images' exposures differ (gain {gain.min():.3f} to {gain.max():.3f}, offset "
        f"{offset.min():+.1f} to {offset.max():+.1f} DN; {recs[k].path.name} the most): equalised before "
        "matching; an exposure held fixed over the board's images is better"]


def _most_flagged(res, program) -> list:
    """A warning when more than half of the deposits the images see (ten
    or more) are flagged: a board printed that badly is rarer than a
    program that does not match it (its frame's origin or rotation, a
    mirrored axis, its units), which reads as a board of defects (the
    bench's board 0 with its program's y mirrored: 82 of 121 flagged)."""
    seen = [r for r in res if "not-seen" not in r.flags]
    bad = sum(1 for r in seen if r.flags)
    if len(seen) < 10 or 2 * bad <= len(seen):
        return []
    name = Path(program).name if isinstance(program, (str, Path)) else "the program"
    return [f"{bad} of the {len(seen)} deposits the images see are flagged: check that "
            f"{name} is this board's and placed as it lies (its origin and "
            "rotation, a mirrored axis, its units) before reading them as defects"]


def _board_plane_record(hmap) -> dict:
    """The bare board's plane the map and the deposits' first segmentation
    stand on: its Z at a point, and its tilt (mrad about x and y) when the
    board was not level (``HeightMap.board_plane``; else level)."""
    if hmap.board_plane is None:
        return {"z_mm": float(hmap.z_board_mm), "tilt_mrad": [0.0, 0.0], "fitted": False}
    z, sx, sy, x, y = (float(v) for v in hmap.board_plane)
    return {"z_mm": z, "at_mm": [x, y], "tilt_mrad": [1e3 * sx, 1e3 * sy], "fitted": True}


def _grey_line(g: dict) -> str:
    """The report's line on the images' grey levels."""
    if g.get("bits", 8) == 8 and g.get("dtype") == "uint8":
        return "8-bit"
    return (f"{g['bits']}-bit in {g['dtype']} images ({g['source']}), scaled by {g['scale_to_8bit']:.5g} "
            "to the 8-bit levels the thresholds are in")


def _board_registration(dense, tiles, imgs, cams, prog, cell_mm: float, lattice, where: str):
    """``((registration, warnings), ortho)``: in one area what ran beside
    the dense figures (:func:`_register_on_map`); in tiles the stage
    registration over the whole board at once (a tile's overlaps alone may
    have too few board edges to tie its views), no ortho views."""
    if tiles is None:
        return dense[0].pop("during_measure")
    from microcal.measure.stereo import grid_for

    zb = float(np.median([a["hmap"].z_board_mm for a in dense]))
    grid = grid_for(cams, zb, cell_mm, _area_bbox(prog), lattice_mm=lattice)
    return _register(imgs, cams, prog, grid, zb, where), None


def _register_on_map(imgs, cams, prog, where: str, hm):
    """The stage registration on the map ``hm``'s grid and plane (on the
    views the refinement used, when they are at that plane: :func:`_register`),
    and the images resampled there through the registered cameras, where
    the cap fits' first pass starts: ``((cameras, shifts, warnings), ortho)``."""
    from microcal.measure.deposit_fit import map_orthos

    same = hm.info.get("z_ortho_mm") == hm.z_board_mm
    reg, warnings = _register(imgs, cams, prog, hm.grid, hm.z_board_mm, where, views=hm.views if same else None)
    hm.views = None     # (done with them: not held beside the next ones)
    return (reg, warnings), map_orthos(imgs, reg.cameras, hm.grid, hm.z_board_mm)


def _register(imgs, cams, prog, grid, z_board_mm: float, where: str, views=None):
    """The stage's repeatability error of each view, from the bare board
    (:func:`microcal.measure.stereo.register_views`; ``views``: the images
    already resampled there): the registration and the warnings."""
    from microcal.measure import stereo

    discs = np.c_[prog.stage_xy_mm, 0.55e-3 * prog.diameter_um + 0.005]
    reg = stereo.register_views(imgs, cams, grid, z_board_mm, discs, views=views)
    warnings = []
    if not np.all(np.isfinite(reg.shifts_mm)):
        warnings.append(f"{where}: the stage's repeatability error was not corrected: the images' "
                        "overlaps have too few board edges (pad outlines off the programmed "
                        "deposits) to register every image; the stage positions are used as given")
    return reg, warnings


def _stage_repeat(ds, stage_repeat_um) -> float | None:
    """The stage's stated repeatability (um per axis): the argument, else
    the dataset's ``board.stage_repeat_um`` (0 to
    :data:`~microcal.schemas.STAGE_REPEAT_MAX_UM` by the manifest's
    schema), else None (measured)."""
    from microcal.schemas import STAGE_REPEAT_MAX_UM

    if stage_repeat_um is None:
        v = (ds.manifest.get("board") or {}).get("stage_repeat_um")
        return None if v is None else float(v)
    try:
        v = float(stage_repeat_um) if not isinstance(stage_repeat_um, str) else float("nan")
    except (TypeError, ValueError):
        v = float("nan")
    if isinstance(stage_repeat_um, bool) or not (np.isfinite(v) and 0.0 <= v < STAGE_REPEAT_MAX_UM):
        raise InputError(f"stage_repeat_um: expected the stage's repeatability in um, 0 to "
                         f"{STAGE_REPEAT_MAX_UM:g}, got {stage_repeat_um!r}")
    return v


def _placed_registered(prog, placement: dict, reg, cams, names, stage_mm: float):
    """The board placed again on its fiducials moved into the registered
    frame (each less the mean shift of the views it was measured in), so
    that the stage errors' mean cancels between them and the deposits; the
    placement record updated, with what the centres' uncertainty needs of
    it under ``"_sigma"``: ``(F (n, 2) mm, sigma mm, scale fitted, z (n,)
    mm)``, the fiducials' noise per axis from the placement fit's residual
    when it has degrees of freedom, else from their reprojection RMS (at
    least 0.1 px).  The scale's u holds the reconstruction's own scale
    error from the stage errors (``stage_mm`` per axis; their share in the
    board plane's pattern: :mod:`microcal.measure.stage_uncertainty`)."""
    from microcal.measure.stage_uncertainty import stage_scale_u

    fids = placement["fiducials"]
    board_xy = np.array([f["board_xy_mm"] for f in fids])
    F = np.array([np.asarray(f["stage_xy_mm"], float) - reg.shifts_mm[[names.index(v) for v in f["views"]]].mean(axis=0)
                  for f in fids])
    pl, fitted = _fit_on_fiducials(prog, board_xy, F, placement["scale_fitted"] if len(F) >= 2 else None)
    origin, rot, resid = pl.origin_mm, pl.rotation_deg, pl.residuals_mm
    far = np.hypot(resid[:, 0], resid[:, 1])
    dof = 2 * len(F) - 3 - int(fitted)
    if len(F) >= 2 and dof > 0:
        sigma = float(np.sqrt(np.sum(resid ** 2) / dof))
        how = f"the placement fit's residual ({dof} degree(s) of freedom)"
    else:
        c = cams[0]
        mm_px = (float(c.C[2]) - placement["board_plane_mm"]) / float(c.fx)
        sigma = max(max(f["rms_px"], 0.1) * mm_px / np.sqrt(len(f["views"])) for f in fids)
        how = "the fiducials' reprojection RMS, at least 0.1 px (too few fiducials for a residual)"
    spread = float(np.sum((board_xy - board_xy.mean(axis=0)) ** 2))
    u_turn = sigma / np.sqrt(spread) if len(F) >= 2 and spread > 0 else float("nan")
    u_k = stage_scale_u(reg, stage_mm)
    rec = dict(placement, origin_stage_xy_mm=[float(v) for v in origin], rotation_deg=float(rot),
               scale_ppm=round(1e6 * (pl.scale - 1.0), 2),
               rotation_u_deg=None if not np.isfinite(u_turn) else round(float(np.degrees(u_turn)), 5),
               scale_u_ppm=round(1e6 * float(np.hypot(u_turn, u_k)), 1) if fitted and np.isfinite(u_turn) else None,
               moved_um=[round(1000.0 * float(v), 2) for v in origin - np.asarray(placement["given_origin_stage_xy_mm"])],
               residual_rms_um=float(1000.0 * np.sqrt(np.mean(far ** 2))), frame="registered",
               fiducial_sigma_um=round(1000.0 * sigma, 3), fiducial_sigma_source=how,
               fiducials=[dict(f, stage_xy_mm=[float(v) for v in x], residual_um=round(1000.0 * float(d), 3),
                               registration_um=[round(1000.0 * (float(a) - float(b)), 4)
                                                for a, b in zip(x, f["stage_xy_mm"])])
                          for f, x, d in zip(fids, F, far)],
               _sigma=(F, sigma, fitted, np.array([f["z_mm"] for f in fids])))
    return prog.placed(origin, rot, pl.scale), rec


def _replaced(sub, old, new):
    """A tile's (or the area's) program on the new placement."""
    return new if sub is old else sub.placed(new.board_origin_mm, new.rotation_deg, new.scale)


def _move_results(results, old, new, thresholds) -> None:
    """The dense figures' centroids (board frame) and offsets moved from
    placement ``old`` to ``new``, flagged again."""
    from microcal.inspect import Thresholds, flags_under

    for r in results:
        if not np.isfinite(r.centroid_x_mm):
            continue
        b = new.to_board(old.to_stage([r.centroid_x_mm, r.centroid_y_mm]))
        r.centroid_x_mm, r.centroid_y_mm = float(b[0]), float(b[1])
        r.offset_x_um = (r.centroid_x_mm - r.x_mm) * 1000.0
        r.offset_y_um = (r.centroid_y_mm - r.y_mm) * 1000.0
        r.offset_um = float(np.hypot(r.offset_x_um, r.offset_y_um))
        r.flags = flags_under(r, thresholds or Thresholds())


def _stage_record(reg, stage_um, where: str) -> tuple[dict, list]:
    """What the run takes as the stage's repeatability (the stated figure,
    else the registration's own), how the registration bears it out, and
    the warnings (:mod:`microcal.measure.stage_uncertainty`)."""
    from microcal.measure.stage_uncertainty import stage_consistency, stage_repeatability

    sig, dof = stage_repeatability(reg)
    noise = float(np.sqrt(np.mean(np.diag(reg.noise_cov_mm2)))) if np.isfinite(sig) else float("nan")
    rec = {"measured_um": None if not np.isfinite(sig) else round(1000.0 * sig, 3), "dof": dof,
           "registration_noise_um": None if not np.isfinite(noise) else round(1000.0 * noise, 4)}
    warnings = []
    if stage_um is not None:
        p = stage_consistency(reg, 1e-3 * stage_um)
        rec.update(repeatability_um=float(stage_um), source="given", p_consistent=None if not np.isfinite(p) else p)
        if np.isfinite(p) and p < 1e-3:
            warnings.append(f"{where}: the stage registration moved the images by {1000.0 * sig:.2f} um per axis "
                            f"({dof} degrees of freedom), more than a stage repeatable to {stage_um:g} um would "
                            f"(p = {p:.1g}): the stated repeatability is too small, or the images moved")
    elif dof > 0:
        rec.update(repeatability_um=1000.0 * sig, source=f"measured by the stage registration ({dof} degree(s) of "
                                                          "freedom)")
        if dof < 3:
            warnings.append(f"{where}: the stage's repeatability ({1000.0 * sig:.2f} um) is measured on "
                            f"{len(reg.shifts_mm)} images ({dof} degree(s) of freedom) and may be far off; give "
                            "--stage-repeat-um (or board.stage_repeat_um) from the stage's specification")
    else:
        rec.update(repeatability_um=float("nan"), source="unknown")
        warnings.append(f"{where}: the deposits' centre uncertainties do not hold the stage's repeatability "
                        "(not registered, and none given: --stage-repeat-um)")
    return rec, warnings


def _stage_share(res, reg, prog, z_board_mm: float, sigma_mm: float, thresholds, fiducials=None) -> None:
    """Add the stage errors' share to each cap-fit deposit's centre
    uncertainty (:func:`microcal.measure.stage_uncertainty.stage_uncertainty`)."""
    from microcal.inspect import add_stage_uncertainty
    from microcal.measure.stage_uncertainty import stage_uncertainty

    fitted = [r for r in res if r.method == "cap-fit"]
    if not fitted or not np.isfinite(sigma_mm):
        return
    xy = prog.to_stage(np.array([[r.centroid_x_mm, r.centroid_y_mm] for r in fitted]))
    u = stage_uncertainty(reg, xy, z_board_mm, sigma_mm, fiducials=fiducials)
    for r, uc in zip(fitted, u):
        add_stage_uncertainty(r, 1000.0 * float(uc), thresholds)


def _fit_area(dense: dict, imgs, cams, cams_fit, prog, ctx: dict) -> dict:
    """The cap fits of an area's deposits (:func:`fit_caps`, in place in
    ``dense["results"]``) with the registered cameras ``cams_fit``, and the
    calibration's share of their uncertainty."""
    import time

    t0 = time.perf_counter()
    res, hmap, tick, n = dense["results"], dense["hmap"], ctx["tick"], len(prog)
    blur_mm, blur_source, warnings = _board_blur(ctx["blur_mm"], ctx["cal"], cams[0], hmap.z_board_mm,
                                                 str(ctx["cam_name"]))
    warnings += [w for w in [(hmap.info.get("focus") or {}).get("warning")] if w]
    info: dict = {}
    fit_caps(res, imgs, cams_fit, prog, hmap.z_board_mm, ctx["thresholds"], cell_mm=ctx["cell_mm"], grid=hmap.grid,
             blur_mm=float(blur_mm), progress=lambda k: tick("fit", k / n), only=ctx.get("only"),
             ortho=ctx.get("ortho"), glare_highpass_mm=ctx.get("glare_highpass_mm"), info=info,
             board_slopes=(0.0, 0.0) if hmap.board_plane is None else tuple(hmap.board_plane[1:3]))
    fid = ctx.get("fiducials_mm")
    _stage_share(res, ctx["registration"], prog, hmap.z_board_mm, ctx["stage_mm"], ctx["thresholds"],
                 None if fid is None else fid[:3])
    cal_u, w = _calibration_share(res, ctx["cal"], ctx.get("all_cameras", cams), prog, hmap.z_board_mm,
                                  ctx["thresholds"], str(ctx["cam_name"]),
                                  None if fid is None else (np.c_[fid[0], fid[3]], fid[2]))
    # a fit whose covariance could not be had (its refit with it failed) is
    # judged on the plain volume window, as a dense figure is: said so
    bare = [r.id for r in res if r.method == "cap-fit" and not np.isfinite(r.volume_u_pct)]
    if bare:
        w = w + [f"{len(bare)} deposit(s) fitted without an uncertainty (ids {', '.join(map(str, bare[:10]))}"
                 f"{', ...' if len(bare) > 10 else ''}): judged on the plain volume window, no guard band"]
    return {"blur_warnings": warnings, "warnings": w, "calibration_uncertainty": cal_u, "blur_mm": blur_mm,
            "blur_source": blur_source, "glare": info.get("glare"), "fit_s": time.perf_counter() - t0}


def _calibration_share(res, cal, cams, prog, z_board_mm: float, thresholds, where: str,
                       fiducials_mm=None) -> tuple[str, list]:
    """Add the camera covariance's share to every cap-fit deposit's
    uncertainty (:mod:`microcal.measure.cal_uncertainty`; ``fiducials_mm``:
    the points the board was placed on, (n, 3), in the registered frame,
    and whether the placement fitted the board's scale);
    what was done and any warning."""
    from microcal.inspect import add_calibration_uncertainty
    from microcal.measure.cal_uncertainty import calibration_uncertainty, camera_block

    block = camera_block(getattr(cal, "covariance_json", None))
    if block is None:
        return "none", [f"{where} carries no covariance of its intrinsics and pose: the deposits' "
                        "uncertainties do not hold the calibration's share"]
    fitted = [r for r in res if r.method == "cap-fit"]
    if not fitted:
        return f"camera covariance ({len(block[0])} parameters)", []
    xy = prog.to_stage(np.array([[r.centroid_x_mm, r.centroid_y_mm] for r in fitted]))
    a = np.sqrt(np.array([r.area_mm2 for r in fitted]) / np.pi)
    h = 1e-3 * np.array([r.height_max_um for r in fitted])
    u_v, u_h, u_c = calibration_uncertainty(cams, block, xy, a, h, z_board_mm, with_centre=True,
                                            fiducials_mm=None if fiducials_mm is None else fiducials_mm[0],
                                            fiducial_scale=fiducials_mm is not None and fiducials_mm[1])
    for r, uv, uh, uc in zip(fitted, u_v, u_h, u_c):
        add_calibration_uncertainty(r, float(uv), 1000.0 * float(uh), thresholds, u_centre_um=1000.0 * float(uc))
    miss = [r.id for r, uv in zip(fitted, u_v) if not np.isfinite(uv)]
    warn = [f"{len(miss)} deposit(s) seen whole by fewer than two images have no calibration share in their "
            f"uncertainty (ids {', '.join(map(str, miss[:10]))}{', ...' if len(miss) > 10 else ''})"] if miss else []
    return f"camera covariance ({len(block[0])} parameters: {', '.join(block[0])})", warn


#: The board's blur over the camera's best (its dot-rim measurement,
#: camera.json ``blur``) from which the inspection warns, and from which it
#: refuses: on the bench (best 0.55 px) a board 0.3 mm off the focus plane
#: is blurred 1.5 x and read its 5 nl deposits at 2.0 / 4.1 % RMS (+ / -)
#: with a 50 % defect missed, one 0.6 mm off 2.4 x and read 31 / 79 % with
#: 4 / 51 false flags, one 1 mm off 3.8 x and read every deposit missing.
FOCUS_LIMITS = (1.3, 2.0)


def _camera_depth(cam, z_board_mm: float) -> float:
    """The depth (camera z, mm) of the board point under the camera's centre."""
    C = np.asarray(cam.C, float)
    return float((np.asarray(cam.R) @ (np.array([C[0], C[1], z_board_mm]) - C))[2])


def _in_focus(cal, cam, z_board_mm: float, where: str) -> dict | None:
    """How far out of focus the board is (the camera's blur table at its
    depth over the table's least, :data:`FOCUS_LIMITS`): ``{"ratio",
    "off_mm", "warning"}`` (``off_mm`` from the best focus along the
    axis), None without a table.

    Raises
    ------
    InputError
        The board blurred :data:`FOCUS_LIMITS` [1] x its best or more.
    """
    if cal.blur is None:
        return None
    depth = _camera_depth(cam, z_board_mm)
    curve = BlurCurve(cal.blur, where)
    # the best focus: the least blur over the plate's levels
    at, best = curve.best()
    off = depth - at
    s = curve.at(depth)[0]
    ratio = s / max(best, 1e-9)
    lies = f"{abs(off):.3f} mm {'nearer the camera than' if off < 0 else 'beyond'} the camera's best focus"
    if ratio >= FOCUS_LIMITS[1]:
        raise InputError(f"{where}: the board lies {lies} (camera depth "
                         f"{depth:.3f} mm), blurred {ratio:.1f} x its best ({s:.2f} px against {best:.2f} px, the "
                         f"calibration's dot-rim measurement): expected within {FOCUS_LIMITS[1]:g} x, the deposits "
                         "cannot be measured so far out of focus; refocus, or move the board's Z")
    warn = None if ratio < FOCUS_LIMITS[0] else (
        f"the board lies {lies}, blurred {ratio:.1f} x its best: the volumes "
        f"degrade out of focus (a bench board 0.3 mm off, 1.5 x, read its 5 nl deposits at 2-4 % RMS against "
        f"1.5 % in focus) and their uncertainties understate it")
    return {"ratio": round(float(ratio), 3), "off_mm": round(off, 4), "warning": warn}


def _board_blur(blur_mm, cal, cam, z_board_mm: float, where: str) -> tuple[float, str, list]:
    """The blur (mm) the cap fit corrects, where it came from and any
    warning: ``blur_mm`` when given, else the camera's dot-rim measurement
    at the board's depth (:func:`microcal.pipeline.blur.blur_at_depth`),
    else 0."""
    if blur_mm is not None:
        return float(blur_mm), "given" if blur_mm > 0 else "off", []
    if cal.blur is None:
        return 0.0, "none", [f"{where} carries no blur measurement (camera.json 'blur', written by "
                             "microcal calibrate on dot targets): the blur is not corrected and small deposits "
                             "read low; give --blur-um to correct it"]
    depth = _camera_depth(cam, z_board_mm)
    s_px, warn = blur_at_depth(cal.blur, depth, where=where)
    n = int(sum(cal.blur.get("n_dots") or [0]))
    src = (f"camera: {s_px:.3f} px at the board's depth {depth:.3f} mm, from {n} dot rims of the "
           "calibration images")
    return s_px * depth / float(cam.fx), src, [warn] if warn else []


def _ply(hmap, step: int = 2) -> bytes:
    X, Y = hmap.grid.xy()
    z = hmap.z_mm
    s = (slice(None, None, step), slice(None, None, step))
    P = np.stack([X[s].ravel(), Y[s].ravel(), z[s].ravel()], 1)
    P = P[np.all(np.isfinite(P), 1)].astype("<f4")
    head = ("ply\nformat binary_little_endian 1.0\ncomment microcal inspect: world (stage) frame, mm\n"
            f"element vertex {len(P)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    return head.encode("ascii") + P.tobytes()


def check_output_folder(out_dir, files=OUTPUT_FILES) -> Path:
    """``out_dir`` as a Path; InputError when it is a file or already holds
    one of ``files`` (default :data:`OUTPUT_FILES`; nothing a user has is
    overwritten)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    for f in files:
        if (out / f).exists():
            raise InputError(f"{out / f}: exists already; choose another --out folder (nothing was overwritten)")
    return out


def _placement_line(pl: dict) -> str:
    (x, y), (dx, dy) = pl["origin_stage_xy_mm"], pl["moved_um"]
    sc = f"scale {pl['scale_ppm']:+.0f} ppm, " if pl.get("scale_fitted") else ""
    return (f"origin ({x:.4f}, {y:.4f}) mm, rotation {pl['rotation_deg']:.4f} deg, {sc}from "
            f"{len(pl['fiducials'])} fiducial(s) ({', '.join(f['id'] for f in pl['fiducials'])}; residual RMS "
            f"{pl['residual_rms_um']:.2f} um); {dx:+.1f}, {dy:+.1f} um from the origin given")


def _stage_line(st: dict) -> str:
    r = st.get("repeatability_um")
    noise = st.get("registration_noise_um")
    return (f"repeatability {r:.2f} um per axis ({st['source']}) in the centres' u" if r is not None and np.isfinite(r)
            else "repeatability unknown: not in the centres' u") + \
        ("" if noise is None else f"; the registration's own noise {noise:.3f} um")


def write_outputs(out_dir, run: dict, meta: dict | None = None) -> dict:
    """Write :data:`OUTPUT_FILES` into ``out_dir`` atomically; an existing
    file is never overwritten (InputError)."""
    import tifffile

    from microcal.io import atomic_write, output_folder, write_json
    from microcal.report.inspection import height_png, inspection_html

    out = output_folder(check_output_folder(out_dir))
    res = run["results"]
    hmap = run["hmap"]
    rows = [r.to_dict() for r in res]
    plane = _board_plane_record(hmap)
    keys = [k for k in rows[0] if k != "flags"] + ["flags"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow([";".join(r["flags"]) if k == "flags" else r[k] for k in keys])
    with atomic_write(out / "deposits.csv", overwrite=False) as fh:
        fh.write(buf.getvalue())
    doc = {"model": "inspection", "version": 1, "summary": run["summary"],
           "grid": hmap.grid.to_dict(), "z_board_mm": hmap.z_board_mm, "board_plane": plane,
           "method": hmap.info.get("method"), "focus": hmap.info.get("focus"), "timing_s": run["timing_s"],
           "stage_correction_um": run.get("stage_correction_um"),
           **({"stage": run["stage"]} if run.get("stage") else {}),
           **({"tiles": run["tiles"]} if run.get("tiles") else {}),
           **({"grey_levels": run["grey_levels"]} if run.get("grey_levels") else {}),
           "blur_um": run.get("blur_um", 0.0), "blur_source": run.get("blur_source"),
           "glare_highpass_um": run.get("glare_highpass_um", 0.0), "glare": run.get("glare", "given"),
           "calibration_uncertainty": run.get("calibration_uncertainty"),
           "warnings": run.get("warnings", []),
           **({"placement": run["placement"]} if run.get("placement") else {}), **(meta or {}),
           "deposits": rows}
    write_json(out / "deposits.json", doc, overwrite=False)
    h = hmap.height_um
    tb = io.BytesIO()
    tifffile.imwrite(tb, h.astype(np.float32), metadata={"unit": "um", **hmap.grid.to_dict()})
    with atomic_write(out / "height_um.tiff", "wb", overwrite=False) as fh:
        fh.write(tb.getvalue())
    with atomic_write(out / "height.png", "wb", overwrite=False) as fh:
        fh.write(height_png(h))
    with atomic_write(out / "points.ply", "wb", overwrite=False) as fh:
        fh.write(_ply(hmap))
    page = inspection_html(h, hmap.grid, res, run["program"],
                           {"dataset": run.get("dataset"), "images": run.get("n_images"),
                            **({"grey levels": _grey_line(run["grey_levels"])} if run.get("grey_levels") else {}),
                            **({"board tilt": "{:.2f} / {:.2f} mrad about x / y (fitted on the bare board; the "
                                "heights are above that plane)".format(*plane["tilt_mrad"])}
                               if plane["fitted"] else {}),
                            **run["summary"]["flags"],
                            "blur corrected": f"{run.get('blur_um', 0.0):.2f} um ({run.get('blur_source')})",
                            "glare high-pass": _glare_line(run),
                            "calibration's share of u": run.get("calibration_uncertainty"),
                            **({"board placement": _placement_line(run["placement"])} if run.get("placement") else {}),
                            **({"stage": _stage_line(run["stage"])} if run.get("stage") else {}),
                            **({"warnings": " | ".join(run["warnings"])} if run.get("warnings") else {})})
    with atomic_write(out / "report.html", overwrite=False) as fh:
        fh.write(page)
    return {f: str(out / f) for f in OUTPUT_FILES}
