"""Shared by the benches: exact projections of a field through the
simulator's true cameras (no rendering), as correspondence dicts."""

from __future__ import annotations

import numpy as np

from microcal.camera import PinholeCamera


def project_views(ims, pid, pts, xyz_given, noise_px, rng, margin_px=40):
    """One correspondence dict per truth.json image record in ``ims``: the
    points ``pts`` (ids ``pid``) projected by that image's true camera, kept
    ``margin_px`` inside the frame, with N(0, ``noise_px``) noise, and
    ``xyz_given`` (e.g. the nominal coordinates) as their field coordinates."""
    out = []
    for im in ims:
        cam = PinholeCamera.from_dict(im["camera"])
        uv = cam.project(pts, on_fail="nan")
        w, h = cam.image_size
        ok = np.isfinite(uv).all(1) & (uv[:, 0] > margin_px) & (uv[:, 0] < w - margin_px) \
            & (uv[:, 1] > margin_px) & (uv[:, 1] < h - margin_px)
        uvn = uv[ok] + rng.normal(0, noise_px, (ok.sum(), 2))
        out.append({"path": im["path"], "stage_xy_mm": im["stage_xy_mm"], "points": [
            {"id": int(i), "u": float(a), "v": float(b), "X": float(x), "Y": float(y), "Z": float(z)}
            for i, (a, b), (x, y, z) in zip(pid[ok], uvn, xyz_given[ok])]})
    return out
