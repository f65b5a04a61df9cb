"""The 2D-3D correspondences of one image (:class:`Correspondences`): the
typed value that flows from the correspondence stage to calibration and
evaluation, and back from a correspondences file.

It sits in the camera layer, below both the stage that makes it
(:mod:`microcal.correspond`) and those that use it (:mod:`microcal.calibrate`,
:mod:`microcal.measure`), so neither has to import the other.  JSON is for
the edges only: :meth:`Correspondences.to_dict` / :meth:`~Correspondences.from_dict`
give the ``microcal correspond`` format (one image of ``{"images": [...]}``).

Examples
--------
>>> import numpy as np
>>> c = Correspondences("a.png", np.array([3, 5]), np.array([[10.0, 20.0], [30.0, 40.0]]), np.zeros((2, 3)))
>>> c.uv_corrected.tolist(), c.kind.tolist()      # no pre-correction: the observed points
([[10.0, 20.0], [30.0, 40.0]], ['dot', 'dot'])
>>> Correspondences.from_dict(c.to_dict()).ids.tolist()
[3, 5]
>>> Correspondences("b.png", np.array([1]), np.zeros((2, 2)), np.zeros((2, 3)))
Traceback (most recent call last):
...
microcal.errors.InputError: b.png: ids (1), uv (2) and xyz (2) differ in length
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any

import numpy as np

from microcal.errors import InputError

__all__ = ["Correspondences", "as_correspondences"]


@dataclass(frozen=True, eq=False)
class Correspondences:
    """2D-3D correspondences of one image.

    Attributes
    ----------
    path : str or None
    ids : (N,) int
        Target marker ids.
    uv : (N, 2) float
        Observed centres, px.
    xyz : (N, 3) float
        Nominal target coordinates, mm.
    uv_corrected : (N, 2) float
        Pre-corrected centres, px (start values only); ``uv`` when the image
        was not pre-corrected.
    kind : (N,) str
        ``"dot"``, ``"square"``, ``"triangle"`` or ``"cross"`` (default dot).
    axes_px : (N, 2) float
        Major, minor axis lengths carried from detection (NaN when unknown).
    angle_deg : (N,) float
        Ellipse angle carried from detection (NaN when unknown).
    n_markers : int
        Markers given to the assignment.
    n_dropped : int
        Markers the checks removed (not assigned).
    lattice_residual_px : float
        RMS residual of the global polynomial check, px.
    info : dict
        Anything else (orientation, origin, checks).
    diameter_mm : (N,) float or None
        Circle diameter per point (conic model), when known.
    stage_xy_mm : (2,) tuple or None
        Stage position of the image (from the dataset manifest).
    role : str or None
        The image's role in its dataset (``"calibration"``, ``"evaluation"``...).
    """

    path: str | None
    ids: np.ndarray
    uv: np.ndarray
    xyz: np.ndarray
    uv_corrected: np.ndarray | None = None
    kind: np.ndarray | None = None
    axes_px: np.ndarray | None = None
    angle_deg: np.ndarray | None = None
    n_markers: int = 0
    n_dropped: int = 0
    lattice_residual_px: float = float("nan")
    info: dict = field(default_factory=dict)
    diameter_mm: np.ndarray | None = None
    stage_xy_mm: tuple | None = None
    role: str | None = None

    def __post_init__(self) -> None:
        where = self.path or "correspondences"
        ids = np.asarray(self.ids).astype(np.int64).reshape(-1)
        uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        if not len(ids) == len(uv) == len(xyz):
            raise InputError(f"{where}: ids ({len(ids)}), uv ({len(uv)}) and xyz ({len(xyz)}) differ in length")
        n = len(ids)
        uvc = uv.copy() if self.uv_corrected is None else np.asarray(self.uv_corrected, np.float64).reshape(n, 2)
        kind = np.full(n, "dot", "<U8") if self.kind is None else np.asarray(self.kind).astype("<U8").reshape(n)
        axes = np.full((n, 2), np.nan) if self.axes_px is None else np.asarray(self.axes_px, np.float64).reshape(n, 2)
        ang = np.full(n, np.nan) if self.angle_deg is None else np.asarray(self.angle_deg, np.float64).reshape(n)
        dia = None if self.diameter_mm is None else np.asarray(self.diameter_mm, np.float64).reshape(n)
        st = None if self.stage_xy_mm is None else tuple(float(v) for v in self.stage_xy_mm)
        for name, val in (("ids", ids), ("uv", uv), ("uv_corrected", uvc), ("xyz", xyz), ("kind", kind),
                          ("axes_px", axes), ("angle_deg", ang), ("diameter_mm", dia), ("stage_xy_mm", st)):
            object.__setattr__(self, name, val)

    def __len__(self) -> int:
        return int(len(self.ids))

    def to_dict(self) -> dict:
        """The image's entry of the correspondences file (JSON-ready)."""
        pts = []
        for k in range(len(self.ids)):
            p = {
                "id": int(self.ids[k]),
                "kind": str(self.kind[k]),
                "u": float(self.uv[k, 0]),
                "v": float(self.uv[k, 1]),
                "u_corr": float(self.uv_corrected[k, 0]),
                "v_corr": float(self.uv_corrected[k, 1]),
                "X": float(self.xyz[k, 0]),
                "Y": float(self.xyz[k, 1]),
                "Z": float(self.xyz[k, 2]),
                "axes_px": [float(self.axes_px[k, 0]), float(self.axes_px[k, 1])],
                "angle_deg": float(self.angle_deg[k]),
            }
            if self.diameter_mm is not None:
                p["diameter_mm"] = float(self.diameter_mm[k])
            pts.append(p)
        out = {
            "path": self.path,
            "points": pts,
            "n_markers": int(self.n_markers),
            "n_assigned": int(len(self.ids)),
            "n_dropped": int(self.n_dropped),
            "lattice_residual_px": float(self.lattice_residual_px),
            "info": _plain(self.info),
        }
        if self.role is not None:
            out["role"] = self.role
        if self.stage_xy_mm is not None:
            out["stage_xy_mm"] = list(self.stage_xy_mm)
        return out

    @classmethod
    def from_dict(cls, d: Any, i: int = 0) -> "Correspondences":
        """Inverse of :meth:`to_dict`; an InputError names the image and the key.

        Only ``path``, ``points`` and each point's ``id, u, v, X, Y, Z`` are
        required; ``u_corr, v_corr`` are used when every point has them.
        """
        if not isinstance(d, dict):
            raise InputError(f"correspondences[{i}]: expected an object with 'points', got {type(d).__name__}")
        pts = d.get("points")
        if not isinstance(pts, list):
            raise InputError(f"correspondences[{i}]: missing key 'points' (a list)")
        path = str(d.get("path", f"image{i}"))
        n = len(pts)
        try:
            ids = np.array([p["id"] for p in pts], np.int64)
            uv = np.array([[p["u"], p["v"]] for p in pts], float).reshape(n, 2)
            xyz = np.array([[p["X"], p["Y"], p["Z"]] for p in pts], float).reshape(n, 3)
            uvc = None
            if n and all(p.get("u_corr") is not None and p.get("v_corr") is not None for p in pts):
                uvc = np.array([[p["u_corr"], p["v_corr"]] for p in pts], float)
            dia = None
            if n and all(p.get("diameter_mm") is not None for p in pts):
                dia = np.array([p["diameter_mm"] for p in pts], float)
            axes = np.array([p.get("axes_px") or [np.nan, np.nan] for p in pts], float).reshape(n, 2)
            ang = np.array([np.nan if p.get("angle_deg") is None else p["angle_deg"] for p in pts], float)
            st = d.get("stage_xy_mm")
            return cls(path, ids, uv, xyz, uvc, np.array([p.get("kind", "dot") for p in pts], "<U8"),
                       axes, ang, int(d.get("n_markers", n)), int(d.get("n_dropped", 0)),
                       float(d.get("lattice_residual_px", float("nan")) if d.get("lattice_residual_px")
                             is not None else float("nan")),
                       dict(d.get("info") or {}), dia, None if st is None else tuple(st), d.get("role"))
        except KeyError as e:
            raise InputError(f"correspondences[{i}] ({path}): point lacks key {e}") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"correspondences[{i}] ({path}): bad value ({exc})") from None


