"""Do the board images move as their stage positions say?

The inspection places the camera of each board image at the calibrated
centre moved by the stage (the normal case: the stage moves the camera in
x-y).  A stage that moves the board under a fixed camera instead reads the
other way round, and one whose axes are swapped against the camera's
reads its x as y: either way every view is misplaced by millimetres, the
stereo matches nothing, and every deposit reads as garbage with nothing to
say why (a board with its stage positions negated read 198 % off at every
deposit, each one flagged).

:func:`motion_scores` tests that directly, before any reconstruction: for
the nearest pair of images it predicts, under each reading of the stage
(:data:`READINGS`), where a board point between the two views appears in
each image, and scores how well the images agree there (the largest
normalised cross-correlation of a patch of one image over the other within
the shift a +-2 mm error of the board's depth gives, on images reduced to
some 500 px or more a side, 4 x 4 at most).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["READINGS", "Motion", "Reduced", "motion_scores", "neighbour_scores", "same_pictures"]

#: The smallest patch (half its side, in reduced pixels) a pair is scored on.
MIN_HALF = 16

#: Half the side of the patch a pair is scored on, in the images' own
#: pixels (2.3 mm of the bench's board; 48 px of the 2048 x 2048 images
#: reduced 4 x 4): as much board whatever the reduction, so a smaller
#: image's patch holds several deposits, not one.  At 48 reduced pixels
#: whatever the factor, a 768 x 768 board (not reduced: 0.6 mm, one
#: deposit of the 1.5 mm grid) scored a stage read with y negated 0.67
#: where it put the board and 0.88 as given, and 0.71-0.76 against
#: 0.86-0.90 with the board 1 mm above or below the focus (its blur
#: blending one deposit into the next): too close to stop it; now every
#: wrong reading 0.16-0.18 against 0.99 (the bench's 2048 x 2048 boards:
#: 48 reduced pixels, as before).
HALF_PX = 192

#: The readings of the stage tested: the matrix that takes the stage
#: move between two images as given to the camera's move under it.
READINGS = {
    "as given": np.eye(2),
    "x and y negated": -np.eye(2),
    "x negated": np.diag([-1.0, 1.0]),
    "y negated": np.diag([1.0, -1.0]),
    "x and y swapped": np.array([[0.0, 1.0], [1.0, 0.0]]),
}


def _nearest_pairs(cameras) -> list:
    """The nearest pair of images whose stage move is mostly along x, and
    the nearest mostly along y (those there are)."""
    C = np.array([np.asarray(c.C, float)[:2] for c in cameras])
    best = {0: (np.inf, None), 1: (np.inf, None)}
    for i in range(len(C)):
        for j in range(i + 1, len(C)):
            d = C[j] - C[i]
            n = float(np.hypot(*d))
            if n < 1e-6:
                continue
            ax = int(abs(d[1]) > abs(d[0]))
            if n < best[ax][0]:
                best[ax] = (n, (i, j))
    return [p for _, p in best.values() if p is not None]


def _small(image, factor: int) -> np.ndarray:
    import cv2

    a = np.asarray(image, np.float32)
    h, w = a.shape[0] // factor, a.shape[1] // factor
    return cv2.resize(a[:h * factor, :w * factor], (w, h), interpolation=cv2.INTER_AREA)


class Reduced:
    """The board images reduced by ``factor`` (default: to some 500 px or
    more a side, 4 x 4 at most), each when first asked for: what
    :func:`motion_scores` and :func:`neighbour_scores` compare; pass one
    to both and each image is reduced once."""

    def __init__(self, images, factor: int | None = None):
        self.images = images
        self.factor = max(1, min(4, min(np.asarray(images[0]).shape[:2]) // 500)) if factor is None else int(factor)
        self._small: dict = {}

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, k: int) -> np.ndarray:
        if k not in self._small:
            self._small[k] = _small(self.images[k], self.factor)
        return self._small[k]


def _reduced(images, factor) -> Reduced:
    return images if isinstance(images, Reduced) else Reduced(images, factor)


#: Where the patch at the point between two cameras is plain (grey levels
#: spreading by less than :data:`MIN_PATCH_SD`), the points tried instead,
#: across the baseline in units of the patch's side (a 3 x 3 board of
#: 768 x 768 crops had bare mask there on both of its nearest pairs and
#: scored 0.22 as given, its diagonal pairs 0.98-0.99; on a small image
#: the patch is cut to what it leaves room for, and the larger steps leave it).
ACROSS = (0.25, -0.25, 0.5, -0.5, 1.0, -1.0, 2.0, -2.0)


def _score(small_i, small_j, cam_i, cam_j, z_mm: float, dz_mm: float, factor: int, half: int,
           min_sd: float = 1e-3) -> tuple[float, float]:
    """The best normalised cross-correlation of image j's patch at the
    point between the two cameras at ``Z = z_mm`` with image i near where
    that point appears in it (within the shift of +-``dz_mm`` of depth);
    where that patch is plain, at the first point across the baseline
    (:data:`ACROSS`) whose patch is not: ``(score, the scored patch's
    grey-level sd)``; the score NaN where the patch or the search leaves
    an image, or the patch's grey levels spread by less than ``min_sd``."""
    mid = 0.5 * (np.asarray(cam_i.C, float)[:2] + np.asarray(cam_j.C, float)[:2])
    b = np.asarray(cam_j.C, float)[:2] - np.asarray(cam_i.C, float)[:2]
    across = np.array([-b[1], b[0]]) / max(float(np.hypot(*b)), 1e-12)
    # a patch's side on the board (mm): its pixels at the cameras' distance
    side = 2 * half * factor * float(cam_j.C[2] - z_mm) / float(cam_j.K[0, 0])
    # the patch cut from j, then from i (searched in the other): an image
    # whose texture lies elsewhere (one rotated 180 deg against the other)
    # may be plain at every point j's patch is tried
    first = None
    for a, b, ca, cb in ((small_i, small_j, cam_i, cam_j), (small_j, small_i, cam_j, cam_i)):
        for t in (0.0,) + ACROSS:
            s, sd = _score_at(a, b, ca, cb, mid + t * side * across, z_mm, dz_mm, factor, half, min_sd)
            if first is None:
                first = (s, sd)
                if not np.isfinite(sd):
                    return first
            if np.isfinite(sd) and sd >= MIN_PATCH_SD:
                return s, sd
    return first


