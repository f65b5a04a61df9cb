"""Former home of the parameter layout, kept so older imports resolve; the
layout lives in :mod:`microcal.camera.params`."""

from microcal.camera.params import INTRINSIC_NAMES, LENS_MODELS, CameraState, ParamLayout, lens_spec

__all__ = ["LENS_MODELS", "INTRINSIC_NAMES", "lens_spec", "CameraState", "ParamLayout"]
