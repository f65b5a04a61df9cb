"""The board's fiducial marks in the board images, and where they lie on the
stage: each mark (a bright copper disc on the darker solder mask, with a
clearance free of other copper around it) is looked for within
``search_mm`` of where the program's placement puts it, in every image
that sees it; its outline's centre is measured to a
fraction of a pixel (:func:`microcal.detect.centres.refine_markers`, the
ellipse fit of the half-contrast outline) and triangulated from the images
that see it (the camera layer), with the bias of a disc's outline centre
against its projected centre removed (the outline is sampled through the
camera model: :func:`microcal.camera.triangulate.remove_outline_bias`).

What the placement is for: the program lists the deposits in the board
frame, and a board clamped in a printer sits some 0.1 mm and a fraction of
a degree from where it was meant to; every offset the inspection reports
is measured from the placement the fiducials give
(:func:`microcal.targets.board.fit_placement`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microcal.errors import InputError

__all__ = ["FiducialFix", "locate_fiducials"]


@dataclass
class FiducialFix:
    """One fiducial found: its id, programmed board position, measured stage
    position and height (mm), the images it was measured in and the RMS of
    its reprojection over them (px)."""

    id: str
    board_xy_mm: tuple
    stage_xy_mm: tuple
    z_mm: float
    views: list
    rms_px: float

    def to_dict(self) -> dict:
        return {"id": self.id, "board_xy_mm": list(self.board_xy_mm), "stage_xy_mm": list(self.stage_xy_mm),
                "z_mm": self.z_mm, "views": list(self.views), "rms_px": self.rms_px}


def _px_per_mm(cam, P) -> float:
    uv = cam.project(np.array([P, P + (0.1, 0.0, 0.0)]), on_fail="nan")
    return float(np.hypot(*(uv[1] - uv[0]))) / 0.1


def _find_in_image(image, cam, P, r_mm: float, search_mm: float):
    """The fiducial's outline centre (px) in one image, or ``(None, why)``;
    ``None, None`` when the image does not see the disc where the program
    puts it."""
    import cv2

    from microcal.detect.centres import refine_markers

    uv0 = cam.project(np.asarray(P, float)[None], on_fail="nan")[0]
    if not np.all(np.isfinite(uv0)):
        return None, None
    s = _px_per_mm(cam, np.asarray(P, float))
    r_px = r_mm * s
    half = int(np.ceil((search_mm + 1.6 * r_mm) * s)) + 6
    h, w = image.shape[:2]
    # the image sees the fiducial when its disc where the program puts it
    # (grown by a fifth and 4 px) is inside; the search area is cut at the
    # image's border (a disc cut by it is not taken)
    e = 1.2 * r_px + 4
    if uv0[0] - e < 0 or uv0[1] - e < 0 or uv0[0] + e > w - 1 or uv0[1] + e > h - 1:
        return None, None
    uc, vc = int(round(uv0[0])), int(round(uv0[1]))
    u0, v0 = max(0, uc - half), max(0, vc - half)
    crop = np.asarray(image[v0:min(h, vc + half + 1), u0:min(w, uc + half + 1)], np.float32)
    sm = cv2.GaussianBlur(crop, (0, 0), 1.0)
    lo, hi = np.percentile(sm, [1, 99.5])
    if not hi - lo > 10.0:
        return None, "no contrast in the search area"
    b8 = np.clip((sm - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    _, bw = cv2.threshold(b8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, lab, stats, cen = cv2.connectedComponentsWithStats(bw, connectivity=8)
    a0 = np.pi * r_px * r_px
    best, why = None, f"no bright disc of {2000 * r_mm:.0f} um"
    for k in range(1, n):
        x, y, bw_, bh_, area = stats[k]
        if x == 0 or y == 0 or x + bw_ >= crop.shape[1] or y + bh_ >= crop.shape[0]:
            continue
        if not (0.6 * a0 <= area <= 1.6 * a0 and 0.8 < bw_ / max(bh_, 1) < 1.25):
            continue
        d = float(np.hypot(*(cen[k] + (u0, v0) - uv0)))
        if d > search_mm * s + 0.3 * r_px:
            why = f"the nearest bright disc of that size lies {d / s:.2f} mm away"
            continue
        if best is None or d < best[0]:
            best = (d, k)
    if best is None:
        return None, why
    k = best[1]
    x, y, bw_, bh_, _ = stats[k]
    sub = refine_markers(crop, np.array([[x, y, bw_, bh_]], float), cen[k][None].astype(float), blur_px=1.5)
    uv = sub.uv_ellipse[0]
    ax = sub.axes_px[0]
    if not (np.all(np.isfinite(uv)) and np.all(np.abs(ax / (2 * r_px) - 1) < 0.2)):
        return None, f"the disc found is not round or not {2000 * r_mm:.0f} um across"
    return uv + (u0, v0), None


def _outline_centre(cam, X, rho: float, n: int = 180) -> np.ndarray:
    """The centre (px) of the ellipse fitted to the image of the horizontal
    circle of radius ``rho`` (mm) about ``X``, sampled through the camera."""
    from microcal.detect.centres import conic_to_ellipse, fit_ellipse

    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    P = np.asarray(X, float) + rho * np.stack([np.cos(t), np.sin(t), np.zeros(n)], 1)
    con = fit_ellipse(cam.project(P, on_fail="nan"))
    el = None if con is None else conic_to_ellipse(con)
    return cam.project(np.asarray(X, float)[None], on_fail="nan")[0] if el is None else np.asarray(el[0], float)


def locate_fiducials(images, cameras, fiducials, to_stage, z_mm: float, *, search_mm: float = 0.5,
                     names=None) -> list[FiducialFix]:
    """Find every fiducial of ``fiducials`` (:class:`microcal.targets.board.Fiducials`)
    in the images, near ``to_stage(board xy)`` at the board plane ``Z =
    z_mm`` (the program's placement as given; ``search_mm``: how far off it
    may lie), and measure its stage position.

    A fiducial seen by two or more images is triangulated from them; one
    seen by a single image is placed where that image's ray meets the plane
    of the others' heights (``z_mm`` when none has two).  InputError (one
    line, naming the fiducial and the images) when no image sees where a
    fiducial should be, it is not found in any, or its images disagree by
    more than a pixel."""
    from microcal.camera.triangulate import remove_outline_bias, triangulate

    names = [f"image {k}" for k in range(len(images))] if names is None else list(names)
    Rs = np.stack([c.R for c in cameras])
    Cs = np.stack([c.C for c in cameras])
    found = []
    for j, fid in enumerate(fiducials.ids):
        r_mm = 0.5e-3 * float(fiducials.diameter_um[j])
        P = np.r_[np.asarray(to_stage(fiducials.xy_mm[j]), float), float(z_mm)]
        uv, views, why, whole = [], [], [], []
        for k, (im, cam) in enumerate(zip(images, cameras)):
            q, reason = _find_in_image(im, cam, P, r_mm, search_mm)
            if q is None and reason is None:
                continue
            whole.append(names[k])
            if q is None:
                why.append(f"{names[k]}: {reason}")
                continue
            uv.append(q)
            views.append(k)
        where = f"fiducial {fid!r} (board {fiducials.xy_mm[j].tolist()} mm, stage {np.round(P[:2], 3).tolist()} mm)"
        if not whole:
            raise InputError(f"{where}: no image sees it; check the board origin and the fiducials' "
                             "coordinates")
        if not uv:
            raise InputError(f"{where}: not found within {search_mm:g} mm of its programmed position "
                             f"({'; '.join(why)}); check the board origin, or widen --fiducial-search-mm")
        found.append((fid, j, r_mm, np.array(uv), views))

    def undistorted(k, q):
        c = cameras[k]
        return c.distortion.undistort(c.pixel_to_normalised(np.asarray(q, float).reshape(-1, 2)), on_fail="nan")

    def project(img, X, rho):
        if rho is None:
            return np.array([cameras[k].project(x[None], on_fail="nan")[0] for k, x in zip(img, X)])
        return np.array([_outline_centre(cameras[k], x, r) for k, x, r in zip(img, X, rho)])

    out: list = [None] * len(found)
    two = [n for n, f in enumerate(found) if len(f[4]) >= 2]
    if two:
        img = np.concatenate([found[n][4] for n in two])
        pt = np.concatenate([[m] * len(found[n][4]) for m, n in enumerate(two)])
        uv = np.concatenate([found[n][3] for n in two])
        rho = np.array([found[n][2] for n in two])

        def tri(u):
            xy = np.concatenate([undistorted(k, q) for k, q in zip(img, u)])
            return triangulate(Rs, Cs, img, pt, xy, len(two))

        X, _ = remove_outline_bias(tri, project, img, pt, uv, rho)
        for m, n in enumerate(two):
            out[n] = X[m]
    zs = [out[n][2] for n in two]
    z_plane = float(np.median(zs)) if zs else float(z_mm)
    for n, (fid, j, r_mm, uv, views) in enumerate(found):
        if out[n] is not None:
            continue
        # one image: its ray through the outline centre less the bias, on the plane
        k, q = views[0], uv[0]
        X = np.r_[np.asarray(to_stage(fiducials.xy_mm[j]), float), z_plane]
        for _ in range(3):
            b = _outline_centre(cameras[k], X, r_mm) - cameras[k].project(X[None], on_fail="nan")[0]
            xn = undistorted(k, q - b)[0]
            d = cameras[k].R.T @ np.r_[xn, 1.0]
            X = cameras[k].C + d * (z_plane - cameras[k].C[2]) / d[2]
        out[n] = X
    fixes = []
    for n, (fid, j, r_mm, uv, views) in enumerate(found):
        X = out[n]
        pred = np.array([_outline_centre(cameras[k], X, r_mm) for k in views])
        rms = float(np.sqrt(np.mean(np.sum((pred - uv) ** 2, axis=1))))
        if not np.all(np.isfinite(X)) or rms > 1.0:
            raise InputError(f"fiducial {fid!r}: the images {', '.join(names[k] for k in views)} disagree on "
                             f"where it lies (reprojection {rms:.2f} px RMS; expected < 1 px): another bright "
                             "disc near it, or a wrong fiducial list")
        fixes.append(FiducialFix(str(fid), tuple(map(float, fiducials.xy_mm[j])), (float(X[0]), float(X[1])),
                                 float(X[2]), [names[k] for k in views], rms))
    return fixes
