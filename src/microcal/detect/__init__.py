"""microcal.detect: pixels -> markers (dots, special markers) with no camera
model (H Sec. 2.4): pre-processing, regions, sub-pixel centres, the stepped
and glass fields, planar dot grids and overlays.  ``detect/ball.py`` (the
telecentric ball) is a separate module of this package."""

from microcal.detect.centres import crb_disc_centre_px, fit_ellipse, refine_markers
from microcal.detect.grid import detect_dot_grid
from microcal.detect.markers import MarkerSet, detect_markers, knn_filter, lattice_model
from microcal.detect.overlay import draw_markers, write_overlay

__all__ = [
    "MarkerSet", "detect_markers", "detect_dot_grid", "knn_filter", "lattice_model", "refine_markers",
    "fit_ellipse", "crb_disc_centre_px", "draw_markers", "write_overlay",
]