def _score_at(small_i, small_j, cam_i, cam_j, xy, z_mm: float, dz_mm: float, factor: int, half: int,
              min_sd: float) -> tuple[float, float]:
    """:func:`_score` at the board point ``xy``: ``(score, the patch's grey-
    level sd)``, ``(NaN, NaN)`` where the patch or the search leaves an
    image."""
    import cv2

    P = np.array([[xy[0], xy[1], z] for z in (z_mm - dz_mm, z_mm, z_mm + dz_mm)])
    ui = np.asarray(cam_i.project(P, on_fail="nan"), float) / factor
    uj = np.asarray(cam_j.project(P, on_fail="nan"), float) / factor
    if not (np.all(np.isfinite(ui)) and np.all(np.isfinite(uj))):
        return float("nan"), float("nan")
    # the patch of j at the point; the search in i around it, as wide as the
    # depth's range moves the point between the two images, and 4 px on
    d = (ui - ui[1]) - (uj - uj[1])
    r = int(np.ceil(np.max(np.abs(d)))) + 4
    cj, ci = np.round(uj[1]).astype(int), np.round(ui[1]).astype(int)
    hj, wj = small_j.shape
    hi, wi = small_i.shape
    # the patch as large as both images leave room for, up to `half`
    room = min(cj[0], wj - 1 - cj[0], cj[1], hj - 1 - cj[1], ci[0] - r, wi - 1 - ci[0] - r, ci[1] - r,
               hi - 1 - ci[1] - r)
    half = min(half, int(room))
    if half < MIN_HALF:
        return float("nan"), float("nan")
    tpl = small_j[cj[1] - half:cj[1] + half, cj[0] - half:cj[0] + half]
    sd = float(tpl.std())
    if sd < min_sd:
        return float("nan"), sd
    area = small_i[ci[1] - half - r:ci[1] + half + r, ci[0] - half - r:ci[0] + half + r]
    return float(cv2.matchTemplate(area, tpl, cv2.TM_CCOEFF_NORMED).max()), sd


class Motion(NamedTuple):
    """What :func:`motion_scores` finds: the pairs scored, each reading's
    score, and each reading's score on patches with texture to tell
    (:data:`MIN_PATCH_SD`; NaN where a pair's patch is plainer): the
    evidence that a reading is wrong."""

    pairs: list
    scores: dict
    textured: dict


