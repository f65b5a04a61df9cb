"""microcal: calibration and measurement for normal-case ultra-close-range
and telecentric micro-vision cameras.

See docs/conventions.md for pixel origin, axes, units and frame names.
"""

__version__ = "0.1.0"
