"""PNG overlays of detected markers on their image, for a person to look at."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["draw_markers", "write_overlay"]

_COLOURS = {  # BGR
    "dot": (0, 200, 0), "square": (0, 0, 255), "triangle": (255, 0, 255), "cross": (0, 200, 255),
}
_CLASS_COLOURS = [(0, 200, 0), (255, 160, 0), (0, 140, 255)]


def draw_markers(image, markers, scale: float | None = None, label: str | None = None) -> np.ndarray:
    """Return a BGR uint8 picture of ``image`` with the markers drawn.

    Dots are drawn as their fitted ellipse (size classes in different
    colours), special markers in their own colour with their kind written
    beside them, the field direction and up direction as arrows from the
    square.

    Parameters
    ----------
    image : (M, N) ndarray, any grey dtype
    markers : MarkerSet
    scale : float, optional
        Output magnification (default: so that the long side is >= 1024 px).
    label : str, optional
        Text in the top-left corner (default: count and scale).
    """
    a = np.asarray(image, dtype=np.float32)
    if a.ndim == 3:
        a = a.mean(axis=2)
    lo, hi = np.percentile(a, [0.5, 99.5])
    g = np.clip((a - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    if scale is None:
        scale = max(1.0, 1024.0 / max(g.shape))
    if scale != 1.0:
        g = cv2.resize(g, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA)
    out = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    sh = 4
    f = scale * (1 << sh)
    for i in range(len(markers)):
        u, v = markers.uv[i]
        if not np.isfinite([u, v]).all():
            continue
        kind = str(markers.kind[i])
        col = _COLOURS.get(kind, (0, 200, 0))
        if kind == "dot" and markers.size_class is not None and int(markers.size_class[i]) > 0:
            col = _CLASS_COLOURS[int(markers.size_class[i]) % 3]
        c = (int(round((u + 0.5) * f - 0.5 * (1 << sh))), int(round((v + 0.5) * f - 0.5 * (1 << sh))))
        ax = markers.axes_px[i]
        if np.isfinite(ax).all() and ax[0] > 0:
            cv2.ellipse(out, c, (max(1, int(ax[0] / 2 * f)), max(1, int(ax[1] / 2 * f))), float(markers.angle_deg[i]),
                        0, 360, col, 1, cv2.LINE_AA, sh)
        cv2.drawMarker(out, (c[0] >> sh, c[1] >> sh), col, cv2.MARKER_CROSS, 5, 1)
        if kind != "dot":
            cv2.putText(out, kind, ((c[0] >> sh) + 8, (c[1] >> sh) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
    sq = np.nonzero(markers.kind == "square")[0]
    if sq.size:
        p = markers.uv[sq[0]] * scale
        L = 2.5 * float(np.nanmax(markers.axes_px[sq[0]])) * scale
        for d, col in ((markers.field_direction, (0, 0, 255)), (markers.up_direction, (255, 0, 255))):
            if d is not None:
                q = p + L * np.asarray(d)
                cv2.arrowedLine(out, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), col, 2, cv2.LINE_AA, tipLength=0.2)
    text = label if label is not None else f"{len(markers)} markers, scale {markers.scale}, {markers.method}"
    cv2.putText(out, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 255), 2, cv2.LINE_AA)
    return out


def write_overlay(path, image, markers, **kw) -> None:
    """Draw ``markers`` on ``image`` and write a PNG to ``path`` (atomic)."""
    pic = draw_markers(image, markers, **kw)
    try:
        from microcal.io import write_image  # atomic writer of the project
    except ImportError:  # io not there yet
        write_image = None
    if write_image is not None:
        try:
            write_image(path, pic)
            return
        except Exception:  # colour not supported by write_image: fall back below
            pass
    import os
    import tempfile

    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=d)
    os.close(fd)
    try:
        if not cv2.imwrite(tmp, pic):
            raise OSError(f"could not write overlay {path}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