def motion_scores(images, cameras, z_mm: float = 0.0, dz_mm: float = 2.0, factor: int | None = None,
                  half: int | None = None, min_sd: float = 1e-3) -> Motion:
    """How well the board images agree where each reading of the stage
    (:data:`READINGS`) puts the board (module docstring), on the nearest
    pair along x and the nearest along y (:class:`Motion`), each score
    the smaller of the pairs' correlations (in [-1, 1]; NaN where a
    reading puts the point outside an image), in one pass for
    ``scores`` and ``textured``.  On a pair along x alone the readings
    that differ only in y tie.  ``cameras``: the images' cameras placed
    as given (the same R); the board is looked for within ``z_mm +-
    dz_mm``.  ``min_sd``: a plainer patch scores NaN in ``scores``."""
    pairs = _nearest_pairs(cameras)
    small = _reduced(images, factor)
    half = HALF_PX // small.factor if half is None else int(half)
    out = {name: float("inf") for name in READINGS}
    tex = dict(out)

    def least(old, s):
        return float("nan") if not np.isfinite(s) or np.isnan(old) else min(old, s)

    for i, j in pairs:
        ci, cj = cameras[i], cameras[j]
        base = np.asarray(cj.C, float)[:2] - np.asarray(ci.C, float)[:2]
        for name, M in READINGS.items():
            C = np.asarray(cj.C, float).copy()
            C[:2] = np.asarray(ci.C, float)[:2] + M @ base
            s, sd = _score(small[i], small[j], ci, cj.with_pose(cj.R, C), z_mm, dz_mm, small.factor, half, min_sd)
            out[name] = least(out[name], s)
            tex[name] = least(tex[name], s if sd >= MIN_PATCH_SD else float("nan"))
    return Motion(pairs, {} if not pairs else out, {} if not pairs else tex)


#: The least grey-level spread (sd, DN) of a patch that
#: :func:`neighbour_scores` counts as evidence: a plain patch (bare mask)
#: correlates poorly wherever it is.
MIN_PATCH_SD = 4.0


def _neighbour_pairs(cameras) -> list:
    """Every pair of images no farther apart than 1.5 x the nearer of the
    two's nearest neighbour (on a grid: the row, the column, the diagonal)."""
    C = np.array([np.asarray(c.C, float)[:2] for c in cameras])
    n = len(C)
    D = np.hypot(*(C[:, None] - C[None, :]).transpose(2, 0, 1))
    np.fill_diagonal(D, np.inf)
    near = D.min(axis=1)
    return [(i, j) for i in range(n) for j in range(i + 1, n)
            if np.isfinite(D[i, j]) and D[i, j] <= 1.5 * min(near[i], near[j]) + 1e-9]


def neighbour_scores(images, cameras, z_mm: float = 0.0, dz_mm: float = 2.0, factor: int | None = None,
                     half: int | None = None) -> dict:
    """How well each pair of neighbouring images (:func:`_neighbour_pairs`)
    agrees where their stage positions as given put the board (the score
    of :func:`motion_scores`): ``{(i, j): score}``, NaN where the patch
    leaves an image or is too plain to tell (:data:`MIN_PATCH_SD`).  An
    image in another's place (the images' order against their stage
    positions) agrees with none of its neighbours, the others with theirs."""
    small = _reduced(images, factor)
    half = HALF_PX // small.factor if half is None else int(half)
    out = {}
    for i, j in _neighbour_pairs(cameras):
        out[(i, j)] = _score(small[i], small[j], cameras[i], cameras[j], z_mm, dz_mm, small.factor, half,
                             min_sd=MIN_PATCH_SD)[0]
    return out


def same_pictures(images, cameras, factor: int | None = None, min_corr: float = 0.995) -> list:
    """The pairs of neighbouring images (:func:`_neighbour_pairs`) that are
    one picture, pixel for pixel (reduced, correlated at no shift to
    ``min_corr`` or more), though their stage positions differ: a file
    copied twice, or a camera that handed over its last frame again.  The
    board moves under the camera between them, so two pictures of it agree
    at no shift only as far as the plain parts of the board do."""
    small = _reduced(images, factor)
    norm: dict = {}

    def standard(k):
        # each image's grey levels as z-scores, once (None: a plain image)
        if k not in norm:
            a = np.asarray(small[k], np.float64).ravel()
            sd = a.std()
            norm[k] = None if sd < 1e-6 else (a - a.mean()) / sd
        return norm[k]

    out = []
    for i, j in _neighbour_pairs(cameras):
        a, b = standard(i), standard(j)
        if a is None or b is None or a.shape != b.shape:
            continue
        if float(np.mean(a * b)) >= min_corr:
            out.append((i, j))
    return out
