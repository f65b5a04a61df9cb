"""The image side of targets whose levels have their own lattices (a
different pitch per level): which detected dots belong to which level, and
one grown lattice per level.

The dots of such a target do not form one lattice in the image, so
:func:`~microcal.correspond.assign.grow_lattice` cannot walk them at once.
Each dot's moment ellipse gives the local image metric of the target plane
(a disc of diameter d images as ``L L^T (d/2)^2`` under the local affine map
``L``), so the distance between two image dots can be read in millimetres
of the target plane, whatever the view's obliquity. Levels are taken in
order of increasing pitch: the dots joined by steps of that level's pitch
(within ``tol``) form a graph, its largest connected component grows the
level's lattice, and the dots it places are removed before the next level.
Steps between dots of one level carry no parallax, so an oblique view
separates the levels as well as a frontal one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from microcal.errors import CorrespondenceError

__all__ = ["LevelSplit", "split_levels"]


@dataclass
class LevelSplit:
    """One level's dots in an image.

    Attributes
    ----------
    level : int
        Index of the target level (:class:`microcal.targets.layout.LevelLattice`).
    index : (n,) int
        Rows of the dots given to :func:`split_levels` that belong to the level.
    lattice : Lattice
        Grown over ``uv[index]`` (its rows follow ``index``).
    """

    level: int
    index: np.ndarray
    lattice: object


def _metric_inverse(axes_px, angle_deg):
    """Inverse shape matrices ``(N, 2, 2)`` of the dots' moment ellipses."""
    t = np.radians(np.asarray(angle_deg, float))
    c, s = np.cos(t), np.sin(t)
    ia2 = 1.0 / (0.5 * np.asarray(axes_px[:, 0], float)) ** 2
    ib2 = 1.0 / (0.5 * np.asarray(axes_px[:, 1], float)) ** 2
    return np.stack([np.stack([ia2 * c * c + ib2 * s * s, (ia2 - ib2) * c * s], -1),
                     np.stack([(ia2 - ib2) * c * s, ia2 * s * s + ib2 * c * c], -1)], -2)


def _pitch_graph(uv, Einv, rows, pitch_mm, radius_mm, tol):
    """Pairs of ``rows`` whose distance, read in mm through the dots' ellipses
    (dots of radius ``radius_mm``), is ``pitch_mm`` within ``tol``."""
    sub = uv[rows]
    major = float(np.sqrt(1.0 / np.min(np.linalg.eigvalsh(np.median(Einv[rows], axis=0)))))
    r_px = (1.0 + 2 * tol) * pitch_mm / radius_mm * major
    pairs = np.array(sorted(cKDTree(sub).query_pairs(r_px)), dtype=np.int64).reshape(-1, 2)
    if not len(pairs):
        return pairs
    w = sub[pairs[:, 1]] - sub[pairs[:, 0]]
    E = 0.5 * (Einv[rows[pairs[:, 0]]] + Einv[rows[pairs[:, 1]]])
    d_mm = radius_mm * np.sqrt(np.einsum("ni,nij,nj->n", w, E, w))
    return pairs[np.abs(d_mm / pitch_mm - 1.0) < tol]


def split_levels(uv, axes_px, angle_deg, layout, grow, *, tol: float = 0.08, grow_tol: float = 0.33,
                 name: str = "<image>") -> list:
    """Split an image's dots into the target's levels and grow each level's lattice.

    Parameters
    ----------
    uv : (N, 2) dot centres, px
    axes_px : (N, 2) major, minor axis lengths of the dots' ellipses
    angle_deg : (N,) their major-axis directions
    layout : TargetLayout
        With ``level_lattices`` (:func:`microcal.targets.layout.describe`).
    grow : callable
        :func:`~microcal.correspond.assign.grow_lattice` (passed in: the
        assignment imports this module).
    tol : float
        Relative tolerance of a step's length against the level's pitch.
    grow_tol : float
        :func:`~microcal.correspond.assign.grow_lattice` tolerance.

    Returns
    -------
    list of LevelSplit
        The levels seen (at least 4 dots), in order of increasing pitch.

    Raises
    ------
    CorrespondenceError
        The dots' ellipses are missing, or no level is seen.
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    axes_px = np.asarray(axes_px, float).reshape(-1, 2)
    if not np.all(np.isfinite(axes_px)) or np.any(axes_px <= 0):
        raise CorrespondenceError(f"{name}: the target's levels have their own lattices; telling them apart needs "
                                  "each dot's ellipse (axes_px, angle_deg) from detection")
    Einv = _metric_inverse(axes_px, angle_deg)
    left = np.arange(len(uv))
    out = []
    for ll in sorted(layout.level_lattices, key=lambda t: t.d_nn_mm):
        if len(left) < 4:
            break
        pairs = _pitch_graph(uv, Einv, left, ll.d_nn_mm, 0.5 * ll.dot_diameter_mm, tol)
        if len(pairs) < 3:
            continue
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(left), len(left)))
        ncomp, lab = connected_components(g, directed=False)
        deg = np.bincount(pairs.ravel(), minlength=len(left))
        sizes = np.bincount(lab[deg >= 2], minlength=ncomp)
        best = int(np.argmax(sizes))
        members = left[(lab == best) & (deg >= 1)]  # a corner dot of the view may have one step only
        if len(members) < 4:
            continue
        try:
            lat = grow(uv[members], tol=grow_tol)
        except CorrespondenceError:
            continue
        idx = members[lat.mask]
        out.append(LevelSplit(level=int(ll.level), index=members, lattice=lat))
        left = np.setdiff1d(left, idx)
    if not out:
        raise CorrespondenceError(f"{name}: no level of the target's lattices found among the dots")
    return out
