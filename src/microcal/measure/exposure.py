"""The board images' exposure, made equal before anything is matched.

A camera's gain or exposure, or the light, can differ between stage
positions (auto-exposure, a flickering or drifting lamp).  The dense
refinement normalises its windows and the cap fit has a gain and offset
per view, but StereoSGBM, the board-plane test and the starts they give do
not: the bench's board 0 with one image 1.25 x brighter (+10 DN) and
another 0.8 x read 65 % RMS off, 89 of its 104 good deposits flagged.

:func:`exposure` measures each image's gain and offset against the
others where they see the same board: on every pair of views resampled
onto the board at a coarse scale (cells of some 16 pixels), the quantiles
of the grey levels both see (5 % to 95 %) are compared, which a small
misregistration (the board's depth is not known yet) leaves alone; the
pairs' ratios are then solved for one gain and offset per image (the
gains' geometric mean 1, the offsets' mean 0).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["exposure"]

#: The quantiles compared (%).
QUANTILES = np.arange(5.0, 96.0, 5.0)


def exposure(images, cameras, z_mm: float = 0.0, px_per_cell: int = 16, min_cells: int = 400):
    """Per image ``(gain, offset)`` such that ``(image - offset) / gain``
    have one exposure (module docstring): two (n,) arrays, ones and zeros
    for images no other overlaps; and the pairs used."""
    import cv2

    from microcal.measure.stereo import _overlap, _prefilter, grid_for, view_ortho

    n = len(images)
    fpx = 0.5 * float(cameras[0].K[0, 0] + cameras[0].K[1, 1])
    cell = px_per_cell * float(cameras[0].C[2] - z_mm) / fpx
    grid = grid_for(cameras, z_mm, cell)
    views = [view_ortho(_prefilter(im, cam, cell, z_mm), cam, grid, z_mm) for im, cam in zip(images, cameras)]
    rows = []   # (i, j, log a_ij, b_ij): I_j = a_ij I_i + b_ij on the same board
    for i in range(n):
        for j in range(i + 1, n):
            sl = _overlap(views[i], views[j])
            if sl is None:
                continue
            (oi, mi), (oj, mj) = views[i].cut(sl), views[j].cut(sl)
            # cells both see, two cells in from either edge
            both = cv2.erode((mi & mj).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            if both.sum() < min_cells:
                continue
            qi, qj = (np.percentile(o[both], QUANTILES) for o in (oi, oj))
            if np.ptp(qi) < 1e-6 or np.ptp(qj) < 1e-6:
                continue
            a, b = np.polyfit(qi, qj, 1)
            if a > 0:
                rows.append((i, j, math.log(a), b))
    gain, offset = np.ones(n), np.zeros(n)
    if not rows:
        return gain, offset, []
    # log a_j - log a_i = log a_ij, the mean of the log gains 0 (least squares)
    A = np.zeros((len(rows) + 1, n))
    for k, (i, j, _, _) in enumerate(rows):
        A[k, i], A[k, j] = -1.0, 1.0
    A[-1] = 1.0
    g = np.linalg.lstsq(A, np.r_[[la for _, _, la, _ in rows], 0.0], rcond=None)[0]
    gain = np.exp(g)
    # b_ij = b_j - a_ij b_i, the mean offset 0
    B = np.zeros((len(rows) + 1, n))
    for k, (i, j, la, _) in enumerate(rows):
        B[k, i], B[k, j] = -math.exp(la), 1.0
    B[-1] = 1.0
    offset = np.linalg.lstsq(B, np.r_[[b for _, _, _, b in rows], 0.0], rcond=None)[0]
    return gain, offset, [(i, j) for i, j, _, _ in rows]
