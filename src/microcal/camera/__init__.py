"""The camera layer, used by every stage: what a camera is.

- :mod:`microcal.camera.params`: the model registry of the solvers (lens
  models, the parameter layout and its packing, :class:`CameraState`);
- :mod:`microcal.camera.projection`: projection with its analytic Jacobians;
- :mod:`microcal.camera.triangulate`: normalisation, undistortion and
  linear N-view triangulation;
- :mod:`microcal.camera.rig`: the frozen camera rig value
  (:class:`CalibrationResult`, the observations it was fitted to, its camera
  model JSON, version 2, with the reader of version 1);
- :mod:`microcal.camera.distortion`, :mod:`microcal.camera.pinhole`,
  :mod:`microcal.camera.telecentric`: the distortion, pinhole and
  telecentric models.

``calibrate`` and ``measure`` both build on this layer and never import each
other.
"""

from microcal.camera.distortion import Distortion, convert
from microcal.camera.pinhole import PinholeCamera

__all__ = ["Distortion", "PinholeCamera", "convert"]
