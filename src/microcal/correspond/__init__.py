"""microcal.correspond: markers -> 2D-3D correspondences without a camera model
(geometry-based distortion pre-correction H Eq. 15, assignment H Sec. 2.5.2)."""

from microcal.correspond.assign import (
    Correspondences,
    Lattice,
    assign,
    assign_dot_target,
    assign_glass_field,
    assign_grid,
    assign_stepped_field,
    grow_lattice,
    homography_residual_px,
    circle_image_centres,
    lattice_lines,
    lattice_right_angle_triples,
)
from microcal.correspond.precorrect import (
    NOTE,
    PreCorrection,
    angle_errors_deg,
    apply_radial,
    precorrect,
    precorrect_lines,
    right_angle_triples_knn,
    straightness_px,
)

__all__ = [
    "NOTE",
    "Correspondences",
    "Lattice",
    "PreCorrection",
    "angle_errors_deg",
    "apply_radial",
    "assign",
    "assign_dot_target",
    "assign_glass_field",
    "assign_grid",
    "assign_stepped_field",
    "grow_lattice",
    "homography_residual_px",
    "circle_image_centres",
    "lattice_lines",
    "lattice_right_angle_triples",
    "precorrect",
    "precorrect_lines",
    "right_angle_triples_knn",
    "straightness_px",
]
