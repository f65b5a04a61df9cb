"""Camera models: what a camera is (distortion, pinhole, telecentric)."""

from microcal.camera.distortion import Distortion, convert
from microcal.camera.pinhole import PinholeCamera

# TelecentricCamera lives in camera/telecentric.py

__all__ = ["Distortion", "PinholeCamera", "convert"]
