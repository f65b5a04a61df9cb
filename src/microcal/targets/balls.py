"""Ball calibration objects of Q Sec. III: the one-ball and the tangent two-ball object."""

from __future__ import annotations

from dataclasses import dataclass

from microcal.errors import InputError

__all__ = ["OneBall", "TwoBall", "builtin_summary"]


@dataclass(frozen=True)
class OneBall:
    """A single precision ball (Q Sec. III.A-C).

    Parameters
    ----------
    radius_um : float
        Default 3175 um: a 1/4 inch bearing ball.  Source: Q Sec. IV.D's fitted
        ellipse for camera 1 has a radius of 909.7 px, which at Q's
        alpha = 0.2865 px/um is a ball radius of 3175 um.
    """

    radius_um: float = 3175.0

    def __post_init__(self):
        if not (float(self.radius_um) > 0):
            raise InputError(f"radius_um: expected a positive radius, got {self.radius_um!r}")

    def to_dict(self) -> dict:
        return {"model": "one-ball", "version": 1, "radius_um": float(self.radius_um)}

    @classmethod
    def from_dict(cls, d: dict) -> "OneBall":
        try:
            return cls(radius_um=float(d["radius_um"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"one-ball: expected key 'radius_um' (a number), got {d!r}") from exc


@dataclass(frozen=True)
class TwoBall:
    """Two tangent balls A (radius ``r1_um``) and B (``r2_um``), Q Sec. III.D.

    The centre distance is ``L_b = r1 + r2``.  Defaults: Q Sec. IV.E gives
    ``L_b = 3950 um`` only; the split into a 4.5 mm ball (r = 2250 um) and a
    3.4 mm ball (r = 1700 um), both stock bearing-ball sizes, is ours.  The
    different sizes let a detector tell A from B in every image.
    """

    r1_um: float = 2250.0
    r2_um: float = 1700.0

    def __post_init__(self):
        if not (float(self.r1_um) > 0 and float(self.r2_um) > 0):
            raise InputError(f"r1_um, r2_um: expected positive radii, got {self.r1_um!r}, {self.r2_um!r}")

    @property
    def L_b(self) -> float:
        """Centre distance in um (Q Sec. III.D: ``L_b = R1 + R2``)."""
        return float(self.r1_um) + float(self.r2_um)

    def radius(self, ball: str) -> float:
        """Radius of ball ``"A"`` (1) or ``"B"`` (2) in um."""
        b = str(ball).upper()
        if b in ("A", "1"):
            return float(self.r1_um)
        if b in ("B", "2"):
            return float(self.r2_um)
        raise InputError(f"ball: expected 'A' or 'B', got {ball!r}")

    def to_dict(self) -> dict:
        return {"model": "two-ball", "version": 1, "r1_um": float(self.r1_um), "r2_um": float(self.r2_um), "L_b_um": self.L_b}

    @classmethod
    def from_dict(cls, d: dict) -> "TwoBall":
        try:
            return cls(r1_um=float(d["r1_um"]), r2_um=float(d["r2_um"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"two-ball: expected keys 'r1_um', 'r2_um' (numbers), got {d!r}") from exc


def builtin_summary() -> dict:
    """The default ball objects, for ``microcal info``."""
    return {"one-ball": OneBall().to_dict(), "two-ball": TwoBall().to_dict()}
