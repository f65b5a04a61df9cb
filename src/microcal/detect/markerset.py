"""The :class:`MarkerSet` every detector returns (one image's markers with
their sub-pixel centres) and the step that builds it from regions and
sub-pixel results, shared by the field and the dot-grid detectors."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from microcal.errors import DetectionError
from microcal.io import to_jsonable

__all__ = ["MarkerSet", "CENTRE_NOTE"]

CENTRE_NOTE = {
    "ellipse": "ellipse-centre (centre of the marker's imaged outline, Fitzgibbon fit to the "
    "half-contrast edge; biased against the projected circle centre under perspective and "
    "distortion: calibrate with conic projection using axes_px/angle_deg)",
    "centroid": "intensity-weighted centroid (biased against the projected circle centre under "
    "perspective and distortion like the ellipse centre; axes_px/angle_deg give the conic)",
}


@dataclass
class MarkerSet:
    """The markers found in one image (docs/api.md).

    Attributes
    ----------
    path : str or None
    uv : (N, 2) centres from the default estimator (``method``)
    kind : (N,) str  "dot" | "square" | "triangle" | "cross"
    area_px : (N,) region area at full resolution
    axes_px : (N, 2) (major, minor) full lengths of the fitted ellipse
    angle_deg : (N,) major-axis direction, degrees from +u towards +v
    size_class : (N,) int  glass field: 0 = smallest dots; else 0
    scale : int  scale-space level the markers were found on (0 = full resolution)
    method : str  "ellipse" | "centroid"
    timings_s : dict
    field_direction : (2,) unit vector along the lines, or None
    up_direction : (2,) unit vector of the target's +Y in the image, or None
    image_size : (width, height)
    uv_ellipse, uv_centroid : (N, 2) both estimators (NaN where one failed)
    fit_rms_px : (N,) rms residual of the ellipse fit
    extra : dict  anything else (polarity, scale of the field, ...)
    rule : (N,) str or None  which rule identified each marker (``"H Eq. 8"``,
        ``"target geometry"``, ``"H Eqs. 9-14"``, ``"grid consistency"``, ...)
    """

    path: str | None
    uv: np.ndarray
    kind: np.ndarray
    area_px: np.ndarray
    axes_px: np.ndarray
    angle_deg: np.ndarray
    size_class: np.ndarray
    scale: int = 0
    method: str = "ellipse"
    timings_s: dict = field(default_factory=dict)
    field_direction: np.ndarray | None = None
    up_direction: np.ndarray | None = None
    image_size: tuple[int, int] = (0, 0)
    uv_ellipse: np.ndarray | None = None
    uv_centroid: np.ndarray | None = None
    fit_rms_px: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    rule: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    @property
    def centre_note(self) -> str:
        """What ``uv`` is, and its bias (for the JSON ``"centre"`` key)."""
        return CENTRE_NOTE.get(self.method, self.method)

    def take(self, idx) -> "MarkerSet":
        """The markers ``idx`` (mask or indices) as a new MarkerSet."""
        idx = np.asarray(idx)
        def t(a):
            return None if a is None else np.asarray(a)[idx]
        return MarkerSet(
            path=self.path, uv=t(self.uv), kind=t(self.kind), area_px=t(self.area_px), axes_px=t(self.axes_px),
            angle_deg=t(self.angle_deg), size_class=t(self.size_class), scale=self.scale, method=self.method,
            timings_s=dict(self.timings_s), field_direction=self.field_direction, up_direction=self.up_direction,
            image_size=self.image_size, uv_ellipse=t(self.uv_ellipse), uv_centroid=t(self.uv_centroid),
            fit_rms_px=t(self.fit_rms_px), extra=dict(self.extra), rule=t(self.rule),
        )

    def to_dict(self) -> dict:
        """JSON-ready dict in the markers format of docs/detection.md (one image)."""
        def vec(a):
            return None if a is None else [float(x) for x in a]
        markers = []
        for i in range(len(self)):
            m = {
                "u": float(self.uv[i, 0]), "v": float(self.uv[i, 1]), "kind": str(self.kind[i]),
                "area_px": float(self.area_px[i]), "axes_px": [float(self.axes_px[i, 0]), float(self.axes_px[i, 1])],
                "angle_deg": float(self.angle_deg[i]), "size_class": int(self.size_class[i]),
            }
            if self.uv_ellipse is not None:
                m["u_ellipse"], m["v_ellipse"] = _f(self.uv_ellipse[i, 0]), _f(self.uv_ellipse[i, 1])
            if self.uv_centroid is not None:
                m["u_centroid"], m["v_centroid"] = _f(self.uv_centroid[i, 0]), _f(self.uv_centroid[i, 1])
            if self.fit_rms_px is not None:
                m["fit_rms_px"] = _f(self.fit_rms_px[i])
            if self.rule is not None and self.rule[i]:
                m["rule"] = str(self.rule[i])
            markers.append(m)
        return {
            "path": self.path, "scale": int(self.scale), "method": self.method, "centre": self.centre_note,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "field_direction": vec(self.field_direction), "up_direction": vec(self.up_direction),
            "timings_s": {k: float(v) for k, v in self.timings_s.items()},
            "extra": _jsonable(self.extra), "markers": markers,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "MarkerSet":
        """Inverse of :meth:`to_dict`."""
        ms = d.get("markers", [])
        n = len(ms)
        def col(key, default=np.nan):
            return np.array([m.get(key, default) if m.get(key, default) is not None else np.nan for m in ms], float)
        uv = np.stack([col("u"), col("v")], axis=1) if n else np.zeros((0, 2))
        has_e = n and "u_ellipse" in ms[0]
        has_c = n and "u_centroid" in ms[0]
        return cls(
            path=d.get("path"), uv=uv, kind=np.array([m["kind"] for m in ms], dtype="<U8"),
            area_px=col("area_px"), axes_px=np.array([m.get("axes_px", [np.nan, np.nan]) for m in ms], float).reshape(n, 2),
            angle_deg=col("angle_deg"), size_class=np.array([m.get("size_class", 0) for m in ms], int),
            scale=int(d.get("scale", 0)), method=d.get("method", "ellipse"), timings_s=dict(d.get("timings_s", {})),
            field_direction=None if d.get("field_direction") is None else np.array(d["field_direction"], float),
            up_direction=None if d.get("up_direction") is None else np.array(d["up_direction"], float),
            image_size=tuple(d.get("image_size", (0, 0))),
            uv_ellipse=np.stack([col("u_ellipse"), col("v_ellipse")], axis=1) if has_e else None,
            uv_centroid=np.stack([col("u_centroid"), col("v_centroid")], axis=1) if has_c else None,
            fit_rms_px=col("fit_rms_px") if n and "fit_rms_px" in ms[0] else None,
            extra=dict(d.get("extra", {})),
            rule=np.array([m.get("rule", "") for m in ms], dtype="<U16") if n and "rule" in ms[0] else None,
        )


def _f(x):
    x = float(x)
    return None if not np.isfinite(x) else x


def _jsonable(o):
    return to_jsonable(o, nan_to_none=False)


def _finish(reg, sub, method, scale, timings, path, image_shape, kind=None):
    """Build a MarkerSet from full-resolution regions and sub-pixel results."""
    if method not in ("ellipse", "centroid"):
        raise DetectionError(f"method must be 'ellipse' or 'centroid', got {method!r}")
    n = len(reg)
    uv_e = sub.uv_ellipse
    uv_c = sub.uv_centroid.copy()
    bad_c = ~np.isfinite(uv_c).all(axis=1)
    uv_c[bad_c] = reg.weighted_centroid[bad_c]
    if method == "ellipse":
        uv = uv_e.copy()
        bad = ~np.isfinite(uv).all(axis=1)
        uv[bad] = uv_c[bad]
    else:
        uv = uv_c.copy()
    axes = sub.axes_px.copy()
    ang = sub.angle_deg.copy()
    bad = ~np.isfinite(axes).all(axis=1)
    axes[bad, 0] = reg.major[bad]
    axes[bad, 1] = reg.minor[bad]
    ang[bad] = reg.angle_deg[bad]
    return MarkerSet(
        path=path, uv=uv, kind=np.array(kind if kind is not None else ["dot"] * n, dtype="<U8"),
        area_px=reg.area.astype(float), axes_px=axes, angle_deg=ang, size_class=np.zeros(n, int), scale=int(scale),
        method=method, timings_s=dict(timings), image_size=(int(image_shape[1]), int(image_shape[0])),
        uv_ellipse=uv_e, uv_centroid=uv_c, fit_rms_px=sub.fit_rms_px,
    )