def as_correspondences(correspondences: Any) -> list[Correspondences]:
    """Normalise the accepted inputs to a list of :class:`Correspondences`.

    Accepts a list of :class:`Correspondences`, of dicts (one image of the
    ``microcal correspond`` file), of objects with ``uv`` and ``xyz``
    attributes, or the whole ``{"images": [...]}`` document.  Every image
    must have each marker id at most once.
    """
    if isinstance(correspondences, dict) and "images" in correspondences:
        correspondences = correspondences["images"]
    if correspondences is None or len(correspondences) == 0:
        raise InputError("correspondences: no images given")
    out = []
    for i, c in enumerate(correspondences):
        if isinstance(c, Correspondences):
            out.append(c)
        elif isinstance(c, dict):
            out.append(Correspondences.from_dict(c, i))
        elif hasattr(c, "uv") and hasattr(c, "xyz"):
            out.append(Correspondences(
                str(getattr(c, "path", None) or f"image{i}"),
                np.asarray(getattr(c, "ids", np.arange(len(c.uv))), int), c.uv, c.xyz,
                getattr(c, "uv_corrected", None), getattr(c, "kind", None),
                diameter_mm=getattr(c, "diameter_mm", None), stage_xy_mm=getattr(c, "stage_xy_mm", None)))
        else:
            raise InputError(f"correspondences[{i}]: expected a dict or Correspondences, got {type(c).__name__}")
    for v in out:
        if len(np.unique(v.ids)) != len(v.ids):
            raise InputError(f"{v.path}: a marker id occurs twice")
    return out


def _plain(o: Any) -> Any:
    """Numpy values in ``info`` to plain Python (NaN kept: an in-memory copy)."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if hasattr(o, "to_dict") and callable(o.to_dict):
        return _plain(o.to_dict())
    if isinstance(o, PurePath):
        return str(o)
    return o
